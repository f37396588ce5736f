"""One actuator model: an IK answer is never refused by the daemon's target check.

The tips are reachable ones near an end stop (a cable within 3 mm of its usable travel's
end), where the IK's limits and the check's limits disagreed before: the IK solved against
``[slack_margin, stroke]`` and the check refused anything within 2 mm of either end.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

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


def test_a_corrected_target_beyond_the_models_edge_is_answered_by_its_nearest_shape() -> None:
    """A robot that sags outward and down (a tip correction of +3 mm in x, −2 mm in z): the
    tip of segment 1 bent alone (on the edge of the model's workspace) shifted back by the
    correction leaves the model's workspace, yet the real robot reaches it. The daemon
    answers with the model's nearest shape and reports the corrected tip's own miss, under
    a millimetre, instead of refusing the target."""
    from cablectl.calibration.correction import (
        TipCorrection,
        curvature_scale_per_m,
        ik_configurations,
    )
    from cablectl.calibration.procedures import correction_plan

    controller = Controller(DaemonConfig().synced())
    robot = controller.robot
    q = correction_plan(robot, 40, seed=3)
    residual = np.tile([3e-3, 0.0, -2e-3], (q.shape[0], 1))
    controller.correction = TipCorrection(q, residual * 1e3, curvature_scale_per_m(robot), 0.0)
    bent = np.array([[0.2, 2.0, 0.0], [0.22, 0.0, 0.0]])
    target = np.asarray(controller.tip_of(bent))
    # the shifted target is outside the model's workspace: the plain IK cannot reach it
    _, ok = ik_configurations((target - residual[0])[None, :], robot)
    assert not ok[0]
    solution = controller.solve_tip(target.tolist(), None, None)
    arcs, error_m = solution.arcs, solution.tip_error_m
    assert solution.correction_applied
    corrected = np.asarray(controller.tip_of(arcs)) + residual[0]
    assert np.linalg.norm(corrected - target) == pytest.approx(error_m, abs=1e-9)
    assert error_m < 1e-3
    assert bool(checks.within_travel(arcs, robot))
