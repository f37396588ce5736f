"""Run a calibration, write its file atomically with a residual plot, put it in force."""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Callable
from pathlib import Path

from cablectl.calibration.files import (
    MAX_MODEL_RMS_MM,
    GeometryCalibrationInfo,
    atomic_write_text,
    description_file_text,
    geometry_file_text,
    model_file_text,
)
from cablectl.calibration.model_fit import ModelFit, pretensioned
from cablectl.calibration.plot import plot_model_residuals, plot_path, plot_sensor_residuals
from cablectl.calibration.procedures import (
    CORRECTION_BEND_FRACTION,
    CalibrationError,
    FullRun,
    ModelRun,
    Robot,
    SensorRun,
    calibrate_correction,
    calibrate_model,
    calibrate_sensors,
    utc_now,
)
from cablectl.calibration.references import Reference
from cablectl.client import CablectlClient
from cablectl.kinematics import RobotGeometry
from cablectl.robot.description import RobotDescription

__all__ = [
    "DEFAULT_CORRECTION_POSES",
    "DEFAULT_PRETENSION_MM",
    "full_to_file",
    "model_to_file",
    "sensors_to_file",
]

DEFAULT_CORRECTION_POSES = 300
"""Correction poses of a full calibration (``calibrate model --full``)."""
DEFAULT_PRETENSION_MM = 1.0
"""How much further than the shape needs the full calibration's model pulls every cable."""

Progress = Callable[[int, int], None] | None


def _absolute(path: str | Path) -> Path:
    """Absolute path (the daemon resolves it, not relative to its own directory)."""
    return Path(path).resolve()


async def sensors_to_file(
    client: CablectlClient,
    reference: Reference,
    out: str | Path,
    *,
    points: int = 22,
    load: bool = True,
    plot: bool = True,
    progress: Progress = None,
) -> SensorRun:
    """Sensor calibration → ``out`` (TOML) + ``out.png``; then ``load_calibration`` unless told."""
    run = await calibrate_sensors(client, reference, points=points, progress=progress)
    path = _absolute(out)
    atomic_write_text(path, run.calibration.to_toml())
    if plot:
        # in a thread: an in-process daemon (demo, tests) must keep answering its board
        await asyncio.to_thread(
            plot_sensor_residuals,
            run.fits,
            plot_path(path),
            f"SoftPot calibration residuals ({reference.name})",
        )
    if load:
        await client.rpc.call("load_calibration", {"path": os.fspath(path)})
    return run


async def model_to_file(
    client: CablectlClient,
    reference: Reference,
    out: str | Path,
    *,
    poses: int | None = None,
    seed: int = 0,
    load: bool = True,
    plot: bool = True,
    progress: Progress = None,
) -> ModelRun:
    """Model calibration → ``out`` (geometry or robot TOML) + ``out.png``; then ``load_geometry``.

    A fit whose held-out tip RMS exceeds the limit is refused before anything is written.
    """
    run = await calibrate_model(client, reference, poses=poses, seed=seed, progress=progress)
    fit = run.fit
    if not fit.rms_after_mm <= MAX_MODEL_RMS_MM:
        raise CalibrationError(
            f"the model fits badly: held-out tip RMS {fit.rms_after_mm:.3f} mm "
            f"(limit {MAX_MODEL_RMS_MM} mm); nothing written"
        )
    info = GeometryCalibrationInfo(
        board_id=run.board_id,
        board_ids=run.board_ids,
        created_utc=utc_now(),
        method=(
            f"least squares over {fit.fit_residuals_mm.size} poses: per-cable length offsets, "
            "radius and angle of every cable hole"
        ),
        reference=reference.name,
        poses=int(fit.fit_residuals_mm.size),
        holdout_poses=int(fit.holdout_after_mm.size),
        tip_rms_before_mm=round(fit.rms_before_mm, 6),
        tip_rms_after_mm=round(fit.rms_after_mm, 6),
        tip_max_after_mm=round(fit.max_after_mm, 6),
    )
    path = _absolute(out)
    if isinstance(fit, ModelFit):
        atomic_write_text(path, geometry_file_text(fit.geometry, info))
    else:
        atomic_write_text(path, description_file_text(fit.description, info))
    if plot:
        await asyncio.to_thread(
            plot_model_residuals, fit, plot_path(path), f"model calibration ({reference.name})"
        )
    if load:
        await client.rpc.call("load_geometry", {"path": os.fspath(path)})
    return run


