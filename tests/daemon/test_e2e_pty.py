"""End to end over a pty: client → socket API → daemon → pyserial → pty → emulated board.

Real time: every move here takes the seconds the actuators need.
"""

from __future__ import annotations

import asyncio

import pytest
from daemon_rig import Rig

from cablectl.errors import ApiError
from cablectl.rpc import ErrorCode

TOLERANCE_MM = 0.2


def slowest_axis_min_time_s(
    rig: Rig, start_pos: tuple[float, ...], goal_pos: tuple[float, ...]
) -> float:
    """True distance / true top speed of each axis (the emulator's load model), worst axis."""
    p = rig.emulator.params.actuator
    worst = 0.0
    for a, b in zip(start_pos, goal_pos, strict=True):
        speed = p.full_speed_mm_s
        if b > a:  # pulling the cable in: slower under tension (at the far end, worst case)
            speed *= 1.0 - p.pull_slowdown * (0.5 + 0.5 * max(a, b) / p.stroke_mm)
        worst = max(worst, abs(b - a) / speed)
    return worst


async def advance_emulated(
    rig: Rig, duration_us: int, track: list[tuple[float, ...]] | None = None
) -> None:
    """Yield to the event loop until emulated time has advanced ``duration_us``.

    With ``track``, record the true positions at every pass (about every emulated ms).
    """
    end = (rig.emulator.truth().board_time_us or 0) + duration_us
    while True:
        truth = rig.emulator.truth()
        if track is not None:
            track.append(truth.positions_mm)
        if (truth.board_time_us or 0) >= end:
            return
        await asyncio.sleep(0)


def true_overshoot_mm(track: list[tuple[float, ...]], start: tuple[float, ...]) -> float:
    """Physical overshoot: excursion past where each actuator finally rests, along its travel."""
    rest = track[-1]
    worst = 0.0
    for i in range(6):
        travel = rest[i] - start[i]
        if abs(travel) < 0.5:
            continue
        sign = 1.0 if travel > 0 else -1.0
        worst = max(worst, max((p[i] - rest[i]) * sign for p in track))
    return worst


@pytest.mark.slow
async def test_moves_reach_targets_fast_and_without_overshoot(fast_rig: Rig) -> None:
    """Measured on the board's clock, with the emulator in deterministic mode over the pty."""
    rig = fast_rig
    # Long moves (~40 mm on the longest cable, 7-8 s): the fixed costs of a move
    # (acceleration, settling) are ~0.2 s, so the 10 % bound means something only past ~20 mm.
    for kappa_phi in ([(4.5, 0.0), (0.0, 0.0)], [(0.0, 0.0), (0.0, 0.0)], [(4.0, 2.0), (6.0, -1)]):
        true_start = rig.emulator.truth().positions_mm
        track: list[tuple[float, ...]] = []
        reply = await rig.client.set_arcs(kappa_phi)
        # a wall-clock bound against a hang only: the firmware in simavr on the lockstep clock
        # of a busy machine takes far more wall time than the 7-8 s of board time a move takes
        waiting = asyncio.create_task(rig.client.wait_until_arrived(600))
        while not waiting.done():  # the true positions at (nearly) every emulated millisecond
            track.append(rig.emulator.truth().positions_mm)
            await asyncio.sleep(0)
        done = waiting.result()
        status = done["status"]
        assert done["arrived"] is True, (status["moving"], status["fault"], status["errors"])
        move = done["status"]["last_move"]
        assert move["start_board_time_us"] == reply["start_board_time_us"]
        goal = reply["lengths_mm"]
        # hold for 0.5 s (emulated) and look again: still on target, no late overshoot
        await advance_emulated(rig, 500_000, track)
        # The SoftPot reading is noisy (σ ≈ 0.05 mm): judge the average over 200 ms of holding.
        readings = []
        for _ in range(20):
            await advance_emulated(rig, 10_000)
            status = await rig.client.get_status()
            readings.append([a["measured_mm"] for a in status["axes"]])
        final = [sum(col) / len(col) for col in zip(*readings, strict=True)]
        errors = [abs(f - g) for f, g in zip(final, goal, strict=True)]
        # the physical minimum of the true travel (the uncalibrated SoftPots misjudge it)
        t_min = slowest_axis_min_time_s(rig, true_start, rig.emulator.truth().positions_mm)
        over = true_overshoot_mm(track, true_start)
        print(
            f"move {kappa_phi}: {move['duration_s']:.3f} s vs minimum {t_min:.3f} s "
            f"({move['duration_s'] / t_min:.3f}x), final error {max(errors):.3f} mm (measured), "
            f"overshoot {over:.3f} mm (true), {max(status['last_move']['overshoot_mm']):.3f} mm "
            f"(measured, incl. sensor noise), {len(track)} truth samples"
        )
        assert max(errors) <= TOLERANCE_MM, errors
        assert t_min > 6.0  # long enough for the 10 % bound to mean something
        assert move["duration_s"] <= 1.10 * t_min, (move["duration_s"], t_min)
        assert over <= TOLERANCE_MM, over


