"""End to end over a pty: client → socket API → daemon → pyserial → pty → emulated board.

Real time: every move here takes the seconds the actuators need.
"""

from __future__ import annotations

import asyncio
import math

import pytest
from daemon_rig import Rig

from cablectl.errors import ApiError
from cablectl.rpc import ErrorCode

pytestmark = pytest.mark.slow

TOLERANCE_MM = 0.2


def slowest_axis_min_time_s(rig: Rig, start_mm: list[float], goal_mm: list[float]) -> float:
    """Distance / true top speed of each axis (the emulator's load model), worst axis."""
    p = rig.emulator.params.actuator
    worst = 0.0
    positions = rig.daemon.controller.axis_map
    start_pos = positions.lengths_to_positions(start_mm)
    goal_pos = positions.lengths_to_positions(goal_mm)
    for a, b in zip(start_pos, goal_pos, strict=True):
        speed = p.full_speed_mm_s
        if b > a:  # pulling the cable in: slower under tension (at the far end, worst case)
            speed *= 1.0 - p.pull_slowdown * (0.5 + 0.5 * max(a, b) / p.stroke_mm)
        worst = max(worst, abs(b - a) / speed)
    return worst


async def move_and_watch(rig: Rig, kappa_phi: list[tuple[float, float]]) -> dict[str, object]:
    """Command a move, stream telemetry at 100 Hz until it settles, then hold 0.5 s."""
    status = await rig.client.get_status()
    start = [a["measured_mm"] for a in status["axes"]]
    samples: list[list[float]] = []
    stream = rig.client.telemetry(100.0)
    collector_started = asyncio.Event()

    async def collect() -> None:
        async for note in stream:
            collector_started.set()
            samples.append(note["measured_mm"])

    collector = asyncio.create_task(collect())
    await asyncio.wait_for(collector_started.wait(), 5)
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    reply = await rig.client.set_arcs(kappa_phi)
    done = await rig.client.wait_until_arrived(60)
    elapsed = loop.time() - t0
    await asyncio.sleep(0.5)
    collector.cancel()
    await rig.client.rpc.call("unsubscribe")
    final = await rig.client.get_status()
    return {
        "start": start,
        "goal": reply["lengths_mm"],
        "arrived": done["arrived"],
        "elapsed_s": elapsed,
        "samples": samples,
        "final": [a["measured_mm"] for a in final["axes"]],
    }


def overshoot_mm(start: list[float], goal: list[float], samples: list[list[float]]) -> float:
    """Largest excursion past the goal, in the direction of travel, over all axes."""
    worst = 0.0
    for i in range(6):
        direction = math.copysign(1.0, goal[i] - start[i])
        if abs(goal[i] - start[i]) < 1.0:
            continue  # an axis that barely moves has no direction to overshoot in
        for s in samples:
            worst = max(worst, (s[i] - goal[i]) * direction)
    return worst


async def test_moves_reach_targets_fast_and_without_overshoot(rig: Rig) -> None:
    for kappa_phi in ([(1.6, 0.0), (0.0, 0.0)], [(1.0, math.pi), (3.0, 0.5)]):
        result = await move_and_watch(rig, kappa_phi)
        goal, final = result["goal"], result["final"]
        assert result["arrived"] is True
        errors = [abs(f - g) for f, g in zip(final, goal, strict=True)]  # type: ignore[arg-type]
        assert max(errors) <= TOLERANCE_MM, errors
        t_min = slowest_axis_min_time_s(rig, result["start"], goal)  # type: ignore[arg-type]
        assert t_min > 1.5  # a move long enough for the 10 % bound to mean something
        assert result["elapsed_s"] <= 1.10 * t_min, (result["elapsed_s"], t_min)
        over = overshoot_mm(result["start"], goal, result["samples"])  # type: ignore[arg-type]
        assert over <= TOLERANCE_MM, over
        # Task space: the emulator's true tip agrees with the model to the sensor's accuracy.
        truth = rig.emulator.truth()
        true_err = [abs(t - g) for t, g in zip(truth.cable_lengths_mm, goal, strict=True)]  # type: ignore[arg-type]
        assert max(true_err) < 2.0  # uncalibrated SoftPot nonlinearity is up to ±1.5 mm


