"""End to end on the mechanical truth: the full calibration beats the SoftPots alone.

The emulator's seeded built robot (cable and hole errors of seed 7) as the mechanical robot
(gravity upright, elastic cables, joint friction), its SoftPots reading the rods right (what
the SoftPot calibration gives, without its sweep); few poses, fast lockstep clock.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

import cablectl.calibration.files as files
import cablectl.calibration.run as run_module
from cablectl.calibration.emulated import emulated_rig, tip_errors_mm
from cablectl.calibration.procedures import correction_targets
from cablectl.calibration.references import EmulatorReference
from cablectl.calibration.run import full_to_file
from cablectl.emulator import EmulatorParams
from cablectl.emulator.params import BuildErrorParams, SensorParams
from cablectl.kinematics import RobotGeometry

pytestmark = pytest.mark.slow


async def test_the_full_calibration_beats_the_softpots_alone_on_the_mechanical_robot(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # 30 poses are too few for the file check's 1 mm held-out RMS (1.5 mm here): judged on
    # held-out targets instead (the check itself: test_correction.py)
    for module in (files, run_module):
        monkeypatch.setattr(module, "MAX_MODEL_RMS_MM", 5.0)
    params = EmulatorParams(
        seed=7,
        truth="mech",
        build_errors=BuildErrorParams(softpot_offset_mm=0.0, softpot_gain_fraction=0.0),
        sensor=SensorParams(nonlinearity_mm=0.0),
    )
    # held out; as the benchmark's set_tip targets (70 % of the bend limits, 8 mm margin)
    goals = correction_targets(
        RobotGeometry(), 3, seed=123, bend_fraction=0.7, margin_mm=8.0
    ).tolist()
    async with emulated_rig(params) as rig:
        softpots_only = await tip_errors_mm(rig, goals)
        ref = await EmulatorReference.connect(rig.control_socket, seed=3)
        try:
            run = await full_to_file(
                rig.client, ref, tmp_path / "full.toml", correction_poses=30, seed=3
            )
        finally:
            await ref.close()
        calibration = tomllib.loads((tmp_path / "full.toml").read_text())["calibration"]
        assert calibration["model"] == "cc+correction"
        assert run.correction.rms_after_mm < run.correction.rms_before_mm
        full = await tip_errors_mm(rig, goals)
    assert float(np.median(softpots_only)) > 2.0, softpots_only  # the robot is not its model
    assert float(np.median(full)) < 0.5 * float(np.median(softpots_only)), (softpots_only, full)
    assert max(full) < max(softpots_only), (softpots_only, full)
