"""IK at the limits: targets that need a segment at its bend limit, nearest points."""

from __future__ import annotations

import numpy as np
import pytest

from cablectl.errors import UnreachableError
from cablectl.kinematics import RobotGeometry, tip_transform, within_limits
from cablectl.kinematics.ik import solve_ik, solve_ik_batch
from cablectl.kinematics.workspace import sample_valid_arcs

GEOMETRY = RobotGeometry()


def _segment2_at_its_bend_limit(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    kmax = GEOMETRY.arrays.max_curvature_per_m
    arcs = np.empty((n, 2, 3))
    arcs[:, :, 0] = GEOMETRY.arrays.rest_length_m
    arcs[:, 0, 1] = rng.uniform(0.0, 1.0, n) * kmax[0]
    arcs[:, 1, 1] = kmax[1]
    arcs[:, :, 2] = rng.uniform(-np.pi, np.pi, (n, 2))
    return arcs[within_limits(arcs, GEOMETRY)]


def test_targets_on_the_bend_limit_converge_from_a_nearby_start_without_restarts() -> None:
    arcs = _segment2_at_its_bend_limit(300, 9)
    assert arcs.shape[0] > 100
    targets = tip_transform(arcs)[:, :3, 3]
    start = arcs.copy()
    start[:, 1, 1] *= 0.97  # ~1-3 cm away, off the limit
    start[:, 1, 2] += 0.1
    result = solve_ik_batch(targets, GEOMETRY, initial_arcs=start, restarts=False)
    assert np.all(result.converged)
    assert np.max(result.tip_error_m) < 1e-9
    assert np.all(within_limits(result.arcs, GEOMETRY))
    bends = result.arcs[:, :, 1] * result.arcs[:, :, 0]
    assert np.all(bends <= np.radians(120) + 1e-12)
    # the single-target path as well
    for i in range(0, arcs.shape[0], 10):
        one = solve_ik(targets[i], GEOMETRY, initial_arcs=start[i])
        assert one.tip_error_m < 1e-9


@pytest.mark.parametrize("single", [False, True], ids=["batch", "single"])
def test_nearest_point_of_an_unreachable_target_is_no_farther_than_the_start(
    single: bool,
) -> None:
    # 5 mm steps from random configurations: some leave the workspace. The start is within
    # the limits and its tip is |step| away, so the nearest point found can be no farther.
    n = 300
    current = sample_valid_arcs(n, GEOMETRY, np.random.default_rng(31))
    tips = tip_transform(current)[:, :3, 3]
    targets = tips + np.random.default_rng(32).normal(0.0, 0.005, tips.shape)
    step = np.linalg.norm(targets - tips, axis=1)
    if single:
        errors, arcs, converged = [], [], []
        for i in range(n):
            try:
                r = solve_ik(targets[i], GEOMETRY, initial_arcs=current[i])
            except UnreachableError as exc:
                nearest = np.array(exc.nearest_position_m or [np.nan] * 3)
                errors.append(float(np.linalg.norm(nearest - targets[i])))
                converged.append(False)
            else:
                errors.append(r.tip_error_m)
                converged.append(True)
                arcs.append(r.arcs)
        error = np.array(errors)
        ok = np.array(converged)
    else:
        result = solve_ik_batch(targets, GEOMETRY, initial_arcs=current)
        assert np.all(within_limits(result.arcs, GEOMETRY))
        np.testing.assert_allclose(
            tip_transform(result.arcs)[:, :3, 3], result.tip_position_m, atol=1e-12
        )
        error, ok = result.tip_error_m, result.converged
    assert 5 <= np.count_nonzero(~ok) < n // 4  # the case under test occurs
    assert np.all(error[~ok] <= step[~ok] + 1e-12)
    assert np.all(error[ok] < 1e-9)


def test_reachable_targets_of_a_tight_stroke_geometry_are_found_with_restarts() -> None:
    # 30 mm of stroke: many first attempts end on a stroke limit and need a seed
    tight = RobotGeometry(stroke_m=0.03, zero_position_m=0.015)
    arcs = sample_valid_arcs(300, tight, np.random.default_rng(5))
    targets = tip_transform(arcs)[:, :3, 3]
    batch = solve_ik_batch(targets, tight)
    assert np.all(batch.converged)
    assert np.all(within_limits(batch.arcs, tight))
    first = solve_ik_batch(targets, tight, restarts=False)
    assert not np.all(first.converged)  # the restarts are what this test is about
    for i in range(targets.shape[0]):
        assert solve_ik(targets[i], tight).tip_error_m < 1e-9


def test_large_moves_from_the_current_configuration_find_every_reachable_target() -> None:
    # the daemon's case: start (and stay near) the current shape, go anywhere reachable
    n = 1000
    current = sample_valid_arcs(n, GEOMETRY, np.random.default_rng(1))
    targets = tip_transform(current)[::-1, :3, 3]  # the tip of another configuration
    result = solve_ik_batch(targets, GEOMETRY, initial_arcs=current)
    assert np.all(result.converged)
    assert np.all(within_limits(result.arcs, GEOMETRY))
    first = solve_ik_batch(targets, GEOMETRY, initial_arcs=current, restarts=False)
    assert np.count_nonzero(~first.converged) >= 5  # restarts are needed here
    for i in np.nonzero(~first.converged)[0]:
        assert solve_ik(targets[i], GEOMETRY, initial_arcs=current[i]).tip_error_m < 1e-9
