"""Motion-capture benchmark: every calibration model on the FTDCR v4 recordings.

Run: .venv/bin/python benchmarks/bench_mocap.py [--data DIR] [--models a,b] [--evals N]

Reads ``train.csv`` and ``val.csv`` from DIR (default ``../shared/reference/tdcr-mocap/
ftdcr_v4`` relative to the repository root, or ``$CABLECTL_MOCAP_DIR/ftdcr_v4``), fits each
model of :mod:`cablectl.calibration.mocap` to train (each starting from the previous fit
where they share parameters) and prints per model the fit RMSE on train and the validation
RMSE, median and p95 (tip position error, mm), the number of model evaluations and the
time. Then the IK success rate of the N-segment solver on reachable targets (1, 2 and 3
segments of FTDCR v4, and today's robot).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from cablectl.calibration.mocap import MODELS, MocapFit, fit_recording, read_recording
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=_default_data())
    parser.add_argument("--models", default=",".join(MODELS))
    parser.add_argument("--evals", type=int, default=100, help="least-squares iterations")
    parser.add_argument(
        "--statics-evals", type=int, default=40, help="iterations of the (slow) statics models"
    )
    parser.add_argument("--ik-targets", type=int, default=10000)
    args = parser.parse_args()
    robot = RobotDescription.from_toml(ROBOT)
    if not (args.data / "train.csv").exists():
        print(f"no recordings in {args.data}: pass --data or set CABLECTL_MOCAP_DIR")
        _ik(args.ik_targets)
        return 1
    train = read_recording(args.data / "train.csv", robot)
    val = read_recording(args.data / "val.csv", robot)
    print(f"FTDCR v4: train {train.tips_m.shape[0]} samples, validation {val.tips_m.shape[0]}")
    print("| model | fit RMSE (train) | validation RMSE | median | p95 | evaluations | time |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    previous: MocapFit | None = None
    for model in args.models.split(","):
        t0 = time.perf_counter()
        fit = fit_recording(
            robot,
            train,
            validation=val,
            model=model,
            max_evaluations=args.statics_evals if model.startswith("statics") else args.evals,
            start=previous,
        )
        dt = time.perf_counter() - t0
        previous = fit
        v = fit.validation
        assert v is not None
        print(
            f"| {model} | {fit.train.rmse_mm:.2f} mm | {v.rmse_mm:.2f} mm | "
            f"{v.median_mm:.2f} mm | {v.p95_mm:.2f} mm | {fit.evaluations} | {dt:.0f} s |",
            flush=True,
        )
    _ik(args.ik_targets)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
