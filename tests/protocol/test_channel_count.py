"""Frames of boards with other channel counts than the Uno's six (protocol.md §1.4)."""

from __future__ import annotations

import pytest

from cablectl.errors import RemoteProtocolError
from cablectl.protocol import (
    CHANNELS,
    MAX_CHANNELS,
    BoardConfig,
    Direction,
    FrameDecoder,
    FrameEncoder,
    MotorCommand,
    Telemetry,
)
from cablectl.protocol.framing import max_frame_len


def _telemetry(channels: int, mask: int) -> Telemetry:
    return Telemetry(
        123456,
        tuple(100 + i for i in range(channels)),
        tuple(-i for i in range(channels)),
        0,
        mask,
        mask >> 1,
        7,
    )


def test_six_channels_are_the_original_layout() -> None:
    for cls in (MotorCommand, BoardConfig, Telemetry):
        assert cls.payload_size(CHANNELS) == cls.PAYLOAD_SIZE
    assert len(_telemetry(6, 0x3F).encode_payload()) == Telemetry.PAYLOAD_SIZE


@pytest.mark.parametrize("channels", [1, 3, 8, 9, 12, MAX_CHANNELS])
def test_round_trip_any_channel_count(channels: int) -> None:
    mask = (1 << channels) - 1
    tel = _telemetry(channels, mask)
    motor = MotorCommand(tuple(range(channels)))
    cfg = BoardConfig(soft_min=(10,) * channels, soft_max=(1000,) * channels, invert_mask=mask)
    for msg in (tel, motor, cfg):
        payload = msg.encode_payload()
        assert len(payload) == type(msg).payload_size(channels)
        assert type(msg).decode_payload(payload, channels) == msg
        assert msg.channels() == channels
    # the masks widen to u16 from nine channels on: 2 bytes each
    wide = 2 if channels > 8 else 1
    assert Telemetry.payload_size(channels) == 4 + 4 * channels + 1 + 2 * wide + 1


def test_decoder_takes_the_board_channel_count() -> None:
    enc = FrameEncoder()
    nine = enc.encode(_telemetry(9, 0x1FF))
    six = enc.encode(_telemetry(6, 0x3F))
    dec6 = FrameDecoder(Direction.BOARD_TO_HOST)
    assert [f.message for f in dec6.feed(six + nine)] == [_telemetry(6, 0x3F)]
    assert dec6.counters.malformed >= 1  # a nine-channel frame is the wrong LEN for six
    dec9 = FrameDecoder(Direction.BOARD_TO_HOST, channels=9)
    assert [f.message for f in dec9.feed(nine)] == [_telemetry(9, 0x1FF)]
    with pytest.raises(RemoteProtocolError):
        Telemetry.decode_payload(nine[3:-3], 6)


def test_len_max_follows_the_longest_frame_of_the_channel_count() -> None:
    """§1.2 LEN_max: 64 up to 11 channels; a 12-channel CONFIG (65 bytes) is a valid frame."""
    assert [max_frame_len(c) for c in (1, 6, 9, 11)] == [64] * 4
    cfg12 = BoardConfig(soft_min=(10,) * 12, soft_max=(1000,) * 12, invert_mask=0x0ABC)
    wire = FrameEncoder().encode(cfg12)
    assert wire[0] == len(wire) == 65 == max_frame_len(12)
    assert max_frame_len(MAX_CHANNELS) == 6 + BoardConfig.payload_size(MAX_CHANNELS)
    dec12 = FrameDecoder(Direction.HOST_TO_BOARD, channels=12)
    assert [f.message for f in dec12.feed(wire)] == [cfg12]
    assert dec12.counters.bytes_skipped == 0
    # to an 11-channel board LEN 65 is no LEN: its first byte is dropped, no frame taken
    dec11 = FrameDecoder(Direction.HOST_TO_BOARD, channels=11)
    assert dec11.feed(wire) == []
    assert dec11.counters.frames == 0
    assert dec11.counters.bytes_skipped >= 1
