"""The config's ``model_file``: checked at start as ``load_geometry`` checks, or no start."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cablectl.calibration.correction import TipCorrection
from cablectl.calibration.files import GeometryCalibrationInfo, model_file_text
from cablectl.daemon.app import Daemon
from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.controller import Controller
from cablectl.emulator import EmulatorParams
from cablectl.emulator.params import RobotModel
from cablectl.errors import ConfigError
from cablectl.kinematics import RobotGeometry
from calibration_info import calibration_info

ROBOTS = Path(__file__).resolve().parents[2] / "examples" / "robots"


def info(model: str = "cc", **update: Any) -> GeometryCalibrationInfo:
    """The metadata of a model file on the emulator's board 0."""
    return calibration_info(model, **update)


def correction(dof: int) -> TipCorrection:
    """A correction of ``dof`` curvatures (seeded poses, a constant residual)."""
    q = np.random.default_rng(4).uniform(-5.0, 5.0, (dof + 4, dof))
    return TipCorrection(q, np.ones((dof + 4, 3)), np.full(dof, 20.0), 0.0)


def test_a_model_file_is_in_force_from_the_start(tmp_path: Path) -> None:
    built = RobotModel.build(EmulatorParams(seed=3)).geometry
    path = tmp_path / "full.toml"
    path.write_text(model_file_text(built, info("cc+correction"), correction(4)))
    controller = Controller(DaemonConfig.from_toml(f'model_file = "{path}"\n'))
    assert controller.geometry == built
    assert controller.config.geometry == built
    assert controller.correction is not None
    assert controller.model.model_dump() == {
        "kind": "cc+correction",
        "path": str(path),
        "source": "model_file",
        "board_ids": ["454d5531"],
    }
    # the checks, lengths and IK use it: the cables' rest lengths carry its offsets
    offsets_mm = np.array(built.cable_length_offsets_m) * 1e3
    rest_mm = np.array([a.rest_length_mm for a in controller.axis_map.axes])
    assert rest_mm == pytest.approx(np.array([200.0] * 3 + [420.0] * 3) + offsets_mm)
    plain = Controller(DaemonConfig())
    assert plain.model.source == "config"
    assert plain.model.path is None
    assert plain.correction is None


def test_a_relative_model_file_is_the_config_files(tmp_path: Path) -> None:
    (tmp_path / "model.toml").write_text(model_file_text(RobotGeometry(), info()))
    config_path = tmp_path / "cablectl.toml"
    config_path.write_text('model_file = "model.toml"\n')
    config = DaemonConfig.load(config_path)
    assert config.model_file == str(tmp_path / "model.toml")
    assert Controller(config).model.path == str(tmp_path / "model.toml")


def bad_files(tmp_path: Path) -> dict[str, tuple[str, Path, str]]:
    """Configs a daemon must not start with: (config TOML, model file, what the error says)."""
    geometry = RobotGeometry()
    good = model_file_text(geometry, info())
    cases: dict[str, tuple[str, str | None, str]] = {
        "missing": ("", None, "cannot read"),
        "corrupt": ("", good + "\n[calibration\n", "TOML"),
        "fits badly": ("", model_file_text(geometry, info(tip_rms_after_mm=3.0)), "fits badly"),
        "stroke": (
            "",
            model_file_text(RobotGeometry(stroke_m=0.12), info()),
            "stroke",
        ),
        "correction of 3 segments": (
            "",
            model_file_text(geometry, info("cc+correction"), correction(6)),
            "correction is for 3 segments",
        ),
        "correction without its model": (
            "",
            model_file_text(geometry, info("cc+correction"), correction(4)).replace(
                'model = "cc+correction"', 'model = "cc"'
            ),
            "cc\\+correction",
        ),
        "other robot": (
            f'robot_file = "{ROBOTS / "cablectl-3seg.toml"}"\n',
            (ROBOTS / "cablectl-3seg-2uno.toml").read_text(),
            "not a calibration of",
        ),
        "geometry for a robot file": (
            f'robot_file = "{ROBOTS / "cablectl-3seg.toml"}"\n',
            good,
            "invalid robot description",
        ),
    }
    out = {}
    for name, (config, text, why) in cases.items():
        path = tmp_path / f"{name.replace(' ', '-')}.toml"
        if text is not None:
            path.write_text(text)
        out[name] = (config + f'model_file = "{path}"\n', path, why)
    return out


def test_a_bad_model_file_stops_the_daemon_from_starting(tmp_path: Path) -> None:
    for name, (toml, path, why) in bad_files(tmp_path).items():
        config = DaemonConfig.from_toml(toml)
        with pytest.raises(ConfigError, match=why) as refused:
            Daemon(config)
        assert str(path) in str(refused.value), name
        assert str(refused.value).startswith("model_file"), name


def test_cablectl_daemon_refuses_to_start_on_a_bad_model_file(tmp_path: Path) -> None:
    model = tmp_path / "model.toml"
    model.write_text(model_file_text(RobotGeometry(), info(tip_rms_after_mm=3.0)))
    config = tmp_path / "cablectl.toml"
    config.write_text(f'model_file = "model.toml"\n[api]\nsocket = "{tmp_path}/api.sock"\n')
    proc = subprocess.run(
        [sys.executable, "-m", "cablectl", "daemon", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode != 0
    assert str(model) in proc.stderr
    assert "fits badly" in proc.stderr
    assert not (tmp_path / "api.sock").exists()
