"""The real firmware ELF in simavr: UART, ADC, PWM registers and the hardware watchdog.

firmware/sim/simrun.c loads build/cablectl.elf into simavr's ATmega328P at 16 MHz and
exposes the UART, the six ADC inputs and the I/O registers; simulated time advances only on
``run``. Frames from the board are decoded with ``cablectl.protocol`` (not the firmware's own
codec); frames to it come from fw_support's separate encoder.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import fw_support as fw
import pytest
from fw_support import SimAvr, messages

from cablectl import protocol

SIMAVR_HEADER = Path("/usr/include/simavr/sim_avr.h")
# simrun makes simavr's UART 40 us a byte, as on the wire (10 bits at 250000 baud).
ADC_FULL_MV = 5000


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    fw.require_tool("avr-gcc", "avr-g++", "avr-objcopy", "avr-size", "avr-nm", "make", "cc")
    fw.require_path(SIMAVR_HEADER, "libsimavr-dev")
    build = tmp_path_factory.getbasetemp() / "fw-build"
    fw.make(build, "all", "sim")
    return build / "sim" / "simrun", build / "cablectl.elf"


@pytest.fixture
def board(built: tuple[Path, Path]) -> Iterator[SimAvr]:
    sim = SimAvr(*built)
    yield sim
    sim.close()


def _pwm_on(regs: dict[str, int]) -> dict[int, bool]:
    """Channel -> its timer output is connected to the pin (COMxy1 set)."""
    return {
        0: bool(regs["TCCR2A"] & 0x20),  # COM2B1
        1: bool(regs["TCCR0A"] & 0x20),  # COM0B1
        2: bool(regs["TCCR0A"] & 0x80),  # COM0A1
        3: bool(regs["TCCR1A"] & 0x80),  # COM1A1
        4: bool(regs["TCCR1A"] & 0x20),  # COM1B1
        5: bool(regs["TCCR2A"] & 0x80),  # COM2A1
    }


def test_boot_configures_the_hardware_and_sends_identify(board: SimAvr) -> None:
    frames = board.run(20_000)
    (identify,) = messages(frames, protocol.Identify)
    assert frames[0][1].seq == 0
    assert identify.protocol_version == 1
    assert identify.channel_count == 6
    assert identify.adc_max == 16368
    assert (identify.sample_rate_hz, identify.oversample, identify.watchdog_ms) == (200, 4, 100)
    regs = board.regs()
    assert regs["UBRR0L"] == 3  # 250000 baud exactly at 16 samples a bit
    assert not regs["UCSR0A"] & 0x02  # no U2X: not needed
    assert regs["UCSR0B"] & 0x98 == 0x98  # RXCIE, RXEN, TXEN
    assert regs["TCCR0A"] & 0x03 == 0x03  # Timer0 fast PWM, as the core set it
    assert regs["TCCR0B"] & 0x07 == 0x03  # /64: millis()/micros() untouched
    assert regs["TCCR1A"] & 0x03 == 0x01
    assert regs["TCCR1B"] & 0x1F == 0x0B  # Timer1 fast PWM 8-bit, /64
    assert regs["TCCR2A"] & 0x03 == 0x03
    assert regs["TCCR2B"] & 0x0F == 0x04  # Timer2 fast PWM, /64
    assert regs["DDRD"] & 0xFC == 0xFC  # D2..D7 outputs
    assert regs["DDRB"] & 0x3F == 0x3F  # D8..D13 outputs
    assert regs["DIDR0"] == 0x3F
    assert regs["WDTCSR"] & 0x4F == 0x4C  # WDIE + WDE, 250 ms
    assert not any(_pwm_on(regs).values())


def test_telemetry_streams_on_a_200hz_grid_with_scaled_readings(board: SimAvr) -> None:
    millivolts = [0, 1000, 2500, 4000, 4700, 2000]
    board.adc(millivolts)
    first = fw.armed(board)
    frames = board.run(300_000)
    telemetry = messages(frames, protocol.Telemetry)
    assert len(telemetry) >= 59
    times = [t.board_time_us for t in telemetry]
    steps = [b - a for a, b in itertools.pairwise(times)]
    assert set(steps) == {5000}, steps  # board_time_us is the instant on the grid
    expected = [mv * 16368 / ADC_FULL_MV for mv in millivolts]
    for t in telemetry:
        assert all(abs(r - e) <= 32 for r, e in zip(t.raw, expected, strict=True)), t.raw
        assert t.state_flags & protocol.StateFlag.ARMED
    # ch0 at 0 V is at the rail: latched at the first sample, reported once
    faults = messages(first + frames, protocol.Fault)
    rails = [f for f in faults if f.code == protocol.FaultCode.SENSOR_RAIL]
    assert [(f.channel, f.detail) for f in rails] == [(0, 0)]
    assert all(t.rail_mask == 0b000001 for t in telemetry)


def test_motor_sets_pwm_compare_values_and_direction_pins(board: SimAvr) -> None:
    board.adc([2500] * 6)
    fw.armed(board)
    board.send(fw.motor(board.seq(), [1000, -500, 250, 0, 100, -1000]))
    board.run(3_000)
    regs = board.regs()
    assert _pwm_on(regs) == {0: True, 1: True, 2: True, 3: False, 4: True, 5: True}
    assert regs["OCR2B"] == 255  # ch0: 1000 per mille
    assert regs["OCR0B"] == 127  # ch1: 500 x 255 / 1000
    assert regs["OCR0A"] == 63  # ch2: 250 x 255 / 1000
    assert regs["OCR1BL"] == 25  # ch4: 100 x 255 / 1000
    assert regs["OCR2A"] == 255  # ch5
    assert regs["PORTD"] & 0x04  # D2 = ch0 DIR: positive
    assert not regs["PORTD"] & 0x10  # D4 = ch1 DIR: negative
    assert regs["PORTD"] & 0x80  # D7 = ch2 DIR: positive
    assert regs["PORTB"] & 0x10  # D12 = ch4 DIR: positive
    assert not regs["PORTB"] & 0x20  # D13 = ch5 DIR: negative
    frames = board.run(6_000)
    assert messages(frames, protocol.Telemetry)[-1].duty == (1000, -500, 250, 0, 100, -1000)


def test_command_watchdog_and_estop_switch_the_pwm_off(board: SimAvr) -> None:
    board.adc([2500] * 6)
    fw.armed(board)
    board.send(fw.motor(board.seq(), [600] * 6))
    board.run(3_000)
    assert all(_pwm_on(board.regs()).values())
    frames = board.run(110_000)
    (fault,) = messages(frames, protocol.Fault)
    assert fault.code == protocol.FaultCode.WATCHDOG
    assert 100 <= fault.detail <= 101
    assert not any(_pwm_on(board.regs()).values())

    board.send(fw.motor(board.seq(), [600] * 6))
    board.run(3_000)
    assert all(_pwm_on(board.regs()).values())
    sent_at = board.now_us
    board.send(fw.estop(board.seq()))
    frames = board.run(4_000)
    acks = [(t, f) for t, f in frames if isinstance(f.message, protocol.Ack)]
    assert len(acks) == 1
    ack_time, ack = acks[0]
    assert isinstance(ack.message, protocol.Ack)
    assert ack.message.acked_type == protocol.MsgType.ESTOP
    assert ack_time - sent_at < 2_000  # 6 bytes on the wire, then at once
    assert not any(_pwm_on(board.regs()).values())
    assert [f.code for f in messages(frames, protocol.Fault)] == [protocol.FaultCode.ESTOP]


def test_a_silent_host_is_stopped_at_100ms_a_garbled_line_at_300ms(board: SimAvr) -> None:
    """R-WATCHDOG on the chip: garbled MOTORs every 5 ms keep driving until 3 x watchdog_ms."""
    board.adc([2500] * 6)
    fw.armed(board)
    board.send(fw.motor(board.seq(), [600] * 6))
    frames = board.run(3_000)
    for _ in range(58):  # to 293 ms after the MOTOR
        board.send(fw.garbled_motor(board.seq()))
        frames += board.run(5_000)
    assert messages(frames, protocol.Fault) == []
    assert all(_pwm_on(board.regs()).values())
    for _ in range(4):
        board.send(fw.garbled_motor(board.seq()))
        frames += board.run(5_000)
    (fault,) = messages(frames, protocol.Fault)
    assert fault.code == protocol.FaultCode.WATCHDOG
    assert 300 <= fault.detail <= 301
    assert not any(_pwm_on(board.regs()).values())

    board.send("00" * 63)  # flush a stall on a garbled SEQ that reads as a LEN
    board.send(fw.motor(board.seq(), [400] * 6))  # resumes; then the host falls silent
    board.run(8_000)
    assert all(_pwm_on(board.regs()).values())
    frames = board.run(90_000)
    assert messages(frames, protocol.Fault) == []
    frames = board.run(10_000)
    (fault,) = messages(frames, protocol.Fault)
    assert 100 <= fault.detail <= 101
    assert not any(_pwm_on(board.regs()).values())


def test_ping_reports_the_board_clock(board: SimAvr) -> None:
    board.run(50_000)
    sent_at = board.now_us
    board.send(fw.ping(board.seq(), 0x01020304))
    frames = board.run(5_000)
    (pong,) = messages(frames, protocol.Pong)
    assert pong.token == 0x01020304
    # the board clock (micros(), from the sketch's start) runs a little behind simulated time
    assert sent_at - 1_000 <= pong.board_time_us <= board.now_us


def test_hung_main_loop_is_caught_by_the_hardware_watchdog(
    board: SimAvr, built: tuple[Path, Path]
) -> None:
    board.adc([2500] * 6)
    fw.armed(board)
    board.send(fw.motor(board.seq(), [700] * 6))
    board.run(3_000)
    assert all(_pwm_on(board.regs()).values())
    # park the CPU in an endless loop with interrupts on: the main loop stops feeding the
    # watchdog while the timers keep the PWM running
    board.jump(fw.elf_symbol(built[1], "__stop_program"))
    board.run(200_000)
    assert all(_pwm_on(board.regs()).values())
    board.run(100_000)  # past the first 250 ms time-out: the watchdog interrupt ran
    assert not any(_pwm_on(board.regs()).values())
    frames = board.run(400_000)  # the second time-out resets; the sketch boots again
    identify = messages(frames, protocol.Identify)
    assert len(identify) == 1
    assert identify[0].reset_cause & protocol.ResetCause.WATCHDOG
    (fault,) = messages(frames, protocol.Fault)
    assert fault.code == protocol.FaultCode.HW_RESET
    assert fault.detail & 0x08
    reboot_seq = [f.seq for _, f in frames if isinstance(f.message, protocol.Identify)]
    assert reboot_seq == [0]  # SEQ restarts after reset
    assert not any(_pwm_on(board.regs()).values())


@pytest.mark.parametrize(
    ("bootloader", "interrupts", "reported"),
    [
        ("none", "blocked", True),  # MCUSR survives: no bootloader
        ("optiboot8", "blocked", True),  # leaves MCUSR
        ("optiboot6", "enabled", True),  # the watchdog interrupt's marker
        ("optiboot6", "blocked", False),  # R2's WDRF is also its own exit's: not trusted
        ("optiboot44", "enabled", True),  # clears MCUSR; the watchdog interrupt's marker
        ("optiboot44", "blocked", False),  # stock Uno: nothing left to tell (documented)
    ],
)
def test_watchdog_reset_cause_survives_the_bootloader(
    board: SimAvr, built: tuple[Path, Path], bootloader: str, interrupts: str, reported: bool
) -> None:
    """R-RESET-CAUSE: reset_cause bit 3 after a hardware-watchdog reset, where knowable."""
    board.do(f"boot {bootloader}")
    fw.armed(board)
    board.jump(fw.elf_symbol(built[1], "__stop_program"))
    if interrupts == "blocked":
        board.do("cli")
    board.run(400_000)  # past the first 250 ms time-out; a frame may have been cut short
    board.decoder = protocol.FrameDecoder(protocol.Direction.BOARD_TO_HOST)
    frames = board.run(400_000)  # the reset at the second time-out, 500 ms after the feed
    identify = messages(frames, protocol.Identify)
    assert len(identify) == 1
    assert bool(identify[0].reset_cause & protocol.ResetCause.WATCHDOG) is reported
    faults = [f.code for f in messages(frames, protocol.Fault)]
    assert faults == ([protocol.FaultCode.HW_RESET] if reported else [])


@pytest.mark.parametrize(
    ("bootloader", "external_cause"),
    [("none", 2), ("optiboot44", 0), ("optiboot6", 0), ("optiboot8", 2)],
)
def test_power_on_and_external_resets_are_not_taken_for_the_watchdog(
    board: SimAvr, bootloader: str, external_cause: int
) -> None:
    """R-RESET-CAUSE: no HW_RESET after a DTR reset, though the bootloader left by its watchdog."""
    board.do(f"boot {bootloader}")
    frames = board.run(20_000)
    (identify,) = messages(frames, protocol.Identify)
    assert identify.reset_cause == (1 if bootloader in ("none", "optiboot8") else 0)
    board.do("reset 2")  # DTR: external reset
    frames = board.run(20_000)
    (identify,) = messages(frames, protocol.Identify)
    assert identify.reset_cause == external_cause
    assert not messages(frames, protocol.Fault)


def test_throw_away_conversion_after_a_channel_switch(board: SimAvr) -> None:
    """A lifted wiper (high impedance) first reads the previous channel's charge."""
    board.do("hiz 0x02")  # ch1's wiper is lifted: held only by its pull-down
    board.adc([4000, 0, 2500, 2500, 2500, 2500])
    frames = fw.armed(board) + board.run(50_000)
    rails = [
        f for f in messages(frames, protocol.Fault) if f.code == protocol.FaultCode.SENSOR_RAIL
    ]
    assert [(f.channel, f.detail) for f in rails] == [(1, 0)]  # read as 0: at the rail
    telemetry = messages(frames, protocol.Telemetry)
    assert telemetry
    assert all(t.raw[1] == 0 for t in telemetry)


