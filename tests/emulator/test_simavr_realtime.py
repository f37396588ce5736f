"""The firmware in simavr running in real time by itself (simrun's pacing thread).

No test here asserts a speed: the machine may be loaded. They check what must hold however fast
the machine is: the board runs without being stepped, never ahead of the wall clock, its bytes,
pins and sensors reach the emulator, the sensor inputs move between exchanges, and the
emulator's real-time meter reports where the board is rather than where its clock is.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import select
import time

import pytest
import structlog
from emulator_harness import AsyncHost, fast_params
from test_emulator_memory import handshake

from cablectl.emulator import ClockMode, Emulator
from cablectl.emulator.board import BoardModel
from cablectl.emulator.params import ADC_COUNTS_MAX, BoardParams, EmulatorParams, SensorParams
from cablectl.emulator.runner import REALTIME_WINDOW_S
from cablectl.emulator.simavr import SimavrBoard, SimrunProcess
from cablectl.errors import LinkError, UsageError
from cablectl.protocol import (
    CHANNELS,
    Direction,
    FrameDecoder,
    FrameEncoder,
    Hello,
    Identify,
    MotorCommand,
    Telemetry,
)
from fwbuild import firmware_backend


def _telemetry(decoder: FrameDecoder, data: bytes) -> list[Telemetry]:
    return [f.message for f in decoder.feed(data) if isinstance(f.message, Telemetry)]


def test_moving_inputs_are_extrapolated_per_conversion_for_at_most_20_ms() -> None:
    elf, simrun = firmware_backend()
    sim = SimrunProcess(elf, simrun)
    try:
        decoder = FrameDecoder(Direction.BOARD_TO_HOST)
        sim.set_inputs([100.5] * CHANNELS, 0.0)  # still: the sketch boots and arms
        sim.step(20_000)
        sim.send(FrameEncoder().encode(Hello()))
        tele = _telemetry(decoder, sim.step(30_000).tx)
        assert tele
        assert {t.raw[0] for t in tele} == {16 * 100}
        # 0.02 counts per µs: 100 counts a 5 ms period, for 20 ms from now, then still
        sim.set_inputs_moving([100.5] * CHANNELS, 0.0, [0.02] * CHANNELS)
        tele = _telemetry(decoder, sim.step(60_000).tx)
        assert len(tele) >= 11
        steps = [b.raw[0] - a.raw[0] for a, b in itertools.pairwise(tele)]
        moving, still = steps[1:4], steps[-6:]  # (the first was acquired before the change)
        assert all(abs(s - 16 * 100) <= 16 for s in moving)  # within one count of the ramp
        assert still == [0] * 6
        assert {t.raw[0] for t in tele[-6:]} == {16 * 500}  # 100 + 0.02 x 20000
    finally:
        sim.close()


def test_the_board_runs_by_itself_never_ahead_of_the_wall_clock() -> None:
    elf, simrun = firmware_backend()
    sim = SimrunProcess(elf, simrun)
    try:
        fd = sim.wake_fd()
        sim.set_inputs([511.5] * CHANNELS, 0.0)
        t0 = sim.step(0).t_us
        wall0 = time.monotonic()
        sim.realtime(True, max_lag_us=20_000, notify_us=5_000)
        decoder = FrameDecoder(Direction.BOARD_TO_HOST)
        identified = False
        while not identified:  # woken: nothing steps it, the sketch boots and speaks
            readable, _, _ = select.select([fd], [], [], 30.0)
            assert readable == [fd]
            frames = decoder.feed(sim.poll()[0].tx)
            identified = any(isinstance(f.message, Identify) for f in frames)
        time.sleep(0.2)
        result, stats = sim.poll()
        elapsed_us = (time.monotonic() - wall0) * 1e6
        assert result.t_us - t0 >= 100_000  # it ran on while Python slept
        # paced: never more than a tick (and the sleep that ends it) ahead of the wall clock
        assert result.t_us - t0 <= elapsed_us + 2_000
        assert 0 < stats.busy_us <= stats.wall_us <= elapsed_us
        # its lag is measured before every slice: it sleeps a tick first, so there was one,
        # and the worst since the last poll is never more than the worst since the start
        assert 0 < stats.window_peak_lag_us <= stats.peak_lag_us
        assert sim.poll()[1].window_peak_lag_us <= stats.peak_lag_us  # per poll: started anew
        with pytest.raises(LinkError, match="real time"):
            sim.step(1000)
        sim.realtime(False)
        stopped = sim.poll()[0].t_us
        time.sleep(0.05)
        assert sim.poll()[0].t_us == stopped  # off: the MCU stands still
        sim.step(1000)  # and lockstep works again
        assert stopped + 1000 <= sim.poll()[0].t_us < stopped + 1500
    finally:
        sim.close()


def _quiet_params(seed: int) -> EmulatorParams:
    base = fast_params(seed=seed)
    return EmulatorParams(
        seed=seed, board=base.board, sensor=SensorParams(noise_counts=0.0, nonlinearity_mm=0.0)
    )


async def test_real_time_emulator_moves_the_robot_and_reads_it_back() -> None:
    elf, simrun = firmware_backend()
    board = SimavrBoard(elf, _quiet_params(3), powered=False, simrun=simrun)
    async with Emulator.memory(board=board, clock=ClockMode.REALTIME) as emu:
        assert board.realtime
        host = AsyncHost.on_stream(emu.host)
        await handshake(host)
        start = emu.truth().positions_mm
        duty = (800, -800, 800, -800, 800, -800)
        for _ in range(60):  # ~0.3 s of driving, a MOTOR per TELEMETRY like a control loop
            await host.wait_type(Telemetry, limit_s=10)
            host.send(MotorCommand(duty=duty))
        for _ in range(40):  # then at rest (a reversal or stop is held low by the sequencer)
            await host.wait_type(Telemetry, limit_s=10)
            host.send(MotorCommand(duty=(0,) * CHANNELS))
        tele = await host.wait_type(Telemetry, limit_s=10, fresh=True)
        moved = [b - a for a, b in zip(start, emu.truth().positions_mm, strict=True)]
        assert all(m > 1.0 if d > 0 else m < -1.0 for m, d in zip(moved, duty, strict=True))
        sensors = board.plant.sensors
        positions = emu.truth().positions_mm
        for ch in range(CHANNELS):
            expected = sensors.wiper_fraction(ch, positions[ch]) * ADC_COUNTS_MAX * 16
            assert abs(tele.raw[ch] - expected) <= 32, ch  # two counts: the board saw the robot
        seen = host.of(Telemetry)
        assert all(
            (b.board_time_us - a.board_time_us) % 5000 == 0 for a, b in itertools.pairwise(seen)
        )
        stats = emu.stats()
        assert stats["simavr_pacing"] == "realtime"
        assert stats["simavr_realtime"]["peak_lag_ms"] >= 0
        assert stats["realtime"]["windows"] >= 0
        # the runner's meter takes the board's own worst lag, not its clock's guess
        assert 0 < stats["realtime"]["lag_max_ms"] <= stats["simavr_realtime"]["peak_lag_ms"] + 1e-3
        await host.stop()


def test_nothing_to_catch_up_while_the_board_is_off_or_in_its_bootloader() -> None:
    elf, simrun = firmware_backend()
    params = EmulatorParams(seed=1, board=BoardParams(boot_delay_s=0.5))
    board = SimavrBoard(elf, params, powered=False, simrun=simrun)
    try:
        assert board.max_catchup_s is None
        board.reset(0.0)
        board.advance(0.4)
        assert board.max_catchup_s is None  # the bootloader: no slip, no "behind" windows
        board.advance(0.6)
        assert board.max_catchup_s == board.catchup_s == 0.02
    finally:
        board.close()


class _HalfSpeedBoard(BoardModel):
    """A free-running board that manages half of real time."""

    def __init__(self) -> None:
        super().__init__(fast_params(), powered=False)
        self.fd = os.eventfd(0, os.EFD_NONBLOCK)
        self.free = False

    def run_free(self) -> int:
        self.free = True
        return self.fd

    @property
    def now(self) -> float:
        return self._now / 2

    def close(self) -> None:
        os.close(self.fd)


async def test_meter_reports_where_a_free_running_board_is_not_the_clock() -> None:
    board = _HalfSpeedBoard()
    with structlog.testing.capture_logs() as logs:
        async with Emulator.memory(board=board, clock=ClockMode.REALTIME) as emu:
            assert board.free
            os.eventfd_write(board.fd, 1)  # news: the runner reads it (and so clears it)
            await asyncio.sleep(1.5 * REALTIME_WINDOW_S)
            with pytest.raises(BlockingIOError):
                os.read(board.fd, 8)
            assert emu.realtime.windows >= 1
            factor = emu.realtime.factor_last
    assert factor is not None
    assert factor < 0.75  # the board's half, not the emulated clock's full speed
    assert "board_behind_real_time" in [e["event"] for e in logs]


async def test_the_clock_loop_ends_on_stop_even_if_its_cancel_is_swallowed() -> None:
    """Python 3.11's ``wait_for`` can swallow a cancel that lands as its wait completes (a
    free-running board wakes the loop every few ms): the loop must end on stop regardless."""
    emu = Emulator.memory(fast_params(), clock=ClockMode.REALTIME)
    await emu.start()
    main = emu._main
    assert main is not None
    emu._running = False  # what stop() does first; no cancel follows here
    emu._wake.set()
    await asyncio.wait_for(main, 5.0)
    await emu.stop()


def test_the_pacing_priority_is_one_of_three(monkeypatch: pytest.MonkeyPatch) -> None:
    """``CABLECTL_SIMAVR_PRIORITY`` and ``realtime(priority=…)`` take none, nice or fifo; the
    thread reports what it got (each where allowed, else the next lower: never an error)."""
    elf, simrun = firmware_backend()
    monkeypatch.setenv("CABLECTL_SIMAVR_PRIORITY", "highest")
    with pytest.raises(UsageError, match="CABLECTL_SIMAVR_PRIORITY"):
        SimavrBoard(elf, fast_params(), powered=False, simrun=simrun)
    sim = SimrunProcess(elf, simrun)
    try:
        with pytest.raises(UsageError, match="priority"):
            sim.realtime(True, priority="highest")
        sim.set_inputs([511.5] * CHANNELS, 0.0)
        sim.step(0)
        sim.realtime(True, priority="none")
        time.sleep(0.05)
        stats = sim.poll()[1]
        assert stats.fifo == 0
        assert stats.nice == os.getpriority(os.PRIO_PROCESS, 0)
        sim.realtime(False)
    finally:
        sim.close()


def test_a_host_thread_holding_the_mailbox_does_not_hold_the_board_back() -> None:
    """The pacing thread only tries the mailbox's lock: a host thread preempted while it holds
    it (a loaded machine) costs the board nothing (it waited for such threads before)."""
    elf, simrun = firmware_backend()
    sim = SimrunProcess(elf, simrun)
    try:
        sim.set_inputs([511.5] * CHANNELS, 0.0)
        sim.step(0)
        sim.realtime(True)
        time.sleep(0.05)
        sim.poll()
        before = sim.live_us()
        sim.hold_mailbox(200_000)
        ran_us = sim.live_us() - before
        stats = sim.poll()[1]
        if stats.wake_late_us > 50_000 or stats.slice_max_us > 50_000:
            pytest.skip(
                f"the OS did not run the pacing thread for {stats.wake_late_us / 1e3:.0f} ms "
                "(a busy machine): this test needs a board that keeps real time"
            )
        assert ran_us >= 150_000  # it ran on through the 200 ms hold
        assert stats.slips == 0
        sim.realtime(False)
    finally:
        sim.close()


def _stamps(sim: SimrunProcess) -> list[int]:
    """The board times of the sketch's telemetry over its first 80 ms (handshake at 20 ms)."""
    decoder = FrameDecoder(Direction.BOARD_TO_HOST)
    sim.set_inputs([511.5] * CHANNELS, 0.0)
    sim.step(20_000)
    sim.send(FrameEncoder().encode(Hello()))
    return [t.board_time_us for t in _telemetry(decoder, sim.step(60_000).tx)]


