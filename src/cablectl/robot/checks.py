"""The one definition of a valid target shape of a described robot (pure numpy, SI).

A target is valid when its shape is an inextensible constant-curvature one (every segment's
backbone at its rest length, within a tolerance), within every segment's bend limit, and
every actuator within its usable travel (the actuator map's job:
:class:`cablectl.control.axes.AxisMap`, built from the same description). The daemon's
target checks, the arc-space paths and the IK's final check all use these functions.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cablectl.errors import InvalidLengthsError, KinematicsError, UsageError
from cablectl.robot.description import RobotDescription
from cablectl.robot.kinematics import (
    BEND_TOLERANCE_RAD,
    RoutedModel,
    bend_angles,
    bend_limits_rad,
    cable_lengths,
    lengths_to_arcs,
    lengths_to_positions_mm,
    routed_model,
    segments_within_bend_limits,
)

__all__ = [
    "BEND_TOLERANCE_RAD",
    "DEFAULT_ARC_LENGTH_TOLERANCE_M",
    "arcs_from_kappa_phi",
    "bend_limits_rad",
    "check_bends",
    "check_lengths",
    "within_travel",
]

FloatArray = NDArray[np.float64]

#: How far a segment's backbone length implied by cable lengths may differ from its rest
#: length before the lengths count as impossible (the backbone is inextensible), m. The
#: daemon's ``limits.arc_length_tolerance_mm`` default is this value.
DEFAULT_ARC_LENGTH_TOLERANCE_M = 1e-3


def _model(robot: RobotDescription | RoutedModel) -> RoutedModel:
    return robot if isinstance(robot, RoutedModel) else routed_model(robot)


def arcs_from_kappa_phi(
    kappa_phi: Sequence[Sequence[float]], robot: RobotDescription | RoutedModel
) -> FloatArray:
    """Arcs (N, 3) of the inextensible robot for one ``(kappa 1/m, phi rad)`` per segment.

    Raises :class:`UsageError` unless there is exactly one pair per segment.
    """
    m = _model(robot)
    n = m.segment_count
    if len(kappa_phi) != n or any(len(kp) != 2 for kp in kappa_phi):
        raise UsageError(
            f"need (kappa_per_m, phi_rad) for each of the robot's {n} segments, "
            f"got {len(kappa_phi)}"
        )
    arcs = np.zeros((n, 3))
    arcs[:, 0] = m.rest_length_m
    arcs[:, 1:] = np.asarray(kappa_phi, dtype=np.float64)
    return arcs


def check_bends(arcs: ArrayLike, robot: RobotDescription | RoutedModel) -> None:
    """Raise :class:`InvalidLengthsError` (``"bend"``) naming the first segment over its limit.

    Parameters
    ----------
    arcs : array-like, shape (N, 3)
        ``(s, kappa, phi)`` per segment; the bend is ``|kappa| s``.
    """
    limits = bend_limits_rad(robot)
    bends = bend_angles(arcs)
    for seg in np.flatnonzero(~segments_within_bend_limits(arcs, robot)):
        angle, limit = float(bends[seg]), float(limits[seg])
        raise InvalidLengthsError(
            f"segment {seg + 1}: bend angle {np.degrees(angle):.1f}° exceeds the limit "
            f"{np.degrees(limit):.1f}°",
            kind="bend",
            segment=int(seg) + 1,
            details={"bend_rad": angle, "max_bend_rad": limit},
        )


def check_lengths(
    lengths_m: ArrayLike,
    robot: RobotDescription | RoutedModel,
    tolerance_m: float = DEFAULT_ARC_LENGTH_TOLERANCE_M,
    *,
    bend: bool = True,
) -> FloatArray:
    """The configuration (N, 3) of one set of actuator-side cable lengths (C,) [m], if valid.

    Raises :class:`InvalidLengthsError` naming the first rule broken, in this order: the
    lengths fit no n-section arc (``"sections"``); a segment's implied backbone length
    differs from its rest length by more than ``tolerance_m`` (``"stretch"``;
    ``details["nearest_lengths_m"]`` are the same bends at the rest lengths); a bend limit
    (``"bend"``, unless ``bend=False``). The actuator travel is the actuator map's check.
    """
    m = _model(robot)
    lengths = np.asarray(lengths_m, dtype=np.float64)
    if lengths.shape != (m.cable_count,):
        raise UsageError(f"expected {m.cable_count} cable lengths, got shape {lengths.shape}")
    if not np.all(np.isfinite(lengths)):
        raise InvalidLengthsError("cable lengths must be finite", kind="sections")
    try:
        arcs = lengths_to_arcs(lengths, m, any_backbone=True)
    except KinematicsError as exc:
        raise InvalidLengthsError(
            f"no shape takes these cable lengths: {exc}", kind="sections"
        ) from None
    rest = m.rest_length_m
    for seg in range(m.segment_count):
        s_m, rest_m = float(arcs[seg, 0]), float(rest[seg])
        if abs(s_m - rest_m) > tolerance_m:
            nearest = arcs.copy()
            nearest[:, 0] = rest
            raise InvalidLengthsError(
                f"segment {seg + 1}: these cable lengths need a backbone of {s_m * 1e3:.2f} mm "
                f"but it is {rest_m * 1e3:.2f} mm long and inextensible (tolerance "
                f"{tolerance_m * 1e3:g} mm): no shape takes them"
                + (" (some cables would be slack)" if s_m > rest_m else ""),
                kind="stretch",
                segment=seg + 1,
                details={
                    "arc_length_m": s_m,
                    "rest_length_m": rest_m,
                    "tolerance_m": tolerance_m,
                    "nearest_lengths_m": cable_lengths(nearest, m).tolist(),
                },
            )
    if bend:
        check_bends(arcs, m)
    return arcs


def within_travel(
    arcs: ArrayLike, robot: RobotDescription | RoutedModel, *, tol_mm: float = 1e-9
) -> NDArray[np.bool_]:
    """Whether every actuator of shapes (..., N, 3) is within its usable travel, (...,)."""
    m = _model(robot)
    positions = lengths_to_positions_mm(cable_lengths(arcs, m), m)
    lo, hi = m.usable_mm[:, 0], m.usable_mm[:, 1]
    result: NDArray[np.bool_] = np.all(
        (positions >= lo - tol_mm) & (positions <= hi + tol_mm), axis=-1
    )
    return result