async def test_true_lengths_match_targets_on_the_ideal_robot(ideal_fast_rig: Rig) -> None:
    """The robot as drawn, linear SoftPots: the true cable lengths are where the daemon aims.

    (On the built, uncalibrated robot they are not: that is what ``cablectl calibrate`` and
    tests/calibration are about.)
    """
    rig = ideal_fast_rig
    for kappa_phi in ([(4.0, 2.0), (6.0, -1)], [(2.0, -0.5), (3.0, 1.0)]):
        reply = await rig.client.set_arcs(kappa_phi)
        assert (await rig.client.wait_until_arrived(60))["arrived"] is True
        await advance_emulated(rig, 300_000)
        truth = rig.emulator.truth()
        goal = reply["lengths_mm"]
        true_err = [abs(t - g) for t, g in zip(truth.cable_lengths_mm, goal, strict=True)]
        assert max(true_err) <= TOLERANCE_MM, true_err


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
    assert isinstance(info.value.data, dict)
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


async def assert_actuators_at_rest(rig: Rig, coast_s: float, tolerance_mm: float = 0.01) -> None:
    """After ``coast_s`` (the actuators' run-down), the true positions stay put for 0.5 s."""
    await rig.sleep_emulated(coast_s)
    frozen = rig.emulator.truth().positions_mm
    await rig.sleep_emulated(0.5)
    assert rig.emulator.truth().positions_mm == pytest.approx(frozen, abs=tolerance_mm)


async def test_estop_latches_until_reset(rig: Rig) -> None:
    await rig.client.set_arcs([(1.5, 0.0), (0.0, 0.0)])
    waiting = asyncio.create_task(rig.client.wait_until_arrived(30))
    await rig.sleep_emulated(0.5)
    await rig.client.estop()
    assert (await asyncio.wait_for(waiting, 5))["arrived"] is False
    await assert_actuators_at_rest(rig, coast_s=0.2)
    status = await rig.client.get_status()
    assert status["estopped"] is True
    assert "ESTOP" in status["board"]["flags"]
    with pytest.raises(ApiError) as info:
        await rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)])
    assert info.value.code == ErrorCode.REJECTED
    await rig.client.reset()
    await rig.sleep_emulated(0.1)
    await rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)])
    assert (await rig.client.wait_until_arrived(30))["arrived"] is True


async def test_hardware_estop_button_stops_and_holds_until_released_and_reset(rig: Rig) -> None:
    """Issue 19: the board's e-stop input, end to end: status, refusals, release, reset."""
    await rig.client.set_arcs([(1.5, 0.0), (0.0, 0.0)])
    waiting = asyncio.create_task(rig.client.wait_until_arrived(30))
    await rig.sleep_emulated(0.5)
    await rig.emulator.inject_fault("estop_button")
    assert (await asyncio.wait_for(waiting, 5))["arrived"] is False
    await assert_actuators_at_rest(rig, coast_s=0.2)
    status = await rig.client.get_status()
    assert status["estopped"] is True
    assert status["estop_button"] is True
    assert {"ESTOP", "ESTOP_BUTTON"} <= set(status["board"]["flags"])
    assert any("hardware e-stop" in e["message"] for e in status["errors"])
    for request in (rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)]), rig.client.reset()):
        with pytest.raises(ApiError) as info:
            await request
        assert info.value.code == ErrorCode.REJECTED
    rig.emulator.clear_faults()  # released: the latch holds until reset
    await rig.sleep_emulated(0.1)
    status = await rig.client.get_status()
    assert status["estop_button"] is False
    assert status["estopped"] is True
    assert "ESTOP" in status["board"]["flags"]
    await rig.client.reset()
    await rig.sleep_emulated(0.1)
    assert "ESTOP" not in (await rig.client.get_status())["board"]["flags"]
    await rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)])
    assert (await rig.client.wait_until_arrived(30))["arrived"] is True


