"""Per-axis SoftPot calibration: raw telemetry units ↔ actuator position in mm.

A reading is in *raw units*: the mean of the board's oversampled 10-bit
conversions × 16, so 0…16368 (protocol.md §1.4). Each axis maps raw → mm with a
strictly monotone piecewise-linear table (knots ``raw`` increasing, ``mm``
strictly increasing or strictly decreasing), evaluated by linear interpolation
and, outside the table, by extending its first or last segment (never clamped:
a clamped map would hide motion from the position loop). The inverse
``mm_to_raw`` exists because the board's soft limits are set in raw units.

Nominal mapping (:meth:`AxisCalibration.nominal`), made explicit:

* the SoftPot's 200 mm active length spans the full raw range 0…16368;
* the 150 mm actuator stroke is centred on the strip, so actuator position
  0 mm is 25 mm along the strip and 150 mm is 175 mm along it::

      position_mm = raw / 16368 × 200 mm − 25 mm     (raw 2046 ↔ 0 mm, 14322 ↔ 150 mm)

* ``reversed=True`` describes a strip mounted the other way round (the reading
  falls as the actuator extends): ``position_mm = 175 mm − raw / 16368 × 200 mm``.

A fitted table (:meth:`AxisCalibration.fit`) is the least-squares continuous
piecewise-linear function through measured ``(raw, reference mm)`` pairs, with
knots at quantiles of the raw data; data whose fit is not strictly monotone are
refused with :class:`~cablectl.errors.ConfigError`.

File format (TOML, UTF-8)::

    format = "cablectl-calibration"
    version = 1
    note = "free text, e.g. when and how it was measured"   # optional

    [[axis]]            # exactly six tables, channel 0 first
    raw = [0.0, 16368.0]      # knots, raw units, strictly increasing, ≥ 2 of them
    mm = [-25.0, 175.0]       # actuator position at each knot, strictly monotone

    [metadata]          # optional; written by ``cablectl calibrate sensors``
    board_id = "454d5531"     # build id of the board it was measured on (refused on another)
    board_ids = ["454d5531", "454d5532"]  # optional: every board's, board 0 first (several)
    created_utc = "2026-12-15T05:30:00Z"
    method = "coordinated sweep, 30 points"
    reference = "emulator"    # emulator | manual | csv | hardstops
    points = 30
    residual_rms_mm = [0.004, …]   # per axis, of the fit against the reference
    residual_max_mm = [0.012, …]

Read with :meth:`Calibration.load` / :meth:`Calibration.from_toml`, written with
:meth:`Calibration.save` / :meth:`Calibration.to_toml`.
"""

from __future__ import annotations

import bisect
import itertools
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import numpy as np
import numpy.typing as npt
import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from cablectl.errors import ConfigError

__all__ = [
    "AXIS_COUNT",
    "CALIBRATION_FORMAT",
    "CALIBRATION_VERSION",
    "NOMINAL_ACTIVE_LENGTH_MM",
    "NOMINAL_POSITION_AT_RAW_ZERO_MM",
    "RAW_FULL_SCALE",
    "AxisCalibration",
    "Calibration",
    "CalibrationMetadata",
]

AXIS_COUNT = 6
MAX_AXES = 64
RAW_FULL_SCALE = 16368
"""Largest raw reading: 1023 ADC counts × 16."""
NOMINAL_ACTIVE_LENGTH_MM = 200.0
"""SoftPot active length spanning the full raw range."""
NOMINAL_POSITION_AT_RAW_ZERO_MM = -25.0
"""Actuator position at raw 0: the 150 mm stroke is centred on the 200 mm strip."""
CALIBRATION_FORMAT = "cablectl-calibration"
CALIBRATION_VERSION = 1


def _strictly_monotone(values: Sequence[float]) -> int:
    """+1 if strictly increasing, -1 if strictly decreasing, 0 otherwise."""
    diffs = [b - a for a, b in itertools.pairwise(values)]
    if all(d > 0.0 for d in diffs):
        return 1
    if all(d < 0.0 for d in diffs):
        return -1
    return 0


