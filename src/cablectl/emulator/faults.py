"""Fault injection requests: one pydantic model shared by the Python API and the control socket."""

from __future__ import annotations

import enum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from cablectl.emulator.actuators import SlipFault
from cablectl.emulator.board import BoardModel, LinkDirection
from cablectl.emulator.sensors import SensorMode
from cablectl.errors import UsageError

__all__ = ["FaultKind", "FaultSpec", "apply_board_fault", "fault_from_kwargs"]


class FaultKind(enum.StrEnum):
    """What can be broken."""

    SENSOR_OPEN = "sensor_open"
    """A SoftPot's wiper loses contact: the channel reads 0 (needs ``channel``)."""
    SENSOR_SHORT = "sensor_short"
    """A SoftPot's wiper is tied to the supply: reads full scale (needs ``channel``)."""
    STALL = "stall"
    """An actuator is blocked and does not move (needs ``channel``)."""
    SLIP = "slip"
    """An actuator slips: keeps ``1 - loss_fraction`` of its motion, creeps at ``drift_mm_s``."""
    CORRUPT = "corrupt"
    """Flip one bit of each byte with probability ``rate`` (``direction``, default both)."""
    DROP = "drop"
    """Lose each byte with probability ``rate`` (``direction``, default both)."""
    GARBAGE = "garbage"
    """Put ``count`` random bytes on the wire once (``direction``, default to the host)."""
    SILENT = "silent"
    """The board stops sending and ignores input while still powered (the sketch runs on)."""
    HANG = "hang"
    """The sketch's main loop stalls for ``duration_s`` (≥ 0.5 s: hardware watchdog reset)."""
    UNPLUG = "unplug"
    """The USB cable is pulled: the port goes away, the board loses power."""
    REPLUG = "replug"
    """The USB cable goes back in: a new port (the link symlink follows), the board boots."""
    SWAP_CHANNELS = "swap_channels"
    """Two outputs' motor wires swapped: pin ``channel`` drives motor ``other_channel`` and
    the other way round (needs both)."""
    REVERSE_MOTOR = "reverse_motor"
    """A motor wired the other way round: positive duty drives it backwards (``channel``)."""
    ESTOP_BUTTON = "estop_button"
    """Press the hardware e-stop: its normally-closed contact, in the SoftPots' supply, opens
    (every wiper reads 0) until ``clear_faults`` releases it (protocol.md §1.5 rule 6)."""


_CHANNEL_KINDS = {
    FaultKind.SENSOR_OPEN,
    FaultKind.SENSOR_SHORT,
    FaultKind.STALL,
    FaultKind.SLIP,
    FaultKind.SWAP_CHANNELS,
    FaultKind.REVERSE_MOTOR,
}
_RATE_KINDS = {FaultKind.CORRUPT, FaultKind.DROP}


class FaultSpec(BaseModel):
    """One fault to inject (``inject_fault`` params on the control socket)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: FaultKind
    channel: int | None = Field(
        default=None, ge=0, le=63, description="the robot's cable (axis) index"
    )
    other_channel: int | None = Field(default=None, ge=0, le=63)
    board: int = Field(
        default=0,
        ge=0,
        le=15,
        description="which board a link or board fault (corrupt, drop, garbage, silent, hang, "
        "unplug, replug) hits, for a robot of several boards",
    )
    rate: float | None = Field(default=None, ge=0.0, le=1.0)
    direction: LinkDirection | None = None
    count: int = Field(default=64, ge=0, le=65536)
    loss_fraction: float = Field(default=0.3, ge=0.0, le=1.0)
    drift_mm_s: float = Field(default=0.0, ge=-100.0, le=100.0)
    duration_s: float = Field(default=0.2, gt=0.0, le=60.0)

    @model_validator(mode="after")
    def _needs(self) -> FaultSpec:
        if self.kind in _CHANNEL_KINDS and self.channel is None:
            raise ValueError(f"fault {self.kind.value!r} needs a channel (the cable's index)")
        if self.kind is FaultKind.SWAP_CHANNELS and (
            self.other_channel is None or self.other_channel == self.channel
        ):
            raise ValueError("fault 'swap_channels' needs other_channel (a cable) unlike channel")
        if self.kind in _RATE_KINDS and self.rate is None:
            raise ValueError(f"fault {self.kind.value!r} needs a rate (0…1 per byte)")
        return self


def apply_board_fault(board: BoardModel, spec: FaultSpec, now: float) -> bytes:
    """Apply every kind but unplug/replug (the runner's) to ``board``; return output due."""
    kind = spec.kind
    out = board.advance(now)
    channel = spec.channel if spec.channel is not None else -1
    if kind is FaultKind.SENSOR_OPEN:
        board.set_sensor_mode(channel, SensorMode.OPEN)
    elif kind is FaultKind.SENSOR_SHORT:
        board.set_sensor_mode(channel, SensorMode.SHORT)
    elif kind is FaultKind.STALL:
        board.set_stall(channel)
    elif kind is FaultKind.SLIP:
        board.set_slip(channel, SlipFault(spec.loss_fraction, spec.drift_mm_s))
    elif kind in _RATE_KINDS:
        direction = spec.direction or LinkDirection.BOTH
        for d in _directions(direction):
            noise = board.link_noise(d)
            rate = spec.rate or 0.0
            if kind is FaultKind.DROP:
                board.set_link_noise(d, drop_rate=rate, corrupt_rate=noise.corrupt_rate)
            else:
                board.set_link_noise(d, drop_rate=noise.drop_rate, corrupt_rate=rate)
    elif kind is FaultKind.GARBAGE:
        out += board.inject_garbage(spec.count, spec.direction or LinkDirection.TO_HOST, now)
    elif kind is FaultKind.SILENT:
        board.silent = True
    elif kind is FaultKind.HANG:
        board.hang(spec.duration_s, now)
    elif kind is FaultKind.SWAP_CHANNELS:
        other = spec.other_channel if spec.other_channel is not None else -1
        routing = board.plant.motor_from_pin
        routing[channel], routing[other] = routing[other], routing[channel]
    elif kind is FaultKind.REVERSE_MOTOR:
        board.plant.reversed_wiring_mask ^= 1 << channel
    elif kind is FaultKind.ESTOP_BUTTON:
        board.plant.sensors.supply_open = True
    else:
        raise UsageError(f"fault {kind.value!r} is handled by the emulator runner, not the board")
    if kind in (FaultKind.SWAP_CHANNELS, FaultKind.REVERSE_MOTOR) and board.firmware is not None:
        # rewired now, not at the next output change (through the board's pins: on a robot
        # of several boards the plant drives every board's cables)
        board.pins.apply(board.firmware.applied)
    return out


def _directions(direction: LinkDirection) -> list[LinkDirection]:
    if direction is LinkDirection.BOTH:
        return [LinkDirection.TO_BOARD, LinkDirection.TO_HOST]
    return [direction]


def fault_from_kwargs(kind: str | FaultKind, **fields: Any) -> FaultSpec:
    """Build a :class:`FaultSpec`, turning pydantic's error into a UsageError."""
    try:
        return FaultSpec(kind=FaultKind(kind), **fields)
    except ValueError as exc:
        raise UsageError(f"bad fault request: {exc}") from None
