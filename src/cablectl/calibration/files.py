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

``[calibration].model`` says which model the file holds: ``"cc"`` (the default, and what a
file without the field holds) the constant-curvature fit alone; ``"cc+correction"`` the full
calibration, a consistent constant-curvature fit plus a tip correction in one more table,
``[correction]`` (:class:`cablectl.calibration.correction.TipCorrection`), which
:func:`load_model_file` returns. A ``[correction]`` without that model, or that model
without a ``[correction]``, is refused; the held-out limit applies to the held-out error of
what the file holds (for the full calibration: with its correction).
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import tomli_w
from pydantic import BaseModel, Field, ValidationError

from cablectl.calibration.correction import TipCorrection
from cablectl.control.calibration import Calibration, CalibrationProvenance
from cablectl.errors import ConfigError
from cablectl.kinematics import RobotGeometry
from cablectl.robot.description import RobotDescription

__all__ = [
    "MAX_MODEL_RMS_MM",
    "MAX_SENSOR_MAX_MM",
    "MAX_SENSOR_RMS_MM",
    "MODEL_KINDS",
    "GeometryCalibrationInfo",
    "ModelFile",
    "atomic_write_text",
    "check_board",
    "check_boards",
    "description_file_text",
    "file_mode_for",
    "geometry_file_text",
    "load_calibration_file",
    "load_description_file",
    "load_geometry_file",
    "load_model_file",
    "model_file_text",
    "recorded_board_ids",
]

_Model = TypeVar("_Model", bound=BaseModel)

MAX_SENSOR_RMS_MM = 0.05
"""A sensor calibration whose fit residual RMS exceeds this on any axis fits badly."""
MAX_SENSOR_MAX_MM = 0.2
"""... or whose largest residual exceeds this."""
MAX_MODEL_RMS_MM = 1.0
"""A model calibration whose held-out tip RMS exceeds this fits badly."""

ModelKind = Literal["cc", "cc+correction"]
MODEL_KINDS: tuple[str, ...] = ("cc", "cc+correction")
"""``[calibration].model``: the constant-curvature fit, or the full calibration."""


class GeometryCalibrationInfo(CalibrationProvenance):
    """The ``[calibration]`` table of a fitted geometry file."""

    poses: int = Field(ge=0, description="poses fitted")
    holdout_poses: int = Field(ge=0, description="poses held out to judge the fit")
    tip_rms_before_mm: float = Field(description="held-out tip RMS with the drawing, mm")
    tip_rms_after_mm: float = Field(description="held-out tip RMS with the fit, mm")
    tip_max_after_mm: float = Field(description="held-out largest tip error with the fit, mm")
    model: ModelKind = Field(
        default="cc",
        description="cc: the constant-curvature fit; cc+correction: the full calibration "
        "(a consistent constant-curvature fit and the [correction] table)",
    )
    correction_poses: int = Field(default=0, ge=0, description="poses the correction fitted")
    pretension_mm: float = Field(
        default=0.0, description="how much further than the shape needs every cable is pulled"
    )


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


def recorded_board_ids(board_id: str | None, board_ids: Sequence[str] | None) -> tuple[str, ...]:
    """The boards a calibration records, board 0 first: ``board_ids``, else ``(board_id,)``.

    A file of one board (and every file written before ``board_ids``) records board 0's id
    alone; ``()`` when it records none.
    """
    if board_ids:
        return tuple(board_ids)
    return () if board_id is None else (board_id,)


def check_boards(
    recorded: Sequence[str | None], connected: Sequence[str | None], what: str
) -> None:
    """Refuse a calibration measured on other boards: every board both sides know is compared.

    ``recorded`` and ``connected`` are build ids (hex), board 0 first (None: unknown). A
    calibration of several boards (more than one recorded) must record exactly as many as
    ``connected`` lists (the robot's boards); one recorded id is board 0's.
    """
    if len(recorded) > 1 and connected and len(recorded) != len(connected):
        raise ConfigError(
            f"{what} was measured on {len(recorded)} boards, but the robot has {len(connected)}"
        )
    several = len(recorded) > 1 or len(connected) > 1
    for b, (mine, theirs) in enumerate(zip(recorded, connected, strict=False)):
        check_board(mine, theirs, f"{what} (board {b})" if several else what)


