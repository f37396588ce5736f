"""Calibration files: refusals keep the one in force; atomic writes survive kill -9."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from cablectl.calibration.files import (
    GeometryCalibrationInfo,
    atomic_write_text,
    description_file_text,
    geometry_file_text,
    load_calibration_file,
    load_geometry_file,
)
from cablectl.control.calibration import AxisCalibration, Calibration, CalibrationMetadata
from cablectl.daemon.config import AxesConfig, DaemonConfig
from cablectl.daemon.controller import Controller
from cablectl.daemon.ipc import LoadCalibration
from cablectl.emulator import EmulatorParams
from cablectl.emulator.params import RobotModel
from cablectl.errors import ConfigError, RpcError
from cablectl.kinematics import RobotGeometry
from cablectl.protocol import Identify
from calibration_info import calibration_info

ROBOTS = Path(__file__).resolve().parents[2] / "examples" / "robots"
TWO_UNOS = str(ROBOTS / "cablectl-3seg-2uno.toml")


class FakeRealtime:
    """The real-time process as the controller sees it: a state, and commands it records."""

    def __init__(self, *, moving: bool = False, board_ids: tuple[int, ...] = (0x454D5531,)) -> None:
        identify = Identify(1, board_ids[0], 6, 16368, 200, 4, 100, 0)
        self.state = SimpleNamespace(
            moving=moving, identify=identify, raw=None, seq=0, board_ids=board_ids
        )
        self.commands: list[object] = []
        self.pid = None
        self.started = None
        self.slow = None
        self.alive = False

    async def request(self, command: object, timeout: float = 2.0) -> dict[str, Any]:
        self.commands.append(command)
        return {"loaded": True, "command_id": len(self.commands)}


def connected_controller(
    *,
    moving: bool = False,
    config: DaemonConfig | None = None,
    board_ids: tuple[int, ...] = (0x454D5531,),
) -> tuple[Controller, FakeRealtime]:
    """A controller whose (fake) real-time side has identified the emulator's board(s)."""
    controller = Controller(config or DaemonConfig())
    fake = FakeRealtime(moving=moving, board_ids=board_ids)
    controller.rt = fake  # type: ignore[assignment]
    return controller, fake


def good_calibration(
    board: str | None = "454d5531",
    rms: float = 0.01,
    *,
    axes_count: int = 6,
    boards: tuple[str, ...] | None = None,
) -> Calibration:
    axes = tuple(
        AxisCalibration(raw=(0.0, 8000.0, 16368.0), mm=(-24.0 + i, 73.0 + i, 176.0 + i))
        for i in range(axes_count)
    )
    meta = CalibrationMetadata(
        board_id=board,
        board_ids=boards,
        created_utc="2026-12-15T05:00:00Z",
        method="test",
        reference="synthetic",
        points=30,
        residual_rms_mm=(rms,) * axes_count,
        residual_max_mm=(2 * rms,) * axes_count,
    )
    return Calibration(axes=axes, metadata=meta)


def info(
    rms_after: float = 0.1, board: str | None = "454d5531", boards: tuple[str, ...] | None = None
) -> GeometryCalibrationInfo:
    """A geometry file's metadata (no model field: today's constant-curvature fit)."""
    return calibration_info(rms_after_mm=rms_after, board=board, board_ids=boards)


BAD_CALIBRATIONS = {
    "corrupt": "format = 'cablectl-calibration'\nversion = 1\n[[axis\nraw = [",
    "non-monotone": good_calibration().to_toml().replace("73.0", "-30.0", 1),
    "other board": good_calibration(board="deadbeef").to_toml(),
    "fits badly": good_calibration(rms=0.4).to_toml(),
    "not calibration": "format = 'something-else'\nversion = 1\n",
}


