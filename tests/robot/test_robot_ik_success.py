"""IK success on reachable targets for 1, 2 and 3 segments, as the daemon solves them.

Targets are the tips of seeded random shapes inside the bend limits and the actuators'
usable travel (so a solution the daemon's target check accepts exists); a target counts as
solved when the answer's tip, recomputed here, is within 1 µm of it, every bend is within its
limit and every actuator within its travel. The quick tier samples 300 targets per robot,
``--full`` 2,000. The robots: ``cablectl-3seg.toml`` cut to its first one, two and three
segments, and the daemon's two-segment IK on today's robot (the ``[geometry]`` table).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cablectl.kinematics import RobotGeometry, solve_ik_batch, within_limits
from cablectl.robot import RobotDescription, checks, description_from_geometry
from cablectl.robot import kinematics as rk
from cablectl.robot.ik import solve_tip_position

THREE = RobotDescription.from_toml(
    Path(__file__).resolve().parents[2] / "examples" / "robots" / "cablectl-3seg.toml"
)
TOLERANCE_M = 1e-6


def _first_segments(n: int) -> RobotDescription:
    return RobotDescription(
        name=f"cablectl-{n}seg",
        segments=THREE.segments[:n],
        cables=tuple(c for c in THREE.cables if c.ends_on_segment <= n),
    )


def _reachable(robot: RobotDescription, count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shapes = np.empty((0, robot.segment_count, 3))
    while shapes.shape[0] < count:
        more = rk.sample_arcs(robot, rng, 2 * count)
        shapes = np.concatenate([shapes, more[checks.within_travel(more, robot)]])
    result: np.ndarray = rk.tip_transform(shapes[:count])[:, :3, 3]
    return result


def _report(name: str, solved: np.ndarray) -> None:
    count = solved.size
    print(f"IK {name}: {int(solved.sum())} of {count} reachable targets solved")
    # at least 99.9 %: no failure at all below 1,000 targets
    assert count - int(solved.sum()) <= count // 1000, f"{name}: {int(solved.sum())}/{count}"


COUNTS = [300, pytest.param(2000, marks=pytest.mark.slow)]


@pytest.mark.parametrize("count", COUNTS)
@pytest.mark.parametrize("segments", [1, 2, 3])
def test_the_n_segment_ik_solves_reachable_targets_inside_the_travel(
    segments: int, count: int
) -> None:
    robot = _first_segments(segments)
    targets = _reachable(robot, count, seed=100 + segments)
    result = solve_tip_position(targets, robot, tolerance_m=TOLERANCE_M, within_travel=True)
    reached = rk.tip_transform(result.arcs)[:, :3, 3]
    solved = (
        (np.linalg.norm(reached - targets, axis=1) <= TOLERANCE_M)
        & rk.within_bend_limits(result.arcs, robot)
        & checks.within_travel(result.arcs, robot)
        & np.all(np.abs(result.arcs[..., 0] - rk.routed_model(robot).rest_length_m) == 0, axis=1)
    )
    # what the IK reports agrees with what is checked here
    np.testing.assert_array_equal(result.converged, solved)
    _report(f"{segments} segment(s), N-segment IK", solved)


@pytest.mark.parametrize("count", COUNTS)
def test_the_two_segment_ik_of_todays_robot_solves_reachable_targets(count: int) -> None:
    # the daemon's limits for today's robot: its 2 mm end-stop margin on both ends
    geometry = RobotGeometry(slack_margin_m=0.002, stroke_m=0.148)
    robot = description_from_geometry(RobotGeometry(), end_stop_margin_mm=2.0)
    targets = _reachable(robot, count, seed=7)
    result = solve_ik_batch(targets, geometry, tolerance_m=TOLERANCE_M)
    reached = rk.tip_transform(result.arcs)[:, :3, 3]
    solved = (
        (np.linalg.norm(reached - targets, axis=1) <= TOLERANCE_M)
        & checks.within_travel(result.arcs, robot)
        & within_limits(result.arcs, geometry)
    )
    _report("2 segments, today's two-segment IK", solved)
