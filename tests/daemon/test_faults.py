"""The fault campaign on the emulator: every fault injected mid-move, judged on the truth.

Deterministic clock (the emulator in lockstep with the daemon): every figure here is in
emulated time. After any single-axis fault, all six axes stop together, the shape stays one
the backbone can take (each segment's true arc length within 1 mm of its rest length), the
fault is reported by name, nothing moves until a new command, and ``reset`` recovers.
"""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from daemon_rig import Rig

from cablectl.errors import ApiError
from cablectl.rpc import ErrorCode

REST_MM = (200.0, 220.0)


@pytest.fixture
def backend() -> str:
    """The campaign runs on the model board (its faults act on the firmware's model too)."""
    return "model"


#: A move with 20-30 mm of travel on several cables, both segments bent.
BEND = [(4.0, 0.3), (5.0, 2.0)]


async def advance(rig: Rig, duration_s: float) -> None:
    """Let ``duration_s`` of emulated time pass."""
    end = (rig.emulator.truth().board_time_us or 0) + int(duration_s * 1e6)
    while (rig.emulator.truth().board_time_us or 0) < end:  # noqa: ASYNC110
        await asyncio.sleep(0)


def arc_lengths_mm(rig: Rig) -> tuple[float, float]:
    arcs = rig.emulator.truth().arcs
    return arcs[0][0] * 1e3, arcs[1][0] * 1e3


def assert_safe_shape(rig: Rig) -> None:
    for seg, (s, rest) in enumerate(zip(arc_lengths_mm(rig), REST_MM, strict=True)):
        assert abs(s - rest) <= 1.0, f"segment {seg + 1}: true arc length {s:.2f} mm"


def moved_mm(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return max(abs(x - y) for x, y in zip(a, b, strict=True))


async def fault_mid_move(rig: Rig, kind: str, **fields: Any) -> dict[str, Any]:
    """Start the move, inject the fault 1 s in, give the daemon 2 s; return the status."""
    await rig.client.set_arcs(BEND)
    await advance(rig, 1.0)
    await rig.emulator.inject_fault(kind, **fields)
    await advance(rig, 2.0)
    return await rig.client.get_status()


async def assert_still_after(rig: Rig, seconds: float, creeping: int | None = None) -> None:
    """No axis moves (but ``creeping``, whose fault moves it by itself) and no duty is on."""
    before = rig.emulator.truth().positions_mm
    await advance(rig, seconds)
    after = rig.emulator.truth().positions_mm
    keep = [i for i in range(6) if i != creeping]
    assert moved_mm(tuple(before[i] for i in keep), tuple(after[i] for i in keep)) < 0.05
    assert not any(rig.emulator.stats()["applied_duty"])


async def assert_recovers(rig: Rig) -> None:
    rig.emulator.clear_faults()
    await advance(rig, 0.5)
    await assert_still_after(rig, 1.0)  # a fault that cleared by itself moves nothing
    with pytest.raises(ApiError) as info:
        await rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)])
    assert info.value.code == ErrorCode.REJECTED  # latched until reset
    await rig.client.reset()
    await advance(rig, 0.2)
    status = await rig.client.get_status()
    assert status["fault"] is None
    await rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)])
    done = await rig.client.wait_until_arrived(120)
    assert done["arrived"] is True


@pytest.mark.parametrize(
    ("kind", "fields", "cause"),
    [
        ("sensor_open", {"channel": 1}, "sensor_rail"),
        pytest.param("sensor_short", {"channel": 4}, "sensor_rail", marks=pytest.mark.slow),
        pytest.param("stall", {"channel": 0}, "stall", marks=pytest.mark.slow),
        pytest.param(
            "slip",
            {"channel": 2, "loss_fraction": 1.0, "drift_mm_s": -0.5},
            None,
            marks=pytest.mark.slow,
        ),
    ],
    ids=["sensor_open", "sensor_short", "stall", "slip"],
)
async def test_a_single_axis_fault_stops_all_axes_in_a_safe_shape(
    fast_rig: Rig, kind: str, fields: dict[str, Any], cause: str | None
) -> None:
    rig = fast_rig
    status = await fault_mid_move(rig, kind, **fields)
    fault = status["fault"]
    assert fault is not None, f"{kind} not reported: {status['errors'][-3:]}"
    assert fault["axis"] == fields["channel"]
    if cause is not None:
        assert fault["cause"] == cause
    else:
        assert fault["cause"] in ("slip", "stall", "tracking", "effort")
    assert status["axes"][fields["channel"]]["fault"] == fault["cause"]
    assert status["moving"] is False
    assert all(a["duty"] == 0 for a in status["axes"])
    assert any(fault["cause"] in e["message"] for e in status["errors"])
    assert_safe_shape(rig)
    await assert_still_after(rig, 2.0, creeping=fields["channel"] if kind == "slip" else None)
    await assert_recovers(rig)


