"""Fuzzing the decoder: it never raises, never accepts a corrupted frame, recovers every intact one.

Two oracles: the segment bookkeeping of the generated stream (which frames were sent intact),
and the independent byte-at-a-time reference model of §1.2 in tests/vectors/generate.py, whose
frames and counters the codec must reproduce exactly.
"""

from __future__ import annotations

import itertools
import random
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st
from protocol_strategies import frames
from protocol_vectors import reference

from cablectl.protocol import (
    MESSAGE_CLASSES,
    DecoderCounters,
    Direction,
    Frame,
    FrameDecoder,
    encode_frame,
)

B2H = Direction.BOARD_TO_HOST
H2B = Direction.HOST_TO_BOARD
FLUSH = bytes(64)  # completes any LEN the receiver may still be waiting on


def feed_chunked(decoder: FrameDecoder, data: bytes, cuts: list[int]) -> list[Frame]:
    bounds = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    out: list[Frame] = []
    for start, stop in itertools.pairwise(bounds):
        out.extend(decoder.feed(data[start:stop]))
    return out


def consumed_bytes_balance(decoder: FrameDecoder, accepted: list[Frame], total: int) -> None:
    # Every byte fed is either dropped (skipped), part of an accepted frame, or still pending.
    frame_bytes = sum(len(f.encode()) for f in accepted)
    assert decoder.counters.bytes_skipped + frame_bytes + len(decoder.pending) == total
    assert decoder.counters.frames == len(accepted)
    assert len(decoder.pending) < 64


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400), st.sampled_from([B2H, H2B]), st.lists(st.integers(0, 400)))
def test_arbitrary_bytes_never_raise(data: bytes, direction: Direction, cuts: list[int]) -> None:
    decoder = FrameDecoder(direction)
    accepted = feed_chunked(decoder, data, cuts)
    consumed_bytes_balance(decoder, accepted, len(data))


def corrupt(rng: random.Random, wire: bytes) -> bytes:
    """A damaged copy of a frame: 1-3 flipped bits, or truncation.

    A truncated frame ends with one wrong byte: a bare prefix followed by bytes that happen to
    complete it (e.g. a frame cut before its SYNC, then a run of 0x7E) would be intact again.
    """
    if rng.random() < 0.3:
        cut = rng.randrange(1, len(wire))
        return wire[:cut] + bytes([wire[cut] ^ 0xFF])
    damaged = bytearray(wire)
    for _ in range(rng.randint(1, 3)):
        damaged[rng.randrange(len(damaged))] ^= 1 << rng.randrange(8)
    return bytes(damaged) if bytes(damaged) != wire else wire[:-1] + b"\x00"


segment = st.one_of(
    st.tuples(st.just("intact"), frames(B2H)),
    st.tuples(st.just("other"), frames(H2B)),
    st.tuples(st.just("corrupt"), frames(B2H), st.integers(0, 2**32)),
    st.tuples(st.just("garbage"), st.binary(max_size=70)),
    st.tuples(st.just("lenlike"), st.lists(st.integers(6, 64), max_size=20).map(bytes)),
    st.tuples(st.just("syncs"), st.integers(1, 10).map(lambda n: b"\x7e" * n)),
)


def build_stream(segments: list[tuple[Any, ...]]) -> tuple[bytes, list[Frame]]:
    parts: list[bytes] = []
    intact: list[Frame] = []
    for seg in segments:
        kind = seg[0]
        if kind == "intact":
            parts.append(seg[1].encode())
            intact.append(seg[1])
        elif kind == "other":
            parts.append(seg[1].encode())
        elif kind == "corrupt":
            parts.append(corrupt(random.Random(seg[2]), seg[1].encode()))
        else:
            parts.append(seg[1])
    return b"".join(parts), intact


