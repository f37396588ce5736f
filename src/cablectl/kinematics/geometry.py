"""Geometry and actuator limits of the two-segment, six-cable robot (a frozen pydantic model).

The defaults are the prototype of ``docs/kinematics.md`` (from the paper) /
``kinematics-vectors.json``: segment 1 0.20 m, cables at 0.055 m and 90/210/330 deg;
segment 2 0.22 m, cables at 0.030 m (also 0.030 m while they run through segment 1) and
30/150/270 deg; 7 sections each; 150 mm actuator stroke, zero (straight shape) at mid-stroke.

In TOML every field may be given in SI (``cable_angles_rad``, ``max_bend_rad``) or in degrees
(``cable_angles_deg``, ``max_bend_deg``); ``sections = "continuous"`` selects the continuous
backbone model::

    d2_in_1_m = 0.03
    stroke_m = 0.150
    zero_position_m = 0.075

    [segment1]
    rest_length_m = 0.20
    sections = 7
    cable_radius_m = 0.055
    cable_angles_deg = [90, 210, 330]
    max_bend_deg = 120

A built robot differs from its drawing; a calibrated geometry (``cablectl calibrate model``)
carries the differences as optional fields: per segment ``hole_radii_m`` and ``hole_angles_rad``
(or ``hole_angles_deg``), the radius and angle of each of its three cable holes as built
(omitted: ``cable_radius_m`` and ``cable_angles_rad``); at the top level
``d2_in_1_hole_radii_m`` / ``d2_in_1_hole_angles_rad`` for the holes of cables 4-6 in segment
1's discs (omitted: ``d2_in_1_m`` and segment 2's angles), and ``cable_length_offsets_m``, per
cable the actuator-side length at the zero position minus the nominal rest length (a cable
crimped long: positive). The nominal ``cable_angles_rad`` stay the drawing's, 120 degrees
apart; they name the cables' order.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cablectl.errors import ConfigError

__all__ = ["GeometryArrays", "RobotGeometry", "SegmentGeometry"]

_DEG = math.pi / 180.0
_MAX_HOLE_ANGLE_ERROR_RAD = 15.0 * _DEG
"""A hole angle further than this from the drawing is a mistake, not a build error."""
_MAX_HOLE_RADIUS_RATIO = 1.5
"""A hole radius more than this factor off the drawing is a mistake."""

Triple = tuple[float, float, float]


def _degrees_to_radians(data: dict[str, Any], pairs: tuple[tuple[str, str], ...]) -> None:
    """Replace each ``*_deg`` key by its ``*_rad`` twin (in place); refuse both given."""
    for deg_key, rad_key in pairs:
        if deg_key in data:
            if rad_key in data:
                raise ValueError(f"give {deg_key} or {rad_key}, not both")
            value = data.pop(deg_key)
            if isinstance(value, list | tuple):
                data[rad_key] = tuple(float(v) * _DEG for v in value)
            else:
                data[rad_key] = float(value) * _DEG


def _check_holes(
    radii: Triple | None, angles: Triple | None, radius: float, nominal: Triple, what: str
) -> None:
    """Hole radii and angles as built must be finite and near the drawing's."""
    if radii is not None:
        for r in radii:
            if not (math.isfinite(r) and r > 0.0):
                raise ValueError(f"{what}: hole radii must be finite and > 0")
            if radius > 0.0 and not 1.0 / _MAX_HOLE_RADIUS_RATIO <= r / radius <= (
                _MAX_HOLE_RADIUS_RATIO
            ):
                raise ValueError(f"{what}: hole radius {r} m is far from the drawing's {radius} m")
    if angles is not None:
        for a, n in zip(angles, nominal, strict=True):
            off = math.remainder(a - n, 2.0 * math.pi)
            if not (math.isfinite(a) and abs(off) <= _MAX_HOLE_ANGLE_ERROR_RAD):
                raise ValueError(
                    f"{what}: hole angle {a} rad is more than 15 degrees from the drawing's {n}"
                )


