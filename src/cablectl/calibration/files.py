"""Calibration files: atomic writes and loading with every check the daemon applies.

A calibration is refused (:class:`~cablectl.errors.ConfigError`) when it is corrupt (not
TOML, wrong format, a non-monotone table), when it was measured on another board, or when its
recorded residuals say it fits badly; the caller then keeps the one in force.

The file written by ``cablectl calibrate model`` is, for today's robot (the daemon's
``[geometry]`` table), a RobotGeometry TOML (:meth:`cablectl.kinematics.RobotGeometry.to_toml_str`),
for a robot description (``robot_file``) a robot description TOML
(:meth:`cablectl.robot.RobotDescription.to_toml_str`, usable as a robot file itself), each with
one extra table, ``[calibration]`` (:class:`GeometryCalibrationInfo`), which
:func:`load_geometry_file` / :func:`load_description_file` check and strip.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
import tomllib
from pathlib import Path
from typing import Any, TypeVar

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from cablectl.control.calibration import Calibration
from cablectl.errors import ConfigError
from cablectl.kinematics import RobotGeometry
from cablectl.robot.description import RobotDescription

__all__ = [
    "MAX_MODEL_RMS_MM",
    "MAX_SENSOR_MAX_MM",
    "MAX_SENSOR_RMS_MM",
    "GeometryCalibrationInfo",
    "atomic_write_text",
    "check_board",
    "description_file_text",
    "file_mode_for",
    "geometry_file_text",
    "load_calibration_file",
    "load_description_file",
    "load_geometry_file",
]

_Model = TypeVar("_Model", bound=BaseModel)

MAX_SENSOR_RMS_MM = 0.05
"""A sensor calibration whose fit residual RMS exceeds this on any axis fits badly."""
MAX_SENSOR_MAX_MM = 0.2
"""... or whose largest residual exceeds this."""
MAX_MODEL_RMS_MM = 1.0
"""A model calibration whose held-out tip RMS exceeds this fits badly."""


class GeometryCalibrationInfo(BaseModel):
    """The ``[calibration]`` table of a fitted geometry file."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    board_id: str | None = Field(default=None, description="build id (hex) of the board")
    created_utc: str = Field(description="ISO 8601 time of the measurement, UTC")
    method: str = Field(description="how it was measured")
    reference: str = Field(description="where the tip positions came from")
    poses: int = Field(ge=0, description="poses fitted")
    holdout_poses: int = Field(ge=0, description="poses held out to judge the fit")
    tip_rms_before_mm: float = Field(description="held-out tip RMS with the drawing, mm")
    tip_rms_after_mm: float = Field(description="held-out tip RMS with the fit, mm")
    tip_max_after_mm: float = Field(description="held-out largest tip error with the fit, mm")


def file_mode_for(path: str | Path) -> int:
    """The mode a replacement of ``path`` gets: the old file's, else the umask's default.

    (mkstemp makes files 0600: the daemon's user could not read what an operator wrote.)
    """
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def atomic_write_text(path: str | Path, text: str) -> None:
    """Replace ``path`` by ``text`` so that a crash at any instant leaves old or new, whole.

    Written to a temporary file in the same directory, flushed and fsync'ed, renamed over
    ``path`` (atomic on POSIX), then the directory is fsync'ed so the rename survives a power
    cut. On any error the temporary file is removed and ``path`` is untouched.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    try:
        os.fchmod(fd, file_mode_for(target))
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def check_board(recorded: str | None, connected: str | None, what: str) -> None:
    """Refuse a calibration measured on another board (both ids known and different)."""
    if recorded is not None and connected is not None and recorded.lower() != connected.lower():
        raise ConfigError(
            f"{what} was measured on board {recorded}, but board {connected} is connected"
        )


def load_calibration_file(path: str | Path, *, board_id: str | None = None) -> Calibration:
    """Read and check a SoftPot calibration (corrupt, non-monotone, other board, bad fit)."""
    cal = Calibration.load(path)
    meta = cal.metadata
    if meta is not None:
        check_board(meta.board_id, board_id, f"calibration {path}")
        axes = len(cal.axes)
        if len(meta.residual_rms_mm) != axes or len(meta.residual_max_mm) != axes:
            raise ConfigError(f"{path}: metadata needs {axes} residuals per kind, one per axis")
        worst_rms, worst_max = max(meta.residual_rms_mm), max(meta.residual_max_mm)
        if worst_rms > MAX_SENSOR_RMS_MM or worst_max > MAX_SENSOR_MAX_MM:
            raise ConfigError(
                f"{path}: the calibration fits badly (residual RMS up to {worst_rms:.3f} mm, "
                f"max {worst_max:.3f} mm; limits {MAX_SENSOR_RMS_MM} / {MAX_SENSOR_MAX_MM} mm)"
            )
    return cal


def _with_calibration(text: str, info: GeometryCalibrationInfo) -> str:
    table = tomli_w.dumps({"calibration": info.model_dump(mode="json", exclude_none=True)})
    return f"{text}\n{table}"


def geometry_file_text(geometry: RobotGeometry, info: GeometryCalibrationInfo) -> str:
    """The geometry TOML with its ``[calibration]`` table."""
    return _with_calibration(geometry.to_toml_str(), info)


def description_file_text(robot: RobotDescription, info: GeometryCalibrationInfo) -> str:
    """The robot description TOML with its ``[calibration]`` table."""
    return _with_calibration(robot.to_toml_str(), info)


def _read_fitted(
    path: str | Path, what: str, board_id: str | None
) -> tuple[dict[str, Any], GeometryCalibrationInfo | None]:
    """The TOML table of a (possibly fitted) file and its checked ``[calibration]``, stripped."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read {what} file {path}: {exc}") from exc
    try:
        data: dict[str, Any] = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    info = None
    if "calibration" in data:
        try:
            info = GeometryCalibrationInfo.model_validate(data.pop("calibration"))
        except ValidationError as exc:
            raise ConfigError(f"{path}: invalid [calibration]: {exc}") from exc
        check_board(info.board_id, board_id, f"{what} {path}")
        if not info.tip_rms_after_mm <= MAX_MODEL_RMS_MM:
            raise ConfigError(
                f"{path}: the model fits badly (held-out tip RMS {info.tip_rms_after_mm:.3f} mm"
                f" > {MAX_MODEL_RMS_MM} mm)"
            )
    return data, info


def load_geometry_file(
    path: str | Path, *, board_id: str | None = None
) -> tuple[RobotGeometry, GeometryCalibrationInfo | None]:
    """Read and check a geometry file (plain, or fitted with a ``[calibration]`` table)."""
    data, info = _read_fitted(path, "geometry", board_id)
    return _validated(RobotGeometry, data, path, "robot geometry"), info


def load_description_file(
    path: str | Path, *, board_id: str | None = None
) -> tuple[RobotDescription, GeometryCalibrationInfo | None]:
    """Read and check a robot description file (plain, or fitted with ``[calibration]``)."""
    data, info = _read_fitted(path, "robot", board_id)
    return _validated(RobotDescription, data, path, "robot description"), info


def _validated(model: type[_Model], data: dict[str, Any], path: str | Path, what: str) -> _Model:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{path}: invalid {what}: {exc}") from exc