@settings(max_examples=150, deadline=None)
@given(st.lists(segment, max_size=25), st.lists(st.integers(0, 3000), max_size=8))
def test_mixed_stream_recovers_exactly_the_intact_frames(
    segments: list[tuple[Any, ...]], cuts: list[int]
) -> None:
    data, intact = build_stream(segments)
    data += FLUSH
    decoder = FrameDecoder(B2H)
    accepted = feed_chunked(decoder, data, cuts)
    assert accepted == intact
    consumed_bytes_balance(decoder, accepted, len(data))

    model = reference().ReferenceDecoder(B2H.value)
    expected = model.feed(data)
    assert [wire for *_, wire in expected] == [f.encode() for f in accepted]
    assert decoder.counters == DecoderCounters(**model.counters)
    assert decoder.pending == bytes(model.buf)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.one_of(frames(), st.binary(max_size=40)), max_size=12))
def test_chunking_never_changes_the_outcome(items: list[Frame | bytes]) -> None:
    data = b"".join(i.encode() if isinstance(i, Frame) else i for i in items)
    whole = FrameDecoder(H2B)
    expected = whole.feed(data)
    single = FrameDecoder(H2B)
    got = [f for i in range(len(data)) for f in single.feed(data[i : i + 1])]
    assert got == expected
    assert single.counters == whole.counters
    assert single.pending == whole.pending


def random_frame(rng: random.Random, direction: Direction) -> Frame:
    classes = [cls for kind, cls in MESSAGE_CLASSES.items() if kind.direction is direction]
    cls = rng.choice(classes)
    ranges = {"B": (0, 0xFF), "H": (0, 0xFFFF), "I": (0, 0xFFFF_FFFF), "h": (-0x8000, 0x7FFF)}
    values: dict[str, Any] = {}
    for name, code, count in cls.LAYOUT:
        low, high = ranges[code]
        draw = [rng.randint(low, high) for _ in range(count)]
        values[name] = draw[0] if count == 1 else tuple(draw)
    return Frame(rng.randrange(256), cls(**values))


def test_megabyte_random_stream() -> None:
    rng = random.Random(0xC0FFEE)
    parts: list[bytes] = []
    intact: list[Frame] = []
    size = 0
    while size < 1_000_000:
        roll = rng.random()
        if roll < 0.40:
            frame = random_frame(rng, B2H)
            part = frame.encode()
            intact.append(frame)
        elif roll < 0.55:
            part = corrupt(rng, random_frame(rng, B2H).encode())
        elif roll < 0.60:
            part = random_frame(rng, H2B).encode()
        elif roll < 0.85:
            part = rng.randbytes(rng.randrange(1, 80))
        elif roll < 0.95:
            part = bytes(rng.randint(6, 64) for _ in range(rng.randrange(1, 30)))
        else:
            part = b"\x7e" * rng.randrange(1, 20)
        parts.append(part)
        size += len(part)
    data = b"".join(parts) + FLUSH

    decoder = FrameDecoder(B2H)
    accepted: list[Frame] = []
    at = 0
    while at < len(data):
        step = rng.randrange(1, 4096)
        accepted.extend(decoder.feed(data[at : at + step]))
        at += step

    assert len(intact) > 10_000
    assert accepted == intact  # nothing corrupted accepted, every intact frame recovered
    consumed_bytes_balance(decoder, accepted, len(data))
    counters = decoder.counters
    assert counters.crc_errors > 0
    assert counters.malformed > 0
    assert counters.resyncs > 0

    # The first 100 kB against the independent byte-at-a-time model of §1.2.
    head = data[:100_000]
    fast = FrameDecoder(B2H)
    fast_frames = fast.feed(head)
    model = reference().ReferenceDecoder(B2H.value)
    model_frames = model.feed(head)
    assert [wire for *_, wire in model_frames] == [f.encode() for f in fast_frames]
    assert fast.counters == DecoderCounters(**model.counters)


def test_encode_frame_is_what_the_model_accepts() -> None:
    rng = random.Random(7)
    model = reference()
    for direction in (B2H, H2B):
        for _ in range(200):
            frame = random_frame(rng, direction)
            wire = encode_frame(frame.seq, frame.message)
            ((seq, type_name, fields, got),) = model.ReferenceDecoder(direction.value).feed(wire)
            assert got == wire
            assert seq == frame.seq
            assert type_name == frame.type.name
            assert fields == frame.message.as_fields()
