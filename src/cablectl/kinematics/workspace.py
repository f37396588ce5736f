"""Random valid configurations and the reachable workspace (tip positions) they span."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cablectl.kinematics.geometry import RobotGeometry
from cablectl.kinematics.robot import routed_model_of, within_limits
from cablectl.robot import checks
from cablectl.robot import kinematics as rk
from cablectl.robot.legacy import Robot

FloatArray = NDArray[np.float64]

__all__ = ["sample_valid_arcs", "sample_workspace"]


def sample_valid_arcs(n: int, geometry: Robot, rng: np.random.Generator) -> FloatArray:
    """Draw ``n`` random configurations (n, N, 3) that respect every limit.

    Segments keep their rest lengths; each curvature vector ``kappa (cos phi, sin phi)`` is
    uniform over the disc ``kappa s <= max_bend`` (:func:`cablectl.robot.kinematics.sample_arcs`)
    and configurations whose actuators leave their travel are rejected and redrawn: a
    description's actuator maps (:func:`cablectl.robot.checks.within_travel`), a legacy
    geometry's ``[slack_margin_m, stroke_m]`` (:func:`cablectl.kinematics.within_limits`).
    """
    if n < 0:
        raise ValueError("n must be >= 0")
    if isinstance(geometry, RobotGeometry):
        g = geometry
        model = routed_model_of(g)

        def valid(a: FloatArray) -> NDArray[np.bool_]:
            return within_limits(a, g)
    else:
        model = rk.routed_model(geometry)

        def valid(a: FloatArray) -> NDArray[np.bool_]:
            return checks.within_travel(a, model)

    out = np.empty((n, model.segment_count, 3))
    filled = 0
    while filled < n:
        cand = rk.sample_arcs(model, rng, max(64, int(1.6 * (n - filled))))
        good = cand[valid(cand)]
        take = min(good.shape[0], n - filled)
        out[filled : filled + take] = good[:take]
        filled += take
    return out


def sample_workspace(n: int, geometry: Robot, rng: np.random.Generator) -> FloatArray:
    """Tip positions (n, 3) [m] of ``n`` random valid configurations (:func:`sample_valid_arcs`)."""
    return rk.tip_transform(sample_valid_arcs(n, geometry, rng))[:, :3, 3]
