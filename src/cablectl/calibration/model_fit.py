"""The model fit: the robot as built, by least squares on measured tip positions (pure).

Unknowns, for a robot description of C cables: per cable its length offset at the zero
position (C), and for every cable hole (one per segment a cable passes) its radius and
angle. Today's two-segment robot has 24: 6 offsets and 9 holes (cables 1-3 in segment 1's
discs, cables 4-6 in segment 1's and in segment 2's); the three-segment, nine-cable one 45
(9 offsets, 18 holes). Data: per pose the actuator positions as the (calibrated) SoftPots
measure them and the tip position from the reference. The predicted tip is the forward
kinematics of the positions (:mod:`cablectl.robot.kinematics`) through the candidate
description; the fit minimises the tip residuals with :func:`scipy.optimize.least_squares`
(trust region, bounds that keep the robot inside what the description accepts).

Every parameter is observable from tip positions alone: per segment the cable lengths are an
affine function of ``(S, S kx, S ky)`` whose coefficients are the hole coordinates and the
offsets, and poses spread over the workspace excite all of them (the recovery tests show it).
The segments' rest lengths are not fitted: in the forward kinematics of measured positions a
rest length enters only through the cable lengths at the zero position, where lengthening
segment ``j`` by ``d`` is the same as lengthening by ``d`` the offset of every cable that
passes it — the tips cannot tell them apart (the offsets take it). The actuator zeros are the
offsets too (a zero ``d`` mm higher is an offset ``d`` mm longer).

Parameter order: the C offsets (mm); then the hole groups, first every segment's own cables'
holes in it (base first), then the holes of the cables passing a segment they do not end on
(by the segment they end on, then the segment passed); per group the relative radius errors,
then the angle errors (degrees). For today's robot this is the order of
:func:`geometry_from_parameters`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from cablectl.errors import ConfigError, KinematicsError
from cablectl.kinematics import RobotGeometry
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.legacy import description_from_geometry

__all__ = [
    "DescriptionFit",
    "FitErrors",
    "HeldOutErrors",
    "ModelFit",
    "consistent_parameters",
    "description_from_parameters",
    "fit_description",
    "fit_model",
    "geometry_from_parameters",
    "hole_groups",
    "parameter_count",
    "predict_description_tips_m",
    "predict_tips_m",
    "pretensioned",
]

FloatArray = NDArray[np.float64]
PARAMETERS = 24
"""The two-segment robot's parameter count (:func:`geometry_from_parameters`)."""
_OFFSET_BOUND_MM = 10.0
_RADIUS_BOUND = 0.2  # relative
_ANGLE_BOUND_DEG = 10.0


def hole_groups(robot: RobotDescription) -> list[tuple[int, tuple[int, ...]]]:
    """The fitted hole groups in parameter order: ``(segment index, cable indices)``."""
    ends = [c.ends_on_segment - 1 for c in robot.cables]
    n = robot.segment_count
    own = [(j, tuple(c for c, e in enumerate(ends) if e == j)) for j in range(n)]
    through = [
        (i, tuple(c for c, e in enumerate(ends) if e == j)) for j in range(n) for i in range(j)
    ]
    return [(seg, cables) for seg, cables in own + through if cables]


def parameter_count(robot: RobotDescription) -> int:
    """How many parameters the fit of ``robot`` has: C offsets and two per cable hole."""
    return robot.cable_count + 2 * sum(len(c.route) for c in robot.cables)


def description_from_parameters(drawing: RobotDescription, x: ArrayLike) -> RobotDescription:
    """The drawing with the parameters applied (order: the module docstring)."""
    v = np.asarray(x, dtype=np.float64)
    count = parameter_count(drawing)
    if v.shape != (count,):
        raise ConfigError(f"need {count} model parameters, got shape {v.shape}")
    data: dict[str, Any] = drawing.model_dump()
    cables = data["cables"]
    for c, cable in enumerate(cables):
        cable["length_offset_m"] = drawing.cables[c].length_offset_m + float(v[c]) * 1e-3
    at = drawing.cable_count
    for seg, group in hole_groups(drawing):
        k = len(group)
        for i, c in enumerate(group):
            hole = cables[c]["route"][seg]
            built = drawing.cables[c].route[seg]
            hole["radius_m"] = built.radius_m * (1.0 + float(v[at + i]))
            hole["angle_rad"] = built.angle_rad + math.radians(float(v[at + k + i]))
        at += 2 * k
    return RobotDescription.model_validate(data)


def consistent_parameters(drawing: RobotDescription, x: ArrayLike) -> FloatArray:
    """The parameters with every segment's common cable length left as drawn.

    Per segment, the mean offset of the cables ending on it is subtracted from theirs: what
    the offsets of a segment's cables share is the length its backbone would need, which
    rigid sections cannot take (the cables would fight: 1 mm is ~300 N on 1 mm steel). The
    differences, which bend it, stay. Order: the module docstring.
    """
    v = np.array(x, dtype=np.float64)
    ends = np.array([c.ends_on_segment - 1 for c in drawing.cables])
    for j in range(drawing.segment_count):
        own = ends == j
        if own.any():
            v[: drawing.cable_count][own] -= float(np.mean(v[: drawing.cable_count][own]))
    return v


