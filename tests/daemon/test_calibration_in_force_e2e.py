"""The calibrations in force: the config's ``model_file`` from the start, every board checked.

The emulator's robot as drawn (linear SoftPots): its true tip is the constant-curvature tip
of the lengths the loops reach. A full calibration file whose tip correction says the real
tip lands ``RESIDUAL_MM`` from the model's (a constant, which the RBF reproduces exactly):
a daemon that uses it aims that much short, so the true tip lands ``RESIDUAL_MM`` from the
target, and the same daemon without it (the drawing loaded) puts it on the target.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from daemon_rig import Rig, RigFactory

from cablectl.calibration.correction import (
    TipCorrection,
    curvature_scale_per_m,
    ik_configurations,
)
from cablectl.calibration.files import GeometryCalibrationInfo, model_file_text
from cablectl.calibration.procedures import Robot
from cablectl.control.calibration import Calibration, CalibrationMetadata
from cablectl.emulator import BoardParams
from cablectl.errors import ApiError
from cablectl.kinematics import RobotGeometry
from cablectl.robot import kinematics as rk
from cablectl.robot.legacy import as_description
from cablectl.rpc import REJECTED
from calibration_info import calibration_info

GEOMETRY = RobotGeometry()
ROBOT = as_description(GEOMETRY)
RESIDUAL_MM = np.array([6.0, -4.0, 0.0])
#: How far the true tip may settle from where the kinematics put it, mm (0.14 mm measured;
#: the residual is 7.2 mm).
SETTLE_MM = 0.5
EMULATOR_BOARD = "454d5531"
#: A tip target inside the workspace, where the two-segment robot's redundancy is wide.
GOAL_M = np.array([0.05, 0.02, 0.39])


def info(model: str, board: str | None = EMULATOR_BOARD) -> GeometryCalibrationInfo:
    """A constant tip residual's metadata (held-out RMS 0: the residual is exact)."""
    return calibration_info(model, rms_after_mm=0.0, board=board, poses=0, holdout_poses=2)


