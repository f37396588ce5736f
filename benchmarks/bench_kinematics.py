"""Kinematics benchmarks: batch forward kinematics and IK time per target.

Run: .venv/bin/python benchmarks/bench_kinematics.py [--quick] [--repeats N]

Every figure is measured ``N`` times (default 5; 3 with ``--quick``) and the median of the
runs is printed, with the spread (min-max) beside it: the machine is shared, so single runs
are noisy. The load average before and after is printed too.

- FK: ``tip_transform(actuator_lengths_to_arcs(L))`` for 10^6 random valid configurations in
  one batch (target: < 1 s), and the ``arcs -> tip`` part alone.
- IK, single calls of ``solve_ik`` (what the daemon does per ``set_tip``): median and p99 per
  call over all targets of a run, for reachable targets from the straight shape, for 2 mm
  moves from the current configuration (split into reachable and unreachable: a 2 mm step
  from a boundary configuration can leave the workspace), for large moves (the tip of
  another random configuration, from the current one; all reachable, so a failure there
  is printed as "not found"), and for unreachable targets drawn in a box around the robot
  (those that raise ``UnreachableError``).
- IK batch: ``solve_ik_batch`` on 10^4 targets from the straight shape, time per target;
  and on the unreachable ones among random points in the box, time per target: what the
  nearest-point search costs (16 starts from a library of 16,384 configurations, each a
  Levenberg-Marquardt run of up to 60 iterations) on top of the restarts.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np

from cablectl.errors import UnreachableError
from cablectl.kinematics import (
    RobotGeometry,
    actuator_lengths_to_arcs,
    arcs_to_actuator_lengths,
    solve_ik,
    solve_ik_batch,
    tip_transform,
)
from cablectl.kinematics.workspace import sample_valid_arcs


def load() -> str:
    """The 1/5/15-minute load averages."""
    return "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def timed(fn: Callable[[], object]) -> float:
    """Wall time of one call [s]."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def spread(values: list[float], unit: str, fmt: str = ".3f") -> str:
    """``median (min-max) unit`` of the runs."""
    return (
        f"{statistics.median(values):{fmt}} {unit} (runs {min(values):{fmt}}-{max(values):{fmt}})"
    )


def single_calls(
    goals: np.ndarray, starts: np.ndarray | None, geometry: RobotGeometry
) -> tuple[list[float], list[float]]:
    """Per-call times [ms] of ``solve_ik``, split into (reached, unreachable)."""
    reached: list[float] = []
    unreachable: list[float] = []
    for i in range(goals.shape[0]):
        start = None if starts is None else starts[i]
        t0 = time.perf_counter()
        try:
            solve_ik(goals[i], geometry, initial_arcs=start)
        except UnreachableError:
            unreachable.append((time.perf_counter() - t0) * 1e3)
        else:
            reached.append((time.perf_counter() - t0) * 1e3)
    return reached, unreachable


def report_calls(label: str, runs: list[list[float]]) -> None:
    """Median of the per-run median and p99 of single-call times."""
    counts = {len(r) for r in runs}
    if not runs or min(counts) == 0:
        print(f"  {label}: no targets")
        return
    medians = [float(np.median(r)) for r in runs]
    p99s = [float(np.percentile(r, 99)) for r in runs]
    worst = max(max(r) for r in runs)
    print(
        f"  {label} ({len(runs[0])} targets): median {spread(medians, 'ms')}, "
        f"p99 {spread(p99s, 'ms', '.2f')}, max {worst:.2f} ms"
    )


