"""The SoftPot fit: a smooth, strictly monotone raw → mm map per axis (pure).

Per axis, a least-squares Chebyshev polynomial (degree 7 by default: the SoftPot track's
nonlinearity is smooth over the stroke, and a polynomial does not chase the noise of single
points as a table through every point would) is fitted to the reference points, checked to be
strictly monotone over the measured range, and sampled into the daemon's piecewise-linear
table (:class:`~cablectl.control.calibration.AxisCalibration`; beyond the measured range it
extends linearly). The residuals are those of the *table* against the reference points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cablectl.calibration.files import MAX_SENSOR_MAX_MM, MAX_SENSOR_RMS_MM
from cablectl.control.calibration import AxisCalibration, Calibration, CalibrationMetadata
from cablectl.errors import ConfigError

__all__ = ["AxisFit", "fit_axis", "fit_sensors"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class AxisFit:
    """One axis: its table and how well it fits the reference points."""

    table: AxisCalibration
    raw: FloatArray
    reference_mm: FloatArray
    residuals_mm: FloatArray
    """Table minus reference at each point."""

    @property
    def rms_mm(self) -> float:
        """RMS residual, mm."""
        return float(np.sqrt(np.mean(self.residuals_mm**2)))

    @property
    def max_mm(self) -> float:
        """Largest |residual|, mm."""
        return float(np.max(np.abs(self.residuals_mm)))


def fit_axis(
    raw: ArrayLike,
    reference_mm: ArrayLike,
    *,
    degree: int = 7,
    knots: int = 61,
    max_rms_mm: float = MAX_SENSOR_RMS_MM,
    max_residual_mm: float = MAX_SENSOR_MAX_MM,
) -> AxisFit:
    """Fit one axis; :class:`ConfigError` if too few points, non-monotone, or a bad fit."""
    x = np.asarray(raw, dtype=np.float64).ravel()
    y = np.asarray(reference_mm, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise ConfigError(f"need as many raw readings as reference values ({x.size} vs {y.size})")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ConfigError("calibration points must be finite numbers")
    distinct = np.unique(x).size
    if distinct < 2:
        raise ConfigError("need at least 2 distinct raw readings per axis")
    deg = max(1, min(degree, (distinct - 1) // 3 if distinct >= 4 else 1))
    lo, hi = float(x.min()), float(x.max())
    poly = np.polynomial.Chebyshev.fit(x, y, deg, domain=[lo, hi])
    grid = np.linspace(lo, hi, knots)
    slope = poly.deriv()(np.linspace(lo, hi, 20 * knots))
    if not (np.all(slope > 0) or np.all(slope < 0)):
        raise ConfigError(
            "calibration data are not monotone: the fitted position does not rise (or fall) "
            "steadily with the reading; check the reference and the sensor wiring"
        )
    table = AxisCalibration(raw=tuple(grid.tolist()), mm=tuple(poly(grid).tolist()))
    residuals = table.raw_to_mm_array(x) - y
    fit = AxisFit(table=table, raw=x, reference_mm=y, residuals_mm=residuals)
    if fit.rms_mm > max_rms_mm or fit.max_mm > max_residual_mm:
        raise ConfigError(
            f"the calibration fits badly: residual RMS {fit.rms_mm:.3f} mm, max "
            f"{fit.max_mm:.3f} mm (limits {max_rms_mm} / {max_residual_mm} mm); check the "
            "reference readings"
        )
    return fit


def fit_sensors(
    raw: ArrayLike,
    reference_mm: ArrayLike,
    *,
    board_id: str | None,
    board_ids: Sequence[str] | None = None,
    created_utc: str,
    method: str,
    reference: str,
    degree: int = 7,
    note: str = "",
) -> tuple[Calibration, list[AxisFit]]:
    """Fit every axis from points (N, C); return the calibration (with metadata) and fits.

    NaN marks a point an axis lacks (a reference that did not read that rod).
    """
    r = np.asarray(raw, dtype=np.float64)
    m = np.asarray(reference_mm, dtype=np.float64)
    if r.ndim != 2 or r.shape[1] < 1 or r.shape != m.shape:
        raise ConfigError(
            f"need (N, C) raw readings and reference values alike, got {r.shape} and {m.shape}"
        )
    fits: list[AxisFit] = []
    for axis in range(r.shape[1]):
        keep = np.isfinite(r[:, axis]) & np.isfinite(m[:, axis])
        try:
            fits.append(fit_axis(r[keep, axis], m[keep, axis], degree=degree))
        except ConfigError as exc:
            raise ConfigError(f"axis {axis}: {exc}") from exc
    meta = CalibrationMetadata(
        board_id=board_id,
        board_ids=None if board_ids is None else tuple(board_ids),
        created_utc=created_utc,
        method=method,
        reference=reference,
        points=int(r.shape[0]),
        residual_rms_mm=tuple(round(f.rms_mm, 6) for f in fits),
        residual_max_mm=tuple(round(f.max_mm, 6) for f in fits),
    )
    return Calibration(axes=tuple(f.table for f in fits), note=note, metadata=meta), fits


def axis_points(fits: Sequence[AxisFit]) -> int:
    """Smallest number of points any axis was fitted on."""
    return min(f.raw.size for f in fits)
