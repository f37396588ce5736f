"""The firmware backend: the compiled sketch in simavr behind the same Emulator and physics."""

from __future__ import annotations

import itertools

import pytest
from emulator_harness import AsyncHost, fast_params
from test_emulator_memory import FULL, drive_until, handshake, stroke_time_s

from cablectl.emulator import ClockMode, Emulator
from cablectl.emulator.simavr import SimavrBoard
from cablectl.protocol import CHANNELS, Fault, FaultCode, ResetCause, Telemetry
from fwbuild import firmware_backend


def firmware_board(seed: int = 0, board: str = "uno") -> SimavrBoard:
    elf, simrun = firmware_backend(board)
    return SimavrBoard(elf, fast_params(seed=seed), powered=False, simrun=simrun)


async def test_handshake_and_200hz_telemetry_from_the_real_sketch() -> None:
    async with Emulator.memory(board=firmware_board(), clock=ClockMode.FAST) as emu:
        host = AsyncHost.on_stream(emu.host)
        ident = await handshake(host)
        assert ident.reset_cause == ResetCause.POWER_ON
        assert ident.build_id != 0x454D5531  # the sketch's, not the model's
        seen = await drive_until(host, (0,) * 6, lambda t: len(host.of(Telemetry)) >= 50)
        assert {b.board_time_us - a.board_time_us for a, b in itertools.pairwise(seen)} == {5000}
        # the SoftPots at mid-stroke (75 mm): raw 8184 nominal, within the nonlinearity
        assert all(abs(r - 8184) < 800 for r in seen[-1].raw)
        await host.stop()


async def test_a_mega_elf_runs_as_a_12_channel_board_behind_the_six_actuators() -> None:
    """SimavrBoard takes the MCU from the ELF: the Mega's sketch in simavr's ATmega2560, its
    first six channels driving the plant's actuators and the spare six reading mid-scale."""
    board = firmware_board(board="mega")
    assert (board.sim.mcu, board.sim.channels) == ("atmega2560", 12)
    async with Emulator.memory(board=board, clock=ClockMode.FAST) as emu:
        host = AsyncHost.on_stream(emu.host)
        host.decoder.channels = 12
        ident = await handshake(host)
        assert ident.channel_count == 12
        start = emu.truth().positions_mm
        duty = (800, 0, 0, 0, 0, -800) + (0,) * 6
        seen = await drive_until(host, duty, lambda t: len(host.of(Telemetry)) >= 100)
        moved = [b - a for a, b in zip(start, emu.truth().positions_mm, strict=True)]
        assert moved[0] > 1.0
        assert moved[5] < -1.0
        assert all(abs(m) < 0.01 for m in moved[1:5])
        assert seen[-1].duty == duty
        assert seen[-1].raw[0] > seen[0].raw[0] + 100
        assert all(abs(r - 511.5 * 16) <= 16 for r in seen[-1].raw[6:])
        assert seen[-1].rail_mask == 0
        await host.stop()


@pytest.mark.slow
async def test_full_stroke_through_the_firmware_takes_150_over_5_7_s() -> None:
    board = firmware_board(seed=5)
    emu = Emulator.memory(board=board, clock=ClockMode.FAST)
    async with emu:
        board.set_positions_mm([0.0] * CHANNELS, emu.now())
        host = AsyncHost.on_stream(emu.host)
        await handshake(host)
        seen = await drive_until(host, FULL, lambda t: emu.truth().positions_mm[0] >= 150.0)
        p = emu.params.actuator
        speed = p.full_speed_mm_s * (1 - p.pull_slowdown * 0.75)  # mean load over the stroke
        assert stroke_time_s(seen, 1000) == pytest.approx(150 / speed, rel=0.03)
        await host.stop()


async def test_sensor_fault_and_hang_reach_the_sketch() -> None:
    board = firmware_board()
    async with Emulator.memory(board=board, clock=ClockMode.FAST) as emu:
        host = AsyncHost.on_stream(emu.host)
        await handshake(host)
        await emu.inject_fault("sensor_open", channel=3)
        fault = await host.wait_type(Fault)
        assert (fault.code, fault.channel) == (FaultCode.SENSOR_RAIL, 3)
        assert fault.detail <= 64  # the pull-down's 0 V plus conversion noise: at rail_low
        await emu.inject_fault("hang", duration_s=0.7)  # past the hardware watchdog
        fault = await host.wait_type(Fault, limit_s=30)
        while fault.code != FaultCode.HW_RESET:
            fault = await host.wait_type(Fault, limit_s=30)
        assert fault.detail & ResetCause.WATCHDOG
        assert emu.stats()["firmware_reboots"] == 1
        await host.stop()
