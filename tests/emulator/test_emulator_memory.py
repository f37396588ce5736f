"""The asyncio Emulator in-process on memory pairs (how the daemon's tests use it)."""

from __future__ import annotations

import asyncio
import itertools

import pytest
from emulator_harness import AsyncHost, fast_params

from cablectl.emulator import ClockMode, Emulator, EmulatorParams
from cablectl.errors import LinkError, UsageError
from cablectl.protocol import (
    CHANNELS,
    Fault,
    FaultCode,
    Hello,
    Identify,
    MotorCommand,
    ResetCause,
    Telemetry,
)
from cablectl.transport.memory import lossy_pair, trickle_pair

FULL = (1000,) * CHANNELS


async def handshake(host: AsyncHost) -> Identify:
    await host.wait_type(Identify)  # the boot one
    host.send(Hello())
    return await host.wait_type(Identify)


async def drive_until(
    host: AsyncHost, duty: tuple[int, ...], done: object, limit_s: float = 120.0
) -> list[Telemetry]:
    """Answer every TELEMETRY with MOTOR(duty) until ``done(telemetry)`` (like a control loop)."""
    seen: list[Telemetry] = []
    while True:
        tele = await host.wait_type(Telemetry, limit_s=30)
        seen.append(tele)
        host.send(MotorCommand(duty=duty))
        if done(tele):  # type: ignore[operator]
            return seen
        assert (tele.board_time_us - seen[0].board_time_us) / 1e6 < limit_s


async def test_fast_clock_handshake_and_telemetry() -> None:
    async with Emulator.memory(fast_params(), clock=ClockMode.FAST) as emu:
        host = AsyncHost.on_stream(emu.host)
        ident = await handshake(host)
        assert ident.reset_cause == ResetCause.POWER_ON
        seen = await drive_until(host, (0,) * 6, lambda t: len(host.of(Telemetry)) >= 50)
        steps = {b.board_time_us - a.board_time_us for a, b in itertools.pairwise(seen)}
        assert steps == {5000}
        await host.stop()


def stroke_time_s(seen: list[Telemetry], duty: int) -> float:
    """Board time from the first sample driven at ``duty`` to the reading settling at the stop."""
    start_us = next(t for t in seen if t.duty[0] == duty).board_time_us
    final = seen[-40:]
    final_raw = sum(t.raw[0] for t in final) / len(final)
    arrived = next(t for t in seen if abs(t.raw[0] - final_raw) < 20 and t.duty[0] == duty)
    return (arrived.board_time_us - start_us) / 1e6


@pytest.mark.slow
async def test_full_stroke_takes_150_over_5_7_seconds_of_board_time() -> None:
    params = fast_params(seed=5)
    emu = Emulator.memory(params, clock=ClockMode.FAST)
    emu.board.plant.actuators.set_positions_mm([150.0] * CHANNELS)
    a = params.actuator
    lag_s = a.time_constant_s
    settle_mm = 20 / 81.84  # the 20-raw arrival window, in mm
    async with emu:
        host = AsyncHost.on_stream(emu.host)
        await handshake(host)
        t0 = (await host.wait_type(Telemetry)).board_time_us

        def after(seconds: float) -> object:
            return lambda t: t.board_time_us - t0 > seconds * 1e6

        # release: 150 → 0 mm at full negative duty, unloaded speed
        released = await drive_until(host, (-1000,) * 6, after(28.0))
        assert emu.truth().positions_mm == (0.0,) * CHANNELS
        expected = (a.stroke_mm - settle_mm) / a.full_speed_mm_s + lag_s
        assert expected == pytest.approx(26.3, abs=0.1)
        assert stroke_time_s(released, -1000) == pytest.approx(expected, abs=0.06)
        # pull: 0 → 150 mm against the cable tension, a few % slower
        pulled = await drive_until(host, FULL, after(57.0))
        assert emu.truth().positions_mm == (150.0,) * CHANNELS
        steps = 15000
        dp = (a.stroke_mm - settle_mm) / steps
        expected = lag_s + sum(
            dp / (a.full_speed_mm_s * (1 - a.pull_slowdown * (0.5 + 0.5 * (k + 0.5) * dp / 150)))
            for k in range(steps)
        )
        assert stroke_time_s(pulled, 1000) == pytest.approx(expected, abs=0.06)
        assert 26.5 < expected < 27.5
        await host.stop()


async def test_faults_through_the_api() -> None:
    async with Emulator.memory(fast_params(), clock=ClockMode.FAST) as emu:
        host = AsyncHost.on_stream(emu.host)
        await handshake(host)
        await drive_until(host, (200,) * 6, lambda t: True)
        await emu.inject_fault("sensor_open", channel=3)
        fault = await host.wait_for(lambda m: isinstance(m, Fault))
        assert isinstance(fault, Fault)
        assert (fault.code, fault.channel) == (FaultCode.SENSOR_RAIL, 3)
        tele = (await drive_until(host, (200,) * 6, lambda t: True))[-1]
        assert tele.rail_mask == 0b1000
        assert emu.board.active_faults()["sensors"] == {"3": "open"}
        emu.clear_faults()
        assert emu.board.active_faults()["sensors"] == {}
        with pytest.raises(UsageError):
            await emu.inject_fault("stall")  # needs a channel
        with pytest.raises(UsageError):
            await emu.inject_fault("melt", channel=1)
        await host.stop()


