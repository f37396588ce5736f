"""``cablectl calibrate sensors|model``: calibrate the SoftPots or the robot model.

Both drive the robot through the daemon (``--socket``), read a reference (``--reference``:
``emulator:CONTROL_SOCKET``, ``manual``, ``csv:FILE``, or for the sensors ``hardstops``),
fit, write ``--out`` atomically with its metadata and a residual plot beside it (``.png``),
and make the running daemon use it at once (``load_calibration`` / ``load_geometry``).

``calibrate model --robot-file ROBOT --reference csv:FILE [--validate csv:FILE] --out OUT``
needs no daemon: it fits the robot description to a motion-capture recording and writes the
fitted description to OUT and the errors (RMSE, median, p95) as JSON beside it.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``cablectl calibrate``."""
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate the SoftPots (sensors) or the robot model (model)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="what", metavar="sensors|model", required=True)
    for name, help_text in (
        ("sensors", "sweep all axes together through valid shapes; fit raw → mm per axis"),
        ("model", "visit poses over the workspace; fit cable offsets and hole radii/angles"),
    ):
        q = sub.add_parser(name, help=help_text)
        q.add_argument("--socket", metavar="PATH", default=None, help="daemon socket")
        q.add_argument(
            "--reference",
            required=True,
            metavar="REF",
            help="emulator:CONTROL_SOCKET | manual | csv:FILE"
            + (" | hardstops" if name == "sensors" else ""),
        )
        q.add_argument("--out", required=True, metavar="FILE", help="calibration file to write")
        q.add_argument("--seed", type=int, default=0, help="seed of the reference noise / poses")
        q.add_argument("--no-load", action="store_true", help="write the file only")
        q.add_argument("--no-progress", action="store_true", help="no progress bar")
        if name == "sensors":
            q.add_argument(
                "--points", type=int, default=22, help="points on the cone (default 22; +4 radial)"
            )
            q.add_argument(
                "--yes",
                action="store_true",
                help="hardstops: confirm driving each rod into its end stops",
            )
        else:
            q.add_argument(
                "--poses",
                type=int,
                default=None,
                help="poses (default 40; more for a robot with more cables: 4/3 per parameter)",
            )
            q.add_argument(
                "--full",
                action="store_true",
                help="the full calibration: the drawing with its cables pretensioned, and a "
                "tip correction learned at --correction-poses IK poses (for a robot that is "
                "not constant curvature; file model cc+correction)",
            )
            q.add_argument(
                "--correction-poses",
                type=int,
                default=None,
                metavar="N",
                help="with --full: correction poses (default 300; a fifth held out)",
            )
            q.add_argument(
                "--pretension-mm",
                type=float,
                default=None,
                metavar="MM",
                help="with --full: pull every cable this much further than the shape needs, "
                "so none goes slack (default 1.0)",
            )
            q.add_argument(
                "--robot-file",
                metavar="ROBOT",
                default=None,
                help="fit this robot description to a motion-capture recording "
                "(--reference csv:FILE; no daemon)",
            )
            q.add_argument(
                "--validate", metavar="csv:FILE", default=None, help="held-out recording"
            )
            q.add_argument(
                "--model",
                default=None,
                help="with --robot-file: BASE[+OPTION...], BASE one of cc, cc-inextensible, "
                "cc-cable, linear, statics; OPTIONs routing, coupling, friction, gravity, links, "
                "hysteresis, measured, slack, release, bendplay, residual and the residual's "
                "memory, loadrelease, creep, bendmemory, capstan (default "
                "linear+links+hysteresis+measured+release+residual+bendmemory+capstan; see "
                "calibration/mocap.py)",
            )
            q.add_argument(
                "--exclude-label",
                action="append",
                default=[],
                metavar="TEXT",
                help="with --robot-file: leave the reference's samples whose pattern_label "
                "contains TEXT out of the fit (repeatable; e.g. tendon)",
            )
            q.add_argument(
                "--max-evaluations",
                type=int,
                default=100,
                help="with --robot-file: least-squares iterations (default 100)",
            )
        q.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    if getattr(args, "robot_file", None) is not None:
        return _mocap(args)
    if getattr(args, "validate", None) is not None:
        from cablectl.errors import UsageError

        raise UsageError("--validate needs --robot-file (a motion-capture fit)")
    for flag in ("correction_poses", "pretension_mm"):
        if getattr(args, flag, None) is not None and not args.full:
            from cablectl.errors import UsageError

            raise UsageError(f"--{flag.replace('_', '-')} needs --full")
    return asyncio.run(_calibrate(args))


