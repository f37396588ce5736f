"""Today's two-segment robot as a :class:`RobotGeometry`: a view of the one kinematics.

Every function here takes the legacy geometry (the daemon's ``[geometry]`` table, the
``cablectl kin`` CLI's ``--geometry`` file), converts it once to the robot description it
stands for (:func:`cablectl.robot.legacy.description_from_geometry`, cached) and calls the
N-segment kinematics of :mod:`cablectl.robot.kinematics` and the one target check of
:mod:`cablectl.robot.checks`: there is no second model of the robot. What is left here is
the two-segment shapes (``arcs`` of shape ``(..., 2, 3)``, six cables, Jacobians as
``(..., 6, 6)`` matrices) and the geometry's own actuator range ``[slack_margin_m,
stroke_m]`` in metres.

Configurations are ``arcs`` arrays of shape ``(..., 2, 3)`` with ``arcs[..., i, :] =
(s_i, kappa_i, phi_i)`` for segment ``i`` (0 = base segment); segment 2's ``phi`` is measured
in segment 1's tip frame. Cables 1-3 (indices 0-2) end on segment 1, cables 4-6 (3-5) on
segment 2 and run through segment 1 first at radius ``d2_in_1``. All lengths are the
*actuator-side* lengths: for a segment-2 cable the sum of its path through both segments.
Twists and Jacobians use the robot's base frame: rows 0-2 the tip velocity [m per unit
parameter], rows 3-5 its angular velocity [rad per unit parameter].
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cablectl.errors import InvalidLengthsError
from cablectl.kinematics.geometry import RobotGeometry
from cablectl.robot import checks as _checks
from cablectl.robot import kinematics as _rk
from cablectl.robot import legacy as _legacy

FloatArray = NDArray[np.float64]

__all__ = [
    "CONTINUOUS_DRAW_INTERVALS",
    "DEFAULT_ARC_LENGTH_TOLERANCE_M",
    "actuator_lengths_to_arcs",
    "arcs_to_actuator_lengths",
    "arcs_to_curvature_vectors",
    "cable_paths",
    "check_lengths",
    "curvature_vectors_to_arcs",
    "disc_frames",
    "jacobian_arcs",
    "jacobian_curvature_vectors",
    "jacobian_lengths",
    "lengths_to_positions",
    "positions_to_lengths",
    "rest_actuator_lengths",
    "routed_model_of",
    "segment_transforms",
    "tip_transform",
    "within_limits",
]

CONTINUOUS_DRAW_INTERVALS = _rk.CONTINUOUS_DRAW_INTERVALS
"""Disc intervals drawn for a segment modelled as a continuous backbone (it has no discs)."""

DEFAULT_ARC_LENGTH_TOLERANCE_M = _checks.DEFAULT_ARC_LENGTH_TOLERANCE_M
"""How far a segment's implied backbone length may differ from its rest length, m."""


@lru_cache(maxsize=64)
def routed_model_of(geometry: RobotGeometry) -> _rk.RoutedModel:
    """The one kinematics' arrays of a legacy geometry (converted once, cached).

    Its actuator maps have no end-stop margin: the geometry's own range
    ``[slack_margin_m, stroke_m]`` is checked here, not through the maps.
    """
    return _rk.routed_model(_legacy.description_from_geometry(geometry, end_stop_margin_mm=0.0))


def _arcs(arcs: ArrayLike) -> FloatArray:
    a = np.asarray(arcs, dtype=np.float64)
    if a.shape[-2:] != (2, 3):
        raise ValueError(f"arcs must have shape (..., 2, 3), got {a.shape}")
    return a


def _lengths6(lengths_m: ArrayLike) -> FloatArray:
    a = np.asarray(lengths_m, dtype=np.float64)
    if a.shape[-1:] != (6,):
        raise ValueError(f"expected shape (..., 6), got {a.shape}")
    return a


def arcs_to_curvature_vectors(arcs: ArrayLike) -> FloatArray:
    """``(s, kappa, phi)`` -> ``(s, kx, ky)``, (..., 2, 3): ``robot.kinematics.arcs_to_u``."""
    return _rk.arcs_to_u(_arcs(arcs))


def curvature_vectors_to_arcs(u: ArrayLike) -> FloatArray:
    """``(s, kx, ky)`` -> ``(s, kappa, phi)``, (..., 2, 3): ``robot.kinematics.u_to_arcs``."""
    return _rk.u_to_arcs(_arcs(u))


