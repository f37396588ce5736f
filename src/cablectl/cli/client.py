"""Client commands: ``status``, ``move``, ``stop``, ``estop``, ``reset``, ``watch``."""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
from collections.abc import Awaitable, Callable
from typing import Any

from cablectl.client import CablectlClient, default_socket


def _add_socket(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--socket",
        metavar="PATH",
        default=None,
        help="daemon socket (default: $CABLECTL_SOCKET or /run/cablectl/cablectl.sock)",
    )


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the client commands."""
    p = subparsers.add_parser("status", help="show the daemon's status")
    _add_socket(p)
    p.add_argument("--json", action="store_true", help="print the raw JSON status")
    p.set_defaults(handler=_status)

    p = subparsers.add_parser("move", help="move the robot (cable lengths, arcs or tip)")
    _add_socket(p)
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument(
        "--lengths-mm", nargs=6, type=float, metavar="L", help="six cable lengths, mm"
    )
    target.add_argument(
        "--arc",
        nargs=4,
        type=float,
        metavar=("K1", "PHI1", "K2", "PHI2"),
        help="curvature (1/m) and direction (rad) of segment 1 then segment 2",
    )
    target.add_argument("--tip", nargs=3, type=float, metavar=("X", "Y", "Z"), help="tip, m")
    p.add_argument("--no-wait", action="store_true", help="return once the move has started")
    p.add_argument("--timeout", type=float, default=120.0, help="wait at most this long, s")
    p.set_defaults(handler=_move)

    for name, help_text in (
        ("stop", "controlled stop; hold position"),
        ("estop", "emergency stop (latched until reset)"),
        ("reset", "release the emergency stop and latched faults"),
    ):
        p = subparsers.add_parser(name, help=help_text)
        _add_socket(p)
        p.set_defaults(handler=_simple, method=name)

    p = subparsers.add_parser("watch", help="live view of the axes in the terminal")
    _add_socket(p)
    p.add_argument("--rate-hz", type=float, default=10.0, help="refresh rate, Hz")
    p.add_argument("--count", type=int, default=0, help="stop after N updates (0: run until ^C)")
    p.set_defaults(handler=_watch)


def _run(args: argparse.Namespace, body: Callable[[CablectlClient], Awaitable[int]]) -> int:
    async def main() -> int:
        async with await CablectlClient.connect(args.socket or default_socket()) as client:
            return await body(client)

    return asyncio.run(main())


def _fmt(value: Any, spec: str = "8.3f") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return f"{'—':>{spec.split('.')[0]}}"
    return format(value, spec)


def format_status(status: dict[str, Any]) -> str:
    """A human-readable status table."""
    link = status["link"]
    board = status.get("board") or {}
    lines = [
        f"link: {link.get('state')}   board: {board.get('build_id', '—')}   "
        f"moving: {status['moving']}   estop: {status['estopped']}",
        "axis  target_mm  measured_mm  error_mm  position_mm  duty  fault",
    ]
    for a in status["axes"]:
        t, m = a["target_mm"], a["measured_mm"]
        err = None if t is None or m is None else m - t
        lines.append(
            f"{a['index'] + 1:>4} {_fmt(t, '10.3f')} {_fmt(m, '12.3f')} {_fmt(err, '9.3f')} "
            f"{_fmt(a['position_mm'], '12.3f')} {_fmt(a['duty'], '5d')}  {a['fault'] or ''}"
        )
    tip = status.get("tip_position_m")
    if tip:
        lines.append(
            "tip (from measured lengths): " + ", ".join(f"{v * 1e3:.1f}" for v in tip) + " mm"
        )
    loop = status["loop"]
    lines.append(
        f"loop: {loop['samples']} samples, {loop['missed_samples']} missed, "
        f"{loop['overruns']} overruns; link: crc {link.get('crc_errors', 0)}, "
        f"lost {link.get('frames_lost', 0)}, reconnects {max(0, int(link.get('connects', 1)) - 1)}"
    )
    for e in status.get("errors", [])[-5:]:
        lines.append(f"error [{e['source']}]: {e['message']}")
    return "\n".join(lines)


def _status(args: argparse.Namespace) -> int:
    async def body(client: CablectlClient) -> int:
        status = await client.get_status()
        print(json.dumps(status, indent=2) if args.json else format_status(status))
        return 0

    return _run(args, body)


def _move(args: argparse.Namespace) -> int:
    async def body(client: CablectlClient) -> int:
        if args.lengths_mm is not None:
            reply = await client.set_cable_lengths(args.lengths_mm)
        elif args.arc is not None:
            k1, p1, k2, p2 = args.arc
            reply = await client.set_arcs([(k1, p1), (k2, p2)])
        else:
            reply = await client.set_tip(args.tip)
        print(json.dumps(reply))
        if args.no_wait:
            return 0
        done = await client.wait_until_arrived(args.timeout)
        print(format_status(done["status"]))
        if not done["arrived"]:
            print("cablectl: move did not settle in time", file=sys.stderr)
            return 1
        return 0

    return _run(args, body)


def _simple(args: argparse.Namespace) -> int:
    async def body(client: CablectlClient) -> int:
        print(json.dumps(await client.rpc.call(args.method)))
        return 0

    return _run(args, body)


def format_telemetry(note: dict[str, Any]) -> str:
    """One screen of the live view from a ``telemetry`` notification."""
    t_us = note.get("board_time_us")
    lines = [
        f"board time: {_fmt(None if t_us is None else t_us * 1e-6, '10.3f')} s   "
        f"link: {note.get('link_state')}   moving: {note['moving']}   estop: {note['estopped']}",
        "axis  target_mm  measured_mm  error_mm   duty",
    ]
    rows = zip(note["target_mm"], note["measured_mm"], note["duty"], strict=True)
    for i, (t, m, d) in enumerate(rows):
        err = None if t is None or m is None else m - t
        lines.append(
            f"{i + 1:>4} {_fmt(t, '10.3f')} {_fmt(m, '12.3f')} {_fmt(err, '9.3f')} {_fmt(d, '6d')}"
        )
    tip = note.get("tip_position_m")
    if tip:
        lines.append("tip: " + ", ".join(f"{v * 1e3:.1f}" for v in tip) + " mm")
    return "\n".join(lines)


def _watch(args: argparse.Namespace) -> int:
    async def body(client: CablectlClient) -> int:
        shown = 0
        tty = sys.stdout.isatty()
        async for note in client.telemetry(args.rate_hz):
            sys.stdout.write(("\x1b[H\x1b[2J" if tty else "") + format_telemetry(note) + "\n")
            sys.stdout.flush()
            shown += 1
            if args.count and shown >= args.count:
                break
        return 0

    try:
        return _run(args, body)
    except KeyboardInterrupt:
        return 0
