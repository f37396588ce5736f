"""``cablectl demo``: emulator + daemon + a scripted sequence of moves."""

from __future__ import annotations

import argparse
import asyncio

from cablectl.cli.emulator import add_truth_arguments, mechanics_from_args, truth_from_args


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``demo`` command."""
    p = subparsers.add_parser(
        "demo",
        help="run the daemon on the emulator through a scripted sequence",
        description="Start the emulator (pty, fast clock) and the daemon, run a sequence (bend "
        "each segment, an S-shape, a tip target, straight) on the uncalibrated built robot, "
        "calibrate the SoftPots and the model, run it again; print target vs reached and the "
        "tip error before vs after.",
    )
    p.add_argument("--seed", type=int, default=7, help="emulator seed (noise, built robot)")
    p.add_argument(
        "--robot-file",
        metavar="ROBOT.toml",
        help="run the demo on this robot description (examples/robots/): its boards, a "
        "sequence for its segments, both calibrations; on its constant-curvature truth "
        "unless --truth mech (the full calibration of a three-segment mechanical robot needs "
        "more poses than the demo visits)",
    )
    add_truth_arguments(p)
    p.add_argument("--verbose", action="store_true", help="show the daemon's log")
    p.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from cablectl.demo import run_demo, run_robot_file_demo
    from cablectl.service import configure_logging

    configure_logging(json=False, level="info" if args.verbose else "error")
    mechanics = mechanics_from_args(args)
    if args.robot_file is not None:
        results = asyncio.run(
            run_robot_file_demo(
                args.robot_file,
                seed=args.seed,
                truth=args.truth or "cc",
                mechanics=mechanics,
            )
        )
    else:
        results = asyncio.run(
            run_demo(seed=args.seed, truth=truth_from_args(args), mechanics=mechanics)
        )
    return 0 if all(r.arrived for r in results) else 1
