"""The Uno sketch builds with avr-gcc against the Arduino core and fits the ATmega328P."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import fw_support as fw
import pytest

FLASH_MAX = 32256  # 32 KiB minus Optiboot's 512 bytes
RAM_MAX = 2048
RAM_STACK_RESERVE = 512  # static RAM must leave at least this much for the stack


@pytest.fixture(scope="module")
def avr_build(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    fw.require_tool("avr-gcc", "avr-g++", "avr-size", "avr-objcopy", "make")
    build = tmp_path_factory.getbasetemp() / "fw-build"
    proc = fw.make(build, "all")
    return build, proc.stdout


def _berkeley(elf: Path) -> tuple[int, int, int]:
    out = subprocess.run(["avr-size", str(elf)], capture_output=True, text=True, check=True)
    text, data, bss = (int(v) for v in out.stdout.splitlines()[1].split()[:3])
    return text, data, bss


def test_sketch_builds_and_fits_the_uno(avr_build: tuple[Path, str]) -> None:
    build, log = avr_build
    elf = build / "cablectl.elf"
    hexfile = build / "cablectl.hex"
    assert elf.is_file()
    assert hexfile.is_file()
    assert hexfile.read_text().startswith(":")
    text, data, bss = _berkeley(elf)
    flash, ram = text + data, data + bss
    print(
        f"\nfirmware: flash {flash} / {FLASH_MAX} bytes ({100 * flash / FLASH_MAX:.1f} %), "
        f"RAM {ram} / {RAM_MAX} bytes ({100 * ram / RAM_MAX:.1f} %)"
    )
    assert flash <= FLASH_MAX
    assert ram <= RAM_MAX - RAM_STACK_RESERVE
    # the Makefile's own check-size report agrees with avr-size
    assert f"flash: {flash} of {FLASH_MAX} bytes" in log
    assert f"ram: {ram} of {RAM_MAX} bytes" in log


def test_sketch_compiles_without_warnings(avr_build: tuple[Path, str]) -> None:
    build, _ = avr_build
    # rebuild only the sketch objects, capturing the compiler's diagnostics
    for obj in (build / "sketch").glob("*.o"):
        obj.unlink()
    proc = fw.make(build, "all")
    assert "warning:" not in proc.stderr, proc.stderr


def test_isrs_and_reset_cause_capture_are_linked(avr_build: tuple[Path, str]) -> None:
    build, _ = avr_build
    symbols = subprocess.run(
        ["avr-nm", "-C", str(build / "cablectl.elf")], capture_output=True, text=True, check=True
    ).stdout
    for vector in ("__vector_6", "__vector_18", "__vector_19", "__vector_21"):
        # WDT, USART RX, USART UDRE, ADC: the firmware's own interrupt handlers
        assert re.search(rf"\bT {vector}\b", symbols), vector
    assert "hal_capture_reset" in symbols
    assert "HardwareSerial" not in symbols  # the core's Serial (and its ISRs) stay out
    sections = subprocess.run(
        ["avr-objdump", "-h", str(build / "cablectl.elf")],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert ".noinit" in sections


def test_check_size_fails_when_over_the_limit(avr_build: tuple[Path, str]) -> None:
    build, _ = avr_build
    proc = subprocess.run(
        ["make", "-C", str(fw.FIRMWARE_DIR), f"BUILD={build}", "check-size", "FLASH_MAX=1000"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode != 0
    assert "FAIL: flash exceeds" in proc.stdout


# Instructions whose first operand r2 is only read (the others write it).
_READS_FIRST_OPERAND = {"push", "cp", "cpc", "cpse", "sbrc", "sbrs", "bst", "tst"}


def r2_writers(disassembly: str) -> list[str]:
    """Instructions in an ``avr-objdump -d`` listing that write R2, with their function."""
    found: list[str] = []
    function = "?"
    for line in disassembly.splitlines():
        head = re.match(r"^[0-9a-f]+ <(.+)>:$", line)
        if head:
            function = head.group(1)
            continue
        parts = line.split("\t")
        if len(parts) < 4:
            continue
        mnemonic, operands = parts[2].strip(), parts[3].split(";")[0]
        first = operands.split(",")[0].strip()
        if first == "r2" and mnemonic not in _READS_FIRST_OPERAND:
            found.append(f"{function}: {mnemonic} {operands.strip()}")
    return found


def test_r2_checker_finds_a_write() -> None:
    listing = "00000100 <foo>:\n     100:\t20 2e       \tmov\tr2, r16\n"
    listing += "     102:\t2f 92       \tpush\tr2\n"
    assert r2_writers(listing) == ["foo: mov r2, r16"]


def test_nothing_but_the_reset_capture_writes_r2(avr_build: tuple[Path, str]) -> None:
    """-ffixed-r2 covers the sketch and the core, not libgcc or avr-libc: check the image."""
    build, _ = avr_build
    out = subprocess.run(
        ["avr-objdump", "-d", str(build / "cablectl.elf")],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    writers = [w for w in r2_writers(out) if not w.startswith("_Z17hal_capture_resetv:")]
    assert writers == []
    assert len(r2_writers(out)) == 2  # the capture's own IN and CLR (EOR) are found
