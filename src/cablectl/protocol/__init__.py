"""Sans-I/O codec of cablectl's serial wire protocol (protocol.md, Part 1).

Pure code: no I/O, no clocks. :func:`encode_frame` / :class:`FrameEncoder` turn
messages into bytes; :class:`FrameDecoder` turns any byte stream back into
:class:`Frame` objects, resynchronising after garbage and counting what it drops.
"""

from __future__ import annotations

from cablectl.protocol.crc import crc16_mcrf4xx
from cablectl.protocol.framing import (
    DEFAULT_BAUD,
    FRAME_OVERHEAD,
    MAX_FRAME_LEN,
    MIN_FRAME_LEN,
    SYNC,
    DecoderCounters,
    Frame,
    FrameDecoder,
    FrameEncoder,
    encode_frame,
)
from cablectl.protocol.messages import (
    ADC_MAX,
    CHANNELS,
    DUTY_MAX,
    MESSAGE_CLASSES,
    PROTOCOL_VERSION,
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
    ResetCause,
    StateFlag,
    Telemetry,
    decode_payload,
    encode_payload,
    message_from_fields,
)
from cablectl.protocol.seq import SeqTracker

__all__ = [
    "ADC_MAX",
    "CHANNELS",
    "DEFAULT_BAUD",
    "DUTY_MAX",
    "FRAME_OVERHEAD",
    "MAX_FRAME_LEN",
    "MESSAGE_CLASSES",
    "MIN_FRAME_LEN",
    "PROTOCOL_VERSION",
    "SYNC",
    "Ack",
    "BoardConfig",
    "Clear",
    "DecoderCounters",
    "Direction",
    "EStop",
    "Fault",
    "FaultCode",
    "Frame",
    "FrameDecoder",
    "FrameEncoder",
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
    "SeqTracker",
    "StateFlag",
    "Telemetry",
    "crc16_mcrf4xx",
    "decode_payload",
    "encode_frame",
    "encode_payload",
    "message_from_fields",
]
