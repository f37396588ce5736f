"""The shared JSON vectors (tests/vectors/) against the codec."""

from __future__ import annotations

import itertools
import random
from collections import Counter
from typing import Any

import pytest
from protocol_vectors import load, reference

from cablectl.protocol import (
    MESSAGE_CLASSES,
    DecoderCounters,
    Direction,
    FrameDecoder,
    MsgType,
    encode_frame,
    message_from_fields,
)

FRAMES = load("frames.json")["frames"]
STREAMS = load("streams.json")["streams"]


def test_vector_files_are_up_to_date() -> None:
    ref = reference()
    assert ref.render(ref.build_frames()) == (ref.HERE / "frames.json").read_text()
    assert ref.render(ref.build_streams()) == (ref.HERE / "streams.json").read_text()


def test_frame_vectors_cover_every_type_and_boundaries() -> None:
    per_type = Counter(v["type"] for v in FRAMES)
    assert set(per_type) == {t.name for t in MsgType}
    assert min(per_type.values()) >= 2
    assert any(v["seq"] == 255 for v in FRAMES)
    assert any("7e" in v["hex"][6:-6] for v in FRAMES)  # SYNC inside a payload
    assert any("7e" in v["hex"][-6:-2] for v in FRAMES)  # SYNC inside the CRC
    duties = [d for v in FRAMES if v["type"] == "MOTOR" for d in v["fields"]["duty"]]
    assert {1000, -1000, 32767, -32768} <= set(duties)
    assert any(0xFFFF_FFFF in v["fields"].values() for v in FRAMES)


@pytest.mark.parametrize("vector", FRAMES, ids=[v["name"] for v in FRAMES])
def test_frame_vector(vector: dict[str, Any]) -> None:
    wire = bytes.fromhex(vector["hex"])
    message = message_from_fields(vector["type"], vector["fields"])
    assert message.TYPE.direction == Direction(vector["direction"])
    assert encode_frame(vector["seq"], message) == wire
    decoder = FrameDecoder(Direction(vector["direction"]))
    (frame,) = decoder.feed(wire)
    assert frame.seq == vector["seq"]
    assert frame.type.name == vector["type"]
    assert frame.message.as_fields() == vector["fields"]
    assert decoder.counters == DecoderCounters(frames=1)


def _check_stream(vector: dict[str, Any], chunks: list[bytes]) -> None:
    decoder = FrameDecoder(Direction(vector["direction"]))
    frames = [frame for chunk in chunks for frame in decoder.feed(chunk)]
    got = [{"seq": f.seq, "type": f.type.name, "fields": f.message.as_fields()} for f in frames]
    assert got == vector["frames"]
    assert decoder.counters == DecoderCounters(**vector["counters"])
    assert len(decoder.pending) == vector["pending"]


@pytest.mark.parametrize("vector", STREAMS, ids=[v["name"] for v in STREAMS])
def test_stream_vector_in_one_piece(vector: dict[str, Any]) -> None:
    _check_stream(vector, [bytes.fromhex(vector["hex"])])


@pytest.mark.parametrize("vector", STREAMS, ids=[v["name"] for v in STREAMS])
def test_stream_vector_byte_by_byte_and_random_chunks(vector: dict[str, Any]) -> None:
    data = bytes.fromhex(vector["hex"])
    _check_stream(vector, [data[i : i + 1] for i in range(len(data))])
    rng = random.Random(vector["name"])
    for _ in range(5):
        cuts = sorted(rng.sample(range(len(data) + 1), min(len(data) + 1, rng.randrange(1, 8))))
        bounds = [0, *cuts, len(data)]
        _check_stream(vector, [data[a:b] for a, b in itertools.pairwise(bounds)])


def test_stream_vectors_cover_the_required_cases() -> None:
    names = {v["name"] for v in STREAMS}
    for required in (
        "garbage_before",
        "garbage_between",
        "truncated_then_good",
        "bitflip_payload",
        "bitflip_crc_low",
        "wrong_sync",
        "bad_len_0",
        "bad_len_5",
        "bad_len_65",
        "bad_len_255",
        "unknown_type_good_crc",
        "wrong_payload_size_good_crc",
        "other_direction_frame",
        "sync_everywhere",
        "back_to_back",
    ):
        assert required in names
    totals = Counter[str]()
    for vector in STREAMS:
        totals.update(vector["counters"])
    assert all(totals[k] > 0 for k in ("crc_errors", "malformed", "bytes_skipped", "resyncs"))


def test_reference_model_layouts_match_the_codec() -> None:
    ref = reference()
    for kind, cls in MESSAGE_CLASSES.items():
        name, direction, layout = ref.TYPES[int(kind)]
        assert name == kind.name
        assert direction == kind.direction.value
        assert [(f, c, n) for f, c, n in layout] == list(cls.LAYOUT)
