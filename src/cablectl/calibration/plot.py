"""Residual plots of a calibration, as PNG beside its file (matplotlib, Agg back end)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cablectl.calibration.files import file_mode_for
from cablectl.calibration.model_fit import FitErrors
from cablectl.calibration.sensor_fit import AxisFit

__all__ = ["plot_model_residuals", "plot_path", "plot_sensor_residuals"]


def plot_path(out: str | Path) -> Path:
    """Where the plot of calibration file ``out`` goes: same name, ``.png``."""
    return Path(out).with_suffix(".png")


def _save(fig: object, path: Path) -> None:
    # same atomic pattern as the calibration file: never a half-written PNG
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".png", dir=path.parent or ".")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=100)  # type: ignore[attr-defined]
        os.chmod(tmp, file_mode_for(path))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def plot_sensor_residuals(fits: Sequence[AxisFit], path: str | Path, title: str) -> Path:
    """Residual (table − reference) against reference position, per axis."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5))
    ax = fig.add_subplot()
    for i, f in enumerate(fits):
        order = np.argsort(f.reference_mm)
        ax.plot(
            f.reference_mm[order],
            f.residuals_mm[order] * 1e3,
            marker="o",
            ms=3,
            label=f"axis {i} (RMS {f.rms_mm * 1e3:.1f} µm)",
        )
    ax.axhline(0.0, color="black", lw=0.5)
    ax.set_xlabel("reference rod position, mm")
    ax.set_ylabel("calibrated − reference, µm")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    target = Path(path)
    _save(fig, target)
    return target


def plot_model_residuals(fit: FitErrors, path: str | Path, title: str) -> Path:
    """Tip error per pose: fitted poses, held-out poses before and after."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5))
    ax = fig.add_subplot()
    ax.plot(fit.fit_residuals_mm, "o", ms=4, label="fitted poses, after")
    held = np.arange(fit.holdout_after_mm.size)
    ax.plot(held, fit.holdout_before_mm, "x", label="held-out poses, drawing")
    ax.plot(held, fit.holdout_after_mm, "s", ms=4, label="held-out poses, after")
    ax.set_yscale("log")
    ax.set_xlabel("pose")
    ax.set_ylabel("|tip error|, mm")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    target = Path(path)
    _save(fig, target)
    return target
