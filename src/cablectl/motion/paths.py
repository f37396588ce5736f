"""Constant-curvature paths for ``set_arcs`` / ``set_tip`` moves, as actuator positions.

A move between two shapes is interpolated per segment in the curvature-vector plane,
``(kx, ky) = κ (cos φ, sin φ)``, linearly in the path parameter ``u``; each sample is
an inextensible constant-curvature shape (backbones at their rest lengths), mapped to
every cable's actuator-side length (:func:`cablectl.robot.kinematics.cable_lengths`: a
cable's length sums its path through every segment it passes) and to actuator positions
(:class:`cablectl.control.axes.AxisMap`). :meth:`ControlLoop.move_along` then runs it
time-optimally. Every function takes the robot as a :class:`RobotDescription` (any number
of segments N) or today's :class:`RobotGeometry` (converted by
:func:`cablectl.robot.description_from_geometry`).

Interpolating ``(kx, ky)`` rather than ``(κ, φ)`` passes through the straight shape
instead of swinging around it, and has no 2π wrap of ``φ``.

``set_cable_lengths`` keeps the straight line in actuator space (the user's own
coordinates): a cable length is, for a continuous backbone, exactly linear in
``(kx, ky)`` at fixed backbone length, so when both ends are on the manifold the line is
on it too; with the 7-section model the deviation stays below 0.03 mm of backbone length
even for bends near the limits (see
:func:`manifold_deviation_mm` and the tests), far below the sensors' resolution.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from cablectl.control.axes import AxisMap
from cablectl.errors import InvalidLengthsError, UsageError
from cablectl.robot import checks
from cablectl.robot import kinematics as rk
from cablectl.robot.legacy import Robot, as_description

__all__ = [
    "Robot",
    "arc_space_path",
    "arcs_from_kappa_phi",
    "as_description",
    "curvature_path",
    "manifold_deviation_mm",
    "measured_curvatures",
    "positions_for_curvatures",
]

FloatArray = npt.NDArray[np.float64]


def arcs_from_kappa_phi(kappa_phi: Sequence[Sequence[float]], robot: Robot) -> FloatArray:
    """Arcs (N, 3) ``(s, κ, φ)`` of the inextensible robot for per-segment (κ 1/m, φ rad)."""
    return checks.arcs_from_kappa_phi(kappa_phi, as_description(robot))


def curvature_vectors(arcs: npt.ArrayLike) -> FloatArray:
    """``(kx1, ky1, …, kxN, kyN)`` (..., 2N) of arcs (..., N, 3)."""
    return rk.arcs_to_curvatures(arcs)


def curvature_path(start_arcs: npt.ArrayLike, goal_arcs: npt.ArrayLike, samples: int) -> FloatArray:
    """``samples`` curvature vectors (M, 2N), linear in ``u`` from ``start_arcs`` to the goal."""
    if samples < 2:
        raise UsageError("a path needs at least 2 samples")
    q0 = curvature_vectors(start_arcs)
    q1 = curvature_vectors(goal_arcs)
    u = np.linspace(0.0, 1.0, samples)[:, None]
    result: FloatArray = q0 + u * (q1 - q0)
    return result


def positions_for_curvatures(
    q: npt.ArrayLike, robot: Robot, axis_map: AxisMap | None = None
) -> FloatArray:
    """Actuator positions (M, C) mm of inextensible shapes with curvature vectors ``q`` (M, 2N).

    Raises :class:`~cablectl.control.axes.StrokeLimitError` naming the axis of the first
    sample outside its stroke.
    """
    d = as_description(robot)
    m = rk.routed_model(d)
    qa = np.atleast_2d(np.asarray(q, dtype=np.float64))
    amap = axis_map or AxisMap()
    lengths_mm = rk.cable_lengths_u(rk.curvatures_to_u(qa, m), m) * 1e3
    return np.array([amap.lengths_to_positions(row.tolist()) for row in lengths_mm])


def arc_space_path(
    start_arcs: npt.ArrayLike,
    goal_arcs: npt.ArrayLike,
    robot: Robot,
    axis_map: AxisMap | None = None,
    *,
    samples: int = 65,
) -> FloatArray:
    """The path (M, C) mm for :meth:`ControlLoop.move_along` between two shapes.

    ``start_arcs`` is the present shape (e.g. :func:`measured_curvatures` of the measured
    lengths), ``goal_arcs`` the target of ``set_arcs`` or the IK solution of ``set_tip``,
    both (N, 3). Backbones are taken at their rest lengths. Checks every sample's stroke and
    the bend limits of both ends (the bend angle along the way is at most the larger end's).
    """
    d = as_description(robot)
    n = d.segment_count
    for name, arcs in (("start", start_arcs), ("goal", goal_arcs)):
        a = np.asarray(arcs, dtype=np.float64)
        if a.shape != (n, 3) or not np.all(np.isfinite(a)):
            raise UsageError(f"{name} arcs must be finite, shape ({n}, 3)")
        try:
            checks.check_bends(a, d)
        except InvalidLengthsError as exc:
            raise UsageError(f"{name}: {exc}") from None
    q = curvature_path(start_arcs, goal_arcs, samples)
    return positions_for_curvatures(q, d, axis_map)


def measured_curvatures(
    positions_mm: Sequence[float], robot: Robot, axis_map: AxisMap | None = None
) -> FloatArray:
    """Arcs (N, 3) of measured actuator positions, backbones set to their rest lengths."""
    d = as_description(robot)
    amap = axis_map or AxisMap()
    lengths_m = np.asarray(amap.positions_to_lengths(positions_mm)) * 1e-3
    arcs = rk.lengths_to_arcs(lengths_m, d)
    arcs[:, 0] = rk.routed_model(d).rest_length_m
    return arcs


def manifold_deviation_mm(
    positions_mm: npt.ArrayLike, robot: Robot, axis_map: AxisMap | None = None
) -> FloatArray:
    """Per sample (M,) the largest |backbone length − rest length| (mm) the positions imply.

    Zero on the inextensible constant-curvature manifold.
    """
    d = as_description(robot)
    amap = axis_map or AxisMap()
    p = np.atleast_2d(np.asarray(positions_mm, dtype=np.float64))
    lengths_m = np.array([amap.positions_to_lengths(row.tolist()) for row in p]) * 1e-3
    arcs = rk.lengths_to_arcs(lengths_m, d)
    rest = rk.routed_model(d).rest_length_m
    result: FloatArray = np.abs(arcs[..., 0] - rest).max(axis=-1) * 1e3
    return result