async def test_unplug_mid_move_stops_motors_and_daemon_reconnects(rig: Rig) -> None:
    await rig.client.set_arcs([(2.0, 1.0), (0.0, 0.0)])
    waiting = asyncio.create_task(rig.client.wait_until_arrived(30))
    await rig.sleep_emulated(1.0)
    await rig.emulator.unplug()
    # A client waiting for the move hears that it ended without arriving.
    assert (await asyncio.wait_for(waiting, 5))["arrived"] is False
    await assert_actuators_at_rest(rig, coast_s=0.5)
    status = await rig.client.get_status()
    assert status["link"]["state"] != "ready"
    await rig.emulator.replug()
    await rig.daemon.wait_ready(10.0)
    status = await rig.client.get_status()
    assert status["link"]["state"] == "ready"
    assert status["link"]["connects"] >= 2
    assert any("during a move" in e["message"] for e in status["errors"])
    assert status["moving"] is False  # the interrupted move is cancelled, not resumed blindly
    # The rebooted board's clock started again near 0: the loop takes the new time base.
    before, timing0 = status["loop"], status["timing"]
    board0 = rig.emulator.stats()["sent"] or {}
    await rig.client.set_arcs([(0.5, 1.0), (0.0, 0.0)])
    done = await rig.client.wait_until_arrived(30)
    assert done["arrived"] is True
    after, timing1 = done["status"]["loop"], done["status"]["timing"]
    assert after["refused_samples"] == before["refused_samples"]
    # Samples the loop did not see: lost on the way, or left out on purpose (a newer one was
    # read at the same time, or one came too late: protocol.md §2.6). Only the first count.
    skipped = sum(timing1[k] - timing0[k] for k in ("backlog_samples", "stale_samples"))
    # Frames lost on the wire (a busy machine kept the daemon from reading, and the pty
    # overflowed) are counted by their SEQ gaps: not a time-base error either.
    lost = done["status"]["link"]["frames_lost"] - status["link"]["frames_lost"]
    # Instants the board itself passed over, late (the in-process model board when a busy
    # machine kept this process off the CPU; the firmware does not count them).
    board1 = rig.emulator.stats()["sent"] or {}
    unsent = board1.get("instants_skipped", 0) - board0.get("instants_skipped", 0)
    assert after["missed_samples"] - before["missed_samples"] - skipped - lost - unsent < 20
    assert after["samples"] > before["samples"] + 50


async def test_silent_host_trips_the_board_watchdog(rig: Rig) -> None:
    """The host stops commanding mid-move (its writes are lost): the board stops by itself."""
    await rig.client.set_arcs([(2.0, -1.0), (0.0, 0.0)])
    await rig.sleep_emulated(1.0)
    await rig.emulator.inject_fault("drop", rate=1.0, direction="to_board")
    await rig.sleep_emulated(0.15)  # watchdog_ms = 100, plus a telemetry period and margin
    assert rig.emulator.stats()["applied_duty"] == [0] * 6
    # the actuators coast to rest (time constant 50 ms)
    await assert_actuators_at_rest(rig, coast_s=0.3, tolerance_mm=0.005)
    status = await rig.client.get_status()
    assert any("WATCHDOG" in e["message"] for e in status["errors"])


async def test_stop_decelerates_and_holds_and_is_not_an_arrival(fast_rig: Rig) -> None:
    rig = fast_rig
    reply = await rig.client.set_arcs([(4.0, 0.0), (0.0, 0.0)])
    waiting = asyncio.create_task(rig.client.wait_until_arrived(60))
    await advance_emulated(rig, 2_000_000)  # 2 s into a ~7 s move
    await rig.client.stop()
    done = await asyncio.wait_for(waiting, 30)
    assert done["arrived"] is False
    status = done["status"]
    assert status["moving"] is False
    assert status["last_move"]["cancelled"] is True
    # it stopped part-way, and holds there
    held = [a["measured_mm"] for a in status["axes"]]
    goal = reply["lengths_mm"]
    assert max(abs(h - g) for h, g in zip(held, goal, strict=True)) > 10.0
    track: list[tuple[float, ...]] = []
    await advance_emulated(rig, 1_000_000, track)
    drift = max(abs(a - b) for a, b in zip(track[0], track[-1], strict=True))
    assert drift < 0.2


@pytest.mark.slow
async def test_moves_on_the_ideal_robot_take_at_most_1_05_times_the_physical_minimum(
    ideal_fast_rig: Rig,
) -> None:
    """Bends and the way back to straight (which once took 1.06×), on the board's clock."""
    rig = ideal_fast_rig
    for kappa_phi in ([(4.0, 2.0), (6.0, -1.0)], [(0.0, 0.0), (0.0, 0.0)], [(4.5, 0.0), (0, 0)]):
        start = rig.emulator.truth().positions_mm
        await rig.client.set_arcs(kappa_phi)
        done = await rig.client.wait_until_arrived(60)
        assert done["arrived"] is True
        end = rig.emulator.truth().positions_mm
        travel = max(abs(a - b) for a, b in zip(start, end, strict=True))
        t_min = slowest_axis_min_time_s(rig, start, end)
        duration = done["status"]["last_move"]["duration_s"]
        assert travel >= 15.0
        assert duration <= 1.05 * t_min, (kappa_phi, duration, t_min)