def pretensioned(
    robot: RobotGeometry | RobotDescription, pretension_mm: float
) -> RobotGeometry | RobotDescription:
    """The robot with every cable's length offset ``pretension_mm`` longer.

    The model then pulls every cable that much further than the shape needs: a tension that
    keeps the cables of a segment taut on both sides (a cable that goes slack leaves its
    segment free in one direction: gravity and friction then decide where it stops).
    """
    if not math.isfinite(pretension_mm):
        raise ConfigError("the pretension must be finite")
    shift = pretension_mm * 1e-3
    if isinstance(robot, RobotGeometry):
        offsets = tuple(v + shift for v in robot.cable_length_offsets_m)
        return RobotGeometry.model_validate(
            {**robot.model_dump(), "cable_length_offsets_m": offsets}
        )
    data: dict[str, Any] = robot.model_dump()
    for cable in data["cables"]:
        cable["length_offset_m"] += shift
    return RobotDescription.model_validate(data)


def predict_description_tips_m(robot: RobotDescription, positions_mm: ArrayLike) -> FloatArray:
    """Tip positions (M, 3) [m] for measured actuator positions (M, C) [mm]."""
    m = rk.routed_model(robot)
    arcs = rk.lengths_to_arcs(rk.positions_mm_to_lengths(positions_mm, m), m)
    tips: FloatArray = rk.tip_transform(arcs)[..., :3, 3]
    return tips


def geometry_from_parameters(drawing: RobotGeometry, x: ArrayLike) -> RobotGeometry:
    """The two-segment drawing with the 24 parameters applied.

    ``x``: 6 cable length offsets (mm); then for segment 1's holes, segment 2's holes and the
    holes of cables 4-6 in segment 1, three relative radius errors and three angle errors (deg).
    """
    v = np.asarray(x, dtype=np.float64)
    if v.shape != (PARAMETERS,):
        raise ConfigError(f"need {PARAMETERS} model parameters, got shape {v.shape}")
    data: dict[str, Any] = drawing.model_dump()
    data["cable_length_offsets_m"] = tuple(float(o) * 1e-3 for o in v[:6])

    def holes(radius: float, angles: tuple[float, ...], block: FloatArray) -> tuple[Any, Any]:
        radii = tuple(radius * (1.0 + float(e)) for e in block[:3])
        built = tuple(a + math.radians(float(e)) for a, e in zip(angles, block[3:], strict=True))
        return radii, built

    s1, s2 = drawing.segment1, drawing.segment2
    data["segment1"]["hole_radii_m"], data["segment1"]["hole_angles_rad"] = holes(
        s1.cable_radius_m, s1.cable_angles_rad, v[6:12]
    )
    data["segment2"]["hole_radii_m"], data["segment2"]["hole_angles_rad"] = holes(
        s2.cable_radius_m, s2.cable_angles_rad, v[12:18]
    )
    if drawing.d2_in_1_m > 0:
        data["d2_in_1_hole_radii_m"], data["d2_in_1_hole_angles_rad"] = holes(
            drawing.d2_in_1_m, s2.cable_angles_rad, v[18:24]
        )
    return RobotGeometry.model_validate(data)


def _as_description(geometry: RobotGeometry) -> RobotDescription:
    """The two-segment geometry as the description the fit works on (positions as its own)."""
    return description_from_geometry(geometry, end_stop_margin_mm=0.0)


def predict_tips_m(geometry: RobotGeometry, positions_mm: ArrayLike) -> FloatArray:
    """Tip positions (N, 3) [m] for measured actuator positions (N, 6) [mm]."""
    return predict_description_tips_m(_as_description(geometry), positions_mm)


@dataclass(frozen=True, slots=True)
class HeldOutErrors:
    """How well a fit (or a correction) predicts the tip, on fitted and held-out poses."""

    fit_residuals_mm: FloatArray
    """|tip error| per fitted pose with the fit, mm."""
    holdout_before_mm: FloatArray
    """|tip error| per held-out pose before it (the drawing, or the model alone), mm."""
    holdout_after_mm: FloatArray
    """|tip error| per held-out pose with the fit, mm."""

    @staticmethod
    def _rms(v: FloatArray) -> float:
        return float(np.sqrt(np.mean(v**2))) if v.size else math.nan

    @property
    def rms_before_mm(self) -> float:
        """Held-out tip RMS before the fit, mm."""
        return self._rms(self.holdout_before_mm)

    @property
    def rms_after_mm(self) -> float:
        """Held-out tip RMS with the fit, mm."""
        return self._rms(self.holdout_after_mm)

    @property
    def max_after_mm(self) -> float:
        """Held-out largest tip error with the fit, mm."""
        return float(np.max(self.holdout_after_mm)) if self.holdout_after_mm.size else math.nan


