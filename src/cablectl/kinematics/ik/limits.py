"""The IK's view of the limits in ``q``: bend-limit projection, feasibility, pulling inside.

The same limits as :func:`cablectl.kinematics.within_limits` (which decides ``converged``),
written for the curvature vectors the iteration works in.
"""

from __future__ import annotations

import numpy as np

from cablectl.kinematics.arc import STRAIGHT_KAPPA_PER_M
from cablectl.kinematics.geometry import RobotGeometry
from cablectl.kinematics.ik.constants import (
    BoolArray,
    FloatArray,
)
from cablectl.kinematics.robot import routed_model_of
from cablectl.robot import kinematics as rk


def _project_bend(q: FloatArray, kappa_max: FloatArray) -> FloatArray:
    out = q.copy()
    for i in range(2):
        k = np.hypot(q[:, 2 * i], q[:, 2 * i + 1])
        factor = np.minimum(1.0, kappa_max[i] / np.where(k > 0, k, 1.0))
        out[:, 2 * i : 2 * i + 2] *= factor[:, None]
    return out


def _lengths_of_q(q: FloatArray, geometry: RobotGeometry) -> FloatArray:
    """The six actuator-side lengths (M, 6) of configurations ``q`` (no Jacobian)."""
    m = routed_model_of(geometry)
    return rk.cable_lengths_u(rk.curvatures_to_u(q, m), m)


def _feasible(q: FloatArray, geometry: RobotGeometry, tol: float = 1e-12) -> BoolArray:
    """Every cable length within the actuator range and every bend within its limit."""
    ga = geometry.arrays
    m = routed_model_of(geometry)
    u = rk.curvatures_to_u(q, m)
    lengths = rk.cable_lengths_u(u, m)
    ok_len = np.all(
        (lengths >= ga.min_lengths_m - tol) & (lengths <= ga.max_lengths_m + tol), axis=1
    )
    result: BoolArray = ok_len & rk.within_bend_limits(rk.u_to_arcs(u), m)
    return result


def _shrink_to_feasible(q: FloatArray, geometry: RobotGeometry) -> FloatArray:
    """Scale each configuration toward straight (always feasible) until it respects limits."""
    ok = _feasible(q, geometry)
    if np.all(ok):
        return q
    bad = np.nonzero(~ok)[0]
    qb = q[bad]
    lo = np.zeros(bad.size)
    hi = np.ones(bad.size)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        fits = _feasible(qb * mid[:, None], geometry)
        lo = np.where(fits, mid, lo)
        hi = np.where(fits, hi, mid)
    out = q.copy()
    out[bad] = qb * lo[:, None]
    return out


def _straighten(q: FloatArray) -> FloatArray:
    """``q`` with a segment's curvature vector 0 where it is below ``STRAIGHT_KAPPA_PER_M``.

    Such a segment is straight; the rounding left in its curvature vector would otherwise
    report an arbitrary bending direction.
    """
    out = q.copy()
    for seg in range(2):
        tiny = np.hypot(q[:, 2 * seg], q[:, 2 * seg + 1]) < STRAIGHT_KAPPA_PER_M
        out[tiny, 2 * seg : 2 * seg + 2] = 0.0
    return out