@dataclass(frozen=True, slots=True)
class AxisCalibration:
    """A strictly monotone piecewise-linear map from raw units to actuator position in mm."""

    raw: tuple[float, ...]
    mm: tuple[float, ...]
    _direction: int = field(init=False, repr=False, compare=False)
    _mm_key: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        raw = tuple(float(x) for x in self.raw)
        mm = tuple(float(x) for x in self.mm)
        if len(raw) != len(mm) or len(raw) < 2:
            raise ConfigError(
                f"a calibration table needs ≥ 2 (raw, mm) knots of equal count, got "
                f"{len(raw)} raw and {len(mm)} mm"
            )
        if not all(math.isfinite(x) for x in (*raw, *mm)):
            raise ConfigError("calibration knots must be finite numbers")
        if _strictly_monotone(raw) != 1:
            raise ConfigError(f"calibration raw knots must be strictly increasing: {raw}")
        direction = _strictly_monotone(mm)
        if direction == 0:
            raise ConfigError(f"calibration mm values must be strictly monotone: {mm}")
        object.__setattr__(self, "raw", raw)
        object.__setattr__(self, "mm", mm)
        object.__setattr__(self, "_direction", direction)
        # Increasing key for bisecting the inverse map.
        object.__setattr__(self, "_mm_key", mm if direction > 0 else tuple(-x for x in mm))

    @classmethod
    def nominal(
        cls,
        *,
        active_length_mm: float = NOMINAL_ACTIVE_LENGTH_MM,
        position_at_raw_zero_mm: float = NOMINAL_POSITION_AT_RAW_ZERO_MM,
        raw_full_scale: float = RAW_FULL_SCALE,
        reversed: bool = False,
    ) -> AxisCalibration:
        """The nominal linear map (see the module doc); ``reversed`` for a flipped strip."""
        low, high = position_at_raw_zero_mm, position_at_raw_zero_mm + active_length_mm
        if reversed:
            low, high = high, low
        return cls(raw=(0.0, float(raw_full_scale)), mm=(low, high))

    @classmethod
    def fit(
        cls,
        raw: Sequence[float] | npt.ArrayLike,
        mm: Sequence[float] | npt.ArrayLike,
        *,
        segments: int = 8,
    ) -> AxisCalibration:
        """Least-squares monotone piecewise-linear fit to measured (raw, reference mm) pairs.

        Knots sit at ``segments + 1`` quantiles of the raw data (fewer when there are
        too few distinct readings: at least 3 points per segment). Raises
        :class:`ConfigError` for fewer than 3 points, non-finite values, fewer than
        2 distinct readings, or data whose fit is not strictly monotone.
        """
        x = np.asarray(raw, dtype=float).ravel()
        y = np.asarray(mm, dtype=float).ravel()
        if x.shape != y.shape:
            raise ConfigError(f"fit needs as many raw as mm values ({x.size} vs {y.size})")
        if x.size < 3:
            raise ConfigError(f"fit needs at least 3 (raw, mm) pairs, got {x.size}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ConfigError("fit data must be finite numbers")
        if segments < 1:
            raise ConfigError("fit needs at least one segment")
        distinct = np.unique(x)
        if distinct.size < 2:
            raise ConfigError("fit needs at least 2 distinct raw readings")
        n_seg = max(1, min(segments, x.size // 3, distinct.size - 1))
        knots = np.unique(np.quantile(x, np.linspace(0.0, 1.0, n_seg + 1)))
        # Hat-function basis of the continuous piecewise-linear interpolant on the knots.
        idx = np.clip(np.searchsorted(knots, x, side="right") - 1, 0, knots.size - 2)
        frac = (x - knots[idx]) / (knots[idx + 1] - knots[idx])
        basis = np.zeros((x.size, knots.size))
        rows = np.arange(x.size)
        basis[rows, idx] = 1.0 - frac
        basis[rows, idx + 1] = frac
        values, *_ = np.linalg.lstsq(basis, y, rcond=None)
        if _strictly_monotone(values.tolist()) == 0:
            raise ConfigError(
                "calibration data are not monotone: the fitted position does not rise (or fall)"
                f" steadily with the reading (knots {np.round(values, 3).tolist()} mm); check"
                " the reference measurements and the sensor wiring"
            )
        return cls(raw=tuple(knots.tolist()), mm=tuple(values.tolist()))

    @property
    def increasing(self) -> bool:
        """Whether the position rises with the raw reading."""
        return self._direction > 0

    def raw_to_mm(self, raw: float) -> float:
        """Actuator position, mm, for one raw reading (linear beyond the table)."""
        xs = self.raw
        i = bisect.bisect_right(xs, raw) - 1
        last = len(xs) - 2
        i = 0 if i < 0 else (last if i > last else i)
        x0 = xs[i]
        y0 = self.mm[i]
        return y0 + (raw - x0) * (self.mm[i + 1] - y0) / (xs[i + 1] - x0)

    def mm_to_raw(self, position_mm: float) -> float:
        """Raw reading, raw units (float), at actuator position ``position_mm``."""
        key = self._mm_key
        k = position_mm if self._direction > 0 else -position_mm
        i = bisect.bisect_right(key, k) - 1
        last = len(key) - 2
        i = 0 if i < 0 else (last if i > last else i)
        k0 = key[i]
        x0 = self.raw[i]
        return x0 + (k - k0) * (self.raw[i + 1] - x0) / (key[i + 1] - k0)

    def raw_to_mm_array(self, raw: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Vectorised :meth:`raw_to_mm`."""
        x = np.asarray(raw, dtype=float)
        xs = np.asarray(self.raw)
        ys = np.asarray(self.mm)
        i = np.clip(np.searchsorted(xs, x, side="right") - 1, 0, xs.size - 2)
        out: npt.NDArray[np.float64] = ys[i] + (x - xs[i]) * (ys[i + 1] - ys[i]) / (
            xs[i + 1] - xs[i]
        )
        return out


class CalibrationProvenance(BaseModel):
    """Which boards a calibration was measured on, when, how and against what reference."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    board_id: str | None = Field(default=None, description="build id (hex) of the board")
    board_ids: tuple[str, ...] | None = Field(
        default=None,
        min_length=1,
        description="build id (hex) of every board of the robot, board 0 first (written for "
        "a robot of several boards; board_id is board 0's)",
    )
    created_utc: str = Field(description="ISO 8601 time of the measurement, UTC")
    method: str = Field(description="how it was measured")
    reference: str = Field(
        description="what the reference was (emulator, manual, csv, where the tips came from)"
    )

    @model_validator(mode="after")
    def _board_0_once(self) -> Self:
        ids, board = self.board_ids, self.board_id
        if ids is not None and board is not None and ids[0].lower() != board.lower():
            raise ValueError(f"board_id {board} and board_ids[0] {ids[0]} both name board 0")
        return self


class CalibrationMetadata(CalibrationProvenance):
    """Where a SoftPot calibration comes from and how well it fitted (``[metadata]``)."""

    points: int = Field(ge=0, description="reference points used")
    residual_rms_mm: tuple[float, ...] = Field(description="per axis RMS fit residual, mm")
    residual_max_mm: tuple[float, ...] = Field(description="per axis largest fit residual, mm")


def _default_axes() -> tuple[AxisCalibration, ...]:
    return tuple(AxisCalibration.nominal() for _ in range(AXIS_COUNT))


@dataclass(frozen=True, slots=True)
class Calibration:
    """Every axis's calibration, axis 0 first (six by default, today's robot)."""

    axes: tuple[AxisCalibration, ...] = field(default_factory=_default_axes)
    note: str = ""
    metadata: CalibrationMetadata | None = None

    def __post_init__(self) -> None:
        axes = tuple(self.axes)
        if not 1 <= len(axes) <= MAX_AXES:
            raise ConfigError(f"a calibration has 1…{MAX_AXES} axes, got {len(axes)}")
        if not all(isinstance(a, AxisCalibration) for a in axes):
            raise ConfigError("every calibration axis must be an AxisCalibration")
        object.__setattr__(self, "axes", axes)

    @classmethod
    def nominal(cls, axes: int = AXIS_COUNT) -> Calibration:
        """``axes`` nominal axes (see :meth:`AxisCalibration.nominal`)."""
        return cls(tuple(AxisCalibration.nominal() for _ in range(axes)))

    def raw_to_mm(self, raw: Sequence[float]) -> tuple[float, ...]:
        """Positions, mm, for one raw reading per axis."""
        if len(raw) != len(self.axes):
            raise ConfigError(f"expected {len(self.axes)} raw readings, got {len(raw)}")
        return tuple(a.raw_to_mm(r) for a, r in zip(self.axes, raw, strict=True))

    def mm_to_raw(self, positions_mm: Sequence[float]) -> tuple[float, ...]:
        """Raw readings (floats) for one position per axis, mm."""
        if len(positions_mm) != len(self.axes):
            raise ConfigError(f"expected {len(self.axes)} positions, got {len(positions_mm)}")
        return tuple(a.mm_to_raw(p) for a, p in zip(self.axes, positions_mm, strict=True))

    def to_toml(self) -> str:
        """Serialise in the documented TOML format."""
        doc: dict[str, Any] = {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION}
        if self.note:
            doc["note"] = self.note
        doc["axis"] = [{"raw": list(a.raw), "mm": list(a.mm)} for a in self.axes]
        if self.metadata is not None:
            doc["metadata"] = self.metadata.model_dump(mode="json", exclude_none=True)
        return tomli_w.dumps(doc)

    @classmethod
    def from_toml(cls, text: str, *, source: str = "<string>") -> Calibration:
        """Parse the documented TOML format; :class:`ConfigError` names the problem."""
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{source}: not valid TOML: {exc}") from exc
        if doc.get("format") != CALIBRATION_FORMAT:
            raise ConfigError(f"{source}: format must be {CALIBRATION_FORMAT!r}")
        if doc.get("version") != CALIBRATION_VERSION:
            raise ConfigError(
                f"{source}: calibration version {doc.get('version')!r} is not supported"
                f" (this build reads version {CALIBRATION_VERSION})"
            )
        unknown = set(doc) - {"format", "version", "note", "axis", "metadata"}
        if unknown:
            raise ConfigError(f"{source}: unknown keys {sorted(unknown)}")
        note = doc.get("note", "")
        if not isinstance(note, str):
            raise ConfigError(f"{source}: note must be a string")
        tables = doc.get("axis")
        if not isinstance(tables, list) or not 1 <= len(tables) <= MAX_AXES:
            raise ConfigError(f"{source}: need one [[axis]] table per axis (1…{MAX_AXES})")
        axes = []
        for i, table in enumerate(tables):
            if not isinstance(table, dict) or set(table) != {"raw", "mm"}:
                raise ConfigError(f"{source}: axis {i} must have exactly the keys raw and mm")
            raw, mm = table["raw"], table["mm"]
            if not (isinstance(raw, list) and isinstance(mm, list)) or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in (*raw, *mm)
            ):
                raise ConfigError(f"{source}: axis {i}: raw and mm must be arrays of numbers")
            try:
                axes.append(AxisCalibration(raw=tuple(raw), mm=tuple(mm)))
            except ConfigError as exc:
                raise ConfigError(f"{source}: axis {i}: {exc}") from exc
        metadata = None
        if "metadata" in doc:
            try:
                metadata = CalibrationMetadata.model_validate(doc["metadata"])
            except ValidationError as exc:
                raise ConfigError(f"{source}: invalid [metadata]: {exc}") from exc
        return cls(axes=tuple(axes), note=note, metadata=metadata)

    def save(self, path: str | Path) -> None:
        """Write the TOML file."""
        Path(path).write_text(self.to_toml(), encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a TOML file written by :meth:`save` (or by hand)."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read calibration file {p}: {exc}") from exc
        return cls.from_toml(text, source=str(p))