async def test_bad_requests_get_structured_errors_and_change_nothing(rig: Rig) -> None:
    client = rig.client.rpc
    before = await rig.client.get_status()
    cases = [
        ("set_cable_lengths", {"lengths_mm": [200, 200, 200, 420, 420]}, ErrorCode.INVALID_PARAMS),
        (
            "set_cable_lengths",
            {"lengths_mm": ["a", 200, 200, 420, 420, 420]},
            ErrorCode.INVALID_PARAMS,
        ),
        (
            "set_cable_lengths",
            {"lengths_mm": [100, 200, 200, 420, 420, 420]},
            ErrorCode.OUT_OF_RANGE,
        ),
        (
            "set_cable_lengths",
            {"lengths_mm": [205, 205, 205, 420, 420, 420]},
            ErrorCode.UNREACHABLE,
        ),
        ("set_arcs", {"segments": [{"kappa_per_m": 50, "phi_rad": 0}] * 2}, ErrorCode.OUT_OF_RANGE),
        ("set_tip", {"position_m": [1.0, 0.0, 0.0]}, ErrorCode.UNREACHABLE),
        ("no_such_method", {}, ErrorCode.METHOD_NOT_FOUND),
        ("subscribe", {"rate_hz": 1e6}, ErrorCode.OUT_OF_RANGE),
    ]
    for method, params, code in cases:  # (NaN/Infinity: see the raw-socket test)
        with pytest.raises(ApiError) as info:
            await client.call(method, params)
        assert info.value.code == code, (method, params, info.value)
    # Unreachable tip targets name the nearest reachable point.
    with pytest.raises(ApiError) as info:
        await client.call("set_tip", {"position_m": [1.0, 0.0, 0.0]})
    assert len(info.value.data["nearest_position_m"]) == 3
    after = await rig.client.get_status()
    assert after["moving"] is False
    assert [a["target_mm"] for a in after["axes"]] == [a["target_mm"] for a in before["axes"]]


async def test_raw_garbage_and_oversized_lines_on_the_socket(rig: Rig) -> None:
    reader, writer = await asyncio.open_unix_connection(rig.daemon.socket_path)
    try:
        writer.write(b"this is not json\n")
        writer.write(b'{"jsonrpc": "2.0", "id": 1, "method": "ping", "params": {"x": NaN}}\n')
        await writer.drain()
        first = await asyncio.wait_for(reader.readline(), 5)
        second = await asyncio.wait_for(reader.readline(), 5)
        assert b"-32700" in first
        assert b"-32700" in second or b"-32602" in second
        writer.write(b"[" * 70000 + b"\n")
        await writer.drain()
        third = await asyncio.wait_for(reader.readline(), 5)
        assert str(int(ErrorCode.LINE_TOO_LONG)).encode() in third
    finally:
        writer.close()
    # The daemon is still serving everyone else.
    assert (await rig.client.rpc.call("ping"))["pong"] is True


async def test_estop_latches_until_reset(rig: Rig) -> None:
    await rig.client.set_arcs([(1.5, 0.0), (0.0, 0.0)])
    await asyncio.sleep(0.5)
    await rig.client.estop()
    await asyncio.sleep(0.2)
    frozen = rig.emulator.truth().positions_mm
    await asyncio.sleep(0.5)
    assert rig.emulator.truth().positions_mm == pytest.approx(frozen, abs=0.01)
    status = await rig.client.get_status()
    assert status["estopped"] is True
    assert "ESTOP" in status["board"]["flags"]
    with pytest.raises(ApiError) as info:
        await rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)])
    assert info.value.code == ErrorCode.REJECTED
    await rig.client.reset()
    await asyncio.sleep(0.1)
    await rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)])
    assert (await rig.client.wait_until_arrived(30))["arrived"] is True


async def test_unplug_mid_move_stops_motors_and_daemon_reconnects(rig: Rig) -> None:
    await rig.client.set_arcs([(2.0, 1.0), (0.0, 0.0)])
    await asyncio.sleep(1.0)
    await rig.emulator.unplug()
    await asyncio.sleep(0.5)
    frozen = rig.emulator.truth().positions_mm
    await asyncio.sleep(0.5)
    assert rig.emulator.truth().positions_mm == pytest.approx(frozen, abs=0.01)
    status = await rig.client.get_status()
    assert status["link"]["state"] != "ready"
    await rig.emulator.replug()
    await rig.daemon.wait_ready(10.0)
    status = await rig.client.get_status()
    assert status["link"]["state"] == "ready"
    assert status["link"]["connects"] >= 2
    assert any("during a move" in e["message"] for e in status["errors"])
    assert status["moving"] is False  # the interrupted move is cancelled, not resumed blindly


async def test_silent_host_trips_the_board_watchdog(rig: Rig) -> None:
    """The host stops commanding mid-move (its writes are lost): the board stops by itself."""
    await rig.client.set_arcs([(2.0, -1.0), (0.0, 0.0)])
    await asyncio.sleep(1.0)
    await rig.emulator.inject_fault("drop", rate=1.0, direction="to_board")
    await asyncio.sleep(0.15)  # watchdog_ms = 100, plus a telemetry period and margin
    assert rig.emulator.stats()["applied_duty"] == [0] * 6
    await asyncio.sleep(0.3)  # the actuators coast to rest (time constant 50 ms)
    frozen = rig.emulator.truth().positions_mm
    await asyncio.sleep(0.3)
    assert rig.emulator.truth().positions_mm == pytest.approx(frozen, abs=0.005)
    status = await rig.client.get_status()
    assert any("WATCHDOG" in e["message"] for e in status["errors"])
