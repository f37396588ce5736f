"""The emulator on a pty, reached with pyserial-asyncio exactly as the daemon opens the board."""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import serial
from emulator_harness import AsyncHost, exists, fast_params, lexists, resolve

from cablectl.emulator import Emulator
from cablectl.protocol import (
    PROTOCOL_VERSION,
    Ack,
    BoardConfig,
    Clear,
    EStop,
    Fault,
    FaultCode,
    Hello,
    Identify,
    MotorCommand,
    Nack,
    NackCode,
    ResetCause,
    StateFlag,
    Telemetry,
)

BOOT_S = 0.02


@pytest.fixture
async def emu(tmp_path: Path) -> AsyncIterator[Emulator[str]]:
    emulator = Emulator.pty(fast_params(seed=9, boot_delay_s=BOOT_S), link=tmp_path / "board")
    await emulator.start()
    try:
        yield emulator
    finally:
        await emulator.stop()


@pytest.fixture
async def host(emu: Emulator[str]) -> AsyncIterator[AsyncHost]:
    assert emu.link_path is not None
    h, writer = await AsyncHost.on_serial(emu.link_path)
    try:
        yield h
    finally:
        await h.stop()
        writer.close()


async def arm(host: AsyncHost) -> Identify:
    await host.wait_type(Identify, limit_s=3)  # sent after the reset that the open caused
    host.send(Hello())
    return await host.wait_type(Identify, limit_s=3)


async def keep_driving(host: AsyncHost, duty: tuple[int, ...], seconds: float) -> None:
    """Send MOTOR every 10 ms of wall time for ``seconds``."""
    for _ in range(round(seconds / 0.01)):
        host.send(MotorCommand(duty=duty))
        await asyncio.sleep(0.01)


def periods(tele: list[Telemetry]) -> set[int]:
    return {b.board_time_us - a.board_time_us for a, b in itertools.pairwise(tele)}


async def test_handshake_over_pyserial(emu: Emulator[str], host: AsyncHost) -> None:
    ident = await arm(host)
    assert ident.protocol_version == PROTOCOL_VERSION
    assert ident.channel_count == 6
    assert ident.adc_max == 16368
    assert (ident.sample_rate_hz, ident.oversample, ident.watchdog_ms) == (200, 4, 100)
    assert ident.reset_cause == ResetCause.EXTERNAL  # opening the port reset the board
    assert ident.build_id == emu.params.board.build_id
    tele = await host.wait_type(Telemetry)
    assert tele.state_flags & StateFlag.ARMED
    assert resolve(emu.link_path or "") == emu.host


async def test_version_mismatch_gets_nack_and_no_telemetry(host: AsyncHost) -> None:
    await host.wait_type(Identify, limit_s=3)
    host.send(Hello(protocol_version=PROTOCOL_VERSION + 1))
    nack = await host.wait_type(Nack)
    assert nack.code == NackCode.VERSION
    await keep_driving(host, (0,) * 6, 0.2)
    assert host.of(Telemetry) == []


async def test_telemetry_rates_from_board_timestamps(host: AsyncHost) -> None:
    await arm(host)
    await keep_driving(host, (0,) * 6, 0.3)
    tele = host.of(Telemetry)
    assert len(tele) > 20
    assert periods(tele) == {5000}  # 200 Hz, however the bytes were chunked by the pty
    host.send(BoardConfig(sample_rate_hz=125))
    await host.wait_type(Ack)
    n = len(host.of(Telemetry))
    await keep_driving(host, (0,) * 6, 0.3)
    assert periods(host.of(Telemetry)[n + 1 :]) == {8000}


async def test_watchdog_stops_outputs_within_timeout_plus_one_period(host: AsyncHost) -> None:
    await arm(host)
    await keep_driving(host, (400,) * 6, 0.2)
    fault = await host.wait_type(Fault, limit_s=2)  # we stopped sending MOTOR
    assert fault.code == FaultCode.WATCHDOG
    assert fault.detail == 100  # ms since the last MOTOR
    await asyncio.sleep(0.2)
    tele = host.of(Telemetry)
    before = [t for t in tele if t.board_time_us < fault.board_time_us]
    after = [t for t in tele if t.board_time_us >= fault.board_time_us]
    assert before[-1].duty == (400,) * 6
    assert after[0].duty == (0,) * 6
    assert after[0].board_time_us - fault.board_time_us <= 5000
    assert all(t.state_flags & StateFlag.WATCHDOG for t in after)
    assert [f.code for f in host.of(Fault)] == [FaultCode.WATCHDOG]  # once


