"""Kinematics benchmarks: batch forward kinematics and IK time per target.

Run: .venv/bin/python benchmarks/bench_kinematics.py [--quick]
"""

from __future__ import annotations

import sys
import time

import numpy as np

from cablectl.errors import UnreachableError
from cablectl.kinematics import (
    RobotGeometry,
    actuator_lengths_to_arcs,
    arcs_to_actuator_lengths,
    tip_transform,
)
from cablectl.kinematics.ik import solve_ik, solve_ik_batch
from cablectl.kinematics.workspace import sample_valid_arcs


def best_of(repeats: int, fn: object) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    quick = "--quick" in sys.argv
    geometry = RobotGeometry()
    rng = np.random.default_rng(0)
    n_fk = 100_000 if quick else 1_000_000
    arcs = sample_valid_arcs(n_fk, geometry, rng)
    lengths = arcs_to_actuator_lengths(arcs, geometry)

    def fk() -> None:
        tip_transform(actuator_lengths_to_arcs(lengths, geometry))

    t_fk = best_of(3, fk)
    print(
        f"forward kinematics, lengths -> arcs -> tip transform, {n_fk} configurations in one batch:"
    )
    print(f"  {t_fk:.3f} s  ({t_fk / n_fk * 1e9:.0f} ns per configuration; target < 1 s for 1e6)")
    t_arcs = best_of(3, lambda: tip_transform(arcs))
    print(f"  of which arcs -> tip transform: {t_arcs:.3f} s")

    # IK: single-target calls (what the daemon does), from the straight shape and from a
    # nearby current configuration
    n_single = 200 if quick else 1000
    cfg = sample_valid_arcs(n_single, geometry, np.random.default_rng(1))
    targets = tip_transform(cfg)[:, :3, 3]
    nearby = targets + np.random.default_rng(2).normal(0.0, 0.002, targets.shape)
    for label, goal, start in (
        ("single call, from straight", targets, None),
        ("single call, 2 mm move from current", nearby, cfg),
    ):
        per = []
        failed = 0
        for i in range(n_single):
            t0 = time.perf_counter()
            try:
                solve_ik(goal[i], geometry, initial_arcs=None if start is None else start[i])
            except UnreachableError:  # perturbed targets may leave the workspace
                failed += 1
            per.append(time.perf_counter() - t0)
        ms = np.array(per) * 1e3
        print(
            f"IK {label}: median {np.median(ms):.2f} ms, p99 {np.percentile(ms, 99):.2f} ms "
            f"({n_single} targets, {failed} unreachable)"
        )

    # IK batch-amortised
    n_batch = 2000 if quick else 10_000
    cfg = sample_valid_arcs(n_batch, geometry, np.random.default_rng(3))
    targets = tip_transform(cfg)[:, :3, 3]
    t0 = time.perf_counter()
    result = solve_ik_batch(targets, geometry)
    t_batch = time.perf_counter() - t0
    print(
        f"IK batch of {n_batch} from straight: {t_batch:.2f} s = {t_batch / n_batch * 1e3:.3f} ms "
        f"per target amortised; converged {result.converged.mean() * 100:.2f} % "
        f"(median {np.median(result.iterations):.0f} iterations, "
        f"max tip error of converged {result.tip_error_m[result.converged].max():.1e} m)"
    )


if __name__ == "__main__":
    main()
