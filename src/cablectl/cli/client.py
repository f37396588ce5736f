"""Client commands: ``status``, ``move``, ``stop``, ``estop``, ``reset``, ``watch``.

Every one finds the daemon by ``--socket PATH``, ``--robot NAME`` (the instance
``cablectl@NAME``, socket ``/run/cablectl/NAME.sock``), ``$CABLECTL_SOCKET`` or
``/run/cablectl/cablectl.sock``, in that order.

``move`` exit status: 0 arrived; 1 refused, failed or cancelled (stop, emergency stop,
link lost); 3 not arrived within ``--timeout`` (the move carries on, unless
``--stop-on-timeout`` stopped it).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from typing import Any

from cablectl.cli._common import (
    add_client_args,
    finite,
    positive_finite,
    run_client,
    socket_of,
)
from cablectl.client import CablectlClient
from cablectl.daemon.stopsocket import urgent_call
from cablectl.errors import UsageError

#: ``move`` exit status when the move did not arrive within ``--timeout``.
EXIT_TIMEOUT = 3
#: A ``--tip`` coordinate beyond this many metres is surely a value in mm.
_TIP_M_PLAUSIBLE = 2.0
#: Longest ``--timeout`` the daemon's ``wait_until_arrived`` accepts, s.
_MAX_WAIT_S = 600.0


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the client commands."""
    p = subparsers.add_parser("status", help="show the daemon's status")
    add_client_args(p)
    p.add_argument("--json", action="store_true", help="print the raw JSON status")
    p.set_defaults(handler=_status)

    p = subparsers.add_parser(
        "move",
        help="move the robot (cable lengths, arcs or tip)",
        description="Move, wait for the move to settle and say whether it arrived. Exit "
        "status: 0 arrived; 1 refused or cancelled; 3 not arrived within --timeout (the move "
        "carries on unless --stop-on-timeout).",
    )
    add_client_args(p)
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument(
        "--lengths-mm",
        nargs="+",
        type=finite("mm"),
        metavar="L",
        help="one cable length per cable, mm (six on today's robot)",
    )
    target.add_argument(
        "--arc",
        nargs="+",
        type=finite("1/m or rad"),
        metavar="K1 PHI1",
        help="curvature (1/m) and direction (rad) of each segment, segment 1 first: 2×N "
        "numbers (K1 PHI1 K2 PHI2 on today's robot)",
    )
    target.add_argument(
        "--tip", nargs=3, type=finite("m"), metavar=("X", "Y", "Z"), help="tip position, m"
    )
    target.add_argument(
        "--tip-mm",
        nargs=3,
        type=finite("mm"),
        metavar=("X", "Y", "Z"),
        help="tip position, mm",
    )
    p.add_argument("--no-wait", action="store_true", help="return once the move has started")
    p.add_argument(
        "--timeout",
        type=positive_finite("s", upper=_MAX_WAIT_S),
        default=120.0,
        help="wait at most this long for the move to settle, s (default 120); "
        "the move carries on after it unless --stop-on-timeout",
    )
    p.add_argument(
        "--stop-on-timeout",
        action="store_true",
        help="on --timeout, stop the move (controlled stop) instead of letting it carry on",
    )
    p.set_defaults(handler=_move)

    for name, help_text in (
        ("stop", "controlled stop; hold position"),
        ("estop", "emergency stop (latched until reset)"),
        ("reset", "release the emergency stop and latched faults"),
    ):
        p = subparsers.add_parser(name, help=help_text)
        add_client_args(p)
        p.set_defaults(handler=_simple, method=name)

    p = subparsers.add_parser("watch", help="live view of the axes in the terminal")
    add_client_args(p)
    p.add_argument(
        "--rate-hz", type=positive_finite("Hz"), default=10.0, help="refresh rate, Hz (> 0)"
    )
    p.add_argument("--count", type=_count, default=0, help="stop after N updates (0: run until ^C)")
    p.set_defaults(handler=_watch)


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


# -- formatting that survives whatever the daemon leaves out ---------------------------------