async def test_estop_latches_through_hello_until_clear(host: AsyncHost) -> None:
    await arm(host)
    host.send(EStop())
    ack = await host.wait_type(Ack)
    assert ack.acked_type == 0x04
    fault = await host.wait_for(lambda m: isinstance(m, Fault) and m.code == FaultCode.ESTOP)
    assert isinstance(fault, Fault)
    assert fault.channel == 255
    host.send(Hello())
    await host.wait_type(Identify)
    await keep_driving(host, (300,) * 6, 0.15)
    last = host.of(Telemetry)[-1]
    assert last.state_flags & StateFlag.ESTOP
    assert last.duty == (0,) * 6
    assert any(n.code == NackCode.ESTOP_LATCHED for n in host.of(Nack))
    host.send(Clear())
    await host.wait_type(Ack)
    await keep_driving(host, (300,) * 6, 0.1)
    last = host.of(Telemetry)[-1]
    assert not last.state_flags & StateFlag.ESTOP
    assert last.duty == (300,) * 6


async def test_rail_and_soft_limit_faults(emu: Emulator[str], host: AsyncHost) -> None:
    await arm(host)
    await emu.inject_fault("sensor_open", channel=1)
    await keep_driving(host, (300,) * 6, 0.1)
    rail = [f for f in host.of(Fault) if f.code == FaultCode.SENSOR_RAIL]
    assert [(f.channel, f.detail <= 64) for f in rail] == [(1, True)]
    last = host.of(Telemetry)[-1]
    assert last.rail_mask == 0b10
    assert last.duty[1] == 0
    # a soft maximum just under the present reading of channel 4
    raw4 = last.raw[4]
    host.send(BoardConfig(soft_max=(16368, 16368, 16368, 16368, raw4 - 50, 16368)))
    await host.wait_type(Ack)
    await keep_driving(host, (300,) * 6, 0.1)
    last = host.of(Telemetry)[-1]
    assert last.limit_mask & 0b10000
    assert not last.limit_mask & 0b101101  # (channel 1 reads 0, which is <= soft_min = 0)
    assert last.duty[4] == 0
    assert any(f.code == FaultCode.SOFT_LIMIT and f.channel == 4 for f in host.of(Fault))


async def test_corruption_counts_crc_errors_and_recovers(
    emu: Emulator[str], host: AsyncHost
) -> None:
    await arm(host)
    await emu.inject_fault("corrupt", rate=0.01, direction="to_host")
    await keep_driving(host, (0,) * 6, 0.4)
    emu.clear_faults()
    assert host.decoder.counters.crc_errors > 0
    n = len(host.of(Telemetry))
    await keep_driving(host, (0,) * 6, 0.2)
    clean = host.of(Telemetry)[n:]
    assert len(clean) > 10
    assert periods(clean[1:]) == {5000}


async def test_silent_board_sends_no_telemetry(emu: Emulator[str], host: AsyncHost) -> None:
    await arm(host)
    await host.wait_type(Telemetry)
    await emu.inject_fault("silent")
    await asyncio.sleep(0.02)
    n = len(host.frames)
    await keep_driving(host, (0,) * 6, 0.2)
    assert len(host.frames) == n
    assert emu.board.state is not None  # still powered and running


async def test_unplug_fails_host_reads_and_replug_reboots(
    emu: Emulator[str], host: AsyncHost
) -> None:
    await arm(host)
    old_path = emu.host
    await emu.inject_fault("unplug")
    with pytest.raises(serial.SerialException):
        await host.wait_type(Telemetry, limit_s=2, fresh=True)
    assert not exists(old_path)
    assert emu.link_path is not None
    assert not lexists(emu.link_path)  # like udev removing the symlink
    with pytest.raises(serial.SerialException):
        serial.Serial(old_path, 250000)
    with pytest.raises(serial.SerialException):
        serial.Serial(emu.link_path, 250000)
    await emu.replug()
    assert resolve(emu.link_path) == emu.host
    host2, writer = await AsyncHost.on_serial(emu.link_path)
    try:
        ident = await arm(host2)
        assert ident.protocol_version == PROTOCOL_VERSION
        assert emu.stats()["plugs"] == 2
        await host2.wait_type(Telemetry)
    finally:
        await host2.stop()
        writer.close()


async def test_stop_removes_the_link(tmp_path: Path) -> None:
    emulator = Emulator.pty(fast_params(), link=tmp_path / "dev")
    path = await emulator.start()
    assert lexists(tmp_path / "dev")
    await emulator.stop()
    assert not lexists(tmp_path / "dev")
    assert not exists(path)
