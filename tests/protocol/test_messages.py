from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from protocol_strategies import messages

from cablectl.errors import LocalProtocolError, RemoteProtocolError
from cablectl.protocol import (
    ADC_MAX,
    MESSAGE_CLASSES,
    Ack,
    BoardConfig,
    Clear,
    Direction,
    EStop,
    Fault,
    FaultCode,
    Hello,
    Identify,
    Message,
    MotorCommand,
    MsgType,
    Nack,
    NackCode,
    Ping,
    Pong,
    StateFlag,
    Telemetry,
    decode_payload,
    encode_payload,
    message_from_fields,
)
from cablectl.protocol.messages import ResetCause

SPEC_SIZES = {  # protocol.md §1.4 "size" columns
    MsgType.HELLO: 1,
    MsgType.MOTOR: 12,
    MsgType.CONFIG: 34,
    MsgType.ESTOP: 0,
    MsgType.CLEAR: 0,
    MsgType.PING: 4,
    MsgType.IDENTIFY: 14,
    MsgType.TELEMETRY: 32,
    MsgType.ACK: 2,
    MsgType.NACK: 3,
    MsgType.FAULT: 8,
    MsgType.PONG: 8,
}


def test_type_ids_sizes_and_directions_match_the_spec() -> None:
    assert {t.name: int(t) for t in MsgType} == {
        "HELLO": 0x01,
        "MOTOR": 0x02,
        "CONFIG": 0x03,
        "ESTOP": 0x04,
        "CLEAR": 0x05,
        "PING": 0x06,
        "IDENTIFY": 0x81,
        "TELEMETRY": 0x82,
        "ACK": 0x83,
        "NACK": 0x84,
        "FAULT": 0x85,
        "PONG": 0x86,
    }
    for kind, size in SPEC_SIZES.items():
        assert kind.payload_size == size
        assert MESSAGE_CLASSES[kind].TYPE is kind
        expected = Direction.HOST_TO_BOARD if kind < 0x40 else Direction.BOARD_TO_HOST
        assert kind.direction is expected


def test_enum_values() -> None:
    assert [int(c) for c in FaultCode] == [1, 2, 3, 4, 5, 6, 7]
    assert [c.name for c in NackCode] == [
        "UNKNOWN_TYPE",
        "BAD_VALUE",
        "NOT_ARMED",
        "ESTOP_LATCHED",
        "VERSION",
    ]
    assert (StateFlag.ESTOP, StateFlag.WATCHDOG, StateFlag.ARMED, StateFlag.RX_OVERFLOW) == (
        1,
        2,
        4,
        8,
    )


