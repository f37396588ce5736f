"""``cablectl run FILE``: run a trajectory (CSV or JSON) with a progress bar and a report.

CSV: a header row with ``t_s`` and one set of point columns, one row per point:
``lengths_mm_1 … lengths_mm_C`` (one cable length per cable, mm: C = 6 on today's robot),
``kappa1_per_m phi1_rad … kappaN_per_m phiN_rad`` (arcs, one pair per segment), or ``x_m
y_m z_m`` (tip). JSON: the ``follow_trajectory`` params
(``{"points": [...], "interpolation": ...}``). ``--interpolation`` overrides the file's.

The file is parsed and validated here first (:mod:`cablectl.motion.trajectory`, with
``--robot-file``'s robot, default today's, and the actuators' speed limit): a bad
trajectory is refused naming its first bad point before anything moves. ``--dry-run`` stops
there and prints the plan. Otherwise the daemon runs it (``follow_trajectory``: it first
moves to the first point, then starts the clock), the progress is shown from the telemetry
stream, and the daemon's tracking report is printed at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import sys
from collections.abc import AsyncIterator, Mapping
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from pydantic import ValidationError

from cablectl.client import CablectlClient, default_socket
from cablectl.daemon.config import axis_map_of
from cablectl.errors import UnreachableError, UsageError
from cablectl.motion.trajectory import (
    FollowTrajectoryParams,
    Trajectory,
    build_trajectory,
    trajectory_from_rows,
)
from cablectl.robot.description import RobotDescription
from cablectl.robot.ik import solve_tip_position

__all__ = ["format_plan", "load_trajectory_file", "register", "run_on_daemon"]

_TIP_COLUMNS = ("x_m", "y_m", "z_m")


def _numbered(header: list[str], names: tuple[str, ...]) -> tuple[str, ...]:
    """The columns ``names`` formatted with 1, 2, … for as long as all of them are there."""
    cols: list[str] = []
    i = 1
    while all(n.format(i) in header for n in names):
        cols.extend(n.format(i) for n in names)
        i += 1
    return tuple(cols)


def _columns(header: list[str]) -> dict[Literal["lengths_mm", "arcs", "tip_m"], tuple[str, ...]]:
    """Every set of point columns present: lengths of cables 1…C, arcs of segments 1…N, tip."""
    found: dict[Literal["lengths_mm", "arcs", "tip_m"], tuple[str, ...]] = {
        "lengths_mm": _numbered(header, ("lengths_mm_{}",)),
        "arcs": _numbered(header, ("kappa{}_per_m", "phi{}_rad")),
        "tip_m": _TIP_COLUMNS if all(c in header for c in _TIP_COLUMNS) else (),
    }
    return {k: v for k, v in found.items() if v}


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``run``."""
    p = subparsers.add_parser("run", help="run a trajectory file (CSV or JSON)")
    p.add_argument("file", help="CSV (t_s + lengths, arcs or tip columns) or JSON params")
    p.add_argument("--interpolation", choices=("linear", "cubic"), default=None)
    p.add_argument(
        "--robot-file",
        metavar="ROBOT.toml",
        help="check the trajectory against this robot description (the daemon's robot_file; "
        "default: today's two-segment robot)",
    )
    p.add_argument("--dry-run", action="store_true", help="validate and print the plan only")
    p.add_argument("--json", action="store_true", help="print the plan / report as JSON")
    p.add_argument(
        "--max-speed-mm-s", type=float, default=5.4, help="fastest allowed axis speed, mm/s"
    )
    p.add_argument(
        "--socket",
        metavar="PATH",
        default=None,
        help="daemon socket (default: $CABLECTL_SOCKET or /run/cablectl/cablectl.sock)",
    )
    p.set_defaults(handler=_run_cmd)


def _float(text: str, where: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"{where}: {text!r} is not a number") from None