@pytest.mark.parametrize("kind", sorted(BAD_CALIBRATIONS))
async def test_bad_calibrations_are_refused_and_the_old_one_stays(
    kind: str, tmp_path: Path
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(BAD_CALIBRATIONS[kind], encoding="utf-8")
    with pytest.raises(ConfigError):
        load_calibration_file(path, board_id="454d5531")
    controller, fake = connected_controller()
    with pytest.raises(RpcError) as err:
        await controller.load_calibration(str(path))
    assert str(path) in str(err.value) or "deadbeef" in str(err.value)
    assert fake.commands == []  # the real-time side keeps the one in force


async def test_a_good_calibration_is_used_at_once(tmp_path: Path) -> None:
    path = tmp_path / "good.toml"
    atomic_write_text(path, good_calibration().to_toml())
    controller, fake = connected_controller()
    reply = await controller.load_calibration(str(path))
    assert reply["loaded"] is True
    assert reply["metadata"]["board_id"] == "454d5531"
    [command] = fake.commands
    assert isinstance(command, LoadCalibration)
    assert command.calibration == good_calibration()


async def test_loads_are_refused_while_moving(tmp_path: Path) -> None:
    path = tmp_path / "good.toml"
    atomic_write_text(path, good_calibration().to_toml())
    controller, fake = connected_controller(moving=True)
    with pytest.raises(RpcError, match="moves"):
        await controller.load_calibration(str(path))
    with pytest.raises(RpcError, match="moves"):
        await controller.load_geometry(str(path))
    assert fake.commands == []


async def test_geometry_files(tmp_path: Path) -> None:
    built = RobotModel.build(EmulatorParams(seed=3)).geometry
    good = tmp_path / "geometry.toml"
    atomic_write_text(good, geometry_file_text(built, info()))
    geometry, meta = load_geometry_file(good, board_id="454d5531")
    assert geometry == built
    assert meta == info()
    controller, _fake = connected_controller()
    await controller.load_geometry(str(good))
    assert controller.geometry == built
    offsets_mm = np.array(built.cable_length_offsets_m) * 1e3
    rest_mm = np.array([a.rest_length_mm for a in controller.axis_map.axes])
    assert rest_mm == pytest.approx(np.array([200.0] * 3 + [420.0] * 3) + offsets_mm)
    for name, text in {
        "badly": geometry_file_text(built, info(rms_after=3.0)),
        "board": geometry_file_text(built, info(board="deadbeef")),
        "corrupt": geometry_file_text(built, info())[:-40],
        "invalid": "stroke_m = -1\n",
    }.items():
        bad = tmp_path / f"{name}.toml"
        bad.write_text(text, encoding="utf-8")
        with pytest.raises(RpcError):
            await controller.load_geometry(str(bad))
        assert controller.geometry == built, name


BOARD_0, BOARD_1 = "454d5531", "454d5532"  # the emulator's two Unos


async def test_a_two_board_calibration_is_checked_on_every_board(tmp_path: Path) -> None:
    config = DaemonConfig(robot_file=TWO_UNOS)
    connected = (0x454D5531, 0x454D5532)
    refused = {
        "board 1 another": ((BOARD_0, "454d5599"), BOARD_0, ("board 1", "454d5599", BOARD_1)),
        "board 0 another": (("454d5599", BOARD_1), None, ("board 0", "454d5599", BOARD_0)),
        "three boards": ((BOARD_0, BOARD_1, "454d5533"), BOARD_0, ("3 boards", "has 2")),
        "old file, board 0 another": (None, "454d5599", ("454d5599", BOARD_0)),
    }
    for name, (boards, board, words) in refused.items():
        path = tmp_path / "bad.toml"
        path.write_text(good_calibration(board, axes_count=9, boards=boards).to_toml())
        controller, fake = connected_controller(config=config, board_ids=connected)
        with pytest.raises(RpcError) as err:
            await controller.load_calibration(str(path))
        for word in words:
            assert word in str(err.value), (name, str(err.value))
        assert fake.commands == [], name
    for name, (boards, board) in {
        "both boards": ((BOARD_0, BOARD_1), BOARD_0),
        "old file": (None, BOARD_0),  # records board 0 alone: that one is checked
    }.items():
        path = tmp_path / "good.toml"
        path.write_text(good_calibration(board, axes_count=9, boards=boards).to_toml())
        controller, fake = connected_controller(config=config, board_ids=connected)
        reply = await controller.load_calibration(str(path))
        assert reply["loaded"] is True, name
        assert [type(c) for c in fake.commands] == [LoadCalibration], name
        assert controller.sensor_calibration.path == str(path)
        assert controller.sensor_calibration.board_ids == list(boards or (board,))


async def test_a_two_board_model_file_is_checked_on_every_board(tmp_path: Path) -> None:
    config = DaemonConfig(robot_file=TWO_UNOS)
    controller, _ = connected_controller(config=config, board_ids=(0x454D5531, 0x454D5532))
    robot = controller.robot
    other = tmp_path / "other.toml"
    other.write_text(description_file_text(robot, info(boards=(BOARD_0, "454d5599"))))
    with pytest.raises(RpcError, match="board 1"):
        await controller.load_geometry(str(other))
    assert controller.model.path is None
    good = tmp_path / "good.toml"
    good.write_text(description_file_text(robot, info(boards=(BOARD_0, BOARD_1))))
    await controller.load_geometry(str(good))
    assert controller.model.path == str(good)
    assert controller.model.board_ids == [BOARD_0, BOARD_1]


def test_the_config_files_are_checked_on_every_board_when_they_connect(tmp_path: Path) -> None:
    path = tmp_path / "softpots.toml"
    path.write_text(good_calibration(axes_count=9, boards=(BOARD_0, "454d5599")).to_toml())
    config = DaemonConfig(robot_file=TWO_UNOS, axes=AxesConfig(calibration_file=str(path)))
    controller, fake = connected_controller(config=config, board_ids=(0x454D5531,))
    fake.state.board_ids = ()  # not connected yet: nothing to compare
    fake.state.identify = None
    assert controller.calibration_mismatch() is None
    fake.state.board_ids = (0x454D5531, 0x454D5532)
    mismatch = controller.calibration_mismatch()
    assert mismatch is not None
    for word in (str(path), "board 1", "454d5599", "load_calibration"):
        assert word in mismatch
    fake.state.board_ids = (0x454D5531, 0x454D5599)
    assert controller.calibration_mismatch() is None


def test_a_board_id_recorded_twice_must_agree() -> None:
    with pytest.raises(ValueError, match="board 0"):
        good_calibration(BOARD_0, boards=(BOARD_1, BOARD_0))
    with pytest.raises(ValueError, match="board 0"):
        info(board=BOARD_0, boards=(BOARD_1, BOARD_0))


def test_plain_geometry_toml_loads(tmp_path: Path) -> None:
    path = tmp_path / "g.toml"
    path.write_text(RobotGeometry().to_toml_str(), encoding="utf-8")
    geometry, meta = load_geometry_file(path)
    assert geometry == RobotGeometry()
    assert meta is None


DYING_WRITER = """
import os, signal, sys
from cablectl.calibration import files

path, when = sys.argv[1], sys.argv[2]
die = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)
real_fdopen = os.fdopen


class HalfThenDie:
    def __init__(self, f):
        self.f = f
    def __enter__(self):
        return self
    def __exit__(self, *exc):
        self.f.close()
    def write(self, text):
        self.f.write(text[: len(text) // 2])
        self.f.flush()
        die()


if when == "write":
    files.os.fdopen = lambda *a, **k: HalfThenDie(real_fdopen(*a, **k))
elif when == "fsync":
    files.os.fsync = die
elif when == "rename":
    files.os.replace = die
files.atomic_write_text(path, "new = true\\n" + "# padding\\n" * 100_000)
"""


@pytest.mark.parametrize("when", ["write", "fsync", "rename"])
def test_kill_9_during_a_write_leaves_the_old_file(when: str, tmp_path: Path) -> None:
    """The writer is killed (SIGKILL) half-way through the data, at the fsync, at the rename."""
    path = tmp_path / "cal.toml"
    old = good_calibration().to_toml()
    path.write_text(old, encoding="utf-8")
    proc = subprocess.run([sys.executable, "-c", DYING_WRITER, str(path), when], check=False)
    assert proc.returncode == -signal.SIGKILL
    assert path.read_text(encoding="utf-8") == old
    assert load_calibration_file(path) == good_calibration()


def test_a_write_that_completes_replaces_the_file(tmp_path: Path) -> None:
    path = tmp_path / "cal.toml"
    path.write_text("old", encoding="utf-8")
    proc = subprocess.run([sys.executable, "-c", DYING_WRITER, str(path), "none"], check=False)
    assert proc.returncode == 0
    assert path.read_text(encoding="utf-8").startswith("new = true")
    assert [p.name for p in tmp_path.iterdir()] == ["cal.toml"]  # no temporary file left


def test_written_files_are_readable_like_normal_files(tmp_path: Path) -> None:
    path = tmp_path / "new.toml"
    atomic_write_text(path, "a = 1\n")
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    path.chmod(0o640)
    atomic_write_text(path, "a = 2\n")
    assert path.stat().st_mode & 0o777 == 0o640
    assert path.read_text() == "a = 2\n"
