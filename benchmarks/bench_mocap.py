"""Motion-capture benchmark: the calibration models on the FTDCR v4 recordings.

Run: .venv/bin/python benchmarks/bench_mocap.py [--data DIR] [--models a,b] [--evals N]
[--ridges r1,r2] [--holdout-only] [--coverage]

Reads ``train.csv`` and ``val.csv`` from DIR (default ``../shared/reference/tdcr-mocap/
ftdcr_v4`` relative to the repository root, or ``$CABLECTL_MOCAP_DIR/ftdcr_v4``). The
single-tendon pulls (labels with ``tendon``: the other eight tendons pulled 10 mm, a
pretensioned regime the other patterns never visit) are left out of every fit unless
``--keep-tendon-pulls``. Per model of :mod:`cablectl.calibration.mocap`: a fit to the first
80 % of train (by time) scored on its last 20 % (the model-selection holdout: the choice of
model and ridge is made on it, not on the validation file), then a fit to all of train
scored once on the validation file (each fit starting from the previous model's where they
share parameters). A model with ``+residual`` reuses its physics stage's fits when that
model was fitted before it in the same run (list it first), and its ridge is chosen on the
holdout among ``--ridges``. ``--holdout-only``: the model-selection fits alone (no fit to
all of train, the validation file not read), for trying candidates without looking at it.
``--coverage``: afterwards, a diagnosis that fits on the validation file (never a choice):
each ``+residual`` model's residual fitted to all validation patterns but one, scored on it.
Prints the fit RMSE on train, the holdout RMSE, the validation RMSE, median and p95 (tip
position error, mm) and the time. Then the IK success rate of the
N-segment solver on reachable targets (1, 2 and 3 segments of FTDCR v4, and today's robot).
"""

from __future__ import annotations

import argparse
import os
import re
import time
from pathlib import Path

import numpy as np

from cablectl.calibration.mocap import (
    BENCHMARK_MODELS,
    DEFAULT_RESIDUAL_RIDGE,
    MocapFit,
    Recording,
    fit_recording,
    fit_residual,
    parse_mocap_model,
    physics_model,
    read_recording,
    select_samples,
    split_by_time,
)
from cablectl.robot import RobotDescription, description_from_geometry
from cablectl.robot import kinematics as rk
from cablectl.robot.ik import solve_tip_position

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "examples" / "robots" / "ftdcr-v4.toml"


def _default_data() -> Path:
    base = os.environ.get("CABLECTL_MOCAP_DIR")
    top = Path(base) if base else ROOT.parent / "shared" / "reference" / "tdcr-mocap"
    return top / "ftdcr_v4"


def _ik(count: int) -> None:
    full = RobotDescription.from_toml(ROBOT)
    robots = {
        f"ftdcr-v4, {n} segment(s)": RobotDescription(
            segments=full.segments[:n],
            cables=tuple(c for c in full.cables if c.ends_on_segment <= n),
        )
        for n in (1, 2, 3)
    }
    robots["cablectl-2seg"] = description_from_geometry()
    print(f"\nIK on {count} reachable targets each (tips of random valid shapes, seed 0):")
    print("| robot | success | mean iterations | time per target |")
    print("| --- | --- | --- | --- |")
    for name, robot in robots.items():
        targets = rk.tip_transform(rk.sample_arcs(robot, np.random.default_rng(0), count))
        t0 = time.perf_counter()
        result = solve_tip_position(targets[:, :3, 3], robot)
        dt = time.perf_counter() - t0
        print(
            f"| {name} | {100 * result.success_rate:.2f} % "
            f"({int(result.converged.sum())}/{count}) | {result.iterations.mean():.1f} | "
            f"{1e3 * dt / count:.3f} ms |"
        )


