"""End to end on the emulator (fast lockstep clock, fewer points than the defaults).

The daemon on the seeded built robot; ``calibrate sensors`` and ``calibrate model`` against
the emulator's instruments; the daemon uses the files at once; tips land where asked.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from cablectl.calibration.emulated import emulated_rig, tip_errors_mm
from cablectl.calibration.procedures import Robot
from cablectl.calibration.references import EmulatorReference
from cablectl.calibration.run import model_to_file, sensors_to_file
from cablectl.emulator import EmulatorParams
from cablectl.errors import ApiError

pytestmark = pytest.mark.slow


async def test_calibrate_sensors_and_model_on_the_emulator(tmp_path: Path) -> None:
    async with emulated_rig(EmulatorParams(seed=7)) as rig:
        robot = Robot(rig.client)
        ref = await EmulatorReference.connect(rig.control_socket, seed=3)
        try:
            sensors = await sensors_to_file(rig.client, ref, tmp_path / "s.toml", points=20)
            # the daemon measures the true rod positions now (it used the nominal map before)
            _, measured = await robot.samples(20)
            rods = np.abs(measured - np.array(rig.emulator.truth().positions_mm))
            assert rods.max() < 0.1, rods
            meta = tomllib.loads((tmp_path / "s.toml").read_text())["metadata"]
            assert meta["board_id"] == "454d5531"
            assert meta["reference"] == "emulator"
            assert (tmp_path / "s.png").stat().st_size > 1000
            assert sensors.board_s > 60  # a full turn of the cone at <= 5.7 mm/s

            model = await model_to_file(rig.client, ref, tmp_path / "m.toml", poses=28, seed=3)
            assert model.fit.rms_before_mm > 2.0
            assert model.fit.rms_after_mm < 0.3
            assert (tmp_path / "m.png").exists()
        finally:
            await ref.close()
        config = await rig.client.rpc.call("get_config")
        assert any(config["geometry"]["cable_length_offsets_m"])  # the fit is in force
        errors = await tip_errors_mm(rig, ([0.05, -0.02, 0.40], [-0.08, 0.06, 0.37]))
        assert max(errors) < 0.5, errors

        # a bad file is refused over the API and the calibration in force stays
        (tmp_path / "bad.toml").write_text("format = 'cablectl-calibration'\nversion = 1\n")
        with pytest.raises(ApiError, match="axis"):
            await rig.client.rpc.call("load_calibration", {"path": str(tmp_path / "bad.toml")})
        _, measured = await robot.samples(20)
        rods = np.abs(measured - np.array(rig.emulator.truth().positions_mm))
        assert rods.max() < 0.1
