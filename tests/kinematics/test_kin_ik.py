"""Inverse kinematics: convergence on random reachable targets, limits, unreachable targets."""

from __future__ import annotations

import numpy as np
import pytest

from cablectl.errors import UnreachableError, UsageError
from cablectl.kinematics import (
    RobotGeometry,
    actuator_lengths_to_arcs,
    arcs_to_actuator_lengths,
    arcs_to_curvature_vectors,
    tip_transform,
    within_limits,
)
from cablectl.kinematics.ik import solve_ik, solve_ik_batch
from cablectl.kinematics.workspace import sample_valid_arcs, sample_workspace

GEOMETRY = RobotGeometry()


def test_ten_thousand_random_reachable_targets() -> None:
    arcs = sample_valid_arcs(10_000, GEOMETRY, np.random.default_rng(2024))
    targets = tip_transform(arcs)[:, :3, 3]
    result = solve_ik_batch(targets, GEOMETRY)  # from the straight shape
    ok = result.converged
    assert ok.mean() >= 0.999
    # independent check of every converged solution: FK from its six cable lengths
    tips = tip_transform(actuator_lengths_to_arcs(result.lengths_m[ok], GEOMETRY))[:, :3, 3]
    assert np.max(np.linalg.norm(tips - targets[ok], axis=1)) < 1e-6
    assert np.all(within_limits(result.arcs[ok], GEOMETRY))
    assert np.all(result.positions_m[ok] >= 0.0)
    assert np.all(result.positions_m[ok] <= 0.150)
    assert np.all(result.arcs[ok][:, :, 1] * result.arcs[ok][:, :, 0] <= np.radians(120) + 1e-12)
    np.testing.assert_allclose(result.arcs[:, :, 0], np.broadcast_to([0.20, 0.22], (10_000, 2)))
    # the few that fail still report a configuration within the limits
    assert np.all(within_limits(result.arcs, GEOMETRY))


def test_single_target_solution_and_fields() -> None:
    arcs = np.array([[0.2, 3.0, 0.7], [0.22, 5.0, -2.0]])
    target = tip_transform(arcs)[:3, 3]
    result = solve_ik(target, GEOMETRY)
    assert result.converged
    assert result.tip_error_m < 1e-9
    np.testing.assert_allclose(result.tip_position_m, target, atol=1e-9)
    np.testing.assert_allclose(arcs_to_actuator_lengths(result.arcs, GEOMETRY), result.lengths_m)
    assert result.positions_m.shape == (6,)
    assert result.direction_error_rad is None
    assert result.iterations > 0
    # batch of one gives the same answer, and the solver is deterministic
    batch = solve_ik_batch(target[None], GEOMETRY)
    np.testing.assert_array_equal(batch.arcs[0], result.arcs)
    np.testing.assert_array_equal(solve_ik(target, GEOMETRY).arcs, result.arcs)


def test_stays_near_the_current_configuration() -> None:
    rng = np.random.default_rng(5)
    current = sample_valid_arcs(200, GEOMETRY, rng)
    tips = tip_transform(current)[:, :3, 3]
    targets = tips + rng.normal(0, 0.002, tips.shape)  # small moves
    moved = solve_ik_batch(targets, GEOMETRY, initial_arcs=current)
    fresh = solve_ik_batch(targets, GEOMETRY)
    q_cur = arcs_to_curvature_vectors(current)[:, :, 1:].reshape(-1, 4)
    ok = moved.converged & fresh.converged
    assert ok.mean() > 0.95
    d_moved = np.linalg.norm(
        arcs_to_curvature_vectors(moved.arcs)[:, :, 1:].reshape(-1, 4) - q_cur, axis=1
    )
    d_fresh = np.linalg.norm(
        arcs_to_curvature_vectors(fresh.arcs)[:, :, 1:].reshape(-1, 4) - q_cur, axis=1
    )
    # a 2 mm move needs well under 1/m of curvature change from the current shape
    assert np.median(d_moved[ok]) < 0.5
    assert np.all(d_moved[ok] <= d_fresh[ok] + 1e-6)


def test_direction_is_a_secondary_objective() -> None:
    arcs = sample_valid_arcs(300, GEOMETRY, np.random.default_rng(11))
    pose = tip_transform(arcs)
    targets, axes = pose[:, :3, 3], pose[:, :3, 2]
    with_dir = solve_ik_batch(targets, GEOMETRY, target_directions=axes)
    without = solve_ik_batch(targets, GEOMETRY, target_directions=axes * 0 + [0, 0, 1])
    assert with_dir.direction_error_rad is not None
    assert without.direction_error_rad is not None
    ok = with_dir.converged
    assert ok.mean() > 0.99  # the position is still met
    assert np.max(with_dir.tip_error_m[ok]) < 1e-6
    # the tip axis of the configuration the target came from is reachable along the
    # redundancy, so the solver finds it in most cases
    assert np.median(with_dir.direction_error_rad[ok]) < 1e-3
    assert np.median(with_dir.direction_error_rad) < np.median(
        np.arccos(
            np.clip(np.einsum("ij,ij->i", tip_transform(without.arcs)[:, :3, 2], axes), -1, 1)
        )
    )


def test_unreachable_above_the_straight_robot() -> None:
    with pytest.raises(UnreachableError) as info:
        solve_ik([0.0, 0.0, 0.5], GEOMETRY)
    nearest = np.array(info.value.nearest_position_m)
    np.testing.assert_allclose(nearest, [0.0, 0.0, 0.42], atol=1e-4)
    assert "nearest reachable point" in str(info.value)


def test_unreachable_lateral_target_reports_a_near_reachable_point() -> None:
    target = np.array([0.5, 0.1, 0.2])
    batch = solve_ik_batch(target, GEOMETRY)
    assert not batch.converged[0]
    assert within_limits(batch.arcs[0], GEOMETRY)
    np.testing.assert_allclose(tip_transform(batch.arcs[0])[:3, 3], batch.tip_position_m[0])
    cloud = sample_workspace(20_000, GEOMETRY, np.random.default_rng(1))
    best_sampled = np.min(np.linalg.norm(cloud - target, axis=1))
    assert batch.tip_error_m[0] <= best_sampled + 1e-3
    with pytest.raises(UnreachableError) as info:
        solve_ik(target, GEOMETRY)
    assert info.value.nearest_position_m is not None


def test_usage_errors() -> None:
    with pytest.raises(UsageError):
        solve_ik([0.0, 0.1], GEOMETRY)
    with pytest.raises(UsageError):
        solve_ik([0.0, 0.0, np.nan], GEOMETRY)
    with pytest.raises(UsageError):
        solve_ik([0.0, 0.0, 0.4], GEOMETRY, initial_arcs=np.zeros(6))
    with pytest.raises(UsageError):
        solve_ik([0.0, 0.0, 0.4], GEOMETRY, target_direction=[0.0, 0.0, 0.0])
