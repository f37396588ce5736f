"""Message types of the wire protocol and their payload layouts (protocol.md §1.4).

Every message is a frozen, slotted dataclass whose fields are named exactly as in
protocol.md. Construction checks *encodability* only: every field must fit its
wire width (u8/u16/u32/i16) and every "×C" field must hold one value per channel (the
same count C in every such field of a message, 1 to :data:`MAX_CHANNELS`; ``LAYOUT`` shows
the six-channel layout of the Uno), else :class:`~cablectl.errors.LocalProtocolError`. The
channel count is the board's ``IDENTIFY.channel_count``: the per-channel fields hold C values
and the channel bit masks are u8 up to 8 channels, u16 from 9 (protocol.md §1.4); with six
channels every frame is the protocol's original one. *Application* ranges
(``|duty| <= 1000``, the CONFIG ranges) are the receiver's business: the board
answers them with NACK ``BAD_VALUE``, and :meth:`MotorCommand.validation_error`
and :meth:`BoardConfig.validation_error` implement that check for the emulator
and the host. Keeping the two apart lets tests and fault injection send
out-of-range values on purpose.

Integer fields accept anything with ``__index__`` (e.g. numpy integers) and are
stored as plain ``int``; fields with a known enumeration are stored as its
member when the value is known (``Fault.code`` as :class:`FaultCode`,
``Telemetry.state_flags`` as :class:`StateFlag`, ...), which compares equal to the
integer, and as a plain ``int`` otherwise (a newer peer may send new codes).
"""

from __future__ import annotations

import enum
import operator
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Self, TypeAlias

from cablectl.errors import LocalProtocolError, RemoteProtocolError

__all__ = [
    "ADC_MAX",
    "CHANNELS",
    "DUTY_MAX",
    "MAX_CHANNELS",
    "MESSAGE_CLASSES",
    "PROTOCOL_VERSION",
    "Ack",
    "BoardConfig",
    "Clear",
    "Direction",
    "EStop",
    "Fault",
    "FaultCode",
    "Hello",
    "Identify",
    "Message",
    "MotorCommand",
    "MsgType",
    "Nack",
    "NackCode",
    "Ping",
    "Pong",
    "ResetCause",
    "StateFlag",
    "Telemetry",
    "decode_payload",
    "encode_payload",
    "message_from_fields",
]

PROTOCOL_VERSION = 1
CHANNELS = 6
"""The Uno's channel count: the default of every per-channel field."""
MAX_CHANNELS = 16
"""The most channels a board may report (a channel mask is at most u16)."""
ADC_MAX = 16368  # 1023 × 16: raw units are 1/16 of an ADC count
DUTY_MAX = 1000  # ‰ of full scale

FieldValue: TypeAlias = int | list[int]


class Direction(enum.StrEnum):
    """Which way a frame travels; the value is the name used in JSON and on the CLI."""

    HOST_TO_BOARD = "host_to_board"
    BOARD_TO_HOST = "board_to_host"


class MsgType(enum.IntEnum):
    """The TYPE byte of a frame: 0x01-0x3F host → board, 0x81-0xBF board → host."""

    HELLO = 0x01
    MOTOR = 0x02
    CONFIG = 0x03
    ESTOP = 0x04
    CLEAR = 0x05
    PING = 0x06
    IDENTIFY = 0x81
    TELEMETRY = 0x82
    ACK = 0x83
    NACK = 0x84
    FAULT = 0x85
    PONG = 0x86

    @property
    def direction(self) -> Direction:
        """The direction this type travels in."""
        return Direction.BOARD_TO_HOST if self & 0x80 else Direction.HOST_TO_BOARD

    @property
    def payload_size(self) -> int:
        """The fixed payload size N of this type, in bytes (frame LEN = N + 6)."""
        return MESSAGE_CLASSES[self].PAYLOAD_SIZE


class FaultCode(enum.IntEnum):
    """FAULT ``code`` values."""

    WATCHDOG = 1
    SENSOR_RAIL = 2
    SOFT_LIMIT = 3
    ESTOP = 4
    HW_RESET = 5
    RX_OVERFLOW = 6
    ESTOP_BUTTON = 7
    """The hardware e-stop button was pressed (protocol.md §1.5 rule 6): the latch is set."""


class NackCode(enum.IntEnum):
    """NACK ``code`` values."""

    UNKNOWN_TYPE = 1
    BAD_VALUE = 2
    NOT_ARMED = 3
    ESTOP_LATCHED = 4
    VERSION = 5


