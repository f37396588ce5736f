"""In-memory ByteStream pairs and their impaired variants."""

from __future__ import annotations

import asyncio
import time

import pytest

from cablectl.errors import LinkError, UsageError
from cablectl.transport import ByteStream
from cablectl.transport.memory import (
    LinkImpairment,
    MemoryStream,
    delayed_pair,
    lossy_pair,
    memory_pair,
    trickle_pair,
)


async def read_exactly(stream: MemoryStream, n: int, limit_s: float = 2.0) -> bytes:
    out = b""
    async with asyncio.timeout(limit_s):
        while len(out) < n:
            out += await stream.read()
    return out


async def test_pair_implements_bytestream_and_carries_bytes_both_ways() -> None:
    a, b = memory_pair()
    assert isinstance(a, ByteStream)
    assert isinstance(b, ByteStream)
    a.write(b"hello")
    b.write(b"world!")
    assert await b.read() == b"hello"
    assert await a.read() == b"world!"
    a.write(b"x")
    a.write(b"yz")
    assert await read_exactly(b, 3) == b"xyz"


async def test_read_waits_for_a_write() -> None:
    a, b = memory_pair()
    reader = asyncio.create_task(b.read())
    await asyncio.sleep(0.01)
    assert not reader.done()
    a.write(b"\x7e")
    assert await asyncio.wait_for(reader, 1.0) == b"\x7e"


async def test_close_drains_then_raises_on_both_ends() -> None:
    a, b = memory_pair()
    a.write(b"last words")
    pending = asyncio.create_task(a.read())
    await asyncio.sleep(0)
    await a.close()
    with pytest.raises(LinkError):
        await asyncio.wait_for(pending, 1.0)  # a blocked reader is woken with the error
    assert a.is_closed
    assert b.is_closed
    assert await b.read() == b"last words"
    with pytest.raises(LinkError):
        await b.read()
    with pytest.raises(LinkError):
        b.write(b"x")
    await a.close()  # idempotent
    await b.close()


async def test_one_byte_at_a_time() -> None:
    a, b = trickle_pair()
    a.write(b"abcdef")
    chunks = [await b.read() for _ in range(6)]
    assert chunks == [b"a", b"b", b"c", b"d", b"e", b"f"]


async def test_lossy_pair_drops_and_corrupts_at_the_seeded_rate() -> None:
    a, b = lossy_pair(drop_rate=0.05, corrupt_rate=0.02, seed=11)
    payload = bytes(range(256)) * 40  # 10240 bytes
    a.write(payload)
    stats = a.stats
    assert stats["bytes_written"] == len(payload)
    # binomial(10240, 0.05): mean 512, sd 22
    assert 420 < stats["bytes_dropped"] < 600
    received = await read_exactly(b, len(payload) - stats["bytes_dropped"])
    assert len(received) == len(payload) - stats["bytes_dropped"]
    assert 140 < stats["bytes_corrupted"] < 280
    # same seed, same damage
    c, d = lossy_pair(drop_rate=0.05, corrupt_rate=0.02, seed=11)
    c.write(payload)
    assert await read_exactly(d, len(received)) == received
    assert received != payload[: len(received)]


async def test_lossy_pair_corruption_flips_one_bit() -> None:
    a, b = memory_pair(LinkImpairment(corrupt_rate=1.0, seed=3))
    a.write(bytes(100))
    got = await read_exactly(b, 100)
    assert all(bin(x).count("1") == 1 for x in got)


async def test_delayed_pair_holds_bytes_for_the_latency() -> None:
    a, b = delayed_pair(0.05)
    t0 = time.monotonic()
    a.write(b"ping")
    assert await b.read() == b"ping"
    elapsed = time.monotonic() - t0
    assert elapsed >= 0.05
    # order is kept across writes
    a.write(b"1")
    a.write(b"2")
    assert await read_exactly(b, 2) == b"12"


async def test_directions_can_differ() -> None:
    a, b = memory_pair(LinkImpairment(), impair_b_to_a=LinkImpairment(one_byte_reads=True))
    a.write(b"abc")
    b.write(b"xyz")
    assert await b.read() == b"abc"
    assert await a.read() == b"x"


def test_bad_impairment_is_a_usage_error() -> None:
    with pytest.raises(UsageError):
        LinkImpairment(drop_rate=1.5)
    with pytest.raises(UsageError):
        LinkImpairment(latency_s=-1)
