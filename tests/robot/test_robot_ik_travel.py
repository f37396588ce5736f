"""The N-segment IK within the actuators' travel: the answers the daemon's check accepts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cablectl.robot import checks
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.ik import solve_tip_position
from cablectl.robot.legacy import description_from_geometry

ROBOTS = Path(__file__).resolve().parents[2] / "examples" / "robots"


@pytest.mark.parametrize(
    "robot",
    [
        RobotDescription.from_toml(ROBOTS / "cablectl-3seg.toml"),
        description_from_geometry(end_stop_margin_mm=2.0),
    ],
    ids=["3seg", "2seg"],
)
def test_reachable_targets_inside_the_travel_are_solved_inside_it(
    robot: RobotDescription,
) -> None:
    rng = np.random.default_rng(2112)
    arcs = rk.sample_arcs(robot, rng, 6000)
    arcs = arcs[checks.within_travel(arcs, robot)][:1000]
    assert arcs.shape[0] == 1000
    tips = rk.tip_transform(arcs)[:, :3, 3]
    plain = solve_tip_position(tips, robot)
    result = solve_tip_position(tips, robot, within_travel=True)
    assert result.success_rate >= 0.999
    ok = result.converged
    assert np.all(result.error_m[ok] <= 1e-6)
    assert np.all(checks.within_travel(result.arcs[ok], robot))
    # without the travel term some answers leave it: the test tells the two apart
    assert not np.all(checks.within_travel(plain.arcs[plain.converged], robot))