class StateFlag(enum.IntFlag):
    """TELEMETRY ``state_flags`` bits."""

    ESTOP = 1
    WATCHDOG = 2
    ARMED = 4
    RX_OVERFLOW = 8
    ESTOP_BUTTON = 16
    """The hardware e-stop button is pressed now (its latest sample says so)."""


class ResetCause(enum.IntFlag):
    """IDENTIFY ``reset_cause`` bits (the AVR's MCUSR at boot)."""

    POWER_ON = 1
    EXTERNAL = 2
    BROWN_OUT = 4
    WATCHDOG = 8


# struct code -> (min, max) of the wire width
_RANGES: dict[str, tuple[int, int]] = {
    "B": (0, 0xFF),
    "H": (0, 0xFFFF),
    "I": (0, 0xFFFF_FFFF),
    "h": (-0x8000, 0x7FFF),
}
_WIDTH_NAMES = {"B": "u8", "H": "u16", "I": "u32", "h": "i16"}


def _enum_or_int(enum_type: type[enum.IntEnum] | type[enum.IntFlag], value: int) -> int:
    if issubclass(enum_type, enum.IntFlag):
        return enum_type(value)  # IntFlag keeps unknown bits
    try:
        return enum_type(value)
    except ValueError:
        return value


def _check_int(owner: str, name: str, code: str, value: object) -> int:
    try:
        number = operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise LocalProtocolError(
            f"{owner}.{name} must be an integer, not {type(value).__name__}"
        ) from None
    low, high = _RANGES[code]
    if not low <= number <= high:
        raise LocalProtocolError(
            f"{owner}.{name} = {number} does not fit {_WIDTH_NAMES[code]} ({low}…{high})"
        )
    return number


def _layout_for(
    layout: tuple[tuple[str, str, int], ...], channels: int
) -> tuple[tuple[str, str, int], ...]:
    """``layout`` (written for :data:`CHANNELS`) for a board of ``channels`` channels."""
    wide = channels > 8
    return tuple(
        (
            name,
            "H" if wide and name.endswith("_mask") else code,
            channels if count == CHANNELS else count,
        )
        for name, code, count in layout
    )