def _coverage(robot: RobotDescription, model: str, physics: MocapFit, val: Recording) -> None:
    """Diagnosis, after the choice: ``model``'s residual fitted on the validation file itself.

    On the physics fitted to train, the residual is fitted to all validation patterns but
    one and scored on that one, for every pattern (``_hold`` samples go with their pattern):
    how well the features predict three-segment bends when they have seen others.
    """
    patterns = np.array([re.sub(r"_hold$", "", lab) for lab in val.labels])

    def part(mask: np.ndarray) -> Recording:
        labels = tuple(lab for lab, k in zip(val.labels, mask, strict=True) if k)
        return Recording(val.timestamps_s[mask], labels, val.positions_mm[mask], val.tips_m[mask])

    print(f"\ncoverage check of {model} (diagnosis only: fitted on the validation file):")
    for ridge in (DEFAULT_RESIDUAL_RIDGE, 10 * DEFAULT_RESIDUAL_RIDGE):
        squares = 0.0
        for name in sorted(set(patterns)):
            out = patterns == name
            fit = fit_residual(robot, model, physics, part(~out), part(out), ridge)
            assert fit.validation is not None
            squares += fit.validation.rmse_mm**2 * int(out.sum())
        whole = fit_residual(robot, model, physics, val, None, ridge)
        rmse = float(np.sqrt(squares / patterns.size))
        print(
            f"ridge {ridge:g}: each of {len(set(patterns))} patterns predicted from the others "
            f"{rmse:.2f} mm RMSE; all fitted {whole.train.rmse_mm:.2f} mm"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=_default_data())
    parser.add_argument("--models", default=",".join(BENCHMARK_MODELS))
    parser.add_argument("--evals", type=int, default=100, help="least-squares iterations")
    parser.add_argument("--holdout", type=float, default=0.2, help="last fraction of train")
    parser.add_argument("--keep-tendon-pulls", action="store_true")
    parser.add_argument("--ik-targets", type=int, default=10000)
    parser.add_argument(
        "--ridges",
        default=",".join(str(r) for r in (1e-6, 1e-5, 1e-4, DEFAULT_RESIDUAL_RIDGE, 1e-2)),
        help="the +residual ridges to choose from on the holdout (comma-separated)",
    )
    parser.add_argument(
        "--holdout-only", action="store_true", help="fit the first 80 %% only, score the holdout"
    )
    parser.add_argument(
        "--coverage",
        action="store_true",
        help="then fit each +residual model's residual on the validation file's other patterns "
        "and score the one left out (a diagnosis, never a choice)",
    )
    args = parser.parse_args()
    robot = RobotDescription.from_toml(ROBOT)
    if not (args.data / "train.csv").exists():
        print(f"no recordings in {args.data}: pass --data or set CABLECTL_MOCAP_DIR")
        _ik(args.ik_targets)
        return 1
    start = time.perf_counter()
    train = read_recording(args.data / "train.csv", robot)
    val = None if args.holdout_only else read_recording(args.data / "val.csv", robot)
    every = train.tips_m.shape[0]
    if not args.keep_tendon_pulls:
        train = select_samples(train, exclude_labels=("tendon",))
    first, held = split_by_time(train, args.holdout)
    print(
        f"FTDCR v4: train {every} samples, {train.tips_m.shape[0]} fitted "
        f"({every - train.tips_m.shape[0]} single-tendon pulls left out), model selection on "
        f"its last {100 * args.holdout:.0f} % ({held.tips_m.shape[0]}), "
        f"validation {'not read' if val is None else val.tips_m.shape[0]}"
    )
    print(
        "| model | fit RMSE (train) | holdout RMSE (last 20 % of train) | validation RMSE "
        "| median | p95 | time |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    fits: dict[str, tuple[MocapFit, MocapFit | None]] = {}
    ridges = [float(r) for r in args.ridges.split(",")]
    for model in args.models.split(","):
        t0 = time.perf_counter()
        physics = physics_model(model)
        note = ""
        if "residual" in parse_mocap_model(model)[2] and physics in fits:
            # the physics stage as fitted for its own row; the ridge chosen on the holdout
            phys_sel, phys_full = fits[physics]
            tried = [fit_residual(robot, model, phys_sel, first, held, r) for r in ridges]
            score = [t.validation.rmse_mm if t.validation else np.inf for t in tried]
            best = int(np.argmin(score))
            sel = tried[best]
            full = None
            if phys_full is not None:
                full = fit_residual(robot, model, phys_full, train, val, ridges[best])
            note = f" (ridge {ridges[best]:g}; physics of its row)"
        else:
            # start where the richest fit tried so far whose name this model extends ended
            base = max(
                (m for m in fits if set(m.split("+")) <= set(model.split("+"))),
                key=len,
                default=None,
            )
            prev_sel, prev_full = fits[base] if base is not None else (None, None)
            sel = fit_recording(
                robot,
                first,
                validation=held,
                model=model,
                max_evaluations=args.evals,
                start=prev_sel,
            )
            full = None
            if val is not None:
                full = fit_recording(
                    robot,
                    train,
                    validation=val,
                    model=model,
                    max_evaluations=args.evals,
                    start=prev_full,
                )
        fits[model] = (sel, full)
        dt = time.perf_counter() - t0
        h = sel.validation
        assert h is not None
        if full is None:
            print(
                f"| {model}{note} | {sel.train.rmse_mm:.2f} mm (first 80 %) | {h.rmse_mm:.2f} mm "
                f"| | | | {dt:.0f} s |",
                flush=True,
            )
            continue
        v = full.validation
        assert v is not None
        print(
            f"| {model}{note} | {full.train.rmse_mm:.2f} mm | {h.rmse_mm:.2f} mm "
            f"| {v.rmse_mm:.2f} mm | {v.median_mm:.2f} mm | {v.p95_mm:.2f} mm | {dt:.0f} s |",
            flush=True,
        )
    print(f"total {time.perf_counter() - start:.0f} s")
    if args.coverage and val is not None:
        for model, (_, full) in fits.items():
            physics = physics_model(model)
            if full is not None and physics != model and physics in fits:
                phys_full = fits[physics][1]
                assert phys_full is not None
                _coverage(robot, model, phys_full, val)
    _ik(args.ik_targets)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