async def full_to_file(
    client: CablectlClient,
    reference: Reference,
    out: str | Path,
    *,
    poses: int | None = None,
    correction_poses: int = DEFAULT_CORRECTION_POSES,
    pretension_mm: float = DEFAULT_PRETENSION_MM,
    fit_model: bool = False,
    seed: int = 0,
    load: bool = True,
    progress: Progress = None,
    bend_fraction: float = CORRECTION_BEND_FRACTION,
) -> FullRun:
    """The full calibration → ``out``: the model, consistent and pretensioned, then the correction.

    The model is the robot as drawn (``fit_model``: first the model poses and a
    constant-curvature fit that keeps every segment's common cable length as drawn; on the
    mechanical robot that fit moves the holes to explain the sag, and the common length it
    then asks for changes with the bend: slack or fighting cables), every cable pulled
    ``pretension_mm`` further (so that no cable of a segment goes slack:
    :func:`~cablectl.calibration.model_fit.pretensioned`); the daemon takes it (a plain
    file beside ``out``, removed after), and the correction
    poses are visited through it; the file holds both (model
    ``cc+correction``) and is refused before anything is written if the correction's
    held-out tip RMS exceeds the limit. Then ``load_geometry`` unless told. ``progress``
    counts the poses of both stages; ``bend_fraction``: how far the correction poses bend
    (:func:`~cablectl.calibration.procedures.correction_plan`).
    """
    wall0 = time.monotonic()
    first: ModelRun | None = None
    base: RobotGeometry | RobotDescription
    if fit_model:
        first = await calibrate_model(
            client, reference, poses=poses, seed=seed, consistent=True, progress=progress
        )
        fit = first.fit
        base = fit.geometry if isinstance(fit, ModelFit) else fit.description
    else:
        base = await Robot(client).drawing()
    fitted = pretensioned(base, pretension_mm)
    path = _absolute(out)
    stage = path.with_name(f".{path.name}.stage1.toml")
    atomic_write_text(stage, fitted.to_toml_str())
    try:
        await client.rpc.call("load_geometry", {"path": os.fspath(stage)})
    finally:
        stage.unlink(missing_ok=True)
    start = 0 if first is None else first.positions_mm.shape[0]
    correction, robot, q, tips, board_s = await calibrate_correction(
        client,
        reference,
        poses=correction_poses,
        seed=seed,
        first_index=start,
        progress=None if progress is None else _offset(progress, start),
        bend_fraction=bend_fraction,
    )
    if not correction.rms_after_mm <= MAX_MODEL_RMS_MM:
        raise CalibrationError(
            f"the full calibration fits badly: held-out tip RMS {correction.rms_after_mm:.3f} mm"
            f" (limit {MAX_MODEL_RMS_MM} mm); nothing written (its model, without the "
            "correction, is in force)"
        )
    model_text = (
        "the drawing"
        if first is None
        else f"least squares over {first.fit.fit_residuals_mm.size} poses: per-cable length "
        "offsets with every segment's common length as drawn, radius and angle of every "
        "cable hole"
    )
    board_id = await Robot(client).board_id()
    fitted_poses = int(correction.correction.points_q.shape[0])
    info = GeometryCalibrationInfo(
        board_id=board_id,
        board_ids=await Robot(client).board_ids(),
        created_utc=utc_now(),
        method=(
            f"{model_text}; every cable {pretension_mm:g} mm pretension; then a tip "
            "correction (RBF of the commanded curvatures, kernel "
            f"{correction.correction.kernel}, smoothing {correction.correction.smoothing:g}) over "
            f"{fitted_poses} IK poses (judged on {correction.holdout_after_mm.size} held out "
            f"of a fit on the other {correction.fit_residuals_mm.size})"
        ),
        reference=reference.name,
        poses=0 if first is None else int(first.fit.fit_residuals_mm.size),
        holdout_poses=int(correction.holdout_after_mm.size),
        tip_rms_before_mm=round(correction.rms_before_mm, 6),
        tip_rms_after_mm=round(correction.rms_after_mm, 6),
        tip_max_after_mm=round(correction.max_after_mm, 6),
        model="cc+correction",
        correction_poses=fitted_poses,
        pretension_mm=pretension_mm,
    )
    atomic_write_text(path, model_file_text(fitted, info, correction.correction))
    if load:
        await client.rpc.call("load_geometry", {"path": os.fspath(path)})
    return FullRun(
        model=first,
        robot=robot,
        correction=correction,
        q=q,
        tips_m=tips,
        board_s=(0.0 if first is None else first.board_s) + board_s,
        wall_s=time.monotonic() - wall0,
        board_id=board_id,
    )


def _offset(progress: Callable[[int, int], None], start: int) -> Callable[[int, int], None]:
    """``progress`` for a second stage that follows ``start`` done steps."""

    def update(done: int, total: int) -> None:
        progress(start + done, start + total)

    return update