class _Message:
    """Shared machinery of every message dataclass (layout, checks, payload codec)."""

    __slots__ = ()

    TYPE: ClassVar[MsgType]
    # (field name, struct code, count): count is 1 or CHANNELS (one value per channel)
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = ()
    ENUMS: ClassVar[Mapping[str, type[enum.IntEnum] | type[enum.IntFlag]]] = {}
    PAYLOAD_SIZE: ClassVar[int] = 0
    """Payload bytes with :data:`CHANNELS` channels (:meth:`payload_size` for others)."""
    PER_CHANNEL: ClassVar[bool] = False
    """Whether the layout has per-channel fields (its size depends on the channel count)."""
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<")
    _LAYOUTS: ClassVar[dict[int, tuple[tuple[tuple[str, str, int], ...], struct.Struct]]] = {}
    _ARRAYS: ClassVar[frozenset[str]] = frozenset()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        codes = "".join(code * count for _, code, count in cls.LAYOUT)
        cls._STRUCT = struct.Struct("<" + codes)
        cls.PAYLOAD_SIZE = cls._STRUCT.size
        cls._ARRAYS = frozenset(name for name, _, count in cls.LAYOUT if count == CHANNELS)
        cls.PER_CHANNEL = bool(cls._ARRAYS)
        cls._LAYOUTS = {}

    @classmethod
    def _layout(cls, channels: int) -> tuple[tuple[tuple[str, str, int], ...], struct.Struct]:
        """The layout and struct for ``channels`` channels (cached per class)."""
        entry = cls._LAYOUTS.get(channels)
        if entry is None:
            if not 1 <= channels <= MAX_CHANNELS:
                raise LocalProtocolError(f"channel count {channels} is outside 1…{MAX_CHANNELS}")
            layout = _layout_for(cls.LAYOUT, channels) if cls.PER_CHANNEL else cls.LAYOUT
            codes = "".join(code * count for _, code, count in layout)
            entry = cls._LAYOUTS[channels] = (layout, struct.Struct("<" + codes))
        return entry

    @classmethod
    def payload_size(cls, channels: int = CHANNELS) -> int:
        """Payload bytes of this message type on a board of ``channels`` channels."""
        return cls._layout(channels)[1].size

    def channels(self) -> int:
        """How many channels the per-channel fields hold (:data:`CHANNELS` if none)."""
        for name, _, count in self.LAYOUT:
            if count == CHANNELS:
                return len(getattr(self, name))
        return CHANNELS

    def __post_init__(self) -> None:
        owner = type(self).__name__
        channels: int | None = None
        for name, _, count in self.LAYOUT:
            if count != CHANNELS:
                continue
            value = getattr(self, name)
            if isinstance(value, str | bytes | bytearray) or not isinstance(value, Sequence):
                raise LocalProtocolError(
                    f"{owner}.{name} must be a sequence of integers (one per channel), not "
                    f"{type(value).__name__}"
                )
            if channels is None:
                channels = len(value)
                if not 1 <= channels <= MAX_CHANNELS:
                    raise LocalProtocolError(
                        f"{owner}.{name} must hold 1…{MAX_CHANNELS} values (one per channel), "
                        f"not {channels}"
                    )
            elif len(value) != channels:
                raise LocalProtocolError(
                    f"{owner}.{name} must hold {channels} values (one per channel, as the "
                    f"message's other per-channel fields), not {len(value)}"
                )
        layout = self._layout(channels or CHANNELS)[0]
        arrays = self._ARRAYS
        for name, code, _ in layout:
            value = getattr(self, name)
            enum_type = self.ENUMS.get(name)
            if name not in arrays:
                number = _check_int(owner, name, code, value)
                if enum_type is not None:
                    number = _enum_or_int(enum_type, number)
                object.__setattr__(self, name, number)
                continue
            checked = tuple(_check_int(owner, f"{name}[{i}]", code, v) for i, v in enumerate(value))
            object.__setattr__(self, name, checked)

    def encode_payload(self) -> bytes:
        """Return this message's payload bytes (the frame minus LEN/SEQ/TYPE and CRC/SYNC)."""
        layout, packer = (
            self._layout(self.channels())
            if self.PER_CHANNEL
            else (
                self.LAYOUT,
                self._STRUCT,
            )
        )
        flat: list[int] = []
        arrays = self._ARRAYS
        for name, _, _ in layout:
            value = getattr(self, name)
            if name not in arrays:
                flat.append(value)
            else:
                flat.extend(value)
        return packer.pack(*flat)

    @classmethod
    def decode_payload(cls, payload: bytes, channels: int = CHANNELS) -> Self:
        """Build the message from exactly :meth:`payload_size` payload bytes."""
        layout, unpacker = cls._layout(channels) if cls.PER_CHANNEL else (cls.LAYOUT, cls._STRUCT)
        if len(payload) != unpacker.size:
            raise RemoteProtocolError(
                f"{cls.TYPE.name} payload must be {unpacker.size} bytes, got {len(payload)}"
            )
        flat = unpacker.unpack(payload)
        # The struct codes guarantee the widths, so skip __post_init__'s checks (decoder hot path).
        message = object.__new__(cls)
        at = 0
        arrays = cls._ARRAYS
        for name, _, count in layout:
            if name not in arrays:
                value = flat[at]
                enum_type = cls.ENUMS.get(name)
                if enum_type is not None:
                    value = _enum_or_int(enum_type, value)
            else:
                value = flat[at : at + count]
            object.__setattr__(message, name, value)
            at += count
        return message

    def as_fields(self) -> dict[str, FieldValue]:
        """Return the fields as JSON-ready plain ints (×C fields as lists), in wire order."""
        out: dict[str, FieldValue] = {}
        for name, _, count in self.LAYOUT:
            value = getattr(self, name)
            out[name] = int(value) if count == 1 else [int(v) for v in value]
        return out

    @classmethod
    def from_fields(cls, values: Mapping[str, object]) -> Self:
        """Build the message from a field mapping (e.g. parsed JSON); missing fields default."""
        known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(values) - known)
        if unknown:
            raise LocalProtocolError(
                f"{cls.__name__} has no field(s) {', '.join(unknown)}; fields: "
                f"{', '.join(name for name, _, _ in cls.LAYOUT) or '(none)'}"
            )
        try:
            return cls(**values)
        except TypeError as exc:  # a required field is missing
            raise LocalProtocolError(f"{cls.__name__}: {exc}") from None


def _six(value: int) -> tuple[int, ...]:
    return (value,) * CHANNELS


# ---------------------------------------------------------------- host → board


