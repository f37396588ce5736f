"""Run a calibration, write its file atomically with a residual plot, put it in force."""

from __future__ import annotations

import asyncio
import os
from collections.abc import Callable
from pathlib import Path

from cablectl.calibration.files import (
    MAX_MODEL_RMS_MM,
    GeometryCalibrationInfo,
    atomic_write_text,
    description_file_text,
    geometry_file_text,
)
from cablectl.calibration.model_fit import ModelFit
from cablectl.calibration.plot import plot_model_residuals, plot_path, plot_sensor_residuals
from cablectl.calibration.procedures import (
    CalibrationError,
    ModelRun,
    SensorRun,
    calibrate_model,
    calibrate_sensors,
    utc_now,
)
from cablectl.calibration.references import Reference
from cablectl.client import CablectlClient

__all__ = ["model_to_file", "sensors_to_file"]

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
