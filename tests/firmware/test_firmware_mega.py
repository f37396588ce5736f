"""The Mega 2560 build (12 channels) of the same sketch: it fits, and in simavr's ATmega2560 it
speaks the protocol with 12 channels, samples A0..A11 on its grid and drives 12 PWM pins.

The important Uno tests of test_firmware_simavr.py, on the Mega's pins and registers (the pin
map of firmware/README.md, written out again here from the datasheet, not from simrun's table).
"""

from __future__ import annotations

import itertools
import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import fw_support as fw
import pytest
from fw_support import SimAvr, messages

from cablectl import protocol

SIMAVR_HEADER = Path("/usr/include/simavr/sim_avr.h")
C = 12
FLASH_MAX = 253952  # 256 KiB minus the stk500v2 bootloader's 8 KiB
RAM_MAX = 8192
ADC_FULL_MV = 5000

# channel -> (COM register, COMx1 bit, OCR register, DIR register, DIR bit), as documented
PINS = [
    ("TCCR3A", 5, "OCR3BL", "PORTA", 0),  # D2 OC3B, DIR D22
    ("TCCR3A", 3, "OCR3CL", "PORTA", 1),  # D3 OC3C, DIR D23
    ("TCCR3A", 7, "OCR3AL", "PORTA", 2),  # D5 OC3A, DIR D24
    ("TCCR4A", 7, "OCR4AL", "PORTA", 3),  # D6 OC4A
    ("TCCR4A", 5, "OCR4BL", "PORTA", 4),  # D7 OC4B
    ("TCCR4A", 3, "OCR4CL", "PORTA", 5),  # D8 OC4C
    ("TCCR2A", 5, "OCR2B", "PORTA", 6),  # D9 OC2B
    ("TCCR2A", 7, "OCR2A", "PORTA", 7),  # D10 OC2A, DIR D29
    ("TCCR1A", 7, "OCR1AL", "PORTC", 7),  # D11 OC1A, DIR D30
    ("TCCR1A", 5, "OCR1BL", "PORTC", 6),  # D12 OC1B, DIR D31
    ("TCCR5A", 7, "OCR5AL", "PORTC", 5),  # D46 OC5A, DIR D32
    ("TCCR5A", 5, "OCR5BL", "PORTC", 4),  # D45 OC5B, DIR D33
]