@dataclass(frozen=True, slots=True)
class Hello(_Message):
    """HELLO: the host opens a session and states its protocol version."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = (("protocol_version", "B", 1),)

    protocol_version: int = PROTOCOL_VERSION


@dataclass(frozen=True, slots=True)
class MotorCommand(_Message):
    """MOTOR: signed duty of all six channels, ‰ of full scale (application range ±1000)."""

    TYPE: ClassVar[MsgType] = MsgType.MOTOR
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = (("duty", "h", CHANNELS),)

    duty: tuple[int, ...] = _six(0)

    def validation_error(self) -> str | None:
        """Return why the board must NACK this with ``BAD_VALUE``, or None if acceptable."""
        for channel, duty in enumerate(self.duty):
            if abs(duty) > DUTY_MAX:
                return f"duty[{channel}] = {duty} is outside -{DUTY_MAX}…+{DUTY_MAX}"
        return None


# CONFIG application ranges (protocol.md §1.4): this table is the complete list of checks.
SAMPLE_RATE_RANGE_HZ = (10, 500)
OVERSAMPLE_RANGE = (1, 16)
WATCHDOG_RANGE_MS = (20, 2000)
SOFT_LIMIT_HYSTERESIS_RAW = 32  # protocol.md §1.5 rule 4; a soft window must be wider


@dataclass(frozen=True, slots=True)
class BoardConfig(_Message):
    """CONFIG: sampling, watchdog, rail and soft-limit settings; ``BoardConfig()`` = defaults."""

    TYPE: ClassVar[MsgType] = MsgType.CONFIG
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = (
        ("sample_rate_hz", "H", 1),
        ("oversample", "B", 1),
        ("watchdog_ms", "H", 1),
        ("rail_low", "H", 1),
        ("rail_high", "H", 1),
        ("soft_min", "H", CHANNELS),
        ("soft_max", "H", CHANNELS),
        ("invert_mask", "B", 1),
    )

    sample_rate_hz: int = 200
    oversample: int = 4
    watchdog_ms: int = 100
    rail_low: int = 64
    rail_high: int = 16304
    soft_min: tuple[int, ...] = _six(0)
    soft_max: tuple[int, ...] = _six(ADC_MAX)
    invert_mask: int = 0

    def validation_error(self) -> str | None:
        """Return why the board must refuse this CONFIG (NACK ``BAD_VALUE``), or None."""
        checks = (
            ("sample_rate_hz", self.sample_rate_hz, SAMPLE_RATE_RANGE_HZ),
            ("oversample", self.oversample, OVERSAMPLE_RANGE),
            ("watchdog_ms", self.watchdog_ms, WATCHDOG_RANGE_MS),
        )
        for name, value, (low, high) in checks:
            if not low <= value <= high:
                return f"{name} = {value} is outside {low}…{high}"
        for channel, (low, high) in enumerate(zip(self.soft_min, self.soft_max, strict=True)):
            if not low < high:
                return f"soft_min[{channel}] = {low} is not below soft_max[{channel}] = {high}"
            if high - low <= SOFT_LIMIT_HYSTERESIS_RAW:
                return (
                    f"soft window of channel {channel} ({low}…{high}) is not wider than the "
                    f"{SOFT_LIMIT_HYSTERESIS_RAW}-unit hysteresis"
                )
        return None


@dataclass(frozen=True, slots=True)
class EStop(_Message):
    """ESTOP: zero every output now and latch the emergency stop."""

    TYPE: ClassVar[MsgType] = MsgType.ESTOP


@dataclass(frozen=True, slots=True)
class Clear(_Message):
    """CLEAR: release the emergency-stop latch and latched channel faults."""

    TYPE: ClassVar[MsgType] = MsgType.CLEAR


@dataclass(frozen=True, slots=True)
class Ping(_Message):
    """PING: the board answers PONG with the same token and its clock."""

    TYPE: ClassVar[MsgType] = MsgType.PING
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = (("token", "I", 1),)

    token: int


# ---------------------------------------------------------------- board → host


@dataclass(frozen=True, slots=True)
class Identify(_Message):
    """IDENTIFY: the board's version, build and current settings (on boot and per HELLO)."""

    TYPE: ClassVar[MsgType] = MsgType.IDENTIFY
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = (
        ("protocol_version", "B", 1),
        ("build_id", "I", 1),
        ("channel_count", "B", 1),
        ("adc_max", "H", 1),
        ("sample_rate_hz", "H", 1),
        ("oversample", "B", 1),
        ("watchdog_ms", "H", 1),
        ("reset_cause", "B", 1),
    )
    ENUMS: ClassVar[Mapping[str, type[enum.IntEnum] | type[enum.IntFlag]]] = {
        "reset_cause": ResetCause
    }

    protocol_version: int
    build_id: int
    channel_count: int
    adc_max: int
    sample_rate_hz: int
    oversample: int
    watchdog_ms: int
    reset_cause: int