async def test_a_target_within_the_end_stop_margin_is_refused(fast_rig: Rig) -> None:
    status = await fast_rig.client.get_status()
    lengths = [a["measured_mm"] for a in status["axes"]]
    # Cable 1 paid out 74.6 mm: its actuator would go to 0.4 mm, within 2 mm of the end.
    lengths[0] += 74.6
    with pytest.raises(ApiError) as info:
        await fast_rig.client.set_cable_lengths(lengths)
    assert info.value.code in (ErrorCode.OUT_OF_RANGE, ErrorCode.UNREACHABLE)
    config = await fast_rig.client.rpc.call("get_config")
    assert config["board"]["soft_limit_margin_mm"] > 0  # the board's limits sit inside


@pytest.mark.slow
async def test_a_hang_ended_by_the_board_watchdog_counts_a_reboot(fast_rig: Rig) -> None:
    rig = fast_rig
    before = (await rig.client.get_status())["link"]
    await rig.emulator.inject_fault("hang", duration_s=2.0)
    await advance(rig, 6.0)
    status = await rig.client.get_status()
    assert status["link"]["state"] == "ready"
    assert status["link"]["reboots"] == before["reboots"] + 1
    assert status["link"]["last_reset_cause"] is not None


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["corrupt", "drop"])
async def test_a_lossy_link_rides_through_a_move(rig: Rig, kind: str) -> None:
    # Real time: riding through losses is about host timing (command repetition), which the
    # deterministic clock does not model.
    emu0 = rig.emulator.stats()["sent"]["watchdog_trips"]
    stalls0 = (await rig.client.get_status())["timing"]["host_stalls_past_watchdog"]
    await rig.emulator.inject_fault(kind, rate=0.05)
    try:
        await rig.client.set_arcs(BEND)
        done = await rig.client.wait_until_arrived(120)
    finally:
        rig.emulator.clear_faults()
    assert done["arrived"] is True
    trips = rig.emulator.stats()["sent"]["watchdog_trips"] - emu0
    # Lost frames are bridged by repeated commands; a receiver stalled on a corrupted LEN
    # byte can hold every MOTOR back for 100 ms now and then, but the bytes keep coming, so
    # the board waits up to 3 x watchdog_ms for a valid one (protocol.md R-WATCHDOG). A host
    # that a busy machine kept silent for the watchdog's 100 ms is stopped, as it must be:
    # only those stalls may trip it (one trip at 5 % loss beside two CPU-bound processes).
    timing = done["status"]["timing"]
    silent = timing["host_stalls_past_watchdog"] - stalls0  # during this move, each >= 100 ms
    assert trips <= silent, f"{trips} board watchdog trips at 5 % byte {kind}: {timing}"
    assert done["status"]["link"]["command_repeats"] > 0
    assert done["status"]["loop"]["replans"] <= 1  # no stop-and-go


async def test_a_board_unheard_for_2s_trips_no_watchdog_while_the_daemon_says_hello(
    rig: Rig,
) -> None:
    """protocol.md R-HELLO-DISARMS with the daemon: the board hears the host but is not heard
    for 2 s; the daemon zeroes its command and repeats HELLO every 250 ms (R-HELLO-REPEAT), and
    the board, driving nothing, trips no watchdog (it tripped after each HELLO before).

    Real time: the deterministic clock's lockstep waits for the host after every frame the
    board sends, and a host that hears none answers only every 250 ms.
    """
    silences0 = (await rig.client.get_status())["link"]["board_silences"]
    await rig.emulator.inject_fault("drop", rate=1.0, direction="to_host")
    # Once the daemon has noticed the silence it drives nothing and only says HELLO. (Before
    # that, a busy host may let 100 ms pass between its last commands: a trip then is
    # R-WATCHDOG doing its job, not a HELLO's.)
    start_us = rig.emulator.truth().board_time_us or 0
    while (await rig.client.get_status())["link"]["state"] == "ready":
        now_us = rig.emulator.truth().board_time_us or 0
        assert now_us - start_us < 3_000_000, "the daemon never noticed the silence"
        await asyncio.sleep(0.02)
    trips0 = rig.emulator.stats()["sent"]["watchdog_trips"]
    await advance(rig, 1.5)  # six HELLOs
    assert rig.emulator.stats()["sent"]["watchdog_trips"] == trips0  # one after each, before
    rig.emulator.clear_faults()
    await advance(rig, 1.0)
    status = await rig.client.get_status()
    assert status["link"]["state"] == "ready"
    assert status["link"]["board_silences"] == silences0 + 1
