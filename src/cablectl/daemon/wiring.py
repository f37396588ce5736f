"""Cables ↔ (board, channel): the actuator map's wiring, pure (no I/O, no clock).

The loops work in the robot's cable order (axis *i* is cable *i* of the robot description);
the wire protocol works per board in its channels (protocol.md §1.4, R-CHANNELS).
:class:`Wiring` converts between the two:

* :meth:`Wiring.board_config` cuts the cable-order CONFIG (soft limits, invert bits) down to
  one board's channels; :func:`pad_config` fills it up to the board's
  ``IDENTIFY.channel_count`` (an unused channel gets the widest soft window and no invert
  bit);
* :meth:`Wiring.board_duty` sends each cable's duty to its board and channel, zero on every
  channel no cable uses;
* :meth:`Wiring.merge` puts the boards' samples back into one cable-order sample: readings,
  applied duties, the rail and soft-limit bits of the used channels only (an unused channel
  is not monitored: a Mega's free inputs float or read 0).

The cable-order CONFIG is a :class:`CableConfig`, not a wire message: a board has at most
:data:`~cablectl.protocol.MAX_CHANNELS` channels (its masks are u16, protocol.md §1), the
robot as many cables as its boards have channels together. The merged sample is a
:class:`~cablectl.protocol.Telemetry` of all the cables, built without the wire's checks;
its masks are Python integers of one bit per cable.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from cablectl.errors import ConfigError
from cablectl.protocol import ADC_MAX, MAX_CHANNELS, BoardConfig, StateFlag, Telemetry
from cablectl.robot.description import RobotDescription

__all__ = ["CableConfig", "Wiring", "pad_config", "pad_duty"]


@dataclass(frozen=True, slots=True)
class CableConfig:
    """The boards' CONFIG in cable order (one soft window and invert bit per cable): what
    :meth:`Wiring.board_config` cuts into each board's :class:`BoardConfig`."""

    sample_rate_hz: int
    oversample: int
    watchdog_ms: int
    rail_low: int
    rail_high: int
    soft_min: tuple[int, ...]
    """Per cable, raw units."""
    soft_max: tuple[int, ...]
    """Per cable, raw units."""
    invert_mask: int
    """Bit ``i``: cable ``i``'s direction is inverted on its board."""

    def channels(self) -> int:
        """How many cables it configures."""
        return len(self.soft_min)

    def as_board_config(self) -> BoardConfig:
        """The CONFIG of one board whose channel ``i`` drives cable ``i`` (at most
        :data:`~cablectl.protocol.MAX_CHANNELS` cables)."""
        if self.channels() > MAX_CHANNELS:
            raise ConfigError(
                f"{self.channels()} cables on one board: a board has at most {MAX_CHANNELS} "
                "channels (R-CHANNELS)"
            )
        return BoardConfig(
            sample_rate_hz=self.sample_rate_hz,
            oversample=self.oversample,
            watchdog_ms=self.watchdog_ms,
            rail_low=self.rail_low,
            rail_high=self.rail_high,
            soft_min=self.soft_min,
            soft_max=self.soft_max,
            invert_mask=self.invert_mask,
        )


def pad_config(config: BoardConfig, channels: int) -> BoardConfig:
    """``config`` for a board of ``channels`` (≥ its own): the extra channels left alone."""
    have = config.channels()
    if channels == have:
        return config
    if channels < have:
        raise ConfigError(f"a CONFIG of {have} channels cannot be cut to {channels}")
    extra = channels - have
    return replace(
        config,
        soft_min=(*config.soft_min, *(0,) * extra),
        soft_max=(*config.soft_max, *(ADC_MAX,) * extra),
    )


def pad_duty(duty: Sequence[int], channels: int) -> tuple[int, ...]:
    """``duty`` with zeros appended up to ``channels`` values."""
    return (*duty, *(0,) * (channels - len(duty)))