@dataclass(frozen=True, slots=True)
class Telemetry(_Message):
    """TELEMETRY: one sample of the six sensors, the applied duties and the board state."""

    TYPE: ClassVar[MsgType] = MsgType.TELEMETRY
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = (
        ("board_time_us", "I", 1),
        ("raw", "H", CHANNELS),
        ("duty", "h", CHANNELS),
        ("state_flags", "B", 1),
        ("rail_mask", "B", 1),
        ("limit_mask", "B", 1),
        ("last_motor_seq", "B", 1),
    )
    ENUMS: ClassVar[Mapping[str, type[enum.IntEnum] | type[enum.IntFlag]]] = {
        "state_flags": StateFlag
    }

    board_time_us: int
    raw: tuple[int, ...]
    duty: tuple[int, ...]
    state_flags: int
    rail_mask: int
    limit_mask: int
    last_motor_seq: int


@dataclass(frozen=True, slots=True)
class Ack(_Message):
    """ACK of the host frame with SEQ ``acked_seq`` and TYPE ``acked_type``."""

    TYPE: ClassVar[MsgType] = MsgType.ACK
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = (
        ("acked_seq", "B", 1),
        ("acked_type", "B", 1),
    )
    ENUMS: ClassVar[Mapping[str, type[enum.IntEnum] | type[enum.IntFlag]]] = {"acked_type": MsgType}

    acked_seq: int
    acked_type: int


@dataclass(frozen=True, slots=True)
class Nack(_Message):
    """NACK: the host frame ``acked_seq``/``acked_type`` was refused for reason ``code``."""

    TYPE: ClassVar[MsgType] = MsgType.NACK
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = (
        ("acked_seq", "B", 1),
        ("acked_type", "B", 1),
        ("code", "B", 1),
    )
    ENUMS: ClassVar[Mapping[str, type[enum.IntEnum] | type[enum.IntFlag]]] = {
        "acked_type": MsgType,
        "code": NackCode,
    }

    acked_seq: int
    acked_type: int
    code: int


@dataclass(frozen=True, slots=True)
class Fault(_Message):
    """FAULT: something went wrong on the board (``channel`` 0-5, or 255 for the board)."""

    TYPE: ClassVar[MsgType] = MsgType.FAULT
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = (
        ("code", "B", 1),
        ("channel", "B", 1),
        ("detail", "H", 1),
        ("board_time_us", "I", 1),
    )
    ENUMS: ClassVar[Mapping[str, type[enum.IntEnum] | type[enum.IntFlag]]] = {"code": FaultCode}

    BOARD_CHANNEL: ClassVar[int] = 255

    code: int
    channel: int
    detail: int
    board_time_us: int


@dataclass(frozen=True, slots=True)
class Pong(_Message):
    """PONG: answer to PING with its token and the board clock."""

    TYPE: ClassVar[MsgType] = MsgType.PONG
    LAYOUT: ClassVar[tuple[tuple[str, str, int], ...]] = (
        ("token", "I", 1),
        ("board_time_us", "I", 1),
    )

    token: int
    board_time_us: int


Message: TypeAlias = (
    Hello
    | MotorCommand
    | BoardConfig
    | EStop
    | Clear
    | Ping
    | Identify
    | Telemetry
    | Ack
    | Nack
    | Fault
    | Pong
)

MESSAGE_CLASSES: Mapping[MsgType, type[Message]] = {
    cls.TYPE: cls
    for cls in (
        Hello,
        MotorCommand,
        BoardConfig,
        EStop,
        Clear,
        Ping,
        Identify,
        Telemetry,
        Ack,
        Nack,
        Fault,
        Pong,
    )
}


def encode_payload(message: Message) -> bytes:
    """Return the payload bytes of ``message``."""
    return message.encode_payload()


def decode_payload(msg_type: int, payload: bytes, channels: int = CHANNELS) -> Message:
    """Decode a payload of TYPE ``msg_type``; raise RemoteProtocolError if unknown or mis-sized."""
    try:
        cls = MESSAGE_CLASSES[MsgType(msg_type)]
    except ValueError:
        raise RemoteProtocolError(f"unknown message type 0x{msg_type:02X}") from None
    return cls.decode_payload(payload, channels)


def message_from_fields(msg_type: int | str, values: Mapping[str, object]) -> Message:
    """Build a message from its TYPE (id or spec name such as ``"MOTOR"``) and field mapping."""
    try:
        kind = MsgType[msg_type.upper()] if isinstance(msg_type, str) else MsgType(msg_type)
    except (KeyError, ValueError):
        names = ", ".join(t.name for t in MsgType)
        raise LocalProtocolError(f"unknown message type {msg_type!r}; known: {names}") from None
    return MESSAGE_CLASSES[kind].from_fields(values)