def load_trajectory_file(path: str | Path, interpolation: str | None = None) -> dict[str, Any]:
    """``follow_trajectory`` params (a dict) from a CSV or JSON file."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise UsageError(f"cannot read {p}: {exc.strerror}") from None
    params: dict[str, Any]
    if p.suffix.lower() == ".json" or text.lstrip().startswith("{"):
        try:
            loaded = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UsageError(f"{p}: not valid JSON: {exc}") from None
        if not isinstance(loaded, dict):
            raise UsageError(f"{p}: expected a JSON object with 'points'")
        params = loaded
    else:
        rows = list(csv.reader(line for line in text.splitlines() if line.strip()))
        if not rows:
            raise UsageError(f"{p}: empty file")
        header = [h.strip() for h in rows[0]]
        if "t_s" not in header:
            raise UsageError(f"{p}: the header needs a t_s column (got {header})")
        present = _columns(header)
        if len(present) != 1:
            raise UsageError(
                f"{p}: give exactly one set of columns: lengths_mm_1 … lengths_mm_C; "
                "kappa1_per_m phi1_rad … kappaN_per_m phiN_rad; x_m y_m z_m"
            )
        ((kind, cols),) = present.items()
        idx = [header.index(c) for c in cols]
        ti = header.index("t_s")
        times, values = [], []
        for n, row in enumerate(rows[1:], start=2):
            if len(row) != len(header):
                raise UsageError(f"{p}: line {n} has {len(row)} fields, the header {len(header)}")
            times.append(_float(row[ti], f"{p}: line {n}"))
            values.append([_float(row[i], f"{p}: line {n}") for i in idx])
        params = trajectory_from_rows(times, kind, values)
    if interpolation is not None:
        params = {**params, "interpolation": interpolation}
    return params


def validate(
    params: Mapping[str, Any], max_speed_mm_s: float, robot: RobotDescription | None = None
) -> Trajectory:
    """Parse and check the params like the daemon will; :class:`UsageError` if refused.

    ``robot``: the daemon's robot (default: today's two-segment one); a described robot's
    tip points are solved by its N-segment IK within the actuators' travel.
    """
    try:
        model = FollowTrajectoryParams.model_validate(dict(params))
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(x) for x in first["loc"])
        raise UsageError(f"invalid trajectory: {loc}: {first['msg']}") from None
    if robot is None:
        return build_trajectory(model, max_speed_mm_s=max_speed_mm_s)
    described = robot

    def solve(tip: Any, start: Any) -> Any:
        result = solve_tip_position(
            np.asarray(tip, dtype=float)[None, :],
            described,
            initial_arcs=None if start is None else np.asarray(start)[None],
            within_travel=True,
        )
        if not result.converged[0]:
            raise UnreachableError(f"{result.error_m[0] * 1e3:.3f} mm away at best")
        return result.arcs[0]

    return build_trajectory(
        model,
        geometry=described,
        axis_map=axis_map_of(described),
        max_speed_mm_s=max_speed_mm_s,
        solve_tip=solve,
    )


def plan_dict(traj: Trajectory) -> dict[str, Any]:
    """The plan as JSON-ready data."""
    return {
        "points": traj.point_count,
        "duration_s": traj.duration_s,
        "interpolation": traj.interpolation,
        "space": traj.space,
        "max_speed_mm_s": traj.max_speed_mm_s().tolist(),
        "first_positions_mm": traj.point_positions_mm[0].tolist(),
    }


def format_plan(traj: Trajectory) -> str:
    """A human-readable plan: duration and the largest speed of each axis."""
    speeds = traj.max_speed_mm_s()
    lines = [
        f"trajectory: {traj.point_count} points, {traj.duration_s:.3f} s, {traj.interpolation}"
        f" interpolation in {traj.space} space",
        "axis  max_speed_mm_s  first_position_mm",
    ]
    for i, v in enumerate(speeds):
        lines.append(f"{i + 1:>4}  {v:14.3f}  {traj.point_positions_mm[0][i]:17.3f}")
    lines.append("(the daemon first moves to the first point, then starts the trajectory)")
    return "\n".join(lines)


class TrajectoryClient(Protocol):
    """What :func:`run_on_daemon` needs of the daemon client."""

    async def follow_trajectory(self, params: Mapping[str, Any]) -> dict[str, Any]:
        """Start the trajectory."""
        ...

    def telemetry(self, rate_hz: float) -> AsyncIterator[dict[str, Any]]:
        """Stream of telemetry notifications."""
        ...

    async def wait_until_arrived(self, timeout_s: float = 60.0) -> dict[str, Any]:
        """Wait for the end."""
        ...


def _bar(fraction: float, width: int = 30) -> str:
    f = min(max(fraction, 0.0), 1.0)
    full = round(f * width)
    return "[" + "#" * full + "-" * (width - full) + f"] {100 * f:5.1f} %"


def format_report(status: Mapping[str, Any]) -> str:
    """The final tracking report from the daemon's status (its ``trajectory`` section)."""
    tr = status.get("trajectory")
    if not isinstance(tr, Mapping):
        return "(the daemon reported no trajectory statistics)"
    lines = [
        f"trajectory {'done' if tr.get('done') else 'cancelled' if tr.get('cancelled') else '?'}:"
        f" point {tr.get('point_index')} of {tr.get('point_count')}",
        "axis  max_abs_error_mm  rms_error_mm",
    ]
    mx, rms = tr.get("max_abs_error_mm") or [], tr.get("rms_error_mm") or []
    for i, (a, b) in enumerate(zip(mx, rms, strict=False)):
        lines.append(f"{i + 1:>4}  {a:16.3f}  {b:12.3f}")
    return "\n".join(lines)


