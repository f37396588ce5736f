"""The firmware codec (proto.cpp, host-compiled) agrees with the vectors and cablectl.protocol.

tests/vectors/*.json come from an independent model of protocol.md; the Python codec is
tested against the same files in tests/protocol/. Here the C++ codec must give the same
bytes, frames, counters and pending bytes, and must agree with ``cablectl.protocol`` on
seeded random streams the vectors do not cover.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from typing import Any

import fw_support as fw
import pytest

from cablectl import protocol

FRAMES = fw.load_vectors("frames")["frames"]
STREAMS = fw.load_vectors("streams")["streams"]


@pytest.fixture(scope="module")
def harness() -> Iterator[fw.Harness]:
    fw.require_tool("make", "g++")
    exe = fw.build_harness()
    h = fw.Harness(exe)
    yield h
    h.close()


def _decode(harness: fw.Harness, direction: str, data_hex: str) -> dict[str, Any]:
    lines = harness.cmd(f"decode {direction} {data_hex}")
    *frames, tail = lines
    return {
        "frames": [f for f in frames if "unknown_type" not in f],
        "unknown": [f["unknown_type"] for f in frames if "unknown_type" in f],
        "counters": tail["counters"],
        "pending": tail["pending"],
    }


def test_crc_check_value(harness: fw.Harness) -> None:
    (reply,) = harness.cmd("crc " + b"123456789".hex())
    assert reply["crc"] == 0x6F91  # protocol.md §1.2


def test_vectors_cover_every_type() -> None:
    assert {v["type"] for v in FRAMES} == set(fw.FIELD_ORDER)
    assert fw.load_vectors("frames")["protocol_version"] == 1


@pytest.mark.parametrize("vector", FRAMES, ids=[v["name"] for v in FRAMES])
def test_encode_matches_frame_vector(harness: fw.Harness, vector: dict[str, Any]) -> None:
    values = fw.flatten_fields(vector["type"], vector["fields"])
    (reply,) = harness.cmd(
        f"encode {vector['type']} {vector['seq']} {' '.join(str(v) for v in values)}"
    )
    assert reply["hex"] == vector["hex"]


@pytest.mark.parametrize("vector", FRAMES, ids=[v["name"] for v in FRAMES])
def test_decode_matches_frame_vector(harness: fw.Harness, vector: dict[str, Any]) -> None:
    result = _decode(harness, vector["direction"], vector["hex"])
    assert result["frames"] == [
        {"seq": vector["seq"], "type": vector["type"], "fields": vector["fields"]}
    ]
    assert result["counters"] == {
        "frames": 1,
        "crc_errors": 0,
        "malformed": 0,
        "bytes_skipped": 0,
        "resyncs": 0,
    }
    assert result["pending"] == 0


@pytest.mark.parametrize("vector", FRAMES, ids=[v["name"] for v in FRAMES])
def test_frame_is_unknown_in_the_other_direction(
    harness: fw.Harness, vector: dict[str, Any]
) -> None:
    other = "board_to_host" if vector["direction"] == "host_to_board" else "host_to_board"
    result = _decode(harness, other, vector["hex"])
    assert result["frames"] == []
    assert result["counters"]["malformed"] == 1
    assert result["unknown"][0] == {
        "seq": vector["seq"],
        "type": int(vector["hex"][4:6], 16),
        "len": len(vector["hex"]) // 2,
    }


@pytest.mark.parametrize("stream", STREAMS, ids=[s["name"] for s in STREAMS])
def test_decode_matches_stream_vector(harness: fw.Harness, stream: dict[str, Any]) -> None:
    result = _decode(harness, stream["direction"], stream["hex"])
    assert result["frames"] == stream["frames"]
    assert result["counters"] == stream["counters"]
    assert result["pending"] == stream["pending"]


def _python_decode(direction: str, data: bytes) -> dict[str, Any]:
    decoder = protocol.FrameDecoder(protocol.Direction(direction))
    frames = decoder.feed(data)
    c = decoder.counters
    return {
        "frames": [
            {"seq": f.seq, "type": f.type.name, "fields": f.message.as_fields()} for f in frames
        ],
        "counters": {
            "frames": c.frames,
            "crc_errors": c.crc_errors,
            "malformed": c.malformed,
            "bytes_skipped": c.bytes_skipped,
            "resyncs": c.resyncs,
        },
        "pending": len(decoder.pending),
    }


def _random_message(rng: random.Random, direction: str) -> protocol.Message:
    kinds = [t for t in protocol.MsgType if t.direction.value == direction]
    kind = rng.choice(kinds)
    cls = protocol.MESSAGE_CLASSES[kind]
    values: dict[str, Any] = {}
    widths = {"B": 8, "H": 16, "I": 32}
    for name, code, count in cls.LAYOUT:
        if code == "h":
            draw = [rng.randint(-32768, 32767) for _ in range(count)]
        else:
            draw = [rng.getrandbits(widths[code]) for _ in range(count)]
        values[name] = draw[0] if count == 1 else draw
    return protocol.message_from_fields(kind, values)


def _random_stream(rng: random.Random, direction: str) -> bytes:
    """Frames of both directions, garbage, truncations and bit flips, seeded."""
    out = bytearray()
    other = "board_to_host" if direction == "host_to_board" else "host_to_board"
    for _ in range(60):
        roll = rng.random()
        frame = protocol.encode_frame(
            rng.randrange(256), _random_message(rng, direction if roll < 0.8 else other)
        )
        mangle = rng.random()
        if mangle < 0.1:
            frame = frame[: rng.randrange(1, len(frame))]
        elif mangle < 0.2:
            i = rng.randrange(len(frame))
            frame = frame[:i] + bytes((frame[i] ^ (1 << rng.randrange(8)),)) + frame[i + 1 :]
        out += frame
        if rng.random() < 0.2:  # garbage, biased toward LEN-like bytes and SYNC
            out += bytes(
                rng.choice((rng.randrange(6, 65), 0x7E, rng.randrange(256)))
                for _ in range(rng.randrange(1, 12))
            )
    return bytes(out)


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("direction", ["host_to_board", "board_to_host"])
def test_agrees_with_python_codec_on_random_streams(
    harness: fw.Harness, seed: int, direction: str
) -> None:
    data = _random_stream(random.Random(seed * 2 + (direction == "board_to_host")), direction)
    expected = _python_decode(direction, data)
    result = _decode(harness, direction, data.hex())
    assert result["counters"] == expected["counters"]
    assert result["pending"] == expected["pending"]
    assert result["frames"] == expected["frames"]
    assert expected["counters"]["frames"] > 10  # the stream is mostly decodable


@pytest.mark.parametrize("seed", range(4))
def test_python_decodes_what_the_firmware_encodes(harness: fw.Harness, seed: int) -> None:
    rng = random.Random(1000 + seed)
    for direction in ("host_to_board", "board_to_host"):
        for _ in range(25):
            message = _random_message(rng, direction)
            seq = rng.randrange(256)
            type_name = message.TYPE.name
            values = fw.flatten_fields(type_name, message.as_fields())
            (reply,) = harness.cmd(f"encode {type_name} {seq} {' '.join(map(str, values))}")
            assert bytes.fromhex(reply["hex"]) == protocol.encode_frame(seq, message)
            (frame,) = protocol.FrameDecoder(protocol.Direction(direction)).feed(
                bytes.fromhex(reply["hex"])
            )
            assert (frame.seq, frame.message) == (seq, message)