class SegmentGeometry(BaseModel):
    """One segment: rest length, section count, cable hole radius and angles, bend limit."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rest_length_m: float = Field(gt=0.0, description="backbone arc length of the straight shape")
    sections: int | None = Field(
        default=7, ge=1, description="sections n (n + 1 discs); None = continuous backbone"
    )
    cable_radius_m: float = Field(gt=0.0, description="radius d of the cable holes")
    cable_angles_rad: tuple[float, float, float] = Field(
        description="angles sigma of the three cable holes, 120 deg apart, either order"
    )
    max_bend_rad: float = Field(
        default=120.0 * _DEG, gt=0.0, le=2.0 * math.pi, description="limit on kappa * s"
    )
    hole_radii_m: Triple | None = Field(
        default=None, description="radius of each cable hole as built; None = cable_radius_m"
    )
    hole_angles_rad: Triple | None = Field(
        default=None, description="angle of each cable hole as built; None = cable_angles_rad"
    )

    @model_validator(mode="before")
    @classmethod
    def _accept_degrees(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        data = dict(data)
        _degrees_to_radians(
            data,
            (
                ("cable_angles_deg", "cable_angles_rad"),
                ("max_bend_deg", "max_bend_rad"),
                ("hole_angles_deg", "hole_angles_rad"),
            ),
        )
        if data.get("sections") == "continuous":
            data["sections"] = None
        return data

    @model_validator(mode="after")
    def _holes_near_drawing(self) -> SegmentGeometry:
        _check_holes(
            self.hole_radii_m,
            self.hole_angles_rad,
            self.cable_radius_m,
            self.cable_angles_rad,
            "segment",
        )
        return self

    @property
    def nominal_holes(self) -> bool:
        """Whether the holes are the drawing's (no as-built radii or angles given)."""
        return self.hole_radii_m is None and self.hole_angles_rad is None

    def hole_xy_m(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """x and y (3,) of the three holes in the segment's discs, metres."""
        radii = np.asarray(self.hole_radii_m or (self.cable_radius_m,) * 3, dtype=np.float64)
        angles = np.asarray(self.hole_angles_rad or self.cable_angles_rad, dtype=np.float64)
        return radii * np.cos(angles), radii * np.sin(angles)

    @field_validator("cable_angles_rad")
    @classmethod
    def _three_cables_120_apart(
        cls, value: tuple[float, float, float]
    ) -> tuple[float, float, float]:
        if not all(math.isfinite(v) for v in value):
            raise ValueError("cable angles must be finite")
        total = complex(sum(math.cos(v) for v in value), sum(math.sin(v) for v in value))
        if abs(total) > 1e-9:
            raise ValueError(
                "the three cable angles must be 120 degrees apart (their unit vectors sum to 0)"
            )
        return value


_DEFAULT_SEGMENT1 = SegmentGeometry(
    rest_length_m=0.20,
    sections=7,
    cable_radius_m=0.055,
    cable_angles_rad=(90 * _DEG, 210 * _DEG, 330 * _DEG),
)
_DEFAULT_SEGMENT2 = SegmentGeometry(
    rest_length_m=0.22,
    sections=7,
    cable_radius_m=0.030,
    cable_angles_rad=(30 * _DEG, 150 * _DEG, 270 * _DEG),
)


@dataclass(frozen=True, slots=True, eq=False)
class GeometryArrays:
    """The limits of a geometry as numpy arrays, for the two-segment IK (computed once).

    The kinematics itself is the one of :mod:`cablectl.robot.kinematics` (through
    :func:`cablectl.kinematics.robot.routed_model_of`). Compared by identity (``eq=False``) so
    that comparing two geometries, which pydantic does on their ``__dict__`` first, never
    compares arrays.
    """

    rest_length_m: NDArray[np.float64]  # (2,)
    max_curvature_per_m: NDArray[np.float64]  # (2,) max_bend / rest length
    rest_lengths_m: NDArray[np.float64]  # (6,) actuator-side lengths of the straight shape
    min_lengths_m: NDArray[np.float64]  # (6,) shortest allowed (actuator at full stroke)
    max_lengths_m: NDArray[np.float64]  # (6,) longest allowed (no slack)


class RobotGeometry(BaseModel):
    """Geometry and limits of the whole robot; the defaults are the prototype's.

    Actuator position ``p`` [m] in ``[0, stroke_m]`` relates to the actuator-side cable
    length by ``L = L_rest - (p - zero_position_m)``: a higher position pulls the cable in.
    The no-slack rule is ``p >= slack_margin_m`` (a cable may not need more length than the
    actuator can pay out, less a tension margin); full stroke bounds ``p <= stroke_m``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    segment1: SegmentGeometry = _DEFAULT_SEGMENT1
    segment2: SegmentGeometry = _DEFAULT_SEGMENT2
    d2_in_1_m: float = Field(
        default=0.030,
        ge=0.0,
        description="radius of the segment-2 cables in segment 1's discs; 0 = central channel",
    )
    stroke_m: float = Field(default=0.150, gt=0.0, description="actuator stroke")
    zero_position_m: float = Field(
        default=0.075, description="actuator position at the straight rest shape"
    )
    slack_margin_m: float = Field(
        default=0.0, ge=0.0, description="keep every actuator at least this far from 0"
    )
    d2_in_1_hole_radii_m: Triple | None = Field(
        default=None, description="radius of the holes of cables 4-6 in segment 1 as built"
    )
    d2_in_1_hole_angles_rad: Triple | None = Field(
        default=None, description="angle of the holes of cables 4-6 in segment 1 as built"
    )
    cable_length_offsets_m: tuple[float, float, float, float, float, float] = Field(
        default=(0.0,) * 6,
        description="per cable: actuator-side length at the zero position minus the nominal",
    )

    @model_validator(mode="before")
    @classmethod
    def _accept_degrees(cls, data: Any) -> Any:
        if isinstance(data, dict):
            data = dict(data)
            _degrees_to_radians(data, (("d2_in_1_hole_angles_deg", "d2_in_1_hole_angles_rad"),))
        return data

    @model_validator(mode="after")
    def _positions_consistent(self) -> RobotGeometry:
        if not self.slack_margin_m <= self.zero_position_m <= self.stroke_m:
            raise ValueError(
                "need slack_margin_m <= zero_position_m <= stroke_m so the straight shape is valid"
            )
        if self.d2_in_1_hole_radii_m is not None and self.d2_in_1_m == 0.0:
            raise ValueError("d2_in_1_hole_radii_m needs d2_in_1_m > 0 (cables through holes)")
        _check_holes(
            self.d2_in_1_hole_radii_m,
            self.d2_in_1_hole_angles_rad,
            self.d2_in_1_m,
            self.segment2.cable_angles_rad,
            "d2_in_1",
        )
        if not all(math.isfinite(v) and abs(v) < 0.05 for v in self.cable_length_offsets_m):
            raise ValueError("cable_length_offsets_m must be finite and under 50 mm")
        return self

    @property
    def nominal_holes(self) -> bool:
        """Whether every hole is the drawing's (the closed-form inverse applies)."""
        return (
            self.segment1.nominal_holes
            and self.segment2.nominal_holes
            and self.d2_in_1_hole_radii_m is None
            and self.d2_in_1_hole_angles_rad is None
        )

    def hole_xy_21_m(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """x and y (3,) of the holes of cables 4-6 in segment 1's discs, metres."""
        radii = np.asarray(self.d2_in_1_hole_radii_m or (self.d2_in_1_m,) * 3, dtype=np.float64)
        angles = np.asarray(
            self.d2_in_1_hole_angles_rad or self.segment2.cable_angles_rad, dtype=np.float64
        )
        return radii * np.cos(angles), radii * np.sin(angles)

    @property
    def segments(self) -> tuple[SegmentGeometry, SegmentGeometry]:
        """Both segments, base first."""
        return (self.segment1, self.segment2)

    @cached_property
    def arrays(self) -> GeometryArrays:
        """Numpy arrays derived from the fields (computed once, read-only)."""
        segs = self.segments
        rest = np.array([g.rest_length_m for g in segs])
        rest6 = np.concatenate([np.full(3, rest[0]), np.full(3, rest[0] + rest[1])])
        offsets = np.array(self.cable_length_offsets_m, dtype=np.float64)
        arrays = GeometryArrays(
            rest_length_m=rest,
            max_curvature_per_m=np.array([g.max_bend_rad / g.rest_length_m for g in segs]),
            rest_lengths_m=rest6,
            min_lengths_m=rest6 + offsets + self.zero_position_m - self.stroke_m,
            max_lengths_m=rest6 + offsets + self.zero_position_m - self.slack_margin_m,
        )
        for a in (
            arrays.rest_length_m,
            arrays.max_curvature_per_m,
            arrays.rest_lengths_m,
            arrays.min_lengths_m,
            arrays.max_lengths_m,
        ):
            a.setflags(write=False)
        return arrays

    @classmethod
    def from_toml_str(cls, text: str) -> RobotGeometry:
        """Parse a geometry from TOML text; raise :class:`ConfigError` when invalid."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"geometry TOML is malformed: {exc}") from exc
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(f"invalid robot geometry: {exc}") from exc

    @classmethod
    def from_toml(cls, path: str | Path) -> RobotGeometry:
        """Load a geometry from a TOML file; raise :class:`ConfigError` when missing or invalid."""
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read geometry file {path}: {exc}") from exc
        return cls.from_toml_str(text)

    def to_toml_str(self) -> str:
        """Serialise to TOML (SI fields; a continuous segment as ``sections = "continuous"``).

        The as-built fields appear only when they differ from the drawing.
        """
        data = self.model_dump()
        for key in ("segment1", "segment2"):
            seg = data[key]
            seg["cable_angles_rad"] = list(seg["cable_angles_rad"])
            if seg["sections"] is None:
                seg["sections"] = "continuous"
            _drop_none(seg, ("hole_radii_m", "hole_angles_rad"))
        _drop_none(data, ("d2_in_1_hole_radii_m", "d2_in_1_hole_angles_rad"))
        if not any(data["cable_length_offsets_m"]):
            del data["cable_length_offsets_m"]
        else:
            data["cable_length_offsets_m"] = list(data["cable_length_offsets_m"])
        return tomli_w.dumps(data)

    def save_toml(self, path: str | Path) -> None:
        """Write :meth:`to_toml_str` to ``path`` (not atomic; see cablectl.calibration.files)."""
        Path(path).write_text(self.to_toml_str(), encoding="utf-8")


def _drop_none(table: dict[str, Any], keys: tuple[str, ...]) -> None:
    """Remove the keys whose value is None; make the others lists (TOML arrays)."""
    for key in keys:
        if table.get(key) is None:
            table.pop(key, None)
        else:
            table[key] = list(table[key])