@pytest.fixture(scope="module")
def mega_build(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    fw.require_tool("avr-gcc", "avr-g++", "avr-objcopy", "avr-size", "avr-nm", "make", "cc")
    fw.require_path(SIMAVR_HEADER, "libsimavr-dev")
    build = tmp_path_factory.getbasetemp() / "fw-build-mega"
    proc = fw.make(build, "BOARD=mega", "all", "sim")
    return build, proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def built(mega_build: tuple[Path, str]) -> tuple[Path, Path]:
    build, _ = mega_build
    return build / "sim" / "simrun", build / "cablectl.elf"


@pytest.fixture
def board(built: tuple[Path, Path]) -> Iterator[SimAvr]:
    sim = SimAvr(*built, channels=C)
    yield sim
    sim.close()


def _pwm_on(regs: dict[str, int]) -> list[bool]:
    return [bool(regs[com] >> bit & 1) for com, bit, *_ in PINS]


def test_the_mega_build_fits_and_links_its_own_vectors(mega_build: tuple[Path, str]) -> None:
    build, log = mega_build
    elf = build / "cablectl.elf"
    size = subprocess.run(["avr-size", str(elf)], capture_output=True, text=True, check=True)
    text, data, bss = (int(v) for v in size.stdout.splitlines()[1].split()[:3])
    flash, ram = text + data, data + bss
    print(f"\nMega firmware: flash {flash} / {FLASH_MAX} bytes, RAM {ram} / {RAM_MAX} bytes")
    assert flash <= FLASH_MAX
    assert ram <= RAM_MAX - 2048  # most of the 8 KiB is left to the stack
    assert "-mmcu=atmega2560" in log
    assert "warning:" not in log, log
    assert f"flash: {flash} of {FLASH_MAX} bytes" in log
    symbols = subprocess.run(
        ["avr-nm", "-C", str(elf)], capture_output=True, text=True, check=True
    ).stdout
    # the ATmega2560's WDT, USART0 RX, USART0 UDRE and ADC vectors (not the 328P's numbers)
    for vector in ("__vector_12", "__vector_25", "__vector_26", "__vector_29"):
        assert re.search(rf"\bT {vector}\b", symbols), vector
    assert "HardwareSerial" not in symbols


def test_boot_configures_the_mega_and_identifies_12_channels(board: SimAvr) -> None:
    frames = board.run(20_000)
    (identify,) = messages(frames, protocol.Identify)
    assert identify.channel_count == C
    assert (identify.sample_rate_hz, identify.oversample, identify.watchdog_ms) == (200, 4, 100)
    assert board.do("info") == [{"mcu": "atmega2560", "channels": C}]
    regs = board.regs()
    assert regs["UBRR0L"] == 3  # 250000 baud exactly
    assert regs["UCSR0B"] & 0x98 == 0x98
    assert regs["TCCR0B"] & 0x07 == 0x03  # Timer0 as the core set it: millis()/micros()
    for t in "1345":
        assert regs[f"TCCR{t}A"] & 0x03 == 0x01, t  # fast PWM 8-bit (WGM 5) ...
        assert regs[f"TCCR{t}B"] & 0x1F == 0x0B, t  # ... /64
    assert regs["TCCR2A"] & 0x03 == 0x03
    assert regs["TCCR2B"] & 0x0F == 0x04
    assert regs["DDRA"] == 0xFF  # DIR D22..D29
    assert regs["DDRC"] & 0xF0 == 0xF0  # DIR D30..D33
    assert regs["DDRE"] & 0x38 == 0x38  # PWM D5, D2, D3
    assert regs["DDRH"] & 0x78 == 0x78  # PWM D6..D9
    assert regs["DDRB"] & 0x70 == 0x70  # PWM D10..D12
    assert regs["DDRL"] & 0x18 == 0x18  # PWM D45, D46
    assert (regs["DIDR0"], regs["DIDR2"]) == (0xFF, 0x0F)
    assert regs["WDTCSR"] & 0x4F == 0x4C
    assert not any(_pwm_on(regs))


def test_telemetry_on_the_grid_with_12_readings(board: SimAvr) -> None:
    millivolts = [300 + 370 * ch for ch in range(C)]  # A8..A11 (MUX5) differ from A0..A3
    millivolts[10] = 0  # at the rail: a u16 rail mask with bit 10
    board.adc(millivolts)
    first = fw.armed(board)
    frames = board.run(200_000)
    telemetry = messages(frames, protocol.Telemetry)
    assert len(telemetry) >= 39
    times = [t.board_time_us for t in telemetry]
    assert {b - a for a, b in itertools.pairwise(times)} == {5000}  # every instant served
    expected = [mv * 16368 / ADC_FULL_MV for mv in millivolts]
    for t in telemetry:
        assert len(t.raw) == C
        assert all(abs(r - e) <= 32 for r, e in zip(t.raw, expected, strict=True)), t.raw
        assert t.rail_mask == 1 << 10
    rails = [
        f
        for f in messages(first + frames, protocol.Fault)
        if f.code == protocol.FaultCode.SENSOR_RAIL
    ]
    assert [(f.channel, f.detail) for f in rails] == [(10, 0)]


def test_motor_of_12_duties_drives_the_12_pwm_pins(board: SimAvr) -> None:
    board.adc([2500] * C)
    fw.armed(board)
    duty = [1000, -500, 250, 0, 100, -1000, 600, -300, 800, -50, 400, -700]
    board.send(fw.motor(board.seq(), duty))
    board.run(5_000)  # 30 bytes on the wire, then the sequencer (pwm_seq.h)
    regs = board.regs()
    for ch, (com, bit, ocr, dir_reg, dir_bit) in enumerate(PINS):
        assert bool(regs[com] >> bit & 1) == (duty[ch] != 0), ch
        if duty[ch]:
            assert regs[ocr] == abs(duty[ch]) * 255 // 1000, ch
            assert bool(regs[dir_reg] >> dir_bit & 1) == (duty[ch] > 0), ch
    frames = board.run(6_000)
    assert messages(frames, protocol.Telemetry)[-1].duty == tuple(duty)


def test_command_watchdog_and_estop_switch_the_12_outputs_off(board: SimAvr) -> None:
    board.adc([2500] * C)
    fw.armed(board)
    board.send(fw.motor(board.seq(), [600] * C))
    board.run(5_000)
    assert all(_pwm_on(board.regs()))
    frames = board.run(110_000)
    (fault,) = messages(frames, protocol.Fault)
    assert fault.code == protocol.FaultCode.WATCHDOG
    assert 100 <= fault.detail <= 101
    assert not any(_pwm_on(board.regs()))

    board.send(fw.motor(board.seq(), [600] * C))
    board.run(5_000)
    assert all(_pwm_on(board.regs()))
    board.do("outlog 1")
    sent_at = board.now_us
    board.send(fw.estop(board.seq()))
    (result,) = board.do("run 4000")
    offs = [t for t, _, d in result["outs"] if d == 0]
    assert len(offs) == C
    assert max(offs) - (sent_at + 6 * 40) <= 40  # R-ESTOP-ISR: within a byte time
    last = messages(board.run(10_000), protocol.Telemetry)[-1]
    assert last.duty == (0,) * C
    assert last.state_flags & protocol.StateFlag.ESTOP
    assert not any(_pwm_on(board.regs()))  # (the latches cleared: pwm_seq.h)


def test_a_12_channel_config_frame_of_65_bytes_is_accepted(board: SimAvr) -> None:
    """§1.2 LEN_max: the Mega's CONFIG is 65 bytes; the invert mask is u16."""
    board.adc([2500] * C)
    fw.armed(board)
    config = fw.config(board.seq(), channels=C, sample_rate_hz=100, invert_mask=0x0801)
    assert len(bytes.fromhex(config)) == 65
    board.send(config)
    frames = board.run(60_000)
    assert [a.acked_type for a in messages(frames, protocol.Ack)] == [protocol.MsgType.CONFIG]
    times = [t.board_time_us for t in messages(frames, protocol.Telemetry)][-3:]
    assert {b - a for a, b in itertools.pairwise(times)} == {10_000}


@pytest.mark.parametrize("bootloader", ["none", "stk500v2"])
def test_hung_main_loop_resets_with_the_watchdog_cause(
    board: SimAvr, built: tuple[Path, Path], bootloader: str
) -> None:
    """R-RESET-CAUSE on the Mega: the interrupt's marker survives stk500v2 (it clears MCUSR and
    its R2 is not trusted); an external reset through it is never taken for the watchdog."""
    board.do(f"boot {bootloader}")
    board.adc([2500] * C)
    fw.armed(board)
    board.send(fw.motor(board.seq(), [700] * C))
    board.run(5_000)
    board.jump(fw.elf_symbol(built[1], "__stop_program"))
    board.run(300_000)  # past the first 250 ms time-out: the watchdog interrupt ran
    assert not any(_pwm_on(board.regs()))
    frames = board.run(400_000)
    (identify,) = messages(frames, protocol.Identify)
    assert identify.reset_cause & protocol.ResetCause.WATCHDOG
    assert [f.code for f in messages(frames, protocol.Fault)] == [protocol.FaultCode.HW_RESET]
    board.do("reset 2")  # external (DTR)
    (identify,) = messages(board.run(20_000), protocol.Identify)
    assert not identify.reset_cause & protocol.ResetCause.WATCHDOG
    expected = 0 if bootloader == "stk500v2" else protocol.ResetCause.EXTERNAL
    assert identify.reset_cause == expected


def test_every_instant_at_200hz_starts_within_50us_with_a_motor_per_sample(
    board: SimAvr, built: tuple[Path, Path]
) -> None:
    """R-GRID on the Mega at the default rate, the host answering every TELEMETRY with a
    30-byte MOTOR (its bytes arrive while an acquisition ends: the next is armed in time)."""
    board.do(f"microsaddr {fw.elf_symbol(built[1], 'timer0_overflow_count') & 0xFFFF}")
    board.adc([2500] * C)
    fw.armed(board)
    board.do("adclog")
    stamps: list[int] = []
    starts: list[int] = []
    for _ in range(300):
        for t in messages(board.run(1_000), protocol.Telemetry):
            stamps.append(t.board_time_us)
            board.send(fw.motor(board.seq(), [300] * C))
        (log,) = board.do("adclog")
        starts += log["acq_micros"]
    assert len(stamps) >= 59
    assert {b - a for a, b in itertools.pairwise(stamps)} == {5000}
    late = []
    for stamp in stamps[2:]:  # (the first ones may have started before the log was reset)
        (start,) = [s - stamp for s in starts if -50 <= s - stamp < 2500]
        late.append(start)
    assert min(late) >= -4
    assert max(late) <= 50