def test_a_clock_offset_starts_the_sketchs_own_micros_there() -> None:
    """A board whose clock was not reset with the others' (the robot file's clock_offset_us):
    the same sketch, inputs and steps, its stamps later by the offset to a Timer0 overflow."""
    elf, simrun = firmware_backend()
    plain = SimrunProcess(elf, simrun, seed=3)
    try:
        reference = _stamps(plain)
    finally:
        plain.close()
    shifted = SimrunProcess(elf, simrun, seed=3)
    try:
        assert shifted.clock_offset(2_500_000) == 2_499_584  # 2441 overflows of 1024 µs
        stamps = _stamps(shifted)
        shifted.reset(1)  # and again at every sketch start
        again = _stamps(shifted)
    finally:
        shifted.close()
    assert len(reference) >= 8
    assert [s - r for s, r in zip(stamps, reference, strict=True)] == [2_499_584] * len(stamps)
    assert [s - r for s, r in zip(again, reference, strict=True)] == [2_499_584] * len(again)
    with pytest.raises(UsageError):
        shifted.clock_offset(2**32)


def test_a_clock_rate_paces_the_board_at_its_ppm() -> None:
    """Real time at +5 % (a clock_ppm of 50,000): the pacing puts the board 1.05 µs on per µs
    of the host's monotonic clock, and the board is never ahead of where it puts it."""
    elf, simrun = firmware_backend()
    sim = SimrunProcess(elf, simrun)
    try:
        sim.set_inputs([511.5] * CHANNELS, 0.0)
        sim.step(0)
        sim.realtime(True, max_lag_us=20_000, notify_us=5_000, clock_ppm=50_000.0)
        a_ns = time.monotonic_ns()
        time.sleep(0.2)
        b_ns = time.monotonic_ns()
        result, _ = sim.poll()
        assert result.t_us <= sim.paced_us(time.monotonic_ns()) + 2_000
        assert sim.paced_us(b_ns) - sim.paced_us(a_ns) == pytest.approx(
            (b_ns - a_ns) / 1e3 * 1.05, abs=0.01
        )
        sim.realtime(False)
        with pytest.raises(UsageError):
            sim.realtime(True, clock_ppm=2e5)
    finally:
        sim.close()