def constant_correction(goal: np.ndarray) -> TipCorrection:
    """The residual RESIDUAL_MM at the IK's answers for targets 10 mm around ``goal``."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    targets = np.vstack([goal, goal + 0.010 * corners])
    q, ok = ik_configurations(targets, ROBOT)
    assert ok.sum() >= 7
    q = q[ok]
    residuals = np.tile(RESIDUAL_MM, (q.shape[0], 1))
    return TipCorrection(q, residuals, curvature_scale_per_m(ROBOT), smoothing=0.0)


async def tip_after(
    rig: Rig, goal: np.ndarray, direction: tuple[float, ...] | None = None
) -> tuple[np.ndarray, dict[str, Any]]:
    """``set_tip``, settle; the true tip (m) and the reply."""
    reply = await rig.client.set_tip(goal.tolist(), direction)
    assert (await rig.client.wait_until_arrived(60))["arrived"]
    await rig.sleep_emulated(0.3)
    return np.array(rig.emulator.truth().tip_position_m), reply


def direction_of(arcs: list[dict[str, float]]) -> tuple[float, ...]:
    """The tip's z axis of a reply's shape."""
    shape = np.array([[a["s_m"], a["kappa_per_m"], a["phi_rad"]] for a in arcs])
    return tuple(float(v) for v in rk.tip_transform(shape)[:3, 2])


async def test_a_daemon_started_with_a_full_calibration_aims_set_tip_with_its_correction(
    tmp_path: Path, ideal_rig_with: RigFactory
) -> None:
    goal = GOAL_M
    full = tmp_path / "full.toml"
    full.write_text(model_file_text(GEOMETRY, info("cc+correction"), constant_correction(goal)))
    drawing = tmp_path / "drawing.toml"
    drawing.write_text(model_file_text(GEOMETRY, info("cc")))
    shifted = goal - RESIDUAL_MM * 1e-3  # where the model's tip must go
    async with ideal_rig_with(model_file=str(full)) as rig:
        status = await rig.client.get_status()
        assert status["model"] == {
            "kind": "cc+correction",
            "path": str(full),
            "source": "model_file",
            "board_ids": [EMULATOR_BOARD],
        }
        assert status["calibration_mismatch"] is None
        corrected, reply = await tip_after(rig, goal)
        assert reply["correction_applied"] is True
        assert reply["tip_error_m"] < 1e-5
        # a direction the corrected answer has: the same answer, the correction applied
        along = direction_of(reply["arcs"])
        aimed, along_reply = await tip_after(rig, goal, along)
        assert along_reply["correction_applied"] is True
        # pointing back toward -x from there takes another configuration of that tip (segment
        # 1 bent the other way), far from every pose of the correction: the model alone
        away, away_reply = await tip_after(rig, goal, (-1.0, 0.0, 0.0))
        assert away_reply["correction_applied"] is False
        await rig.client.rpc.call("load_geometry", {"path": str(drawing)})
        assert (await rig.client.get_status())["model"]["source"] == "load_geometry"
        plain, plain_reply = await tip_after(rig, goal)
        assert plain_reply["correction_applied"] is False
    assert np.linalg.norm(corrected - shifted) * 1e3 < SETTLE_MM, corrected - shifted
    assert np.linalg.norm(aimed - shifted) * 1e3 < SETTLE_MM, aimed - shifted
    assert np.linalg.norm(plain - goal) * 1e3 < SETTLE_MM, plain - goal
    assert np.linalg.norm(away - goal) * 1e3 < SETTLE_MM, away - goal
    # the two daemons' tips differ by the correction
    np.testing.assert_allclose((plain - corrected) * 1e3, RESIDUAL_MM, atol=2 * SETTLE_MM)
    print(
        "true tip minus where the model in force puts it, mm: corrected "
        f"{(corrected - shifted) * 1e3}, along {(aimed - shifted) * 1e3}, "
        f"away {(away - goal) * 1e3}, drawing {(plain - goal) * 1e3}"
    )


async def test_a_model_file_of_another_board_refuses_motion_when_the_board_connects(
    tmp_path: Path, ideal_rig_with: RigFactory
) -> None:
    other = tmp_path / "other.toml"
    other.write_text(model_file_text(GEOMETRY, info("cc", board="deadbeef")))
    good = tmp_path / "good.toml"
    good.write_text(model_file_text(GEOMETRY, info("cc")))
    async with ideal_rig_with(model_file=str(other)) as rig:
        status = await rig.client.get_status()
        mismatch = status["calibration_mismatch"]
        assert mismatch is not None
        for word in (str(other), "deadbeef", EMULATOR_BOARD, "load_geometry"):
            assert word in mismatch
        assert any(e["source"] == "calibration" for e in status["errors"])
        with pytest.raises(ApiError, match="deadbeef") as refused:
            await rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)])
        assert refused.value.code == REJECTED
        await rig.client.rpc.call("load_geometry", {"path": str(good)})
        assert (await rig.client.get_status())["calibration_mismatch"] is None
        await rig.client.set_arcs([(1.0, 0.0), (0.0, 0.0)])
        assert (await rig.client.wait_until_arrived(60))["arrived"]


def nominal_calibration(axes: int, boards: tuple[str, ...]) -> Calibration:
    """The nominal map of ``axes`` axes, as if measured on ``boards``."""
    meta = CalibrationMetadata(
        board_id=boards[0],
        board_ids=boards,
        created_utc="2026-12-18T17:00:00Z",
        method="test: the nominal map",
        reference="synthetic",
        points=20,
        residual_rms_mm=(0.01,) * axes,
        residual_max_mm=(0.02,) * axes,
    )
    return Calibration(Calibration.nominal(axes).axes, metadata=meta)


async def test_a_softpot_file_of_two_boards_is_checked_on_each_board(
    tmp_path: Path, two_uno_rig: Rig
) -> None:
    rig = two_uno_rig
    emulated = tuple(f"{BoardParams().build_id + b:08x}" for b in range(2))  # group.py's ids
    ids = await Robot(rig.client).board_ids()  # what calibrate sensors records
    assert ids == emulated
    axes = len((await rig.client.get_status())["axes"])
    other = tmp_path / "other.toml"
    other.write_text(nominal_calibration(axes, (emulated[0], "454d5599")).to_toml())
    with pytest.raises(ApiError, match="board 1") as refused:
        await rig.client.rpc.call("load_calibration", {"path": str(other)})
    assert refused.value.code == REJECTED
    assert "454d5599" in str(refused.value)
    assert emulated[1] in str(refused.value)
    assert (await rig.client.get_status())["sensor_calibration"]["source"] == "nominal"
    theirs = tmp_path / "theirs.toml"
    theirs.write_text(nominal_calibration(axes, emulated).to_toml())
    await rig.client.rpc.call("load_calibration", {"path": str(theirs)})
    status = await rig.client.get_status()
    assert status["sensor_calibration"] == {
        "path": str(theirs),
        "source": "load_calibration",
        "board_ids": list(emulated),
    }
    assert status["calibration_mismatch"] is None