def main() -> None:
    """Run the benchmarks and print the figures."""
    quick = "--quick" in sys.argv
    repeats = 3 if quick else 5
    if "--repeats" in sys.argv:
        repeats = int(sys.argv[sys.argv.index("--repeats") + 1])
    print(f"load average at start: {load()}  (2-core machine shared with other jobs)")
    coretype = os.environ.get("OPENBLAS_CORETYPE")
    print(f"OPENBLAS_CORETYPE={coretype!r}; numpy {np.__version__}; {repeats} runs per figure")
    geometry = RobotGeometry()

    n_fk = 100_000 if quick else 1_000_000
    arcs = sample_valid_arcs(n_fk, geometry, np.random.default_rng(0))
    lengths = arcs_to_actuator_lengths(arcs, geometry)
    fk = [
        timed(lambda: tip_transform(actuator_lengths_to_arcs(lengths, geometry)))
        for _ in range(repeats)
    ]
    tip_only = [timed(lambda: tip_transform(arcs)) for _ in range(repeats)]
    print(f"FK, six lengths -> arcs -> tip transform, {n_fk} configurations in one batch:")
    print(f"  total {spread(fk, 's')}  (target < 1 s for 1e6)")
    print(f"  of which arcs -> tip transform: {spread(tip_only, 's')}")
    single = lengths[0]
    t_one = statistics.median(
        timed(lambda: tip_transform(actuator_lengths_to_arcs(single, geometry))) for _ in range(200)
    )
    print(f"  one configuration (no batch): {t_one * 1e6:.0f} us")

    n_single = 200 if quick else 1000
    cfg = sample_valid_arcs(n_single, geometry, np.random.default_rng(1))
    targets = tip_transform(cfg)[:, :3, 3]
    nearby = targets + np.random.default_rng(2).normal(0.0, 0.002, targets.shape)
    box = np.random.default_rng(3).uniform([-0.5, -0.5, -0.1], [0.5, 0.5, 0.6], (4 * n_single, 3))
    solve_ik(targets[0], geometry)  # warm caches (seed library, routed model)
    straight_runs, nearby_ok_runs, nearby_bad_runs, box_bad_runs = [], [], [], []
    large_runs, not_found = [], []
    for _ in range(repeats):
        straight_runs.append(single_calls(targets, None, geometry)[0])
        ok, bad = single_calls(nearby, cfg, geometry)
        nearby_ok_runs.append(ok)
        nearby_bad_runs.append(bad)
        ok, bad = single_calls(targets[::-1], cfg, geometry)
        large_runs.append(ok)
        not_found.append(len(bad))
        box_bad_runs.append(single_calls(box[: n_single // 4], None, geometry)[1])
    print("IK, single solve_ik calls (per call; median/p99 over the targets, median of runs):")
    report_calls("reachable, from the straight shape", straight_runs)
    report_calls("reachable, 2 mm move from the current configuration", nearby_ok_runs)
    report_calls("unreachable, 2 mm move from the current configuration", nearby_bad_runs)
    report_calls("reachable, large move from the current configuration", large_runs)
    print(f"    (large moves not found: {max(not_found)} per run at most)")
    report_calls("unreachable, random points in a 1 x 1 x 0.7 m box", box_bad_runs)

    n_batch = 2000 if quick else 10_000
    cfg = sample_valid_arcs(n_batch, geometry, np.random.default_rng(3))
    targets = tip_transform(cfg)[:, :3, 3]
    times = []
    for _ in range(max(1, repeats // 2)):
        t0 = time.perf_counter()
        result = solve_ik_batch(targets, geometry)
        times.append((time.perf_counter() - t0) / n_batch * 1e3)
    print(
        f"IK batch of {n_batch} from straight: {spread(times, 'ms')} per target amortised; "
        f"converged {result.converged.mean() * 100:.2f} % "
        f"(median {np.median(result.iterations):.0f} iterations, "
        f"max tip error of converged {result.tip_error_m[result.converged].max():.1e} m)"
    )
    box_targets = np.random.default_rng(4).uniform([-0.5, -0.5, -0.1], [0.5, 0.5, 0.6], (4000, 3))
    missed = box_targets[~solve_ik_batch(box_targets, geometry).converged][: n_batch // 10]
    times = [
        timed(lambda: solve_ik_batch(missed, geometry)) / missed.shape[0] * 1e3
        for _ in range(max(1, repeats // 2))
    ]
    print(
        f"IK batch of {missed.shape[0]} unreachable box targets (nearest points): "
        f"{spread(times, 'ms')} per target"
    )
    print(f"load average at end: {load()}")


if __name__ == "__main__":
    main()