def _mocap(args: argparse.Namespace) -> int:
    from cablectl.calibration.mocap_run import mocap_to_file

    run = mocap_to_file(
        args.robot_file,
        args.reference,
        args.out,
        validate=args.validate,
        max_evaluations=args.max_evaluations,
        exclude_labels=tuple(args.exclude_label),
        **({} if args.model is None else {"model": args.model}),
    )
    f = run.fit
    line = (
        f"wrote {run.out} and {run.report}: model {f.model}, "
        f"fit RMSE {f.train.rmse_mm:.2f} mm on {f.train.count} samples"
    )
    if f.validation is not None:
        v = f.validation
        line += (
            f"; held out ({v.count}): RMSE {v.rmse_mm:.2f} mm, median {v.median_mm:.2f} mm, "
            f"p95 {v.p95_mm:.2f} mm"
        )
    print(line)
    return 0


async def _calibrate(args: argparse.Namespace) -> int:
    from cablectl.calibration.procedures import progress_callback
    from cablectl.calibration.references import parse_reference
    from cablectl.calibration.run import (
        DEFAULT_CORRECTION_POSES,
        DEFAULT_PRETENSION_MM,
        full_to_file,
        model_to_file,
        sensors_to_file,
    )
    from cablectl.client import CablectlClient
    from cablectl.errors import UsageError

    if args.reference == "hardstops":
        if args.what == "model":
            raise UsageError("the model needs a tip reference (emulator:, manual, csv:)")
        if not args.yes:
            raise UsageError(
                "hardstops drives every rod into its end stops (up to ~2 mm of cable tension "
                "at each stop); check the robot is clear and add --yes"
            )
    reference = await parse_reference(args.reference, seed=args.seed)
    update, close = progress_callback(
        f"calibrate {args.what}", enabled=False if args.no_progress else None
    )
    try:
        async with await CablectlClient.connect(args.socket) as client:
            if args.what == "sensors":
                if reference is None:
                    from cablectl.calibration.hardstops import hardstops_to_file

                    hs = await hardstops_to_file(client, args.out, progress=update)
                    close()
                    print(f"wrote {args.out} (hardstops, {hs.board_s:.0f} s on the robot)")
                    return 0
                run = await sensors_to_file(
                    client,
                    reference,
                    args.out,
                    points=args.points,
                    load=not args.no_load,
                    progress=update,
                )
                close()
                rms = ", ".join(f"{f.rms_mm * 1e3:.1f}" for f in run.fits)
                print(
                    f"wrote {args.out}: {run.raw.shape[0]} points, residual RMS per axis "
                    f"{rms} µm; {run.board_s:.0f} s on the robot"
                    + ("" if args.no_load else "; the daemon uses it now")
                    + _keep_hint("axes.calibration_file", args.out)
                )
                return 0
            assert reference is not None  # hardstops was refused above
            if args.full:
                frun = await full_to_file(
                    client,
                    reference,
                    args.out,
                    poses=args.poses,
                    correction_poses=args.correction_poses or DEFAULT_CORRECTION_POSES,
                    pretension_mm=DEFAULT_PRETENSION_MM
                    if args.pretension_mm is None
                    else args.pretension_mm,
                    seed=args.seed,
                    load=not args.no_load,
                    progress=update,
                )
                close()
                c = frun.correction
                print(
                    f"wrote {args.out}: {c.correction.points_q.shape[0]} correction poses "
                    f"(a fit on {c.fit_residuals_mm.size} judged on the other "
                    f"{c.holdout_after_mm.size}): tip RMS {c.rms_before_mm:.2f} mm "
                    f"(the model) → {c.rms_after_mm:.3f} mm (max {c.max_after_mm:.3f} "
                    f"mm); {frun.board_s:.0f} s on the robot"
                    + ("" if args.no_load else "; the daemon uses it now")
                    + _keep_hint("model_file", args.out)
                )
                return 0
            mrun = await model_to_file(
                client,
                reference,
                args.out,
                poses=args.poses,
                seed=args.seed,
                load=not args.no_load,
                progress=update,
            )
            close()
            f = mrun.fit
            print(
                f"wrote {args.out}: {f.fit_residuals_mm.size} poses fitted, "
                f"{f.holdout_after_mm.size} held out: tip RMS {f.rms_before_mm:.2f} mm → "
                f"{f.rms_after_mm:.3f} mm (max {f.max_after_mm:.3f} mm); "
                f"{mrun.board_s:.0f} s on the robot"
                + ("" if args.no_load else "; the daemon uses it now")
                + _keep_hint("model_file", args.out)
            )
            return 0
    finally:
        close()
        if reference is not None:
            await reference.close()
        sys.stderr.flush()


def _keep_hint(key: str, path: object) -> str:
    """How to keep a calibration over the daemon's restarts (its config's setting)."""
    return f' (set {key} = "{os.path.abspath(str(path))}" in its config to keep it)'