@dataclass(frozen=True, slots=True)
class Wiring:
    """Where each cable's actuator is wired, and which cables each board drives."""

    where: tuple[tuple[int, int], ...]
    """Per cable (robot order): ``(board, channel)``."""
    channels_used: tuple[int, ...]
    """Per board: its highest used channel + 1 (what its CONFIG and MOTOR need at least)."""
    _on: tuple[tuple[tuple[int, int], ...], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # per board, its (cable, channel) pairs: looked up every cycle on the loops' path
        on = tuple(
            tuple((i, ch) for i, (b, ch) in enumerate(self.where) if b == board)
            for board in range(len(self.channels_used))
        )
        object.__setattr__(self, "_on", on)

    @classmethod
    def of(cls, robot: RobotDescription) -> Wiring:
        """The wiring of a robot description's actuator maps."""
        where = tuple((c.actuator.board, c.actuator.channel) for c in robot.cables)
        used = tuple(robot.channels_used(b) for b in range(robot.board_count))
        if any(n > MAX_CHANNELS for n in used):
            raise ConfigError(f"a board has at most {MAX_CHANNELS} channels (R-CHANNELS)")
        return cls(where, used)

    @property
    def boards(self) -> int:
        """Number of boards."""
        return len(self.channels_used)

    @property
    def cables(self) -> int:
        """Number of cables (axes of the loops)."""
        return len(self.where)

    def cables_on(self, board: int) -> tuple[tuple[int, int], ...]:
        """``(cable, channel)`` of every cable on ``board``, in cable order."""
        return self._on[board]

    def cable_at(self, board: int, channel: int) -> int | None:
        """The cable on ``board``'s ``channel``, or None if no cable uses it."""
        for i, w in enumerate(self.where):
            if w == (board, channel):
                return i
        return None

    def board_config(self, config: CableConfig | BoardConfig, board: int) -> BoardConfig:
        """The cable-order ``config`` (one value per cable) for ``board``'s used channels."""
        if config.channels() != self.cables:
            raise ConfigError(
                f"a CONFIG of {config.channels()} channels for a robot of {self.cables} cables"
            )
        n = self.channels_used[board]
        soft_min = [0] * n
        soft_max = [ADC_MAX] * n
        invert = 0
        for cable, ch in self.cables_on(board):
            soft_min[ch] = config.soft_min[cable]
            soft_max[ch] = config.soft_max[cable]
            if config.invert_mask >> cable & 1:
                invert |= 1 << ch
        if isinstance(config, BoardConfig):
            return replace(
                config, soft_min=tuple(soft_min), soft_max=tuple(soft_max), invert_mask=invert
            )
        return BoardConfig(
            sample_rate_hz=config.sample_rate_hz,
            oversample=config.oversample,
            watchdog_ms=config.watchdog_ms,
            rail_low=config.rail_low,
            rail_high=config.rail_high,
            soft_min=tuple(soft_min),
            soft_max=tuple(soft_max),
            invert_mask=invert,
        )

    def board_duty(self, duty: Sequence[int], board: int, channels: int) -> tuple[int, ...]:
        """The duties (cable order) of ``board``'s cables on its ``channels`` channels."""
        out = [0] * channels
        for cable, ch in self.cables_on(board):
            out[ch] = duty[cable]
        return tuple(out)

    def merge(self, samples: Sequence[Telemetry], board_time_us: int) -> Telemetry:
        """One cable-order sample from each board's newest (board order), stamped
        ``board_time_us`` (the primary's, unwrapped: the loops' time base).

        State flags: ``ARMED`` if every board is armed, any other flag if any board has it.
        """
        n = self.cables
        raw = [0] * n
        duty = [0] * n
        rail = 0
        limit = 0
        for cable, (b, ch) in enumerate(self.where):
            t = samples[b]
            raw[cable] = t.raw[ch]
            duty[cable] = t.duty[ch]
            rail |= (t.rail_mask >> ch & 1) << cable
            limit |= (t.limit_mask >> ch & 1) << cable
        flags = 0
        armed = True
        for t in samples:
            flags |= int(t.state_flags)
            armed = armed and bool(t.state_flags & StateFlag.ARMED)
        if not armed:
            flags &= ~int(StateFlag.ARMED)
        # built without the field checks (the values come from decoded frames): the loops'
        # path, once per cycle
        merged = object.__new__(Telemetry)
        for name, value in (
            ("board_time_us", board_time_us & 0xFFFF_FFFF),
            ("raw", tuple(raw)),
            ("duty", tuple(duty)),
            ("state_flags", StateFlag(flags)),
            ("rail_mask", rail),
            ("limit_mask", limit),
            ("last_motor_seq", samples[0].last_motor_seq),
        ):
            object.__setattr__(merged, name, value)
        return merged
