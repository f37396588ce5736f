"""``cablectl kin forward|inverse`` and ``cablectl workspace``: kinematics from the shell.

Lengths are given and printed in millimetres (actuator-side cable lengths), tip positions
in metres; output is JSON on stdout. ``--robot-file`` takes a robot description (any number
of segments and cables: one length per cable); without it, today's robot (``--geometry``).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from cablectl.control.axes import StrokeLimitError
from cablectl.daemon.config import axis_map_of
from cablectl.errors import InvalidLengthsError, UnreachableError, UsageError
from cablectl.kinematics import (
    RobotGeometry,
    actuator_lengths_to_arcs,
    check_lengths,
    lengths_to_positions,
    solve_ik,
    tip_transform,
)
from cablectl.robot import checks
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.ik import solve_tip_position

_MM = 1e3


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``kin`` and ``workspace`` sub-commands."""
    kin = subparsers.add_parser("kin", help="forward and inverse kinematics (JSON output)")
    kin_sub = kin.add_subparsers(dest="kin_command", metavar="{forward,inverse}", required=True)

    forward = kin_sub.add_parser("forward", help="arc parameters and tip pose from cable lengths")
    forward.add_argument(
        "--lengths-mm",
        nargs="+",
        type=float,
        required=True,
        metavar="L",
        help="one actuator-side cable length per cable [mm] (today's robot: six, cables 1-3 "
        "segment 1, 4-6 segment 2)",
    )
    _add_geometry(forward)
    forward.set_defaults(handler=_forward)

    inverse = kin_sub.add_parser("inverse", help="cable lengths that put the tip at a point")
    inverse.add_argument("--tip-m", nargs=3, type=float, required=True, metavar=("X", "Y", "Z"))
    inverse.add_argument(
        "--direction",
        nargs=3,
        type=float,
        metavar=("DX", "DY", "DZ"),
        help="desired tip z-axis direction (secondary objective; position has priority)",
    )
    inverse.add_argument(
        "--from-lengths-mm",
        nargs="+",
        type=float,
        metavar="L",
        help="current cable lengths [mm]; the solution stays near this configuration",
    )
    _add_geometry(inverse)
    inverse.set_defaults(handler=_inverse)

    workspace = subparsers.add_parser("workspace", help="plot the reachable workspace to a PNG")
    workspace.add_argument("--out", required=True, help="PNG file to write")
    workspace.add_argument("--samples", type=int, default=20000, help="valid configurations")
    workspace.add_argument("--seed", type=int, default=0, help="random seed")
    _add_geometry(workspace)
    workspace.set_defaults(handler=_workspace)


def _add_geometry(parser: argparse.ArgumentParser) -> None:
    robot = parser.add_mutually_exclusive_group()
    robot.add_argument(
        "--geometry", metavar="FILE.toml", help="robot geometry (default: the prototype's)"
    )
    robot.add_argument(
        "--robot-file", metavar="ROBOT.toml", help="a robot description (examples/robots/)"
    )


def _description(args: argparse.Namespace) -> RobotDescription | None:
    path = getattr(args, "robot_file", None)
    return None if path is None else RobotDescription.from_toml(path)


def _lengths(values: list[float], count: int, flag: str) -> np.ndarray[Any, Any]:
    if len(values) != count:
        raise UsageError(f"{flag} takes one length per cable: {count}, got {len(values)}")
    lengths = np.asarray(values, dtype=np.float64) / _MM
    if not np.all(np.isfinite(lengths)) or np.any(lengths <= 0):
        raise UsageError("cable lengths must be positive and finite")
    return lengths


def _geometry(args: argparse.Namespace) -> RobotGeometry:
    path = getattr(args, "geometry", None)
    return RobotGeometry() if path is None else RobotGeometry.from_toml(path)


def _segments(arcs: np.ndarray[Any, Any]) -> list[dict[str, float]]:
    return [{"s_m": float(a[0]), "kappa_per_m": float(a[1]), "phi_rad": float(a[2])} for a in arcs]


def _print(payload: dict[str, Any]) -> None:
    json.dump(payload, sys.stdout, indent=2)
    sys.stdout.write("\n")


