"""``cablectl protocol``: decode captured wire-protocol byte streams, encode single frames."""

from __future__ import annotations

import argparse
import json
import string
import sys
from collections.abc import Iterator
from typing import IO

from cablectl.errors import UsageError
from cablectl.protocol import (
    Direction,
    Frame,
    FrameDecoder,
    MsgType,
    encode_frame,
    message_from_fields,
)

_CHUNK = 4096
_WHITESPACE = string.whitespace.encode()


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``protocol decode`` and ``protocol encode``."""
    parser = subparsers.add_parser("protocol", help="wire-protocol tools (decode/encode frames)")
    commands = parser.add_subparsers(dest="protocol_command", metavar="SUBCOMMAND", required=True)

    decode = commands.add_parser(
        "decode",
        help="decode a captured byte stream from stdin into JSON lines",
        description=(
            "Read a byte stream (raw bytes, or hex text with --hex; whitespace ignored) and print "
            "one JSON object per decoded frame, then a final line with the receive counters."
        ),
    )
    decode.add_argument("--hex", action="store_true", help="input is hex text, not raw bytes")
    decode.add_argument(
        "--direction",
        choices=[d.value for d in Direction] + ["auto"],
        default=Direction.BOARD_TO_HOST.value,
        help="which side sent the bytes (default: board_to_host); auto tries both",
    )
    decode.add_argument(
        "input", nargs="?", default="-", help="file to read instead of stdin ('-' = stdin)"
    )
    decode.set_defaults(handler=_decode)

    encode = commands.add_parser(
        "encode",
        help="encode one message as a frame and print its hex",
        description="Encode one frame. ×6 fields take six comma-separated values.",
    )
    encode.add_argument("type", help=f"message type: {', '.join(t.name for t in MsgType)}")
    encode.add_argument(
        "--field",
        "-f",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a payload field (repeatable); missing fields use their defaults, if any",
    )
    encode.add_argument("--seq", type=lambda v: int(v, 0), default=0, help="SEQ byte (default 0)")
    encode.set_defaults(handler=_encode)


def _frame_json(frame: Frame) -> str:
    return json.dumps(
        {"seq": frame.seq, "type": frame.type.name, "fields": frame.message.as_fields()}
    )


def _summary_json(decoder: FrameDecoder) -> str:
    counters = decoder.counters
    return json.dumps(
        {
            "direction": decoder.direction.value,
            "counters": {
                "frames": counters.frames,
                "crc_errors": counters.crc_errors,
                "malformed": counters.malformed,
                "bytes_skipped": counters.bytes_skipped,
                "resyncs": counters.resyncs,
            },
            "pending_bytes": len(decoder.pending),
        }
    )


def _raw_chunks(stream: IO[bytes]) -> Iterator[bytes]:
    read = getattr(stream, "read1", stream.read)
    while chunk := read(_CHUNK):
        yield chunk


def _hex_chunks(stream: IO[bytes]) -> Iterator[bytes]:
    carry = b""
    for chunk in _raw_chunks(stream):
        digits = carry + chunk.translate(None, _WHITESPACE)
        usable = len(digits) & ~1
        carry = digits[usable:]
        try:
            yield bytes.fromhex(digits[:usable].decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise UsageError("--hex input must be hexadecimal digits and whitespace") from None
    if carry:
        raise UsageError("--hex input has an odd number of hex digits")


def _decode(args: argparse.Namespace) -> int:
    if args.input == "-":
        return _decode_stream(sys.stdin.buffer, args.hex, args.direction)
    try:
        with open(args.input, "rb") as stream:
            return _decode_stream(stream, args.hex, args.direction)
    except OSError as exc:
        raise UsageError(f"cannot read {args.input}: {exc.strerror}") from None


def _decode_stream(stream: IO[bytes], is_hex: bool, direction: str) -> int:
    chunks = _hex_chunks(stream) if is_hex else _raw_chunks(stream)
    out = sys.stdout
    if direction != "auto":
        decoder = FrameDecoder(Direction(direction))
        for chunk in chunks:
            for frame in decoder.feed(chunk):
                print(_frame_json(frame), file=out)
            out.flush()
        print(_summary_json(decoder), file=out)
        return 0
    data = b"".join(chunks)
    # Try both receivers; keep the one that accepts more frames (board_to_host on a tie).
    results = []
    for candidate in (Direction.BOARD_TO_HOST, Direction.HOST_TO_BOARD):
        decoder = FrameDecoder(candidate)
        results.append((decoder.feed(data), decoder))
    frames, decoder = max(results, key=lambda r: len(r[0]))
    for frame in frames:
        print(_frame_json(frame), file=out)
    print(_summary_json(decoder), file=out)
    return 0


def _parse_field(text: str) -> tuple[str, int | list[int]]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise UsageError(f"--field expects NAME=VALUE, got {text!r}")
    try:
        if "," in value:
            return name.strip(), [int(v.strip(), 0) for v in value.split(",")]
        return name.strip(), int(value.strip(), 0)
    except ValueError:
        raise UsageError(f"--field {name}: {value!r} is not an integer (or list)") from None


def _encode(args: argparse.Namespace) -> int:
    values = dict(_parse_field(text) for text in args.field)
    message = message_from_fields(args.type, values)
    print(encode_frame(args.seq, message).hex())
    return 0