def load_calibration_file(
    path: str | Path,
    *,
    board_id: str | None = None,
    board_ids: Sequence[str | None] | None = None,
) -> Calibration:
    """Read and check a SoftPot calibration (corrupt, non-monotone, other board, bad fit).

    ``board_ids``: every connected board's build id (hex), board 0 first (None: unknown);
    without it ``board_id`` is board 0's.
    """
    cal = Calibration.load(path)
    meta = cal.metadata
    if meta is not None:
        check_boards(
            recorded_board_ids(meta.board_id, meta.board_ids),
            (board_id,) if board_ids is None else board_ids,
            f"calibration {path}",
        )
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


def model_file_text(
    robot: RobotGeometry | RobotDescription,
    info: GeometryCalibrationInfo,
    correction: TipCorrection | None = None,
) -> str:
    """A model file: the geometry or description TOML, ``[calibration]``, ``[correction]``.

    ``correction`` is required for ``info.model == "cc+correction"`` and refused otherwise.
    """
    if (correction is not None) != (info.model == "cc+correction"):
        raise ConfigError(f"a model {info.model!r} file takes a correction only for cc+correction")
    text = _with_calibration(robot.to_toml_str(), info)
    if correction is None:
        return text
    return f"{text}\n{tomli_w.dumps({'correction': correction.to_table()})}"


@dataclass(frozen=True, slots=True)
class ModelFile:
    """A checked model file: the robot it describes, its ``[calibration]``, its correction."""

    data: dict[str, Any]
    """The robot's TOML table (geometry or description), ``[calibration]`` stripped."""
    info: GeometryCalibrationInfo | None
    correction: TipCorrection | None


def _read_fitted(
    path: str | Path, what: str, board_id: str | None
) -> tuple[dict[str, Any], GeometryCalibrationInfo | None]:
    """The TOML table of a (possibly fitted) file and its checked ``[calibration]``, stripped."""
    model = _read_model(path, what, (board_id,))
    return model.data, model.info


def _read_model(path: str | Path, what: str, board_ids: Sequence[str | None]) -> ModelFile:
    """:func:`_read_fitted` with the ``[correction]`` (checked against ``model``), stripped."""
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
        check_boards(recorded_board_ids(info.board_id, info.board_ids), board_ids, f"{what} {path}")
        if not info.tip_rms_after_mm <= MAX_MODEL_RMS_MM:
            raise ConfigError(
                f"{path}: the model fits badly (held-out tip RMS {info.tip_rms_after_mm:.3f} mm"
                f" > {MAX_MODEL_RMS_MM} mm)"
            )
    correction = None
    if "correction" in data:
        table = data.pop("correction")
        if info is None or info.model != "cc+correction":
            raise ConfigError(
                f'{path}: a [correction] table needs [calibration] model = "cc+correction"'
            )
        try:
            correction = TipCorrection.from_table(table)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from exc
    elif info is not None and info.model == "cc+correction":
        raise ConfigError(f'{path}: model "cc+correction" needs its [correction] table')
    return ModelFile(data, info, correction)


def load_geometry_file(
    path: str | Path, *, board_id: str | None = None
) -> tuple[RobotGeometry, GeometryCalibrationInfo | None]:
    """Read and check a geometry file (plain, or fitted with a ``[calibration]`` table)."""
    data, info = _read_fitted(path, "geometry", board_id)
    return _validated(RobotGeometry, data, path, "robot geometry"), info


def load_model_file(
    path: str | Path,
    *,
    board_id: str | None = None,
    board_ids: Sequence[str | None] | None = None,
    kind: Literal["geometry", "robot"],
) -> tuple[RobotGeometry | RobotDescription, GeometryCalibrationInfo | None, TipCorrection | None]:
    """Read and check a model file of either kind with its correction (None: none in it).

    ``kind``: ``"geometry"`` for today's robot (a :class:`RobotGeometry`), ``"robot"`` for a
    robot description. ``board_ids``: every connected board's build id, board 0 first (None:
    unknown); without it ``board_id`` is board 0's.
    """
    model = _read_model(path, kind, (board_id,) if board_ids is None else board_ids)
    robot: RobotGeometry | RobotDescription
    if kind == "geometry":
        robot = _validated(RobotGeometry, model.data, path, "robot geometry")
    else:
        robot = _validated(RobotDescription, model.data, path, "robot description")
    return robot, model.info, model.correction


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
