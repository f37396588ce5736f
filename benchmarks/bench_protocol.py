"""Throughput of the wire-protocol codec: decode (clean / garbage-laden) and encode.

Run: .venv/bin/python benchmarks/bench_protocol.py
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable

from cablectl.protocol import (
    Direction,
    FrameDecoder,
    FrameEncoder,
    MotorCommand,
    Telemetry,
    encode_frame,
)


def best_of(repeats: int, run: Callable[[], object]) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return best


def telemetry(rng: random.Random, seq: int) -> bytes:
    message = Telemetry(
        board_time_us=seq * 5000,
        raw=tuple(rng.randrange(16369) for _ in range(6)),
        duty=tuple(rng.randrange(-1000, 1001) for _ in range(6)),
        state_flags=4,
        rail_mask=0,
        limit_mask=0,
        last_motor_seq=seq & 0xFF,
    )
    return encode_frame(seq & 0xFF, message)


def bench_decode(label: str, data: bytes, chunk: int) -> None:
    def run() -> None:
        decoder = FrameDecoder(Direction.BOARD_TO_HOST)
        for at in range(0, len(data), chunk):
            decoder.feed(data[at : at + chunk])

    probe = FrameDecoder(Direction.BOARD_TO_HOST)
    frames = len(probe.feed(data))
    seconds = best_of(3, run)
    print(
        f"decode {label:<40} {len(data) / seconds / 1e6:7.2f} MB/s  "
        f"{frames / seconds:10.0f} frames/s  ({frames} frames, {len(data)} B, chunk {chunk})"
    )


def main() -> None:
    rng = random.Random(1)
    clean = b"".join(telemetry(rng, s) for s in range(20_000))
    garbage_parts = []
    for s in range(20_000):
        garbage_parts.append(rng.randbytes(rng.randrange(0, 40)))
        frame = telemetry(rng, s)
        if rng.random() < 0.1:  # 10 % of frames with a flipped bit
            bad = bytearray(frame)
            bad[rng.randrange(len(bad))] ^= 1 << rng.randrange(8)
            frame = bytes(bad)
        garbage_parts.append(frame)
    garbage = b"".join(garbage_parts)
    pure_garbage = rng.randbytes(1_000_000)

    bench_decode("clean TELEMETRY", clean, 4096)
    bench_decode("clean TELEMETRY, 64-byte reads", clean, 64)
    bench_decode("TELEMETRY + 0-39 B garbage, 10% flips", garbage, 4096)
    bench_decode("random bytes only", pure_garbage, 4096)

    encoder = FrameEncoder()
    command = MotorCommand((100, -200, 300, -400, 500, -600))
    count = 50_000

    def run_encode() -> None:
        for _ in range(count):
            encoder.encode(command)

    def run_build_and_encode() -> None:
        for i in range(count):
            encoder.encode(MotorCommand((i % 1000, 0, 0, 0, 0, -(i % 1000))))

    seconds = best_of(3, run_encode)
    print(f"encode MOTOR (prebuilt message)               {count / seconds:10.0f} frames/s")
    seconds = best_of(3, run_build_and_encode)
    print(f"build + encode MOTOR                          {count / seconds:10.0f} frames/s")


if __name__ == "__main__":
    main()
