from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

from cablectl.cli import main
from cablectl.protocol import Ack, EStop, MotorCommand, Telemetry, encode_frame

TELEMETRY = Telemetry(1234, (1, 2, 3, 4, 5, 6), (0, 10, -10, 0, 0, 0), 4, 0, 0, 7)


def run(
    argv: list[str],
    stdin: bytes,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> tuple[int, list[dict[str, object]], str]:
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(stdin)))
    code = main(argv)
    captured = capsys.readouterr()
    return code, [json.loads(line) for line in captured.out.splitlines()], captured.err


def test_decode_raw_board_stream(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    data = b"\xff\x00" + encode_frame(7, TELEMETRY) + encode_frame(8, Ack(3, 3))
    code, lines, _ = run(["protocol", "decode"], data, monkeypatch, capsys)
    assert code == 0
    assert lines[0] == {
        "seq": 7,
        "type": "TELEMETRY",
        "fields": {
            "board_time_us": 1234,
            "raw": [1, 2, 3, 4, 5, 6],
            "duty": [0, 10, -10, 0, 0, 0],
            "state_flags": 4,
            "rail_mask": 0,
            "limit_mask": 0,
            "last_motor_seq": 7,
        },
    }
    assert lines[1] == {"seq": 8, "type": "ACK", "fields": {"acked_seq": 3, "acked_type": 3}}
    assert lines[2] == {
        "direction": "board_to_host",
        "counters": {
            "frames": 2,
            "crc_errors": 0,
            "malformed": 0,
            "bytes_skipped": 2,
            "resyncs": 1,
        },
        "pending_bytes": 0,
    }


def test_decode_hex_with_whitespace_and_direction(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    wire = encode_frame(1, MotorCommand((1000, -1000, 0, 0, 0, 0))).hex()
    text = " ".join(wire[i : i + 2] for i in range(0, len(wire), 2)) + "\n" + "0604"
    code, lines, _ = run(
        ["protocol", "decode", "--hex", "--direction", "host_to_board"],
        text.encode(),
        monkeypatch,
        capsys,
    )
    assert code == 0
    assert lines[0]["type"] == "MOTOR"
    assert lines[0]["fields"] == {"duty": [1000, -1000, 0, 0, 0, 0]}
    assert lines[-1]["pending_bytes"] == 2  # "06 04": the start of a frame, still waiting
    # The same bytes read as a board capture: MOTOR is not a board type -> nothing decoded.
    code, lines, _ = run(["protocol", "decode", "--hex"], text.encode(), monkeypatch, capsys)
    assert len(lines) == 1
    assert lines[0]["counters"]["malformed"] == 1  # type: ignore[index]


def test_decode_auto_picks_the_direction(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    data = encode_frame(0, EStop()) + encode_frame(1, EStop())
    code, lines, _ = run(["protocol", "decode", "--direction", "auto"], data, monkeypatch, capsys)
    assert code == 0
    assert [line.get("type") for line in lines[:-1]] == ["ESTOP", "ESTOP"]
    assert lines[-1]["direction"] == "host_to_board"


def test_decode_bad_hex_fails_cleanly(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"0g")))
    assert main(["protocol", "decode", "--hex"]) == 1
    assert "hex" in capsys.readouterr().err
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"060")))
    assert main(["protocol", "decode", "--hex"]) == 1
    assert "odd" in capsys.readouterr().err


def test_decode_file_argument(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "capture.bin"
    path.write_bytes(encode_frame(3, Ack(1, 2)))
    assert main(["protocol", "decode", str(path)]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[0])["type"] == "ACK"
    assert main(["protocol", "decode", str(tmp_path / "missing.bin")]) == 1


def test_encode_prints_the_frame_hex(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(["protocol", "encode", "motor", "-f", "duty=1000,-1000,0,1,-1,126", "--seq", "5"]) == 0
    )
    expected = encode_frame(5, MotorCommand((1000, -1000, 0, 1, -1, 126))).hex()
    assert capsys.readouterr().out.strip() == expected
    assert main(["protocol", "encode", "CONFIG", "-f", "oversample=8"]) == 0
    assert len(bytes.fromhex(capsys.readouterr().out.strip())) == 40
    assert main(["protocol", "encode", "PING", "-f", "token=x"]) == 1
    assert main(["protocol", "encode", "NOPE"]) == 1
    assert main(["protocol", "encode", "HELLO", "-f", "protocol_version=300"]) == 1


def test_decode_subprocess_round_trip() -> None:
    data = encode_frame(9, TELEMETRY) + b"\x7e\x7e" + encode_frame(10, TELEMETRY)
    out = subprocess.run(
        [sys.executable, "-m", "cablectl", "protocol", "decode"],
        input=data,
        capture_output=True,
        check=True,
    )
    lines = [json.loads(line) for line in out.stdout.decode().splitlines()]
    assert [line.get("seq") for line in lines[:-1]] == [9, 10]
    assert lines[-1]["counters"]["bytes_skipped"] == 2


class TrickleStream(io.RawIOBase):
    """A stream that returns at most 3 bytes per read, like a slow pipe."""

    def __init__(self, data: bytes) -> None:
        self._data = data

    def readable(self) -> bool:
        return True

    def read(self, size: int = -1) -> bytes:
        chunk, self._data = self._data[:3], self._data[3:]
        return chunk


def test_hex_digits_split_across_reads(capsys: pytest.CaptureFixture[str]) -> None:
    from cablectl.cli.protocol import _decode_stream

    wire = encode_frame(4, Ack(1, 2)) + encode_frame(5, Ack(2, 3))
    text = " \n".join(wire.hex()[i : i + 5] for i in range(0, 2 * len(wire), 5)).encode()
    assert _decode_stream(TrickleStream(text), True, "board_to_host") == 0  # type: ignore[arg-type]
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [line.get("seq") for line in lines[:-1]] == [4, 5]
    assert lines[-1]["counters"]["frames"] == 2
