"""Cable lengths ↔ actuator positions, with stroke checks.

Each actuator pulls one cable. With ``sign`` = +1 extending the actuator
shortens the cable (it pulls), −1 for an actuator mounted the other way round::

    L = rest_length_mm − sign · (p − zero_mm)        p = zero_mm + sign · (rest_length_mm − L)

``rest_length_mm`` is the cable length with the actuator at ``zero_mm``. The
default geometry: cables 1–3 (channels 0–2, segment 1) 200 mm, cables 4–6
(channels 3–5, through both segments) 420 mm, zero at mid-stroke 75 mm,
``sign`` +1, stroke 0…150 mm.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from cablectl.errors import UsageError

__all__ = ["AxisGeometry", "AxisMap", "StrokeLimitError", "default_axis_geometries"]

STROKE_MM = 150.0
STROKE_TOLERANCE_MM = 1e-9
"""Float rounding allowed beyond a stroke end (the result is clamped onto it)."""


class StrokeLimitError(UsageError):
    """A target would put an actuator outside its stroke."""

    def __init__(
        self, axis: int, position_mm: float, stroke_min_mm: float, stroke_max_mm: float, what: str
    ) -> None:
        super().__init__(
            f"axis {axis}: {what} needs actuator position {position_mm:.3f} mm, outside the"
            f" stroke {stroke_min_mm:g}…{stroke_max_mm:g} mm"
        )
        self.axis = axis
        self.position_mm = position_mm
        self.stroke_min_mm = stroke_min_mm
        self.stroke_max_mm = stroke_max_mm


class AxisGeometry(BaseModel):
    """How one cable's length relates to its actuator's position."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rest_length_mm: float = Field(
        gt=0.0, description="Cable length with the actuator at zero_mm, mm."
    )
    zero_mm: float = Field(
        default=STROKE_MM / 2, description="Actuator position at which the cable has rest length."
    )
    sign: Literal[1, -1] = Field(
        default=1,
        description="+1: extending the actuator shortens the cable; -1: mounted the other way.",
    )
    stroke_min_mm: float = Field(default=0.0, description="Lowest allowed actuator position, mm.")
    stroke_max_mm: float = Field(
        default=STROKE_MM, description="Highest allowed actuator position, mm."
    )

    @model_validator(mode="after")
    def _check_stroke(self) -> AxisGeometry:
        if not self.stroke_min_mm < self.stroke_max_mm:
            raise ValueError("stroke_min_mm must be below stroke_max_mm")
        return self

    def position_mm(self, length_mm: float) -> float:
        """Actuator position for a cable length (no stroke check)."""
        return self.zero_mm + self.sign * (self.rest_length_mm - length_mm)

    def length_mm(self, position_mm: float) -> float:
        """Cable length for an actuator position."""
        return self.rest_length_mm - self.sign * (position_mm - self.zero_mm)

    def length_range_mm(self) -> tuple[float, float]:
        """(shortest, longest) cable length reachable within the stroke."""
        a = self.length_mm(self.stroke_min_mm)
        b = self.length_mm(self.stroke_max_mm)
        return (min(a, b), max(a, b))


def default_axis_geometries() -> tuple[AxisGeometry, ...]:
    """The default prototype geometry (see the module doc)."""
    return tuple(AxisGeometry(rest_length_mm=200.0 if i < 3 else 420.0) for i in range(6))


class AxisMap(BaseModel):
    """Every cable's geometry, axis 0 (cable 1) first (six by default: today's robot)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    axes: tuple[AxisGeometry, ...] = Field(
        default_factory=default_axis_geometries,
        min_length=1,
        max_length=64,
        description="One geometry per axis, axis 0 (cable 1) first.",
    )

    def lengths_to_positions(self, lengths_mm: Sequence[float]) -> tuple[float, ...]:
        """Actuator positions for one length per cable; :class:`StrokeLimitError` if outside."""
        if len(lengths_mm) != len(self.axes):
            raise UsageError(f"expected {len(self.axes)} cable lengths, got {len(lengths_mm)}")
        out = []
        for i, (geo, length) in enumerate(zip(self.axes, lengths_mm, strict=True)):
            p = geo.position_mm(float(length))
            lo, hi = geo.stroke_min_mm, geo.stroke_max_mm
            if not lo - STROKE_TOLERANCE_MM <= p <= hi + STROKE_TOLERANCE_MM:
                raise StrokeLimitError(i, p, lo, hi, f"cable length {length:.3f} mm")
            # Rounding at the very ends of the stroke is not a violation.
            out.append(lo if p < lo else (hi if p > hi else p))
        return tuple(out)

    def positions_to_lengths(self, positions_mm: Sequence[float]) -> tuple[float, ...]:
        """Cable lengths for one actuator position per axis (no stroke check: report what is)."""
        if len(positions_mm) != len(self.axes):
            raise UsageError(f"expected {len(self.axes)} positions, got {len(positions_mm)}")
        return tuple(g.length_mm(float(p)) for g, p in zip(self.axes, positions_mm, strict=True))

    def check_positions(self, positions_mm: Sequence[float]) -> None:
        """Raise :class:`StrokeLimitError` if any actuator position is outside its stroke."""
        if len(positions_mm) != len(self.axes):
            raise UsageError(f"expected {len(self.axes)} positions, got {len(positions_mm)}")
        for i, (geo, p) in enumerate(zip(self.axes, positions_mm, strict=True)):
            lo, hi = geo.stroke_min_mm, geo.stroke_max_mm
            if not lo - STROKE_TOLERANCE_MM <= p <= hi + STROKE_TOLERANCE_MM:
                raise StrokeLimitError(i, float(p), lo, hi, "the target")