async def run_on_daemon(
    client: TrajectoryClient,
    params: Mapping[str, Any],
    duration_s: float,
    *,
    out: Any = None,
    rate_hz: float = 5.0,
) -> tuple[bool, dict[str, Any]]:
    """Start the trajectory, show progress until it ends, return (done, final status)."""
    stream = out if out is not None else sys.stdout
    reply = await client.follow_trajectory(params)
    start_us = reply.get("start_board_time_us")
    total = float(reply.get("duration_s", duration_s))
    tty = bool(getattr(stream, "isatty", lambda: False)())
    async for note in client.telemetry(rate_hz):
        tr = note.get("trajectory")
        t_us = note.get("board_time_us")
        if isinstance(tr, Mapping) and "elapsed_s" in tr:
            elapsed = float(tr["elapsed_s"])
        elif isinstance(t_us, int | float) and isinstance(start_us, int | float):
            elapsed = (t_us - start_us) * 1e-6
        else:
            elapsed = 0.0
        err = tr.get("tracking_error_mm") if isinstance(tr, Mapping) else None
        worst = max((abs(e) for e in err if e is not None), default=None) if err else None
        line = _bar(elapsed / total if total > 0 else 1.0) + f"  {max(elapsed, 0.0):7.2f} s"
        if worst is not None:
            line += f"  worst error {worst:.3f} mm"
        stream.write(("\r" if tty else "") + line + ("" if tty else "\n"))
        stream.flush()
        ended = isinstance(tr, Mapping) and (tr.get("done") or tr.get("cancelled"))
        if ended or elapsed >= total or not note.get("moving", True):
            break
    if tty:
        stream.write("\n")
    final = await client.wait_until_arrived(max(total, 1.0) + 30.0)
    status = final.get("status", {})
    return bool(final.get("arrived")), status if isinstance(status, dict) else {}


def _run_cmd(args: argparse.Namespace) -> int:
    params = load_trajectory_file(args.file, args.interpolation)
    robot = None if args.robot_file is None else RobotDescription.from_toml(args.robot_file)
    traj = validate(params, args.max_speed_mm_s, robot)
    if args.dry_run:
        print(json.dumps(plan_dict(traj)) if args.json else format_plan(traj))
        return 0

    async def main() -> int:
        async with await CablectlClient.connect(args.socket or default_socket()) as client:
            done, status = await run_on_daemon(client, params, traj.duration_s)
            tr = status.get("trajectory")
            print(json.dumps(tr) if args.json else format_report(status))
            return 0 if done else 1

    return asyncio.run(main())
