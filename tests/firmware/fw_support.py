"""Helpers for the firmware tests: builds via firmware/Makefile and a driver for the harness."""

from __future__ import annotations

import functools
import json
import struct
import subprocess
from pathlib import Path
from typing import Any

import pytest

from cablectl import protocol
from fwbuild import shared_build
from toolcheck import IN_CI
from toolcheck import require_tool as require_tool  # re-exported for the tests
from vector_reference import crc16_reference

REPO_ROOT = Path(__file__).resolve().parents[2]
FIRMWARE_DIR = REPO_ROOT / "firmware"
VECTORS_DIR = REPO_ROOT / "tests" / "vectors"


def require_path(path: Path, package: str) -> None:
    """Like require_tool, for a file a package installs (e.g. a library's header)."""
    if path.exists():
        return
    reason = f"needs {path} (apt-get install {package})"
    if IN_CI:
        pytest.fail(f"required in CI: {reason}")
    pytest.skip(reason)


def make(build_dir: Path, *targets: str) -> subprocess.CompletedProcess[str]:
    """Run firmware/Makefile with BUILD=build_dir; raise with its output if it fails."""
    proc = subprocess.run(
        ["make", "-C", str(FIRMWARE_DIR), f"BUILD={build_dir}", "-j2", *targets],
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    if proc.returncode != 0:
        raise AssertionError(
            f"make {' '.join(targets)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
        )
    return proc


@functools.cache
def build_harness(build_dir: Path | None = None) -> Path:
    """Build the host harness (once per source state, shared by workers) and return it.

    ``build_dir``: build there instead (a fresh build every time).
    """
    if build_dir is None:
        return shared_build("host", "host/fw_harness")
    make(build_dir, "host")
    return build_dir / "host" / "fw_harness"


class HarnessError(RuntimeError):
    """The harness answered a command with ``err``."""


class Harness:
    """Line protocol client of firmware/host/harness.cpp (see the comment at its top)."""

    def __init__(self, exe: Path) -> None:
        self._proc = subprocess.Popen(
            [str(exe)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )

    def cmd(self, line: str) -> list[dict[str, Any]]:
        """Send one command; return the JSON lines it printed."""
        assert self._proc.stdin is not None
        assert self._proc.stdout is not None
        self._proc.stdin.write(line + "\n")
        self._proc.stdin.flush()
        out: list[dict[str, Any]] = []
        while True:
            reply = self._proc.stdout.readline()
            if not reply:
                code = self._proc.wait(timeout=10)
                raise HarnessError(f"harness exited ({code}) during {line!r}")
            reply = reply.rstrip("\n")
            if reply == "ok":
                return out
            if reply.startswith("err"):
                raise HarnessError(f"{line!r}: {reply}")
            out.append(json.loads(reply))

    def close(self) -> None:
        """Close stdin and wait; a sanitizer report makes the exit code non-zero."""
        assert self._proc.stdin is not None
        self._proc.stdin.close()
        code = self._proc.wait(timeout=30)
        assert code == 0, f"harness exited with {code}"


def load_vectors(name: str) -> dict[str, Any]:
    """Load tests/vectors/<name>.json."""
    data: dict[str, Any] = json.loads((VECTORS_DIR / f"{name}.json").read_text(encoding="utf-8"))
    return data


# Field order of every payload, as in protocol.md §1.4 (the harness's `encode` takes values
# in this order, x6 fields flattened).
FIELD_ORDER: dict[str, tuple[str, ...]] = {
    "HELLO": ("protocol_version",),
    "MOTOR": ("duty",),
    "CONFIG": (
        "sample_rate_hz",
        "oversample",
        "watchdog_ms",
        "rail_low",
        "rail_high",
        "soft_min",
        "soft_max",
        "invert_mask",
    ),
    "ESTOP": (),
    "CLEAR": (),
    "PING": ("token",),
    "IDENTIFY": (
        "protocol_version",
        "build_id",
        "channel_count",
        "adc_max",
        "sample_rate_hz",
        "oversample",
        "watchdog_ms",
        "reset_cause",
    ),
    "TELEMETRY": (
        "board_time_us",
        "raw",
        "duty",
        "state_flags",
        "rail_mask",
        "limit_mask",
        "last_motor_seq",
    ),
    "ACK": ("acked_seq", "acked_type"),
    "NACK": ("acked_seq", "acked_type", "code"),
    "FAULT": ("code", "channel", "detail", "board_time_us"),
    "PONG": ("token", "board_time_us"),
}


def flatten_fields(type_name: str, fields: dict[str, Any]) -> list[int]:
    """Field values in wire order, x6 lists flattened; exactly the fields of type_name."""
    assert set(fields) == set(FIELD_ORDER[type_name]), (type_name, sorted(fields))
    flat: list[int] = []
    for name in FIELD_ORDER[type_name]:
        value = fields[name]
        if isinstance(value, list):
            assert len(value) == 6
            flat.extend(int(v) for v in value)
        else:
            flat.append(int(value))
    return flat


# ---------------------------------------------------------------- host -> board frames
# A deliberately separate, minimal encoder (struct + a bit-by-bit CRC) so the board tests do
# not depend on the firmware's own codec to build what they send.

TYPE_CODES = {
    "HELLO": 0x01,
    "MOTOR": 0x02,
    "CONFIG": 0x03,
    "ESTOP": 0x04,
    "CLEAR": 0x05,
    "PING": 0x06,
}
DEFAULT_CONFIG: dict[str, Any] = {
    "sample_rate_hz": 200,
    "oversample": 4,
    "watchdog_ms": 100,
    "rail_low": 64,
    "rail_high": 16304,
    "soft_min": [0] * 6,
    "soft_max": [16368] * 6,
    "invert_mask": 0,
}


def crc16_mcrf4xx(data: bytes) -> int:
    """CRC-16/MCRF4XX by the tests' one reference (tests/vectors/generate.py, bit by bit)."""
    return crc16_reference(data)


def frame(type_code: int, seq: int, payload: bytes = b"") -> str:
    """Hex of one frame LEN SEQ TYPE PAYLOAD CRC SYNC."""
    head = bytes((len(payload) + 6, seq & 0xFF, type_code)) + payload
    return (head + struct.pack("<H", crc16_mcrf4xx(head)) + b"\x7e").hex()


def hello(seq: int, version: int = 1) -> str:
    """HELLO frame hex."""
    return frame(0x01, seq, bytes((version,)))


def motor(seq: int, duty: list[int]) -> str:
    """MOTOR frame hex."""
    return frame(0x02, seq, struct.pack(f"<{len(duty)}h", *duty))


def garbled_motor(seq: int) -> str:
    """A MOTOR frame hex with its CRC spoiled: bytes on the line, but no valid MOTOR."""
    good = bytearray(bytes.fromhex(motor(seq, [700] * 6)))
    good[-3] ^= 0x01
    return bytes(good).hex()


def config(seq: int, channels: int = 6, **changes: Any) -> str:
    """CONFIG frame hex for a board of ``channels``: the defaults with ``changes`` applied."""
    c = {**DEFAULT_CONFIG, "soft_min": [0] * channels, "soft_max": [16368] * channels, **changes}
    mask = "H" if channels > 8 else "B"
    payload = struct.pack(
        f"<HBHHH{channels}H{channels}H{mask}",
        c["sample_rate_hz"],
        c["oversample"],
        c["watchdog_ms"],
        c["rail_low"],
        c["rail_high"],
        *c["soft_min"],
        *c["soft_max"],
        c["invert_mask"],
    )
    assert len(payload) == 9 + 4 * channels + struct.calcsize(mask)
    return frame(0x03, seq, payload)


def estop(seq: int) -> str:
    """ESTOP frame hex."""
    return frame(0x04, seq)


def clear(seq: int) -> str:
    """CLEAR frame hex."""
    return frame(0x05, seq)


def ping(seq: int, token: int) -> str:
    """PING frame hex."""
    return frame(0x06, seq, struct.pack("<I", token))


# ---------------------------------------------------------------- simavr


class SimAvr:
    """Client of simrun's line protocol, with a host-side decoder of the board's frames."""

    def __init__(self, simrun: Path, elf: Path, channels: int = 6) -> None:
        self._proc = subprocess.Popen(
            [str(simrun), str(elf)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            bufsize=1,
        )
        self.decoder = protocol.FrameDecoder(protocol.Direction.BOARD_TO_HOST, channels)
        self.now_us = 0
        self.host_seq = 0

    def _cmd(self, line: str) -> list[dict[str, Any]]:
        assert self._proc.stdin is not None
        assert self._proc.stdout is not None
        self._proc.stdin.write(line + "\n")
        self._proc.stdin.flush()
        out: list[dict[str, Any]] = []
        while True:
            reply = self._proc.stdout.readline()
            if not reply:
                raise AssertionError(f"simrun exited during {line!r}")
            if reply.startswith("{"):
                out.append(json.loads(reply))
            elif reply.startswith("ok"):
                return out
            elif reply.startswith("err"):
                raise AssertionError(f"simrun: {reply.strip()} (during {line!r})")
            # anything else is simavr's own chatter ("Loaded ... .text")

    def run(self, us: int) -> list[tuple[int, protocol.Frame]]:
        """Simulate ``us`` microseconds; return (time of its last byte, frame) per frame."""
        (result,) = self._cmd(f"run {us}")
        self.now_us = result["t_us"]
        frames: list[tuple[int, protocol.Frame]] = []
        for byte, time_us in zip(bytes.fromhex(result["tx"]), result["tx_us"], strict=True):
            frames.extend((time_us, frame) for frame in self.decoder.feed(bytes((byte,))))
        return frames

    def send(self, frame_hex: str) -> None:
        self._cmd(f"rx {frame_hex}")

    def seq(self) -> int:
        s = self.host_seq
        self.host_seq = (s + 1) & 0xFF
        return s

    def adc(self, millivolts: list[int]) -> None:
        self._cmd("adc " + " ".join(map(str, millivolts)))

    def regs(self) -> dict[str, int]:
        (regs,) = self._cmd("regs")
        return regs

    def jump(self, address: int) -> None:
        self._cmd(f"jump {address}")

    def do(self, line: str) -> list[dict[str, Any]]:
        """Any other simrun command (see firmware/sim/simrun.c)."""
        return self._cmd(line)

    def close(self) -> None:
        assert self._proc.stdin is not None
        self._proc.stdin.close()
        self._proc.wait(timeout=30)


def messages(frames: list[tuple[int, protocol.Frame]], kind: type[Any]) -> list[Any]:
    """The messages of type ``kind`` among ``frames``."""
    return [f.message for _, f in frames if isinstance(f.message, kind)]


def elf_symbol(elf: Path, name: str) -> int:
    """The address of ``name`` in the firmware image (from ``avr-nm``)."""
    out = subprocess.run(["avr-nm", str(elf)], capture_output=True, text=True, check=True).stdout
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[2] == name:
            return int(parts[0], 16)
    raise AssertionError(f"{name} not in {elf}")


def armed(board: SimAvr) -> list[tuple[int, protocol.Frame]]:
    """Boot the board, say HELLO and return what it sent meanwhile (20 ms + 10 ms)."""
    frames = board.run(20_000)
    board.send(hello(board.seq()))
    return frames + board.run(10_000)
