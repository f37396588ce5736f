"""The IK's model, vectorised: tip, Jacobians and cable lengths in ``q = (kx1, ky1, kx2, ky2)``.

The arc lengths are fixed at the rest lengths (inextensible segments). Every value comes
from the one kinematics (:mod:`cablectl.robot.kinematics`) of the geometry's description.
"""

from __future__ import annotations

import numpy as np

from cablectl.kinematics._special import cross_columns
from cablectl.kinematics.geometry import RobotGeometry
from cablectl.kinematics.ik.constants import (
    FloatArray,
)
from cablectl.kinematics.robot import routed_model_of
from cablectl.robot import kinematics as rk


def _u_from_q(q: FloatArray, rest: FloatArray) -> FloatArray:
    u = np.empty((q.shape[0], 2, 3))
    u[:, :, 0] = rest
    u[:, :, 1] = q[:, 0::2]
    u[:, :, 2] = q[:, 1::2]
    return u


def _tip(q: FloatArray, rest: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Tip position (M, 3) and tip z axis (M, 3)."""
    tip = rk.segment_frames_u(_u_from_q(q, rest))[:, -1]
    return tip[:, :3, 3], tip[:, :3, 2]


def _evaluate(
    q: FloatArray, geometry: RobotGeometry, want_axis: bool
) -> tuple[FloatArray, FloatArray, FloatArray | None, FloatArray | None, FloatArray, FloatArray]:
    """Tip (M,3), dtip/dq (M,3,4), axis, daxis/dq, lengths (M,6), dlengths/dq (M,6,4)."""
    m = routed_model_of(geometry)
    u = _u_from_q(q, m.rest_length_m)
    frames = rk.segment_frames_u(u)[:, -1]
    tip = frames[:, :3, 3]
    jac = rk.tip_jacobian_u(u)[..., 1:]  # (M, 6, 2, 2): the curvature columns
    jp = jac[:, :3].reshape(q.shape[0], 3, 4)
    axis = jaxis = None
    if want_axis:
        axis = frames[:, :3, 2]
        jaxis = cross_columns(jac[:, 3:].reshape(q.shape[0], 3, 4), axis[:, :, None])
    lengths = rk.cable_lengths_u(u, m)
    dl_dq = rk.cable_lengths_jacobian_u(u, m)[..., 1:].reshape(q.shape[0], 6, 4)
    return tip, jp, axis, jaxis, lengths, dl_dq


def _null_vectors(jp: FloatArray) -> FloatArray:
    """Unit null vectors (M, 4) of 3 x 4 Jacobians (0 where the rank is below 3)."""
    c = [jp[:, :, i] for i in range(4)]

    def det(a: FloatArray, b: FloatArray, d: FloatArray) -> FloatArray:
        bd = cross_columns(b[:, :, None], d[:, :, None])[:, :, 0]
        result: FloatArray = np.einsum("mi,mi->m", a, bd)
        return result

    n = np.stack(
        [
            det(c[1], c[2], c[3]),
            -det(c[0], c[2], c[3]),
            det(c[0], c[1], c[3]),
            -det(c[0], c[1], c[2]),
        ],
        axis=1,
    )
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    scale = np.max(np.abs(jp), axis=(1, 2))[:, None] ** 3
    ok = norm > 1e-9 * scale
    out: FloatArray = np.where(ok, n / np.where(ok, norm, 1.0), 0.0)
    return out