def _fmt(value: Any, width: int, spec: str) -> str:
    """``value`` formatted by ``spec`` in ``width`` columns; '—' for missing or non-numbers."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return f"{'—':>{width}}"
    if isinstance(value, float) and not math.isfinite(value):
        return f"{'—':>{width}}"
    if spec.endswith("d"):
        value = round(value)
    return format(value, f"{width}{spec}")


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def _list(value: Any) -> list[Any]:
    return value if isinstance(value, list) else []


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _text(value: Any) -> str:
    return "—" if value is None else str(value)


def _tip_mm(tip: Any) -> str | None:
    values = [_num(v) for v in _list(tip)]
    if len(values) != 3 or any(v is None for v in values):
        return None
    return "(" + ", ".join(f"{v * 1e3:.1f}" for v in values if v is not None) + ") mm"


def _diff(a: Any, b: Any) -> float | None:
    x, y = _num(a), _num(b)
    return None if x is None or y is None else x - y


def format_status(status: dict[str, Any]) -> str:
    """A human-readable status table (any field may be missing or None: shown as '—')."""
    link = _dict(status.get("link"))
    board = _dict(status.get("board"))
    lines = [
        f"link: {_text(link.get('state'))}   board: {_text(board.get('build_id'))}   "
        f"moving: {_text(status.get('moving'))}   estop: {_text(status.get('estopped'))}"
        + ("   E-STOP BUTTON PRESSED" if status.get("estop_button") is True else ""),
        "axis  target_mm  measured_mm  error_mm  position_mm  duty_permille  fault",
    ]
    for row, a in enumerate(_list(status.get("axes"))):
        a = _dict(a)
        index = a.get("index")
        number = index + 1 if isinstance(index, int) and not isinstance(index, bool) else row + 1
        t, m = a.get("target_mm"), a.get("measured_mm")
        lines.append(
            f"{number:>4} {_fmt(t, 10, '.3f')} {_fmt(m, 12, '.3f')} {_fmt(_diff(m, t), 9, '.3f')} "
            f"{_fmt(a.get('position_mm'), 12, '.3f')} {_fmt(a.get('duty'), 14, 'd')}  "
            f"{a.get('fault') or ''}"
        )
    tip = _tip_mm(status.get("tip_position_m"))
    if tip:
        lines.append(f"tip (from measured lengths): {tip}")
    loop = _dict(status.get("loop"))
    connects = _num(link.get("connects"))
    reconnects = "—" if connects is None else str(max(0, int(connects) - 1))
    lines.append(
        f"loop: {_fmt(loop.get('samples'), 0, 'd')} samples, "
        f"{_fmt(loop.get('missed_samples'), 0, 'd')} missed, "
        f"{_fmt(loop.get('overruns'), 0, 'd')} overruns; link: crc "
        f"{_fmt(link.get('crc_errors'), 0, 'd')}, lost {_fmt(link.get('frames_lost'), 0, 'd')}, "
        f"reconnects {reconnects}"
    )
    boards = [_dict(b) for b in _list(status.get("boards"))]
    for b in boards if len(boards) > 1 else []:
        aligned = _dict(b.get("clock"))
        skew = _dict(aligned.get("skew"))
        axes = [a + 1 for a in _list(b.get("axes")) if isinstance(a, int)]
        lines.append(
            f"board {_text(b.get('board'))} {_text(b.get('name'))}: {_text(b.get('state'))}, "
            f"{_text(b.get('channel_count'))} channels, axes {axes}; clock vs board 0 "
            f"{_fmt(aligned.get('offset_us'), 0, '.1f')} µs, "
            f"{_fmt(aligned.get('rate_ppm'), 0, '.1f')}"
            f" ppm, skew p50 {_fmt(skew.get('p50_us'), 0, '.0f')} µs"
        )
    fault = _dict(status.get("fault"))
    if fault:
        lines.append(
            f"FAULT {_text(fault.get('cause'))} (all axes stopped; send reset): "
            f"{_text(fault.get('message'))}"
        )
    chatter = _dict(_dict(status.get("motion")).get("chatter"))
    events = [e for e in _list(chatter.get("events")) if isinstance(e, int)]
    if any(events):
        lines.append(
            "duty chatter events per axis: "
            + " ".join(str(e) for e in events)
            + f" (last on axis {_text(chatter.get('last_event_axis'))})"
        )
    now = time.time()
    for e in _list(status.get("errors"))[-5:]:
        e = _dict(e)
        when = _num(e.get("time_unix_s"))
        stamp = ""
        if when is not None:
            clock = time.strftime("%H:%M:%S", time.localtime(when))
            stamp = f" {clock} ({max(0.0, now - when):.0f} s ago)"
        lines.append(f"error{stamp} [{_text(e.get('source'))}]: {_text(e.get('message'))}")
    return "\n".join(lines)


def format_telemetry(note: dict[str, Any]) -> str:
    """One screen of the live view from a ``telemetry`` notification (None-proof)."""
    t_s = _num(note.get("board_time_us"))
    lines = [
        f"board time: {_fmt(None if t_s is None else t_s * 1e-6, 10, '.3f')} s   "
        f"link: {_text(note.get('link_state'))}   moving: {_text(note.get('moving'))}   "
        f"estop: {_text(note.get('estopped'))}"
        + ("   E-STOP BUTTON PRESSED" if note.get("estop_button") is True else ""),
        "axis  target_mm  measured_mm  error_mm  duty_permille",
    ]
    targets, measured, duty = (_list(note.get(k)) for k in ("target_mm", "measured_mm", "duty"))
    rows = max(len(targets), len(measured), len(duty))
    for i in range(rows):
        t = targets[i] if i < len(targets) else None
        m = measured[i] if i < len(measured) else None
        d = duty[i] if i < len(duty) else None
        lines.append(
            f"{i + 1:>4} {_fmt(t, 10, '.3f')} {_fmt(m, 12, '.3f')} {_fmt(_diff(m, t), 9, '.3f')} "
            f"{_fmt(d, 14, 'd')}"
        )
    tip = _tip_mm(note.get("tip_position_m"))
    if tip:
        lines.append(f"tip: {tip}")
    return "\n".join(lines)


# -- commands ----------------------------------------------------------------------------------


def _status(args: argparse.Namespace) -> int:
    async def body(client: CablectlClient) -> int:
        status = await client.get_status()
        print(json.dumps(status, indent=2) if args.json else format_status(status))
        return 0

    return run_client(args, body)


def tip_target_m(args: argparse.Namespace) -> list[float] | None:
    """The ``move`` tip target in metres (from ``--tip`` m or ``--tip-mm``), or None."""
    if args.tip_mm is not None:
        return [v * 1e-3 for v in args.tip_mm]
    if args.tip is None:
        return None
    tip = [float(v) for v in args.tip]
    if max(abs(v) for v in tip) > _TIP_M_PLAUSIBLE:
        mm = " ".join(f"{v:g}" for v in tip)
        raise UsageError(
            f"--tip takes metres: ({', '.join(f'{v:g}' for v in tip)}) m is metres away from a "
            f"robot well under 1 m long; for millimetres use --tip-mm {mm}"
        )
    return tip


def arc_pairs(values: list[float]) -> list[tuple[float, float]]:
    """``--arc K1 PHI1 … KN PHIN`` as one (kappa, phi) per segment; an odd count is refused."""
    if len(values) % 2:
        raise UsageError(
            f"--arc takes a curvature and a direction per segment (2×N numbers), got {len(values)}"
        )
    return [(values[i], values[i + 1]) for i in range(0, len(values), 2)]


def describe_target(args: argparse.Namespace) -> str:
    """The requested target in words, with units."""
    if args.lengths_mm is not None:
        return "cable lengths " + ", ".join(f"{v:.3f}" for v in args.lengths_mm) + " mm"
    if args.arc is not None:
        return "arcs: " + "; ".join(
            f"segment {i + 1} kappa {k:g} 1/m, phi {p:g} rad"
            for i, (k, p) in enumerate(arc_pairs(args.arc))
        )
    tip = tip_target_m(args) or []
    return "tip (" + ", ".join(f"{v * 1e3:.1f}" for v in tip) + ") mm"


def arrival_verdict(done: dict[str, Any], timeout_s: float) -> tuple[int, str]:
    """Exit status and message for a ``wait_until_arrived`` answer (0 only if it arrived)."""
    status = _dict(done.get("status"))
    move = _dict(status.get("last_move"))
    if done.get("arrived") is True:
        duration = _num(move.get("duration_s"))
        took = "" if duration is None else f" in {duration:.2f} s"
        return 0, f"arrived{took}"
    if status.get("moving") is True:
        return EXIT_TIMEOUT, f"not arrived after {timeout_s:g} s; the move carries on"
    if status.get("estopped") is True:
        return 1, "did not arrive: the emergency stop is latched"
    if move.get("cancelled") is True:
        return 1, "did not arrive: the move was cancelled (stop, emergency stop or link lost)"
    return 1, "did not arrive (see status)"


def _move(args: argparse.Namespace) -> int:
    tip = tip_target_m(args)  # checked before connecting: a bad unit moves nothing
    arcs = None if args.arc is None else arc_pairs(args.arc)

    async def body(client: CablectlClient) -> int:
        if args.lengths_mm is not None:
            reply = await client.set_cable_lengths(args.lengths_mm)
        elif arcs is not None:
            reply = await client.set_arcs(arcs)
        else:
            assert tip is not None
            reply = await client.set_tip(tip)
        print(json.dumps(reply))
        duration = _num(reply.get("duration_s"))
        planned = "" if duration is None else f", planned {duration:.2f} s"
        print(f"move started: {describe_target(args)}{planned}")
        if args.no_wait:
            return 0
        done = await client.wait_until_arrived(args.timeout)
        print(format_status(_dict(done.get("status"))))
        code, verdict = arrival_verdict(done, args.timeout)
        if code == 0:
            print(f"move: {verdict}")
            return 0
        if code == EXIT_TIMEOUT and args.stop_on_timeout:
            await client.stop()
            verdict = f"not arrived after {args.timeout:g} s; stopped (controlled stop)"
        elif code == EXIT_TIMEOUT:
            verdict += " (`cablectl stop` stops it; --stop-on-timeout stops it next time)"
        print(f"cablectl: move {verdict}", file=sys.stderr)
        return code

    return run_client(args, body)


def _simple(args: argparse.Namespace) -> int:
    if args.method == "estop" or args.method == "stop":
        # Straight to the real-time process's stop socket: no API connection first, whose
        # accept a connection storm could delay (falls back to the API socket).
        print(json.dumps(asyncio.run(urgent_call(socket_of(args), args.method))))
        return 0

    async def body(client: CablectlClient) -> int:
        print(json.dumps(await client.rpc.call(args.method)))
        return 0

    return run_client(args, body)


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
        return run_client(args, body)
    except KeyboardInterrupt:
        return 0
