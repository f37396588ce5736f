"""The three-segment, nine-cable robot end to end on one Mega and on two Unos.

client → daemon → a pty per board → the emulator's boards on one robot plant. The same bars
as the one-board robot's (test_three_segments_e2e.py): each move's time on the board's clock
within 5 % of the slowest axis's physical minimum (true travel at the true speed, 5.7 mm/s
less the pulling load), every true cable length within 0.1 mm of the goal at arrival. Then
what several boards add: each board's link and clock in ``get_status.boards``, a fault or
link loss on one board stopping every axis on both, the e-stop reaching both, and (real time,
slow tier) the boards' clock alignment against the emulator's truth.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pytest
from daemon_rig import Rig
from test_e2e_pty import slowest_axis_min_time_s

from cablectl.errors import ApiError
from cablectl.protocol import StateFlag
from cablectl.robot.description import RobotDescription

TWO_UNOS = Path(__file__).resolve().parents[2] / "examples/robots/cablectl-3seg-2uno.toml"
ARRIVAL_MM = 0.1
#: Today's bars: the quick tier's end-to-end moves within 10 % of the physical minimum
#: (test_e2e_pty.py), the slow tier's three-segment moves within 5 %
#: (test_three_segments_e2e.py). On a busy machine the FAST lockstep can take a repeated
#: command for the answer to a frame (a sample late): a few per cent, in any robot's moves.
QUICK_BAR = 1.10
SLOW_BAR = 1.05

#: Bends of all three segments (quick tier: the first; slow tier: all, and back).
MOVES = (
    [(3.0, 0.5), (4.0, 2.5), (5.0, -1.0)],
    [(0.0, 0.0), (0.0, 0.0), (0.0, 0.0)],
    [(4.5, -2.0), (0.0, 0.0), (6.0, 1.0)],
)


async def _status_until(rig: Rig, ok: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
    """``get_status`` until ``ok`` says so (its ``boards`` part comes a few times a second),
    for at most 20 s of emulated time."""
    start = rig.emulator.now()
    while True:
        status = await rig.client.get_status()
        if ok(status) or rig.emulator.now() - start > 20.0:
            return status
        await rig.sleep_emulated(0.02)


def _boards_ready(status: dict[str, Any]) -> bool:
    boards = status.get("boards") or []
    return (
        status["link"]["state"] == "ready"
        and bool(boards)
        and all(b["state"] == "ready" for b in boards)
    )


async def _coordinated_move(
    rig: Rig, kappa_phi: list[tuple[float, float]], label: str, bar: float = SLOW_BAR
) -> None:
    start = rig.emulator.truth().positions_mm
    reply = await rig.client.set_arcs(kappa_phi)
    done = await rig.client.wait_until_arrived(120)
    assert done["arrived"] is True, (done["status"]["fault"], done["status"]["errors"])
    await rig.sleep_emulated(0.3)
    truth = rig.emulator.truth()
    t_min = slowest_axis_min_time_s(rig, start, truth.positions_mm)
    duration = done["status"]["last_move"]["duration_s"]
    errors = [abs(t - g) for t, g in zip(truth.cable_lengths_mm, reply["lengths_mm"], strict=True)]
    travel = max(abs(a - b) for a, b in zip(start, truth.positions_mm, strict=True))
    print(
        f"{label} move {kappa_phi}: {duration:.3f} s on board 0's clock vs minimum "
        f"{t_min:.3f} s ({duration / t_min:.3f}x), travel {travel:.1f} mm, true cable error "
        f"max {max(errors):.3f} mm"
    )
    assert travel >= 15.0
    assert duration <= bar * t_min, (kappa_phi, duration, t_min)
    assert max(errors) <= ARRIVAL_MM, errors


async def test_one_mega_pads_its_twelve_channels_and_moves_nine_cables(mega_rig: Rig) -> None:
    rig = mega_rig
    status = await _status_until(rig, _boards_ready)
    assert status["board"]["channel_count"] == 12
    assert len(status["axes"]) == 9
    [board] = status["boards"]
    assert (board["channel_count"], board["channels_used"]) == (12, 9)
    await _coordinated_move(rig, MOVES[0], "Mega", QUICK_BAR)
    # the three unused channels were driven at zero all along
    assert rig.emulator.stats()["applied_duty"][9:] == [0, 0, 0]


async def test_two_unos_move_nine_cables_together(two_uno_rig: Rig) -> None:
    rig = two_uno_rig
    status = await _status_until(rig, _boards_ready)
    assert status["link"]["state"] == "ready"
    boards = status["boards"]
    assert [b["channel_count"] for b in boards] == [6, 6]
    assert [b["axes"] for b in boards] == [[0, 1, 2, 3, 4, 5], [6, 7, 8]]
    assert [b["state"] for b in boards] == ["ready", "ready"]
    await _coordinated_move(rig, MOVES[0], "two Unos", QUICK_BAR)
    status = await _status_until(
        rig, lambda st: (st["boards"][1]["clock"]["skew"] or {}).get("count", 0) > 100
    )
    second = status["boards"][1]
    assert second["link"]["telemetry_frames"] > 100
    assert second["clock"]["skew"]["count"] > 100  # every acted-on cycle used both boards


async def _board_duties(rig: Rig) -> list[list[int]]:
    stats = rig.emulator.stats()
    boards: list[dict[str, Any]] = [stats, *stats.get("boards", [])]
    return [list(b["applied_duty"] or []) for b in boards]


async def _wait_stopped(rig: Rig, limit_s: float = 2.0) -> float:
    """Emulated seconds until the move is cancelled and every output of every board is zero.

    (Outputs at zero alone can be the profile waiting for axes whose board went quiet.)
    """
    start = rig.emulator.now()
    while rig.emulator.now() - start < limit_s:
        status = await rig.client.get_status()
        zero = not any(any(d) for d in await _board_duties(rig))
        if zero and (status.get("last_move") or {}).get("cancelled"):
            return rig.emulator.now() - start
        await asyncio.sleep(0.002)
    return rig.emulator.now() - start


async def _moving(rig: Rig) -> None:
    await rig.client.set_arcs(MOVES[2])
    for _ in range(2000):
        await rig.sleep_emulated(0.05)
        if all(any(d) for d in await _board_duties(rig)):
            return
    raise AssertionError("the move did not drive both boards")


async def test_one_board_lost_stops_every_axis_on_both(two_uno_rig: Rig) -> None:
    rig = two_uno_rig
    await _moving(rig)
    await rig.emulator.inject_fault("unplug", board=1)
    stopped_s = await _wait_stopped(rig)
    positions = rig.emulator.truth().positions_mm
    await rig.sleep_emulated(0.5)
    coasting = max(
        abs(a - b) for a, b in zip(positions, rig.emulator.truth().positions_mm, strict=True)
    )
    status = await _status_until(
        rig,
        lambda st: (
            st["boards"][1]["state"] != "ready"
            and any("board 1" in e["message"] for e in st["errors"])
        ),
    )
    print(f"board 1 unplugged mid-move: every output zero {stopped_s:.3f} s later")
    assert stopped_s < 0.3  # board 0 zeroed by the daemon (board 1 lost power)
    assert coasting < 0.5
    assert status["last_move"]["cancelled"] is True
    assert any("board 1" in e["message"] for e in status["errors"])
    assert status["boards"][1]["state"] != "ready"
    assert status["link"]["state"] != "ready"
    await rig.emulator.inject_fault("replug", board=1)
    # the daemon reconnects board 1 by itself; nothing moved meanwhile
    status = await _status_until(rig, _boards_ready)
    assert status["link"]["state"] == "ready"
    assert status["moving"] is False


async def test_a_board_reset_stops_both_and_the_estop_reaches_both(two_uno_rig: Rig) -> None:
    rig = two_uno_rig
    await _moving(rig)
    rig.emulator.followers[0].board.reset(rig.emulator.now())  # board 1's reset button
    stopped_s = await _wait_stopped(rig)
    print(f"board 1 reset mid-move: every output zero {stopped_s:.3f} s later")
    assert stopped_s < 0.3
    status = await rig.client.get_status()
    assert status["last_move"]["cancelled"] is True
    status = await _status_until(
        rig, lambda st: _boards_ready(st) and st["boards"][1]["link"]["reboots"] >= 1
    )
    assert status["boards"][1]["link"]["reboots"] == 1  # its boot announcement was seen
    assert status["link"]["state"] == "ready"
    await rig.client.estop()
    await rig.sleep_emulated(0.1)
    stats = rig.emulator.stats()
    flags = [stats["flags"], *(b["flags"] for b in stats["boards"])]
    assert all(f is not None and f & StateFlag.ESTOP for f in flags)
    with pytest.raises(ApiError, match="emergency stop"):
        await rig.client.set_arcs(MOVES[0])
    await rig.client.reset()
    await rig.sleep_emulated(0.1)
    stats = rig.emulator.stats()
    flags = [stats["flags"], *(b["flags"] for b in stats["boards"])]
    assert not any(f & StateFlag.ESTOP for f in flags)


@pytest.mark.slow
async def test_two_unos_moves_and_a_tip_target_within_the_bars(two_uno_rig: Rig) -> None:
    rig = two_uno_rig
    for kappa_phi in MOVES:
        await _coordinated_move(rig, kappa_phi, "two Unos")
    target = [0.06, -0.04, 0.55]
    await rig.client.set_tip(target)
    assert (await rig.client.wait_until_arrived(120))["arrived"] is True
    await rig.sleep_emulated(0.3)
    tip = rig.emulator.truth().tip_position_m
    error_mm = 1e3 * sum((a - b) ** 2 for a, b in zip(tip, target, strict=True)) ** 0.5
    print(f"two Unos tip target: true tip {error_mm:.3f} mm off")
    assert error_mm < 1.0


@pytest.mark.slow
async def test_mega_moves_within_the_bars(mega_rig: Rig) -> None:
    for kappa_phi in MOVES:
        await _coordinated_move(mega_rig, kappa_phi, "Mega")


async def _alignment(
    rig: Rig, label: str, true_times_us: Callable[[], Sequence[float | None]]
) -> tuple[dict[str, Any], float, float]:
    """The daemon's clock of board 1 against board 0 and its error against the truth
    (``true_times_us``: both boards' clocks at one true instant, now): (clock, offset error
    µs, true rate ppm)."""
    # the rate needs the fit over several 0.5 s buckets: wait for it
    await _status_until(
        rig,
        lambda st: (
            _boards_ready(st)
            and st["boards"][1]["clock"]["rate_ppm"] is not None
            and st["boards"][1]["clock"]["skew"]["count"] >= 1200
        ),
    )
    await rig.sleep_emulated(4.0)  # a longer fit: 16 buckets span 8 s
    status = await rig.client.get_status()
    truth = true_times_us()
    clock = status["boards"][1]["clock"]
    assert truth[0] is not None
    assert truth[1] is not None
    # the status was made up to 0.2 s before the truth was read, at board 0's time
    # boards[0].board_time_us: carry the true offset back to then along the true drift
    ppm = [b.clock_ppm for b in RobotDescription.from_toml(TWO_UNOS).boards]
    rate = (1 + ppm[1] * 1e-6) / (1 + ppm[0] * 1e-6) - 1
    then_us = status["boards"][0]["board_time_us"]
    true_offset_us = truth[1] - truth[0] - rate * (truth[0] - then_us)
    error_us = clock["offset_us"] - true_offset_us
    print(
        f"{label}, real time: board 1 offset {clock['offset_us']:.1f} us (true "
        f"{true_offset_us:.1f} us, error {error_us:+.1f} us), rate {clock['rate_ppm']:+.1f} "
        f"ppm (true {rate * 1e6:+.1f}, error {clock['rate_ppm'] - rate * 1e6:+.1f}, stderr "
        f"{clock['rate_stderr_ppm']:.1f}), fit RMS "
        f"{clock['fit_residual_us']:.1f} us, skew p50 {clock['skew']['p50_us']:.0f} us p99 "
        f"{clock['skew']['p99_us']:.0f} us, stale cycles {status['boards'][0]['stale_cycles']}"
    )
    fits = [b["clock"]["fit_residual_us"] for b in status["boards"]]
    assert None not in fits
    # the offset is where two fitted lines cross: a busy host spreads the fastest deliveries
    # about both, and the daemon says by how much; a wrong estimate is off by milliseconds
    clock = {**clock, "offset_tolerance_us": max(250.0, 3.0 * math.hypot(*fits))}
    return clock, error_us, rate


def _rate_tolerance_ppm(clock: dict[str, Any]) -> float:
    """60 ppm on a quiet machine, widened by the fits' own scatter: a busy host (or a
    simulated board lagging its pacing) spreads the fastest deliveries, and the daemon says
    by how much (``rate_stderr_ppm``); a wrong estimate is off by far more than 4 of those."""
    stderr = clock["rate_stderr_ppm"]
    assert stderr is not None
    return 60.0 + 4.0 * float(stderr)


@pytest.mark.slow
async def test_the_boards_clocks_are_aligned_in_real_time(two_uno_realtime_rig: Rig) -> None:
    """Board 1's clock starts 2.5 s after board 0's and runs 500 ppm faster (the robot
    file's -150 and +350 ppm): the daemon's offset and rate of board 1 against board 0,
    against the emulator's boards read at one true instant."""
    rig = two_uno_realtime_rig
    clock, error_us, rate = await _alignment(rig, "two Unos", rig.emulator.board_times_us)
    assert abs(error_us) < clock["offset_tolerance_us"]
    assert clock["rate_ppm"] == pytest.approx(rate * 1e6, abs=_rate_tolerance_ppm(clock))
    assert abs(clock["skew"]["p50_us"]) < 5000.0


@pytest.mark.slow
async def test_two_uno_firmwares_clocks_are_aligned_in_real_time(
    two_uno_firmware_realtime_rig: Rig,
) -> None:
    """The same on the compiled sketch in simavr: each board's micros() starts at the robot
    file's offset and its MCU runs at its ppm against the wall clock (simrun's pacing, the
    firmware unchanged); the truth is where the pacing keeps each board at one instant of
    the host's monotonic clock."""
    from cablectl.emulator.simavr import SimavrBoard

    rig = two_uno_firmware_realtime_rig
    boards = [e.board for e in rig.emulator.boards]
    assert all(isinstance(b, SimavrBoard) for b in boards)

    def paced() -> list[float | None]:
        now_ns = time.monotonic_ns()
        return [b.paced_clock_us(now_ns) for b in boards if isinstance(b, SimavrBoard)]

    # the sketch's own clock carries the offset (2.5 s, to a Timer0 overflow of 1024 µs)
    first = paced()
    assert first[0] is not None
    assert first[1] is not None
    assert first[1] - first[0] == pytest.approx(2_499_584 - 0.0017e6, abs=20_000)
    clock, error_us, rate = await _alignment(rig, "two Unos (simavr)", paced)
    assert abs(error_us) < clock["offset_tolerance_us"]
    assert clock["rate_ppm"] == pytest.approx(rate * 1e6, abs=_rate_tolerance_ppm(clock))


@pytest.mark.slow
async def test_mega_firmware_in_simavr_moves_nine_cables(mega_firmware_rig: Rig) -> None:
    """The Mega 2560 build of the sketch in simavr (12 channels, spare inputs mid-scale)."""
    status = await _status_until(mega_firmware_rig, _boards_ready)
    assert status["board"]["channel_count"] == 12
    await _coordinated_move(mega_firmware_rig, MOVES[0], "Mega (simavr)", QUICK_BAR)


@pytest.mark.slow
async def test_two_uno_firmwares_in_simavr_move_nine_cables(two_uno_firmware_rig: Rig) -> None:
    """Two Uno builds of the sketch, each in its own simavr, on one robot plant."""
    status = await _status_until(two_uno_firmware_rig, _boards_ready)
    assert [b["channel_count"] for b in status["boards"]] == [6, 6]
    await _coordinated_move(two_uno_firmware_rig, MOVES[0], "two Unos (simavr)", QUICK_BAR)


async def test_twenty_cables_on_two_megas_move_together(tmp_path: Path) -> None:
    """More cables than one board's u16 masks hold (protocol.md §1): five segments of four
    cables on two Megas (12 + 8 channels), through the daemon, a bend of every segment."""
    from test_wiring import twenty_cables

    from cablectl.calibration.emulated import emulated_rig
    from cablectl.calibration.procedures import Robot
    from cablectl.emulator import BoardParams, EmulatorParams

    robot = twenty_cables()
    path = tmp_path / "twenty.toml"
    robot.save_toml(path)
    params = EmulatorParams.ideal(seed=11, board=BoardParams(boot_delay_s=0.3), robot=robot)
    async with emulated_rig(params, robot_file=str(path)) as rig:
        status = await rig.client.get_status()
        assert len(status["axes"]) == 20
        assert [b["channels_used"] for b in status["boards"]] == [12, 8]
        kappa_phi = [(2.5, 0.3 * j) for j in range(5)]
        reply = await rig.client.set_arcs(kappa_phi)
        done = await rig.client.wait_until_arrived(120)
        assert done["arrived"] is True, (done["status"]["fault"], done["status"]["errors"])
        await Robot(rig.client).wait_board_s(0.3)
        truth = rig.emulator.truth()
        errors = [
            abs(t - g) for t, g in zip(truth.cable_lengths_mm, reply["lengths_mm"], strict=True)
        ]
        travel = [abs(p - 75.0) for p in truth.positions_mm]
        print(
            f"20 cables on two Megas: travel up to {max(travel):.1f} mm, error {max(errors):.3f} mm"
        )
        assert max(travel[12:]) > 5.0  # board 1's cables moved too
        assert max(errors) <= ARRIVAL_MM, errors
