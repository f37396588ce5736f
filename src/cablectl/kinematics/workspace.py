"""Random valid configurations and the reachable workspace (tip positions) they span."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cablectl.kinematics.geometry import RobotGeometry
from cablectl.kinematics.robot import tip_transform, within_limits

FloatArray = NDArray[np.float64]

__all__ = ["sample_valid_arcs", "sample_workspace"]


def sample_valid_arcs(n: int, geometry: RobotGeometry, rng: np.random.Generator) -> FloatArray:
    """Draw ``n`` random configurations (n, 2, 3) that respect every limit.

    Segments keep their rest lengths; each curvature vector ``kappa (cos phi, sin phi)`` is
    uniform over the disc ``kappa s <= max_bend`` and configurations that break the stroke or
    the no-slack rule are rejected and redrawn.
    """
    if n < 0:
        raise ValueError("n must be >= 0")
    rest = geometry.arrays.rest_length_m
    kmax = geometry.arrays.max_curvature_per_m
    out = np.empty((n, 2, 3))
    filled = 0
    while filled < n:
        want = max(64, int(1.6 * (n - filled)))
        radius = kmax * np.sqrt(rng.random((want, 2)))
        angle = rng.uniform(-np.pi, np.pi, (want, 2))
        cand = np.empty((want, 2, 3))
        cand[:, :, 0] = rest
        cand[:, :, 1] = radius
        cand[:, :, 2] = angle
        good = cand[within_limits(cand, geometry)]
        take = min(good.shape[0], n - filled)
        out[filled : filled + take] = good[:take]
        filled += take
    return out


def sample_workspace(n: int, geometry: RobotGeometry, rng: np.random.Generator) -> FloatArray:
    """Tip positions (n, 3) [m] of ``n`` random valid configurations (:func:`sample_valid_arcs`)."""
    return tip_transform(sample_valid_arcs(n, geometry, rng))[:, :3, 3]