def _forward_described(args: argparse.Namespace, robot: RobotDescription) -> int:
    lengths_m = _lengths(args.lengths_mm, robot.cable_count, "--lengths-mm")
    # as below: no inextensible shape, exit 1; past the bend limit or the travel, flagged
    arcs = checks.check_lengths(lengths_m, robot, bend=False)
    broken = None
    try:
        checks.check_bends(arcs, robot)
        axis_map_of(robot).lengths_to_positions((lengths_m * _MM).tolist())  # the travel
    except (InvalidLengthsError, StrokeLimitError) as exc:
        broken = str(exc)
    positions_mm = rk.lengths_to_positions_mm(lengths_m, robot)
    tip = rk.tip_transform(arcs)
    _print(
        {
            "segments": _segments(arcs),
            "tip_transform": tip.tolist(),
            "tip_position_m": tip[:3, 3].tolist(),
            "positions_mm": positions_mm.tolist(),
            "within_limits": broken is None,
            "limit_broken": broken,
        }
    )
    return 0


def _inverse_described(args: argparse.Namespace, robot: RobotDescription) -> int:
    if args.direction is not None:
        raise UsageError("--direction needs today's two-segment robot (no --robot-file)")
    initial = None
    if args.from_lengths_mm is not None:
        start = _lengths(args.from_lengths_mm, robot.cable_count, "--from-lengths-mm")
        initial = rk.lengths_to_arcs(start, robot)[None]
    target = np.asarray(args.tip_m, dtype=np.float64)
    result = solve_tip_position(target[None], robot, initial_arcs=initial, within_travel=True)
    arcs = result.arcs[0]
    if not result.converged[0]:
        raise UnreachableError(
            "no shape within the bend limits and the actuators' travel reaches the target "
            f"(nearest found {result.error_m[0] * _MM:.3f} mm away)",
            nearest_position_m=rk.tip_transform(arcs)[:3, 3].tolist(),
        )
    lengths = rk.cable_lengths(arcs, robot)
    _print(
        {
            "lengths_mm": (lengths * _MM).tolist(),
            "positions_mm": rk.lengths_to_positions_mm(lengths, robot).tolist(),
            "segments": _segments(arcs),
            "tip_position_m": rk.tip_transform(arcs)[:3, 3].tolist(),
            "tip_error_m": float(result.error_m[0]),
            "iterations": int(result.iterations[0]),
        }
    )
    return 0


def _forward(args: argparse.Namespace) -> int:
    robot = _description(args)
    if robot is not None:
        return _forward_described(args, robot)
    geometry = _geometry(args)
    lengths_m = _lengths(args.lengths_mm, 6, "--lengths-mm")
    # lengths no inextensible shape takes (a stretched or slack backbone) have no answer:
    # InvalidLengthsError, exit status 1; a shape past a limit is answered and flagged
    arcs = check_lengths(lengths_m, geometry, bend=False, stroke=False)
    broken = None
    try:
        check_lengths(lengths_m, geometry)
    except InvalidLengthsError as exc:
        broken = str(exc)
    tip = tip_transform(arcs)
    _print(
        {
            "segments": _segments(arcs),
            "tip_transform": tip.tolist(),
            "tip_position_m": tip[:3, 3].tolist(),
            "positions_mm": (lengths_to_positions(lengths_m, geometry) * _MM).tolist(),
            "within_limits": broken is None,
            "limit_broken": broken,
        }
    )
    return 0


def _inverse(args: argparse.Namespace) -> int:
    robot = _description(args)
    if robot is not None:
        return _inverse_described(args, robot)
    geometry = _geometry(args)
    initial = None
    if args.from_lengths_mm is not None:
        start = _lengths(args.from_lengths_mm, 6, "--from-lengths-mm")
        initial = actuator_lengths_to_arcs(start, geometry)
    result = solve_ik(
        np.asarray(args.tip_m, dtype=np.float64),
        geometry,
        initial_arcs=initial,
        target_direction=None if args.direction is None else np.asarray(args.direction),
    )
    payload: dict[str, Any] = {
        "lengths_mm": (result.lengths_m * _MM).tolist(),
        "positions_mm": (result.positions_m * _MM).tolist(),
        "segments": _segments(result.arcs),
        "tip_position_m": result.tip_position_m.tolist(),
        "tip_error_m": result.tip_error_m,
        "iterations": result.iterations,
    }
    if result.direction_error_rad is not None:
        payload["direction_error_rad"] = result.direction_error_rad
    _print(payload)
    return 0


def _workspace(args: argparse.Namespace) -> int:
    from cablectl.kinematics.plot import save_workspace_png

    if args.samples < 1:
        raise UsageError("--samples must be >= 1")
    robot = _description(args)
    out = save_workspace_png(
        args.out,
        _geometry(args) if robot is None else robot,
        samples=args.samples,
        rng=np.random.default_rng(args.seed),
    )
    print(f"wrote {out}")
    return 0