@dataclass(frozen=True, slots=True)
class FitErrors(HeldOutErrors):
    """A model fit's parameters and how well it predicts the tip."""

    parameters: FloatArray
    """The fitted values (order: the module docstring)."""


@dataclass(frozen=True, slots=True)
class DescriptionFit(FitErrors):
    """A fitted robot description and its errors."""

    description: RobotDescription
    """The drawing with the fitted offsets and holes."""


@dataclass(frozen=True, slots=True)
class ModelFit(FitErrors):
    """The fitted two-segment geometry and its errors (the 24 parameters)."""

    geometry: RobotGeometry
    """The drawing with the fitted offsets and holes (``[geometry]`` fields)."""


def fit_description(
    drawing: RobotDescription,
    positions_mm: ArrayLike,
    tips_m: ArrayLike,
    *,
    holdout_every: int = 4,
    consistent: bool = False,
) -> DescriptionFit:
    """Fit offsets and holes to poses (M, C) mm and tips (M, 3) m; every k-th pose held out.

    ``consistent``: the offsets keep every segment's common cable length as drawn
    (:func:`consistent_parameters`), for a robot whose sections cannot change length.
    Raises :class:`ConfigError` for too few poses or non-finite data.
    """
    p = np.asarray(positions_mm, dtype=np.float64)
    t = np.asarray(tips_m, dtype=np.float64)
    c = drawing.cable_count
    if p.ndim != 2 or p.shape[1] != c or t.shape != (p.shape[0], 3):
        raise ConfigError(f"need (M, {c}) positions and (M, 3) tips, got {p.shape} and {t.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(t))):
        raise ConfigError("model calibration data must be finite")
    n = parameter_count(drawing)
    held = np.zeros(p.shape[0], dtype=bool)
    if holdout_every > 1:
        held[holdout_every - 1 :: holdout_every] = True
    train = ~held
    if 3 * int(train.sum()) < 2 * n:
        raise ConfigError(
            f"need at least {math.ceil(2 * n / 3)} fitted poses for {n} parameters, "
            f"got {int(train.sum())}"
        )

    def params(x: FloatArray) -> FloatArray:
        return consistent_parameters(drawing, x) if consistent else x

    def residuals(x: FloatArray) -> FloatArray:
        try:
            robot = description_from_parameters(drawing, params(x))
            out: FloatArray = (predict_description_tips_m(robot, p[train]) - t[train]).ravel()
            out = out * 1e3
        except (KinematicsError, ValueError):
            out = np.full(3 * int(train.sum()), 1e3)
        return out

    groups = hole_groups(drawing)
    bound = np.concatenate(
        [np.full(c, _OFFSET_BOUND_MM)]
        + [np.repeat([_RADIUS_BOUND, _ANGLE_BOUND_DEG], len(g)) for _, g in groups]
    )
    scale = np.concatenate([np.ones(c)] + [np.repeat([0.01, 1.0], len(g)) for _, g in groups])
    result = least_squares(
        residuals,
        np.zeros(n),
        bounds=(-bound, bound),
        x_scale=scale,
        diff_step=1e-6,
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
        max_nfev=200 * n,
    )
    fitted_x = params(np.asarray(result.x))
    fitted = description_from_parameters(drawing, fitted_x)

    def errors(robot: RobotDescription, rows: NDArray[np.bool_]) -> FloatArray:
        tips = predict_description_tips_m(robot, p[rows])
        result: FloatArray = np.linalg.norm(tips - t[rows], axis=1) * 1e3
        return result

    return DescriptionFit(
        parameters=fitted_x,
        fit_residuals_mm=errors(fitted, train),
        holdout_before_mm=errors(drawing, held),
        holdout_after_mm=errors(fitted, held),
        description=fitted,
    )


def fit_model(
    drawing: RobotGeometry,
    positions_mm: ArrayLike,
    tips_m: ArrayLike,
    *,
    holdout_every: int = 4,
    consistent: bool = False,
) -> ModelFit:
    """Fit the two-segment robot's 24 parameters to poses (N, 6) mm and tips (N, 3) m.

    :func:`fit_description` on the geometry's description (``consistent`` as there); the
    result as a geometry.
    Raises :class:`ConfigError` for too few poses or non-finite data.
    """
    # the parameters apply to the drawing's nominal holes and zero offsets (as-built fields of
    # ``drawing`` are not compounded): the description of the drawing with all of them zero
    base = _as_description(geometry_from_parameters(drawing, np.zeros(PARAMETERS)))
    fit = fit_description(
        base, positions_mm, tips_m, holdout_every=holdout_every, consistent=consistent
    )
    return ModelFit(
        parameters=fit.parameters,
        fit_residuals_mm=fit.fit_residuals_mm,
        holdout_before_mm=fit.holdout_before_mm,
        holdout_after_mm=fit.holdout_after_mm,
        geometry=geometry_from_parameters(drawing, fit.parameters),
    )