def test_messages_are_frozen_and_slotted() -> None:
    for cls in MESSAGE_CLASSES.values():
        assert dataclasses.is_dataclass(cls)
        assert "__slots__" in cls.__dict__
    msg = Ping(5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        msg.token = 6  # type: ignore[misc]


def test_board_config_defaults_are_the_spec_defaults() -> None:
    config = BoardConfig()
    assert config.sample_rate_hz == 200
    assert config.oversample == 4
    assert config.watchdog_ms == 100
    assert config.rail_low == 64
    assert config.rail_high == 16304
    assert config.soft_min == (0,) * 6
    assert config.soft_max == (16368,) * 6
    assert config.invert_mask == 0
    assert config.validation_error() is None
    assert Hello().protocol_version == 1


@pytest.mark.parametrize(
    ("changes", "fragment"),
    [
        ({"sample_rate_hz": 9}, "sample_rate_hz"),
        ({"sample_rate_hz": 501}, "sample_rate_hz"),
        ({"oversample": 0}, "oversample"),
        ({"oversample": 17}, "oversample"),
        ({"watchdog_ms": 19}, "watchdog_ms"),
        ({"watchdog_ms": 2001}, "watchdog_ms"),
        ({"soft_min": (0, 0, 500, 0, 0, 0), "soft_max": (ADC_MAX, ADC_MAX, 500, 1, 1, 1)}, "[2]"),
    ],
)
def test_board_config_application_ranges(changes: dict[str, Any], fragment: str) -> None:
    config = dataclasses.replace(BoardConfig(), **changes)  # encodable: no exception
    error = config.validation_error()
    assert error is not None
    assert fragment in error


def test_board_config_range_edges_are_accepted() -> None:
    for changes in (
        {"sample_rate_hz": 10, "oversample": 1, "watchdog_ms": 20},
        {"sample_rate_hz": 500, "oversample": 16, "watchdog_ms": 2000},
        {"soft_min": (0,) * 6, "soft_max": (33,) * 6},  # just wider than the hysteresis
    ):
        assert dataclasses.replace(BoardConfig(), **changes).validation_error() is None


def test_board_config_refuses_a_soft_window_not_wider_than_the_hysteresis() -> None:
    config = dataclasses.replace(BoardConfig(), soft_min=(100,) * 6, soft_max=(132,) * 6)
    error = config.validation_error()
    assert error is not None
    assert "hysteresis" in error


def test_motor_duty_beyond_1000_is_encodable_but_invalid() -> None:
    assert MotorCommand((1000, -1000, 0, 0, 0, 0)).validation_error() is None
    bad = MotorCommand((0, 0, 0, -1001, 0, 0))
    error = bad.validation_error()
    assert error is not None
    assert "duty[3]" in error
    assert MotorCommand.decode_payload(bad.encode_payload()) == bad


@pytest.mark.parametrize(
    "build",
    [
        lambda: Hello(256),
        lambda: Hello(-1),
        lambda: MotorCommand((0, 0, 0, 0, 0, 32768)),
        lambda: MotorCommand((0, 0, 0, 0, 0, -32769)),
        lambda: MotorCommand(()),
        lambda: MotorCommand((0,) * 17),  # more channels than a mask holds
        lambda: MotorCommand(5),  # type: ignore[arg-type]
        lambda: MotorCommand("abcdef"),  # type: ignore[arg-type]
        lambda: MotorCommand((0.5, 0, 0, 0, 0, 0)),  # type: ignore[arg-type]
        lambda: Ping(1 << 32),
        lambda: Ping(1.0),  # type: ignore[arg-type]
        lambda: BoardConfig(sample_rate_hz=65536),
        lambda: BoardConfig(soft_max=(1, 2, 3)),  # 3 values beside soft_min's 6
        lambda: Telemetry(0, (0,) * 9, (0,) * 8, 0, 0, 0, 0),
        lambda: Telemetry(0, (0,) * 8, (0,) * 8, 0, 256, 0, 0),  # 8 channels: u8 masks
        lambda: Telemetry(0, (0,) * 6, (0,) * 6, 256, 0, 0, 0),
        lambda: Fault(1, 0, 0, -1),
    ],
)
def test_unencodable_values_raise_local_protocol_error(build: object) -> None:
    with pytest.raises(LocalProtocolError):
        build()  # type: ignore[operator]


def test_lists_and_numpy_integers_are_normalised() -> None:
    msg = MotorCommand([np.int16(5), 6, np.int64(-7), 0, 0, 0])  # type: ignore[arg-type]
    assert msg.duty == (5, 6, -7, 0, 0, 0)
    assert all(type(v) is int for v in msg.duty)
    assert hash(msg) == hash(MotorCommand((5, 6, -7, 0, 0, 0)))


def test_known_codes_become_enum_members_unknown_stay_int() -> None:
    assert Fault(4, 255, 0, 0).code is FaultCode.ESTOP
    assert type(Fault(99, 255, 0, 0).code) is int
    nack = Nack(1, 2, 2)
    assert nack.acked_type is MsgType.MOTOR
    assert nack.code is NackCode.BAD_VALUE
    assert Nack(1, 0x55, 77) == Nack(1, 0x55, 77)
    telemetry = Telemetry(0, (0,) * 6, (0,) * 6, 5, 0, 0, 0)
    assert telemetry.state_flags == StateFlag.ESTOP | StateFlag.ARMED
    assert StateFlag.ARMED in StateFlag(telemetry.state_flags)
    assert Telemetry(0, (0,) * 6, (0,) * 6, 0xF0, 0, 0, 0).state_flags == 0xF0
    ident = Identify(1, 0, 6, ADC_MAX, 200, 4, 100, 9)
    assert ident.reset_cause == ResetCause.POWER_ON | ResetCause.WATCHDOG


def test_payload_by_hand() -> None:
    # FAULT: u8 code, u8 channel, u16 detail, u32 board_time_us, little-endian.
    fault = Fault(FaultCode.SENSOR_RAIL, 3, 0x1234, 0x89ABCDEF)
    assert encode_payload(fault) == bytes([2, 3, 0x34, 0x12, 0xEF, 0xCD, 0xAB, 0x89])
    # CONFIG defaults: 200, 4, 100, 64, 16304, 0 ×6, 16368 ×6, 0.
    expected = (
        bytes([200, 0, 4, 100, 0, 64, 0])
        + (16304).to_bytes(2, "little")
        + bytes(12)
        + (16368).to_bytes(2, "little") * 6
        + b"\x00"
    )
    assert encode_payload(BoardConfig()) == expected
    assert encode_payload(EStop()) == b""
    assert encode_payload(MotorCommand((-1, 1, 0, 0, 0, -32768))) == bytes(
        [0xFF, 0xFF, 1, 0, 0, 0, 0, 0, 0, 0, 0x00, 0x80]
    )


@settings(deadline=None)
@given(messages())
def test_every_message_round_trips_through_its_payload(message: object) -> None:
    payload = encode_payload(message)  # type: ignore[arg-type]
    assert len(payload) == message.TYPE.payload_size  # type: ignore[attr-defined]
    decoded = decode_payload(message.TYPE, payload)  # type: ignore[attr-defined]
    assert decoded == message
    assert type(decoded) is type(message)
    rebuilt = message_from_fields(message.TYPE.name, decoded.as_fields())
    assert rebuilt == message


def test_round_trip_of_each_type_explicitly() -> None:
    samples: list[Message] = [
        Hello(1),
        MotorCommand((1, -2, 3, -4, 5, -6)),
        BoardConfig(),
        EStop(),
        Clear(),
        Ping(0xDEADBEEF),
        Identify(1, 0xCAFEF00D, 6, ADC_MAX, 200, 4, 100, 1),
        Telemetry(7, (1, 2, 3, 4, 5, 6), (-1, -2, -3, 4, 5, 6), 4, 1, 2, 9),
        Ack(3, 3),
        Nack(4, 2, 2),
        Fault(1, 255, 101, 1234),
        Pong(0xDEADBEEF, 99),
    ]
    assert {type(m) for m in samples} == set(MESSAGE_CLASSES.values())
    for message in samples:
        assert decode_payload(message.TYPE, encode_payload(message)) == message


def test_decode_payload_rejects_unknown_type_and_bad_size() -> None:
    with pytest.raises(RemoteProtocolError):
        decode_payload(0x07, b"")
    with pytest.raises(RemoteProtocolError):
        decode_payload(MsgType.PING, b"\x00\x00")


def test_message_from_fields() -> None:
    assert message_from_fields("motor", {"duty": [1, 2, 3, 4, 5, 6]}) == MotorCommand(
        (1, 2, 3, 4, 5, 6)
    )
    assert message_from_fields(0x03, {"oversample": 8}) == BoardConfig(oversample=8)
    assert message_from_fields("ESTOP", {}) == EStop()
    with pytest.raises(LocalProtocolError, match="no field"):
        message_from_fields("PING", {"tokn": 1})
    with pytest.raises(LocalProtocolError):
        message_from_fields("PING", {})
    with pytest.raises(LocalProtocolError, match="unknown message type"):
        message_from_fields("BOGUS", {})
    assert Pong(1, 2).as_fields() == {"token": 1, "board_time_us": 2}
