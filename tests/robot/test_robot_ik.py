"""Tip-position IK on 1, 2 and 3 segments: success on reachable targets, limits, redundancy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cablectl.errors import UnreachableError
from cablectl.robot import RobotDescription, description_from_geometry
from cablectl.robot import kinematics as rk
from cablectl.robot.ik import solve_tip_position, solve_tip_position_one

FTDCR = Path(__file__).resolve().parents[2] / "examples" / "robots" / "ftdcr-v4.toml"


def _first_segments(robot: RobotDescription, n: int) -> RobotDescription:
    return RobotDescription(
        segments=robot.segments[:n],
        cables=tuple(c for c in robot.cables if c.ends_on_segment <= n),
    )


ROBOTS = {
    "ftdcr-1": _first_segments(RobotDescription.from_toml(FTDCR), 1),
    "ftdcr-2": _first_segments(RobotDescription.from_toml(FTDCR), 2),
    "ftdcr-3": RobotDescription.from_toml(FTDCR),
    "cablectl-2": description_from_geometry(),
}


@pytest.mark.parametrize("name", list(ROBOTS))
def test_reachable_targets_are_reached(name: str) -> None:
    robot = ROBOTS[name]
    rng = np.random.default_rng(2024)
    shapes = rk.sample_arcs(robot, rng, 2000)
    targets = rk.tip_transform(shapes)[:, :3, 3]
    result = solve_tip_position(targets, robot)
    assert result.success_rate >= 0.999, f"{name}: {result.success_rate:.4f}"
    reached = rk.tip_transform(result.arcs)[:, :3, 3]
    ok = result.converged
    assert np.all(np.linalg.norm(reached[ok] - targets[ok], axis=1) <= 1e-6)
    assert rk.within_bend_limits(result.arcs, robot).all()
    np.testing.assert_array_equal(
        result.arcs[..., 0],
        np.broadcast_to(rk.routed_model(robot).rest_length_m, result.arcs.shape[:-1]),
    )


def test_nullspace_term_pulls_toward_the_comfort_posture() -> None:
    robot = ROBOTS["ftdcr-3"]
    rng = np.random.default_rng(5)
    targets = rk.tip_transform(rk.sample_arcs(robot, rng, 300))[:, :3, 3]
    start = rk.sample_arcs(robot, rng, 300)
    with_term = solve_tip_position(targets, robot, initial_arcs=start, nullspace_gain=0.05)
    without = solve_tip_position(targets, robot, initial_arcs=start, nullspace_gain=0.0)
    both = with_term.converged & without.converged
    assert both.mean() > 0.99
    bend_with = np.linalg.norm(rk.arcs_to_u(with_term.arcs)[..., 1:], axis=(-1, -2))
    bend_without = np.linalg.norm(rk.arcs_to_u(without.arcs)[..., 1:], axis=(-1, -2))
    # toward straight (the default comfort posture): less total curvature on most targets
    assert np.mean(bend_with[both] < bend_without[both] - 1e-9) > 0.6


def test_unreachable_target_raises_with_nearest() -> None:
    robot = ROBOTS["ftdcr-3"]
    with pytest.raises(UnreachableError) as info:
        solve_tip_position_one([0.0, 0.0, 1.0], robot)
    assert info.value.nearest_position_m is not None
    nearest = np.array(info.value.nearest_position_m)
    assert nearest[2] == pytest.approx(sum(s.rest_length_m for s in robot.segments), abs=1e-6)


def test_one_target_matches_batch() -> None:
    robot = ROBOTS["cablectl-2"]
    shape = rk.sample_arcs(robot, np.random.default_rng(9), 1)[0]
    target = rk.tip_transform(shape)[:3, 3]
    arcs = solve_tip_position_one(target, robot)
    np.testing.assert_allclose(rk.tip_transform(arcs)[:3, 3], target, atol=1e-6)
