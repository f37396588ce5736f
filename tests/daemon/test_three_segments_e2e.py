"""The three-segment, nine-cable robot end to end: client → daemon → pty → nine-channel board.

The emulator builds the robot and its board from ``examples/robots/cablectl-3seg.toml``
(the robot as drawn, linear SoftPots) and the daemon drives it from the same file
(``robot_file``), on the deterministic clock: the move times are on the board's clock.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from daemon_rig import Rig
from test_e2e_pty import slowest_axis_min_time_s

from cablectl.calibration.procedures import CalibrationError
from cablectl.calibration.procedures import Robot as CalibrationRobot
from cablectl.errors import ApiError
from cablectl.robot import kinematics as rk
from cablectl.rpc import ErrorCode

ARRIVAL_MM = 0.1


async def _settled_truth(rig: Rig, seconds: float = 0.3) -> tuple[float, ...]:
    await rig.sleep_emulated(seconds)
    return rig.emulator.truth().cable_lengths_mm


async def test_status_has_nine_axes_and_three_arcs(three_segment_rig: Rig) -> None:
    status = await three_segment_rig.client.get_status()
    assert status["board"]["channel_count"] == 9
    assert [a["index"] for a in status["axes"]] == list(range(9))
    assert len(status["arcs"]) == 3
    assert len(status["loop"]["rms_error_mm"]) == 9


async def test_wrong_counts_are_structured_errors_and_change_nothing(
    three_segment_rig: Rig,
) -> None:
    rig = three_segment_rig
    before = rig.emulator.truth().positions_mm
    with pytest.raises(ApiError) as exc:
        await rig.client.set_arcs([(2.0, 0.0), (3.0, 1.0)])  # a two-segment request
    assert exc.value.code == ErrorCode.INVALID_PARAMS
    assert exc.value.data == {"expected": 3, "got": 2}
    with pytest.raises(ApiError) as exc:
        await rig.client.set_cable_lengths([200.0] * 6)
    assert exc.value.code == ErrorCode.INVALID_PARAMS
    assert exc.value.data == {"expected": 9, "got": 6}
    await asyncio.sleep(0.2)
    assert rig.emulator.truth().positions_mm == pytest.approx(before, abs=0.05)


@pytest.mark.slow
async def test_three_segment_moves_arrive_coordinated_near_the_physical_minimum(
    three_segment_rig: Rig,
) -> None:
    """Bends of all three segments and back, then a tip target: board-clock time against
    the slowest axis's true travel at its true speed, true cable lengths against the goal."""
    rig = three_segment_rig
    for kappa_phi in (
        [(3.0, 0.5), (4.0, 2.5), (5.0, -1.0)],
        [(0.0, 0.0), (0.0, 0.0), (0.0, 0.0)],
        [(4.5, -2.0), (0.0, 0.0), (6.0, 1.0)],
    ):
        start = rig.emulator.truth().positions_mm
        reply = await rig.client.set_arcs(kappa_phi)
        done = await rig.client.wait_until_arrived(60)
        assert done["arrived"] is True
        true_lengths = await _settled_truth(rig)
        end = rig.emulator.truth().positions_mm
        t_min = slowest_axis_min_time_s(rig, start, end)
        duration = done["status"]["last_move"]["duration_s"]
        errors = [abs(t - g) for t, g in zip(true_lengths, reply["lengths_mm"], strict=True)]
        travel = max(abs(a - b) for a, b in zip(start, end, strict=True))
        print(
            f"3-seg move {kappa_phi}: {duration:.3f} s vs minimum {t_min:.3f} s "
            f"({duration / t_min:.3f}x), travel {travel:.1f} mm, "
            f"true cable error max {max(errors):.3f} mm"
        )
        assert travel >= 15.0
        assert duration <= 1.05 * t_min, (kappa_phi, duration, t_min)
        assert max(errors) <= ARRIVAL_MM, errors
        assert len(rig.emulator.truth().arcs) == 3
    target = np.array([0.06, -0.04, 0.55])
    reply = await rig.client.set_tip(target.tolist())
    assert (await rig.client.wait_until_arrived(60))["arrived"] is True
    await _settled_truth(rig)
    tip = np.array(rig.emulator.truth().tip_position_m)
    planned = rk.tip_transform(
        np.array([[a["s_m"], a["kappa_per_m"], a["phi_rad"]] for a in reply["arcs"]])
    )
    assert np.linalg.norm(planned[:3, 3] - target) < 1e-5
    print(f"3-seg tip target {target * 1e3} mm: true tip {tip * 1e3} mm")
    assert np.linalg.norm(tip - target) < 1e-3


@pytest.mark.slow
async def test_three_segment_trajectory_runs_on_the_board_clock(three_segment_rig: Rig) -> None:
    rig = three_segment_rig
    points = [
        {"t_s": 0.0, "arcs": [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]},
        {"t_s": 6.0, "arcs": [[1.5, 0.0], [2.0, 1.0], [3.0, -2.0]]},
        {"t_s": 12.0, "arcs": [[0.5, 1.0], [1.0, 0.0], [1.0, 0.0]]},
    ]
    reply = await rig.client.rpc.call("follow_trajectory", {"points": points})
    assert reply["points"] == 3
    done = await rig.client.wait_until_arrived(120)
    st = done["status"]
    assert done["arrived"] is True, (st["fault"], st["errors"], st["trajectory"], st["last_move"])
    tr = st["trajectory"]
    assert tr["done"] is True
    assert len(tr["max_abs_error_mm"]) == 9
    print(f"3-seg trajectory: max tracking error {max(tr['max_abs_error_mm']):.3f} mm")
    assert max(tr["max_abs_error_mm"]) < 1.0
    goal = (
        rk.cable_lengths(
            np.array([[0.2, 0.5, 1.0], [0.22, 1.0, 0.0], [0.18, 1.0, 0.0]]),
            rig.daemon.controller.robot,
        )
        * 1e3
    )
    true_lengths = await _settled_truth(rig)
    assert max(abs(t - g) for t, g in zip(true_lengths, goal, strict=True)) <= ARRIVAL_MM


async def test_two_segment_calibration_procedures_refuse_clearly(three_segment_rig: Rig) -> None:
    with pytest.raises(CalibrationError, match="two-segment"):
        await CalibrationRobot(three_segment_rig.client).geometry()