def test_500hz_with_oversample_3_is_sustained_in_simavr(board: SimAvr) -> None:
    board.adc([2500] * 6)
    fw.armed(board)
    board.send(fw.config(board.seq(), sample_rate_hz=500, oversample=3))
    board.run(20_000)
    frames = []
    for _ in range(10):
        board.send(fw.motor(board.seq(), [0] * 6))
        frames += board.run(20_000)
    times = [t.board_time_us for t in messages(frames, protocol.Telemetry)]
    assert len(times) >= 99
    assert {b - a for a, b in itertools.pairwise(times)} == {2000}


def test_a_stalled_loop_trips_the_watchdog_before_a_buffered_motor(
    board: SimAvr, built: tuple[Path, Path]
) -> None:
    """R-TIMERS-FIRST on the chip: a 150 ms stall with a MOTOR arriving meanwhile."""
    board.adc([2500] * 6)
    fw.armed(board)
    board.send(fw.motor(board.seq(), [300] * 6))
    board.run(5_000)
    # the stall starts between two passes of the main loop (at loop()'s entry)
    stop, loop = fw.elf_symbol(built[1], "__stop_program"), fw.elf_symbol(built[1], "loop")
    board.do(f"hang 150000 {stop} {loop}")
    board.run(20_000)
    board.send(fw.motor(board.seq(), [200] * 6))  # buffered by the RX interrupt
    frames = board.run(140_000)
    faults = messages(frames, protocol.Fault)
    assert [f.code for f in faults] == [protocol.FaultCode.WATCHDOG]
    assert faults[0].detail >= 150
    frames = board.run(20_000)
    assert messages(frames, protocol.Telemetry)[-1].duty == (200,) * 6