def rest_actuator_lengths(geometry: RobotGeometry) -> FloatArray:
    """Actuator-side cable lengths (6,) [m] of the straight rest shape (paths, no offsets)."""
    m = routed_model_of(geometry)
    result: FloatArray = m.zero_lengths_m - m.length_offset_m
    return result


def arcs_to_actuator_lengths(arcs: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Six actuator-side cable lengths (..., 6) [m] of a configuration, with the coupling.

    ``L_1..3 = l(arc 1; holes 1-3)``; ``L_4..6 = l(arc 1; holes 4-6 in segment 1) +
    l(arc 2; holes 4-6)``: :func:`cablectl.robot.kinematics.cable_lengths`.
    """
    return _rk.cable_lengths(_arcs(arcs), routed_model_of(geometry))


def actuator_lengths_to_arcs(lengths_m: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Configuration (..., 2, 3) from the six actuator-side cable lengths [m].

    Segment 1 from cables 1-3, then segment 2 from what is left of cables 4-6 after their
    path through segment 1: :func:`cablectl.robot.kinematics.lengths_to_arcs` (a backbone
    the lengths make negative is answered, ``s < 0``: :func:`within_limits` refuses it).

    Raises
    ------
    KinematicsError
        If the lengths of a segment do not belong to any n-section arc.
    """
    return _rk.lengths_to_arcs(_lengths6(lengths_m), routed_model_of(geometry), any_backbone=True)


def segment_transforms(arcs: ArrayLike, geometry: RobotGeometry | None = None) -> FloatArray:
    """Poses (..., 2, 4, 4) of the two segment tips in the robot base frame.

    ``[..., 0]`` is ``T1`` (segment-1 tip), ``[..., 1]`` is ``T1 T2`` (the robot tip).
    ``geometry`` is not needed by the constant-curvature transform; it is accepted so all
    whole-robot functions share one signature.
    """
    result: FloatArray = _rk.segment_frames(_arcs(arcs))[..., 1:, :, :]
    return result


def tip_transform(arcs: ArrayLike, geometry: RobotGeometry | None = None) -> FloatArray:
    """Pose (..., 4, 4) of the robot tip in the base frame: ``T_tip = T1 T2`` (metres)."""
    return _rk.tip_transform(_arcs(arcs))


def disc_frames(arcs: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Poses (..., n1 + 1 + n2, 4, 4) of every disc of both segments, base disc first.

    See :func:`cablectl.robot.kinematics.disc_frames`; a continuous segment is drawn with
    :data:`CONTINUOUS_DRAW_INTERVALS` intervals.
    """
    return _rk.disc_frames(_arcs(arcs), routed_model_of(geometry))


def cable_paths(arcs: ArrayLike, geometry: RobotGeometry) -> tuple[FloatArray, FloatArray]:
    """Points where the six cables pass the discs, in the base frame [m] (for drawing).

    Returns ``(cables_1, cables_2)``: ``cables_1`` has shape (..., 3, n1 + 1, 3), the holes
    of cables 1-3 in segment 1's discs; ``cables_2`` has shape (..., 3, n1 + n2 + 2, 3),
    cables 4-6 through segment 1's discs and then segment 2's (its base disc, shared with
    segment 1's tip, included again): :func:`cablectl.robot.kinematics.cable_hole_points`.
    """
    points = _rk.cable_hole_points(_arcs(arcs), routed_model_of(geometry))
    return np.stack(points[:3], axis=-3), np.stack(points[3:], axis=-3)


def jacobian_curvature_vectors(u: ArrayLike, geometry: RobotGeometry | None = None) -> FloatArray:
    """Tip twist Jacobian (..., 6, 6) w.r.t. ``(s1, kx1, ky1, s2, kx2, ky2)``.

    ``u`` has shape (..., 2, 3) with rows ``(s, kx, ky)``; smooth and non-singular at the
    straight shape too (:func:`cablectl.robot.kinematics.tip_jacobian_u`).
    """
    v = _arcs(u)
    return _rk.tip_jacobian_u(v).reshape(*v.shape[:-2], 6, 6)


def jacobian_arcs(arcs: ArrayLike, geometry: RobotGeometry | None = None) -> FloatArray:
    """Tip twist Jacobian (..., 6, 6) w.r.t. the arc parameters ``(s1, k1, phi1, s2, k2, phi2)``.

    Columns follow ``arcs.reshape(..., 6)``; at ``kappa = 0`` the ``phi`` columns vanish
    (:func:`cablectl.robot.kinematics.tip_jacobian_arcs`).
    """
    a = _arcs(arcs)
    return _rk.tip_jacobian_arcs(a).reshape(*a.shape[:-2], 6, 6)


def jacobian_lengths(arcs: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Tip twist Jacobian (..., 6, 6) w.r.t. the six actuator-side cable lengths [per m].

    Column ``j`` is the tip twist per metre of extra length of cable ``j + 1`` (extensible
    segments: :func:`cablectl.robot.kinematics.tip_jacobian_lengths`).
    """
    return _rk.tip_jacobian_lengths(_arcs(arcs), routed_model_of(geometry))


def lengths_to_positions(lengths_m: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Actuator positions (..., 6) [m] for actuator-side lengths: ``p = zero + L_rest + dL - L``.

    ``dL`` is the geometry's ``cable_length_offsets_m`` (zero for the drawing).
    """
    mm = _rk.lengths_to_positions_mm(_lengths6(lengths_m), routed_model_of(geometry))
    result: FloatArray = mm * 1e-3
    return result


def positions_to_lengths(positions_m: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Actuator-side lengths (..., 6) [m] for positions [m]: ``L = L_rest + dL - (p - zero)``."""
    return _rk.positions_mm_to_lengths(_lengths6(positions_m) * 1e3, routed_model_of(geometry))


def _positions_ok(
    positions_m: FloatArray, geometry: RobotGeometry, tol: float
) -> NDArray[np.bool_]:
    """Per cable whether its actuator is in the geometry's ``[slack_margin_m, stroke_m]``."""
    result: NDArray[np.bool_] = (positions_m >= geometry.slack_margin_m - tol) & (
        positions_m <= geometry.stroke_m + tol
    )
    return result


def within_limits(
    arcs: ArrayLike,
    geometry: RobotGeometry,
    *,
    tol: float = 1e-12,
    arc_length_tolerance_m: float = DEFAULT_ARC_LENGTH_TOLERANCE_M,
) -> NDArray[np.bool_]:
    """Whether configurations (...,) are valid: inextensible, bend limits, stroke, no slack.

    Each segment's arc length within ``arc_length_tolerance_m`` of its rest length (the
    backbone does not stretch), every bend within its limit (the one bend check,
    :func:`cablectl.robot.kinematics.within_bend_limits`) and every actuator position in
    ``[slack_margin_m, stroke_m]`` with absolute tolerance ``tol`` [m].
    """
    a = _arcs(arcs)
    m = routed_model_of(geometry)
    ok_len = np.all(np.abs(a[..., 0] - m.rest_length_m) <= arc_length_tolerance_m, axis=-1)
    positions = lengths_to_positions(_rk.cable_lengths(a, m), geometry)
    ok_pos = np.all(_positions_ok(positions, geometry, tol), axis=-1)
    result: NDArray[np.bool_] = ok_len & _rk.within_bend_limits(a, m) & ok_pos
    return result


def check_lengths(
    lengths_m: ArrayLike,
    geometry: RobotGeometry,
    tolerance_m: float = DEFAULT_ARC_LENGTH_TOLERANCE_M,
    *,
    bend: bool = True,
    stroke: bool = True,
    tol: float = 1e-12,
) -> FloatArray:
    """The configuration (2, 3) of six actuator-side cable lengths [m], if it is a valid one.

    :func:`cablectl.robot.checks.check_lengths` (rules ``"sections"``, ``"stretch"`` and,
    unless ``bend=False``, ``"bend"``), then, unless ``stroke=False``, the geometry's
    actuator range: :class:`~cablectl.errors.InvalidLengthsError` ``"stroke"`` for an
    actuator outside ``[slack_margin_m, stroke_m]`` (tolerance ``tol``, m).
    """
    lengths = _lengths6(lengths_m)
    if lengths.shape != (6,):
        raise ValueError(f"check_lengths takes one set of six lengths, got shape {lengths.shape}")
    arcs = _checks.check_lengths(lengths, routed_model_of(geometry), tolerance_m, bend=bend)
    if not stroke:
        return arcs
    positions = lengths_to_positions(_rk.cable_lengths(arcs, routed_model_of(geometry)), geometry)
    for cable in np.flatnonzero(~_positions_ok(positions, geometry, tol)):
        p = float(positions[cable])
        raise InvalidLengthsError(
            f"cable {cable + 1}: its actuator would be at {p * 1e3:.2f} mm, outside "
            f"{geometry.slack_margin_m * 1e3:g}…{geometry.stroke_m * 1e3:g} mm (stroke, "
            "no slack)",
            kind="stroke",
            cable=int(cable) + 1,
            details={"position_m": p, "range_m": [geometry.slack_margin_m, geometry.stroke_m]},
        )
    return arcs
