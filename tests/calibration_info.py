"""The tests' model-file metadata: a ``GeometryCalibrationInfo`` with test defaults."""

from __future__ import annotations

from typing import Any

from cablectl.calibration.files import GeometryCalibrationInfo


def calibration_info(
    model: str = "cc",
    *,
    rms_after_mm: float = 0.2,
    board: str | None = "454d5531",
    **update: Any,
) -> GeometryCalibrationInfo:
    """A synthetic calibration's metadata (``update``: any other field, e.g. ``board_ids``)."""
    fields: dict[str, Any] = {
        "board_id": board,
        "created_utc": "2026-12-18T17:00:00Z",
        "method": "test",
        "reference": "synthetic",
        "poses": 30,
        "holdout_poses": 10,
        "tip_rms_before_mm": 5.0,
        "tip_rms_after_mm": rms_after_mm,
        "tip_max_after_mm": 2 * rms_after_mm,
        "model": model,
    }
    return GeometryCalibrationInfo(**(fields | update))  # validated: update's fields too
