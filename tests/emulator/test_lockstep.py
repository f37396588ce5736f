"""FAST clock with lockstep: the host's answer lands in the same emulated instant, however late."""

from __future__ import annotations

import asyncio
import itertools

import pytest

from cablectl.emulator import BoardParams, ClockMode, Emulator, EmulatorParams
from cablectl.protocol import (
    Direction,
    Fault,
    FaultCode,
    FrameDecoder,
    FrameEncoder,
    Hello,
    MotorCommand,
    Telemetry,
)


async def slow_host(
    lockstep_timeout_s: float | None, emulated_delay_s: float = 0.0
) -> tuple[int, list[Telemetry]]:
    """Answer every telemetry frame with MOTOR 20 ms (wall) late, and not before the emulated
    clock has moved ``emulated_delay_s`` on; return watchdog trips and the telemetry."""
    params = EmulatorParams(seed=3, board=BoardParams(boot_delay_s=0.0))
    emulator = Emulator.memory(params, clock=ClockMode.FAST, lockstep_timeout_s=lockstep_timeout_s)
    async with emulator:
        host = emulator.host
        tx, rx = FrameEncoder(), FrameDecoder(Direction.BOARD_TO_HOST)
        # the first MOTOR right behind the HELLO arms the command watchdog (R-HELLO-DISARMS)
        host.write(tx.encode(Hello()) + tx.encode(MotorCommand((300, 0, 0, 0, 0, 0))))
        trips = 0
        telemetry: list[Telemetry] = []
        while len(telemetry) < 40:
            frames = rx.feed(await asyncio.wait_for(host.read(), 5))
            for frame in frames:
                msg = frame.message
                if isinstance(msg, Fault) and msg.code == FaultCode.WATCHDOG:
                    trips += 1
                if isinstance(msg, Telemetry):
                    telemetry.append(msg)
                    seen_s = emulator.now()
                    await asyncio.sleep(0.02)
                    async with asyncio.timeout(10.0):
                        while emulator.now() < seen_s + emulated_delay_s:  # noqa: ASYNC110
                            await asyncio.sleep(0.001)
                    host.write(tx.encode(MotorCommand((300, 0, 0, 0, 0, 0))))
    return trips, telemetry


async def test_lockstep_hides_the_host_latency_from_the_board() -> None:
    trips, telemetry = await slow_host(lockstep_timeout_s=0.5)
    assert trips == 0
    assert telemetry[-1].duty[0] == 300  # every command arrived within the watchdog
    periods = {b.board_time_us - a.board_time_us for a, b in itertools.pairwise(telemetry)}
    assert periods == {5000}  # 200 Hz on the board clock, no gaps


async def test_without_lockstep_the_same_host_is_too_slow() -> None:
    # Without lockstep the emulated clock runs on while the host works: on a quiet machine
    # 20 ms of wall time is many emulated ticks, but a busy one runs the FAST clock slower
    # (CI beside two CPU-bound processes: no trip in 40 frames), so the host also waits out
    # 150 ms of emulated time, past the 100 ms watchdog, as any slow host does on a fast clock.
    trips, _ = await slow_host(lockstep_timeout_s=None, emulated_delay_s=0.15)
    assert trips > 0


@pytest.mark.parametrize("timeout_s", [0.01])
async def test_lockstep_waits_only_so_long_for_a_silent_host(timeout_s: float) -> None:
    params = EmulatorParams(seed=3, board=BoardParams(boot_delay_s=0.0))
    emulator = Emulator.memory(params, clock=ClockMode.FAST, lockstep_timeout_s=timeout_s)
    async with emulator:
        emulator.host.write(FrameEncoder().encode(Hello()))
        # The host never answers telemetry; time goes on regardless (≤ timeout per frame).
        # Judged by emulated time reached, not by wall time spent: a busy machine is slower.
        async with asyncio.timeout(30.0):
            while emulator.now() <= 0.2:  # noqa: ASYNC110
                await asyncio.sleep(0.01)
