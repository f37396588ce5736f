"""A scripted host for the sans-I/O board: the project codec talking to a BoardModel."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any, TypeVar

from cablectl.emulator import BoardModel, BoardParams, EmulatorParams
from cablectl.protocol import (
    Direction,
    Frame,
    FrameDecoder,
    FrameEncoder,
    Hello,
    Message,
    MotorCommand,
    Telemetry,
)

M = TypeVar("M")


def fast_params(seed: int = 1, **board: Any) -> EmulatorParams:
    """Prototype parameters with no boot delay (and any board overrides)."""
    return EmulatorParams(seed=seed, board=replace(BoardParams(boot_delay_s=0.0), **board))


class Host:
    """Talks to a BoardModel in emulated time; records every frame with its arrival time."""

    def __init__(self, board: BoardModel | None = None, t: float = 0.0) -> None:
        self.board = board or BoardModel(fast_params(), t)
        self.t = t
        self.encoder = FrameEncoder()
        self.decoder = FrameDecoder(Direction.BOARD_TO_HOST)
        self.frames: list[tuple[float, Frame]] = []
        self.deliver(self.board.advance(t))

    def deliver(self, data: bytes) -> None:
        """Decode board output that arrives now."""
        for frame in self.decoder.feed(data):
            self.frames.append((self.t, frame))

    def send(self, message: Message) -> int:
        """Send one frame now; return its SEQ."""
        seq = self.encoder.next_seq
        self.send_raw(self.encoder.encode(message))
        return seq

    def send_raw(self, data: bytes) -> None:
        self.deliver(self.board.receive(data, self.t))

    def arm(self) -> None:
        self.send(Hello())

    def run(
        self,
        duration_s: float,
        *,
        duty: Sequence[int] | None = None,
        step_s: float = 0.005,
    ) -> None:
        """Let ``duration_s`` pass in ``step_s`` steps, sending MOTOR(duty) each step if given."""
        end = self.t + duration_s
        while self.t < end - 1e-12:
            self.t = min(self.t + step_s, end)
            if duty is not None:
                self.deliver(self.board.advance(self.t))
                self.send(MotorCommand(duty=tuple(duty)))
            else:
                self.deliver(self.board.advance(self.t))

    def of(self, kind: type[M]) -> list[M]:
        return [f.message for _, f in self.frames if isinstance(f.message, kind)]

    def telemetry(self) -> list[Telemetry]:
        return self.of(Telemetry)

    def clear(self) -> None:
        self.frames.clear()

    def positions_mm(self) -> tuple[float, ...]:
        return self.board.plant.actuators.positions_mm
