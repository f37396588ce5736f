"""One actuator model: an IK answer is never refused by the daemon's target check.

The tips are reachable ones near an end stop (a cable within 3 mm of its usable travel's
end), where the IK's limits and the check's limits disagreed before: the IK solved against
``[slack_margin, stroke]`` and the check refused anything within 2 mm of either end.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.controller import Controller
from cablectl.kinematics.ik import solve_ik
from cablectl.robot import checks
from cablectl.robot import kinematics as rk
from cablectl.rpc import RpcError

THREE = str(Path(__file__).resolve().parents[2] / "examples/robots/cablectl-3seg.toml")


def _tips_near_an_end_stop(controller: Controller, count: int, seed: int) -> np.ndarray:
    robot = controller.robot
    m = rk.routed_model(robot)
    rng = np.random.default_rng(seed)
    tips: list[np.ndarray] = []
    while len(tips) < count:
        arcs = rk.sample_arcs(robot, rng, 4000)
        positions = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, robot), robot)
        lo, hi = m.usable_mm[:, 0], m.usable_mm[:, 1]
        inside = np.all((positions >= lo) & (positions <= hi), axis=-1)
        near = np.min(np.minimum(positions - lo, hi - positions), axis=-1) < 3.0
        pick = np.flatnonzero(inside & near)
        tips.extend(rk.tip_transform(arcs[pick])[:, :3, 3])
    return np.array(tips[:count])


def _refused(controller: Controller, arcs: np.ndarray) -> bool:
    try:
        controller.check_lengths((rk.cable_lengths(arcs, controller.robot) * 1e3).tolist())
    except RpcError:
        return True
    return False


def test_two_segment_ik_answers_near_end_stops_are_all_accepted() -> None:
    controller = Controller(DaemonConfig().synced())
    tips = _tips_near_an_end_stop(controller, 150, seed=21)
    refused = solved = 0
    old_refused = 0
    for tip in tips:
        solution = controller.solve_tip(tip.tolist(), None, None)
        arcs, error = solution.arcs, solution.tip_error_m
        solved += error < 1e-6
        refused += _refused(controller, arcs)
        # the same target through the IK with the geometry's own limits, as before
        old = solve_ik(tip, controller.geometry, tolerance_m=1e-6)
        old_refused += _refused(controller, np.asarray(old.arcs))
    assert solved == len(tips)
    assert refused == 0
    assert old_refused > 0  # the test tells the two actuator models apart


def test_three_segment_ik_answers_near_end_stops_are_all_accepted() -> None:
    controller = Controller(DaemonConfig(robot_file=THREE).synced())
    tips = _tips_near_an_end_stop(controller, 60, seed=22)
    solved = 0
    for tip in tips:
        solution = controller.solve_tip(tip.tolist(), None, None)
        arcs, error = solution.arcs, solution.tip_error_m
        solved += 1
        assert error < 1e-6
        assert bool(checks.within_travel(arcs, controller.robot))
        assert not _refused(controller, arcs)
    assert solved == len(tips)