def test_estop_switches_the_outputs_off_from_the_receive_interrupt(
    board: SimAvr, built: tuple[Path, Path]
) -> None:
    """R-ESTOP-ISR: outputs off within one byte time of the frame's end, the main loop stalled."""
    board.adc([2500] * 6)
    fw.armed(board)
    board.do("outlog 1")
    board.send(fw.motor(board.seq(), [600] * 6))
    board.run(5_000)
    assert all(_pwm_on(board.regs()).values())
    stop, loop = fw.elf_symbol(built[1], "__stop_program"), fw.elf_symbol(built[1], "loop")
    board.do(f"hang 50000 {stop} {loop}")
    board.run(1_000)
    sent_at = board.now_us
    board.send(fw.estop(board.seq()))
    (result,) = board.do("run 2000")  # the loop is still parked: only interrupts run
    assert not any(_pwm_on(board.regs()).values())
    last_byte = sent_at + 6 * 40
    offs = [t for t, _, duty in result["outs"] if duty == 0]
    assert offs, "the pins went off during the stall"
    assert max(offs) - last_byte <= 40  # one byte time
    frames = board.run(60_000)  # the stall ends: the decoder latches it, ACK, FAULT
    assert [m.acked_type for m in messages(frames, protocol.Ack)] == [protocol.MsgType.ESTOP]
    assert [f.code for f in messages(frames, protocol.Fault)] == [protocol.FaultCode.ESTOP]
    board.send(fw.motor(board.seq(), [600] * 6))  # refused: latched
    board.run(5_000)
    assert not any(_pwm_on(board.regs()).values())


def test_an_estop_look_alike_inside_another_frame_stops_nothing_for_long(board: SimAvr) -> None:
    """R-ESTOP-ISR: ESTOP-like bytes inside a MOTOR's payload: cut at once, then resumed."""
    board.adc([2500] * 6)
    fw.armed(board)
    board.send(fw.motor(board.seq(), [600] * 6))
    board.run(5_000)
    payload = bytes.fromhex(fw.estop(7)) + bytes(6)  # duty 0x0706 > 1000: refused, harmless
    board.send(fw.frame(0x02, board.seq(), payload))
    board.run(18 * 40 - 6 * 40 + 20)  # up to the look-alike's last byte (mid-frame)
    assert not any(_pwm_on(board.regs()).values())  # the interrupt cut them at once
    frames = board.run(10_000)  # the decoder took the bytes for a MOTOR: the outputs resume
    assert not messages(frames, protocol.Ack)
    assert [n.code for n in messages(frames, protocol.Nack)] == [protocol.NackCode.BAD_VALUE]
    assert all(_pwm_on(board.regs()).values())
    assert messages(frames, protocol.Telemetry)[-1].duty == (600,) * 6
    assert not messages(frames, protocol.Telemetry)[-1].state_flags & protocol.StateFlag.ESTOP