async def test_unplug_fails_the_host_and_replug_boots_a_new_link() -> None:
    async with Emulator.memory(fast_params(), clock=ClockMode.FAST) as emu:
        old = emu.host
        host = AsyncHost.on_stream(old)
        await handshake(host)
        await emu.inject_fault("unplug")
        with pytest.raises(LinkError):
            await host.wait_type(Telemetry, fresh=True)
        assert old.is_closed
        with pytest.raises(LinkError):
            old.write(b"\x00")
        assert emu.board.power.value == "off"
        with pytest.raises(LinkError):
            _ = emu.host
        new = await emu.replug()
        assert new is emu.host
        assert new is not old
        host2 = AsyncHost.on_stream(new)
        ident = await host2.wait_type(Identify)
        assert ident.reset_cause == ResetCause.POWER_ON
        assert emu.stats()["plugs"] == 2
        await host.stop()
        await host2.stop()


async def test_silent_board_then_recovery() -> None:
    async with Emulator.memory(fast_params(), clock=ClockMode.FAST) as emu:
        host = AsyncHost.on_stream(emu.host)
        await handshake(host)
        await host.wait_type(Telemetry)
        await emu.inject_fault("silent")
        await asyncio.sleep(0)
        n = len(host.frames)
        for _ in range(300):  # 300 ticks = 0.3 s emulated
            await asyncio.sleep(0)
        assert len(host.frames) <= n + 1
        emu.clear_faults()
        await host.wait_type(Telemetry)
        await host.stop()


async def test_one_byte_at_a_time_link() -> None:
    emu = Emulator.memory(fast_params(), pair=trickle_pair, clock=ClockMode.FAST)
    async with emu:
        host = AsyncHost.on_stream(emu.host)
        await handshake(host)
        await drive_until(host, (0,) * 6, lambda t: len(host.of(Telemetry)) >= 10)
        assert host.decoder.counters.bytes_skipped == 0
        await host.stop()


async def test_realtime_clock_with_boot_delay() -> None:
    params = EmulatorParams(seed=2, board=fast_params().board.__class__(boot_delay_s=0.05))
    async with Emulator.memory(params) as emu:  # real time by default
        host = AsyncHost.on_stream(emu.host)
        ident = await host.wait_type(Identify, limit_s=2)
        assert ident.protocol_version == 1
        assert emu.now() >= 0.05
        host.send(Hello())
        tele = await host.wait_type(Telemetry, limit_s=2)
        assert tele.state_flags & 4
        await host.stop()


async def test_paced_clock_runs_faster_than_wall_time() -> None:
    async with Emulator.memory(fast_params(), clock=ClockMode.PACED, speed=10.0) as emu:
        host = AsyncHost.on_stream(emu.host)
        await handshake(host)
        await asyncio.sleep(0.05)
        assert emu.now() >= 0.5  # at least 10 × the wall time slept
        await host.stop()


async def test_attach_to_an_existing_pair_end_and_lossy_link() -> None:
    host_end, board_end = lossy_pair(corrupt_rate=0.002, seed=4)
    async with Emulator.attach(board_end, fast_params(), clock=ClockMode.FAST) as emu:
        host = AsyncHost.on_stream(host_end)
        ident = await host.wait_type(Identify)
        assert ident.reset_cause == ResetCause.POWER_ON
        while not host.of(Telemetry):  # HELLO may be corrupted: retry like the daemon does
            host.send(Hello())
            for _ in range(50):
                await asyncio.sleep(0)
        await drive_until(host, (0,) * 6, lambda t: len(host.of(Telemetry)) >= 2000)
        assert host.decoder.counters.crc_errors > 0
        assert emu.stats()["decoder"]["crc_errors"] > 0
        await emu.unplug()
        with pytest.raises(LinkError):
            await emu.replug()
        await host.stop()


async def test_fast_clock_is_deterministic_per_seed() -> None:
    async def run(seed: int) -> list[tuple[int, tuple[int, ...]]]:
        async with Emulator.memory(fast_params(seed=seed), clock=ClockMode.FAST) as emu:
            host = AsyncHost.on_stream(emu.host)
            await handshake(host)
            seen = await drive_until(host, (300,) * 6, lambda t: len(host.of(Telemetry)) >= 200)
            await host.stop()
            return [(t.board_time_us, t.raw) for t in seen]

    first = await run(21)
    assert first == await run(21)
    assert first != await run(22)
