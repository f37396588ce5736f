"""The full calibration's tip correction on the mechanical truth alone: choices, in seconds.

    .venv/bin/python benchmarks/bench_correction.py [--mount upright|horizontal] [--seed 7]
        [--poses 300] [--bend-fraction F] [--pretension-mm 1.0] [--no-refit]
        [--plan-seed 7] [--target-seeds 7,8,9] [--targets 32]

What ``bench_calibration.py --truth mech --only-full`` measures in minutes, without the
daemon: the emulator's seeded built robot as the MuJoCo robot (``MechanicalModel``), its
actuators set to the positions the model (the drawing, every cable pretensioned) gives each
commanded configuration, ramped there (at most 0.1 mm and 300 N a step) and then settled for
0.6 s of the truth's steps (no SoftPots, position loop or reference noise). The correction poses are
the full calibration's (``correction_plan``, ``--bend-fraction`` of the limits), visited in
its order; the correction is fitted as ``full_to_file`` fits it (``--no-refit``: the
interpolant of four fifths of the poses, as before the refit on all of them); then each
target of the benchmark's sets (``bench_calibration.targets``: tips of random shapes within
70 % of the bend limits, held out) is solved through the correction and visited. Printed: the
held-out figures, and per target set the true tip's error (median, 90th percentile, max;
the worst three with each segment's bend over its limit, and whether a cable was slack).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from numpy.typing import NDArray

from bench_calibration import targets
from cablectl.calibration import procedures
from cablectl.calibration.correction import (
    curvature_scale_per_m,
    fit_correction,
    ik_configurations,
    model_tips_m,
    solve_corrected,
)
from cablectl.calibration.model_fit import pretensioned
from cablectl.emulator import EmulatorParams
from cablectl.emulator.mechanics import MechanicalModel, MechanicsParams
from cablectl.emulator.params import RobotModel
from cablectl.errors import UnreachableError
from cablectl.kinematics import RobotGeometry
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.legacy import as_description

FloatArray = NDArray[np.float64]
SETTLE_S = 0.6


def positions_mm(q: FloatArray, model: RobotDescription) -> FloatArray:
    """The actuator positions the model commands for a configuration (2N,)."""
    arcs = rk.u_to_arcs(rk.curvatures_to_u(q, model))
    out: FloatArray = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, model), model)
    return out


def main(args: argparse.Namespace) -> None:
    params = EmulatorParams(
        seed=args.seed, truth="mech", mechanics=MechanicsParams(mount=args.mount)
    )
    built = RobotModel.build(params)
    robot = built.description or as_description(built.geometry)
    mech = MechanicalModel(robot, params.mechanics)
    drawing = pretensioned(RobotGeometry(), args.pretension_mm)
    assert isinstance(drawing, RobotGeometry)
    model = as_description(drawing)
    cpu = time.process_time()

    def visit(q: FloatArray) -> tuple[FloatArray, bool]:
        mech.track(positions_mm(q, model), 0.0)  # ramped there
        mech.step(math.ceil(SETTLE_S / params.mechanics.timestep_s))
        state = mech.state()
        tip: FloatArray = state.tip_transform[:3, 3].copy()
        return tip, bool(state.slack.any())

    plan = procedures.correction_plan(
        model, args.poses, seed=args.plan_seed, bend_fraction=args.bend_fraction
    )
    visited = [visit(q) for q in plan]
    tips = np.array([tip for tip, _ in visited])
    slack = np.mean([s for _, s in visited])
    fit = fit_correction(
        plan,
        model_tips_m(plan, model),
        tips,
        curvature_scale_per_m(model),
        holdout_every=5,
        seed=args.plan_seed,
        refit_all=not args.no_refit,
    )
    print(
        f"seed {args.seed} built robot, mounted {args.mount}; {plan.shape[0]} correction poses "
        f"(bend fraction {args.bend_fraction:g}, pretension {args.pretension_mm:g} mm, "
        f"{'refitted on all' if not args.no_refit else 'four fifths fitted'}); a cable slack "
        f"at {100 * slack:.1f} % of them"
    )
    print(
        f"  held-out ({fit.holdout_after_mm.size} poses) tip RMS {fit.rms_before_mm:.2f} → "
        f"{fit.rms_after_mm:.3f} mm, max {fit.max_after_mm:.3f} mm; "
        f"{fit.correction.kernel} {fit.correction.smoothing:g}"
    )

    def solve(target: FloatArray) -> FloatArray:
        q, ok = ik_configurations(target[None, :], model)
        if not ok[0]:
            raise UnreachableError("no configuration within the travel")
        one: FloatArray = q[0]
        return one

    limits = rk.routed_model(model).max_curvature_per_m
    for seed in (int(s) for s in args.target_seeds.split(",")):
        errors = []
        worst: list[tuple[float, str]] = []
        for goal in np.array(targets(args.targets, seed)):
            try:
                q, _ = solve_corrected(goal, solve, fit.correction)
            except UnreachableError:
                errors.append(np.nan)
                continue
            tip, slack_there = visit(q)
            errors.append(1e3 * float(np.linalg.norm(tip - goal)))
            bends = np.hypot(q[0::2], q[1::2]) / limits
            where = "/".join(f"{b:.2f}" for b in bends) + (", slack" if slack_there else "")
            worst.append((errors[-1], where))
        e = np.array(errors)
        missed = int(np.isnan(e).sum())
        worst.sort(reverse=True)
        print(
            f"  targets seed {seed}: tip error median {np.nanmedian(e):.3f} mm, p90 "
            f"{np.nanpercentile(e, 90):.3f} mm, max {np.nanmax(e):.3f} mm"
            + (f" ({missed} unreachable)" if missed else "")
            + "; worst "
            + ", ".join(f"{v:.2f} mm ({w})" for v, w in worst[:3])
        )
    print(f"  {time.process_time() - cpu:.1f} s of CPU; MuJoCo instabilities {mech.instabilities}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--mount", choices=("upright", "hanging", "horizontal"), default="upright")
    parser.add_argument("--seed", type=int, default=7, help="the emulator's built robot")
    parser.add_argument("--poses", type=int, default=300)
    parser.add_argument("--bend-fraction", type=float, default=procedures.CORRECTION_BEND_FRACTION)
    parser.add_argument("--pretension-mm", type=float, default=1.0)
    parser.add_argument("--no-refit", action="store_true", help="the four-fifths interpolant")
    parser.add_argument("--plan-seed", type=int, default=7, help="the calibration's seed")
    parser.add_argument("--target-seeds", default="7,8,9")
    parser.add_argument("--targets", type=int, default=32)
    main(parser.parse_args())
