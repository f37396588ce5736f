"""Frames: encoding, and the incremental, resynchronising decoder of protocol.md §1.2.

Frame layout: ``LEN SEQ TYPE PAYLOAD[LEN-6] CRC_lo CRC_hi SYNC``, with
``6 <= LEN <= 64``, CRC-16/MCRF4XX over ``LEN..PAYLOAD`` and ``SYNC = 0x7E``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from cablectl.errors import LocalProtocolError
from cablectl.protocol.crc import crc16_mcrf4xx
from cablectl.protocol.messages import CHANNELS, MESSAGE_CLASSES, Direction, Message, MsgType

__all__ = [
    "DEFAULT_BAUD",
    "FRAME_OVERHEAD",
    "MAX_FRAME_LEN",
    "MIN_FRAME_LEN",
    "SYNC",
    "DecoderCounters",
    "Frame",
    "FrameDecoder",
    "FrameEncoder",
    "encode_frame",
    "max_frame_len",
]

SYNC = 0x7E
MIN_FRAME_LEN = 6
MAX_FRAME_LEN = 64
FRAME_OVERHEAD = 6  # LEN, SEQ, TYPE, CRC (2), SYNC
DEFAULT_BAUD = 250000


def max_frame_len(channels: int) -> int:
    """The largest valid LEN on a link to a board of ``channels`` channels (protocol.md §1.2):
    64, or the longest frame of that channel count if longer (a 12-channel CONFIG: 65)."""
    longest = max(cls.payload_size(channels) for cls in MESSAGE_CLASSES.values())
    return max(MAX_FRAME_LEN, longest + FRAME_OVERHEAD)


def _not_a_len(max_len: int) -> re.Pattern[bytes]:
    """Any run of bytes that are not a valid LEN: the decoder drops these in bulk (same counts
    as one by one)."""
    return re.compile(b"[^\\x%02x-\\x%02x]+" % (MIN_FRAME_LEN, max_len))


@dataclass(frozen=True, slots=True)
class Frame:
    """One accepted (or to-be-sent) frame: its sequence number and its message."""

    seq: int
    message: Message

    def __post_init__(self) -> None:
        if not isinstance(self.seq, int) or not 0 <= self.seq <= 0xFF:
            raise LocalProtocolError(f"frame seq must be 0…255, got {self.seq!r}")

    @property
    def type(self) -> MsgType:
        """The TYPE of the carried message."""
        return self.message.TYPE

    def encode(self) -> bytes:
        """Return the wire bytes of this frame."""
        return encode_frame(self.seq, self.message)


def encode_frame(seq: int, message: Message) -> bytes:
    """Return the wire bytes of ``message`` sent with sequence number ``seq`` (0…255)."""
    if not isinstance(seq, int) or not 0 <= seq <= 0xFF:
        raise LocalProtocolError(f"frame seq must be 0…255, got {seq!r}")
    payload = message.encode_payload()
    head = bytes((len(payload) + FRAME_OVERHEAD, seq, message.TYPE)) + payload
    return head + crc16_mcrf4xx(head).to_bytes(2, "little") + b"\x7e"


class FrameEncoder:
    """Numbers outgoing frames: SEQ starts at ``first_seq`` and wraps mod 256."""

    __slots__ = ("_last_seq", "_next_seq")

    def __init__(self, first_seq: int = 0) -> None:
        if not 0 <= first_seq <= 0xFF:
            raise LocalProtocolError(f"frame seq must be 0…255, got {first_seq!r}")
        self._next_seq = first_seq
        self._last_seq: int | None = None

    @property
    def next_seq(self) -> int:
        """The SEQ the next :meth:`encode` will use."""
        return self._next_seq

    @property
    def last_seq(self) -> int | None:
        """The SEQ used by the latest :meth:`encode`, or None before the first."""
        return self._last_seq

    def encode(self, message: Message) -> bytes:
        """Return the wire bytes of ``message`` with the next SEQ, then advance SEQ."""
        data = encode_frame(self._next_seq, message)
        self._last_seq = self._next_seq
        self._next_seq = (self._next_seq + 1) & 0xFF
        return data

    def reset(self, first_seq: int = 0) -> None:
        """Restart numbering (after the port is reopened and the board reset)."""
        self._next_seq = first_seq & 0xFF
        self._last_seq = None


@dataclass(frozen=True, slots=True)
class DecoderCounters:
    """Receive statistics of a :class:`FrameDecoder`, as defined in protocol.md §1.2."""

    frames: int = 0
    crc_errors: int = 0
    malformed: int = 0
    bytes_skipped: int = 0
    resyncs: int = 0


class FrameDecoder:
    """Incremental decoder for the frames travelling in ``direction``.

    :meth:`feed` takes any bytes and never raises: garbage, truncated or corrupted
    frames and frames of unknown TYPE (or of the other direction) are dropped and
    counted exactly as protocol.md §1.2 prescribes, so the counters equal the
    firmware's for the same byte stream, however it is chunked.
    """

    __slots__ = (
        "_buf",
        "_channels",
        "_classes",
        "_crc_errors",
        "_direction",
        "_frames",
        "_in_drop_run",
        "_malformed",
        "_max_len",
        "_not_a_len",
        "_resyncs",
        "_skipped",
    )

    def __init__(self, direction: Direction, channels: int = CHANNELS) -> None:
        self._direction = Direction(direction)
        self._channels = CHANNELS
        self._classes: dict[int, tuple[type[Message], int]] = {}
        self._max_len = MAX_FRAME_LEN
        self._not_a_len = _not_a_len(MAX_FRAME_LEN)
        self.channels = channels
        self._buf = b""
        self._in_drop_run = False
        self._frames = self._crc_errors = self._malformed = self._skipped = self._resyncs = 0

    @property
    def direction(self) -> Direction:
        """The direction whose message types this decoder accepts."""
        return self._direction

    @property
    def channels(self) -> int:
        """The board's channel count, which fixes the LEN of the per-channel frames."""
        return self._channels

    @channels.setter
    def channels(self, channels: int) -> None:
        # TYPE byte -> (class, expected frame LEN)
        self._classes = {
            int(kind): (cls, cls.payload_size(channels) + FRAME_OVERHEAD)
            for kind, cls in MESSAGE_CLASSES.items()
            if kind.direction is self._direction
        }
        self._max_len = max_frame_len(channels)
        self._not_a_len = _not_a_len(self._max_len)
        self._channels = channels

    @property
    def counters(self) -> DecoderCounters:
        """A snapshot of the receive counters."""
        return DecoderCounters(
            frames=self._frames,
            crc_errors=self._crc_errors,
            malformed=self._malformed,
            bytes_skipped=self._skipped,
            resyncs=self._resyncs,
        )

    @property
    def pending(self) -> bytes:
        """The bytes buffered while waiting for the rest of a frame (always < 64)."""
        return self._buf

    def reset(self) -> None:
        """Drop buffered bytes and zero the counters (e.g. after reopening the port)."""
        self._buf = b""
        self._in_drop_run = False
        self._frames = self._crc_errors = self._malformed = self._skipped = self._resyncs = 0

    def feed(self, data: bytes) -> list[Frame]:
        """Consume ``data`` and return the frames it completes, in order."""
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        end = len(buf)
        at = 0
        frames: list[Frame] = []
        classes = self._classes
        in_run = self._in_drop_run
        skipped = resyncs = crc_errors = malformed = 0
        while at < end:
            length = buf[at]
            if not MIN_FRAME_LEN <= length <= self._max_len:  # step 1
                run = self._not_a_len.match(buf, at)
                assert run is not None
                dropped = run.end() - at
                skipped += dropped
                if not in_run:
                    resyncs += 1
                    in_run = True
                at += dropped
                continue
            stop = at + length
            if stop > end:  # step 2: wait for the rest
                break
            if buf[stop - 1] != SYNC:  # step 3
                pass
            elif crc16_mcrf4xx(buf[at : stop - 3]) != int.from_bytes(
                buf[stop - 3 : stop - 1], "little"
            ):
                crc_errors += 1  # step 4
            else:
                entry = classes.get(buf[at + 2])
                if entry is None or entry[1] != length:  # step 5
                    malformed += 1
                else:  # step 6
                    message = entry[0].decode_payload(buf[at + 3 : stop - 3], self._channels)
                    frames.append(Frame(buf[at + 1], message))
                    in_run = False
                    at = stop
                    continue
            skipped += 1  # drop one byte
            if not in_run:
                resyncs += 1
                in_run = True
            at += 1
        self._buf = buf[at:]
        self._in_drop_run = in_run
        self._frames += len(frames)
        self._skipped += skipped
        self._resyncs += resyncs
        self._crc_errors += crc_errors
        self._malformed += malformed
        return frames
