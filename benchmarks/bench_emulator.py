"""How much faster than real time the emulator runs in deterministic mode.

Two figures, each for a full-stroke release (150 → 0 mm at full duty, 150/5.7 ≈ 26 s of
emulated time) with a host that answers every TELEMETRY with a MOTOR through the project's
codec:

* sans-I/O: the BoardModel stepped directly in 1 ms ticks (the stepped clock);
* asyncio: ``Emulator.memory(..., clock="fast")`` with the host as a separate task on an
  in-memory pair (1 ms per event-loop pass), the way the daemon's tests run it.

Run: ``.venv/bin/python benchmarks/bench_emulator.py``
"""

from __future__ import annotations

import asyncio
import time

from cablectl.emulator import BoardModel, BoardParams, ClockMode, Emulator, EmulatorParams
from cablectl.protocol import (
    Direction,
    FrameDecoder,
    FrameEncoder,
    Hello,
    Identify,
    MotorCommand,
    Telemetry,
)

PARAMS = EmulatorParams(seed=1, board=BoardParams(boot_delay_s=0.0))
DUTY = MotorCommand(duty=(-1000,) * 6)


def sans_io() -> tuple[float, float]:
    board = BoardModel(PARAMS, 0.0)
    board.plant.actuators.set_positions_mm([150.0] * 6)
    enc, dec = FrameEncoder(), FrameDecoder(Direction.BOARD_TO_HOST)
    dec.feed(board.advance(0.0))
    dec.feed(board.receive(enc.encode(Hello()), 0.0))
    t, start = 0.0, time.perf_counter()
    first_us = last_us = None
    while board.positions_mm[0] > 0.0:
        t += 0.001
        for frame in dec.feed(board.advance(t)):
            if isinstance(frame.message, Telemetry):
                last_us = frame.message.board_time_us
                first_us = last_us if first_us is None else first_us
                dec.feed(board.receive(enc.encode(DUTY), t))
    wall = time.perf_counter() - start
    assert first_us is not None
    assert last_us is not None
    return (last_us - first_us) / 1e6, wall


async def fast_asyncio() -> tuple[float, float]:
    emu = Emulator.memory(PARAMS, clock=ClockMode.FAST)
    emu.board.plant.actuators.set_positions_mm([150.0] * 6)
    async with emu:
        stream = emu.host
        enc, dec = FrameEncoder(), FrameDecoder(Direction.BOARD_TO_HOST)
        armed = False
        first_us = last_us = None
        start = time.perf_counter()
        while emu.board.positions_mm[0] > 0.0:
            for frame in dec.feed(await stream.read()):
                msg = frame.message
                if isinstance(msg, Identify) and not armed:
                    stream.write(enc.encode(Hello()))
                    armed = True
                elif isinstance(msg, Telemetry):
                    last_us = msg.board_time_us
                    first_us = last_us if first_us is None else first_us
                    stream.write(enc.encode(DUTY))
        wall = time.perf_counter() - start
    assert first_us is not None
    assert last_us is not None
    return (last_us - first_us) / 1e6, wall


def main() -> None:
    for name, run in (("sans-I/O stepped 1 ms", sans_io), ("asyncio fast clock", None)):
        emulated, wall = run() if run is not None else asyncio.run(fast_asyncio())
        print(
            f"{name:24s} full stroke {emulated:6.2f} s emulated in {wall:5.2f} s wall: "
            f"{emulated / wall:5.1f}x real time"
        )


if __name__ == "__main__":
    main()
