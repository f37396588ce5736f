"""Whole-robot kinematics: two chained segments, six cables with coupling, actuator positions.

Configurations are ``arcs`` arrays of shape ``(..., 2, 3)`` with ``arcs[..., i, :] =
(s_i, kappa_i, phi_i)`` for segment ``i`` (0 = base segment); segment 2's ``phi`` is measured
in segment 1's tip frame. Cables 1-3 (indices 0-2) end on segment 1, cables 4-6 (3-5) on
segment 2 and run through segment 1 first at radius ``d2_in_1``. All lengths are the
*actuator-side* lengths, i.e. what the actuator sees: for a segment-2 cable the sum of its
path through segment 1 and through segment 2.

Twists and Jacobians use the base frame of the robot: rows 0-2 are the tip velocity [m per
unit parameter], rows 3-5 the tip angular velocity [rad per unit parameter].
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cablectl.errors import InvalidLengthsError, KinematicsError
from cablectl.kinematics._special import cross_columns
from cablectl.kinematics.arc import (
    arc_to_lengths,
    arc_transform,
    cable_jacobian_u,
    cable_lengths_u,
    segment_jacobian_u,
    segment_pose_u,
    straighten,
)
from cablectl.kinematics.geometry import RobotGeometry
from cablectl.robot import kinematics as _rk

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
    "segment_transforms",
    "tip_transform",
    "within_limits",
]

_NO_OFFSETS = (0.0,) * 6

CONTINUOUS_DRAW_INTERVALS = 8
"""Disc intervals drawn for a segment modelled as a continuous backbone (it has no discs)."""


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
    """``(s, kappa, phi)`` -> ``(s, kx, ky) = (s, kappa cos phi, kappa sin phi)``, (..., 2, 3).

    The two-segment shape of :func:`cablectl.robot.kinematics.arcs_to_u` (the one conversion).
    """
    return _rk.arcs_to_u(_arcs(arcs))


def curvature_vectors_to_arcs(u: ArrayLike) -> FloatArray:
    """``(s, kx, ky)`` -> ``(s, kappa, phi)``, ``kappa >= 0``; straight (``kappa`` below
    :data:`~cablectl.kinematics.arc.STRAIGHT_KAPPA_PER_M`) is ``kappa = phi = 0``.

    The two-segment shape of :func:`cablectl.robot.kinematics.u_to_arcs` (the one conversion).
    """
    return _rk.u_to_arcs(_arcs(u))


def rest_actuator_lengths(geometry: RobotGeometry) -> FloatArray:
    """Actuator-side cable lengths (6,) [m] of the straight rest shape."""
    return geometry.arrays.rest_lengths_m.copy()


def arcs_to_actuator_lengths(arcs: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Six actuator-side cable lengths (..., 6) [m] of a configuration, with the coupling.

    ``L_1..3 = l(arc 1; d1, sigma1)``; ``L_4..6 = l(arc 1; d2_in_1, sigma2) +
    l(arc 2; d2, sigma2)``, each with the segment's own section model.
    """
    a = _arcs(arcs)
    if not geometry.nominal_holes:  # holes as built: the curvature-vector form covers them
        lengths, _ = _lengths_u_and_jacobian(arcs_to_curvature_vectors(a), geometry)
        return lengths
    g1, g2 = geometry.segments
    s1, k1, p1 = a[..., 0, 0], a[..., 0, 1], a[..., 0, 2]
    s2, k2, p2 = a[..., 1, 0], a[..., 1, 1], a[..., 1, 2]
    own1 = arc_to_lengths(s1, k1, p1, g1.cable_radius_m, g1.cable_angles_rad, g1.sections)
    through1 = arc_to_lengths(s1, k1, p1, geometry.d2_in_1_m, g2.cable_angles_rad, g1.sections)
    own2 = arc_to_lengths(s2, k2, p2, g2.cable_radius_m, g2.cable_angles_rad, g2.sections)
    return np.concatenate([own1, through1 + own2], axis=-1)


_CHUNK = 8192  # rows per block: keeps every temporary of the batched FK in cache


def _segment_from_z(
    mean: FloatArray,
    re: FloatArray,
    im: FloatArray,
    radius_m: float,
    half_inv_sections: float,
    out: FloatArray,
    scale: FloatArray,
) -> float:
    """Write ``(s, kappa, phi)`` of one segment into ``out`` (m, 3); return max ``kappa m/(2n)``.

    ``mean`` is the mean of the three cable lengths and ``re + j im = mean kappa d exp(j phi)``;
    ``scale`` the size of the lengths ``re``/``im`` were computed from (their rounding decides
    what counts as straight, see :func:`~cablectl.kinematics.arc.straighten`).
    """
    magnitude = np.sqrt(re * re + im * im)
    out[:, 1], out[:, 2] = straighten(
        magnitude, scale, magnitude / (radius_m * mean), np.arctan2(im, re)
    )
    if not half_inv_sections:
        out[:, 0] = mean
        return 0.0
    # s = mean asin(x) / x with x = kappa mean / (2n); asin(x)/x -> 1 as x -> 0 (and exactly
    # 1 for x <= 1e-20, where the true value differs from 1 by x**2 / 6)
    x = magnitude * (half_inv_sections / radius_m)
    worst = float(np.max(x)) if x.size else 0.0
    np.clip(x, 1e-20, 1.0, out=x)
    np.multiply(mean, np.arcsin(x), out=out[:, 0])
    out[:, 0] /= x
    return worst


def actuator_lengths_to_arcs(lengths_m: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Configuration (..., 2, 3) from the six actuator-side cable lengths [m].

    Segment 1 is solved from cables 1-3; the segment-1 part of each segment-2 cable is then
    subtracted and segment 2 solved from the remainder (see :func:`lengths_to_arc`).
    Both steps are linear in the lengths before the final ``atan2``/``asin``: the segment-1
    part of the segment-2 cables has mean ``chord_1`` (= the mean of cables 1-3) and complex
    moment ``(d2_in_1 / d1) z_1``, so ``z_2 = z(L_4..6) - (d2_in_1 / d1) z_1`` and
    ``mean_2 = mean(L_4..6) - mean(L_1..3)``; no trigonometry of segment 1 is needed.

    Raises
    ------
    KinematicsError
        If the lengths of a segment do not belong to any n-section arc.
    """
    lengths = _lengths6(lengths_m)
    batch_shape = lengths.shape[:-1]
    flat = lengths.reshape(-1, 6)
    ga = geometry.arrays
    hin1, hin2 = ga.half_inv_sections
    d1, d2 = (float(v) for v in ga.cable_radius_m)
    beta = ga.d2_in_1_m / d1
    (c1, c2), (s1, s2) = (-2.0 / 3.0 * ga.cos_sigma).tolist(), (-2.0 / 3.0 * ga.sin_sigma).tolist()
    inverse = ga.lengths_inverse
    out = np.empty((flat.shape[0], 2, 3))
    worst = [0.0, 0.0]
    for start in range(0, flat.shape[0], _CHUNK):
        block = flat[start : start + _CHUNK]
        res = out[start : start + _CHUNK]
        l0, l1, l2, l3, l4, l5 = (block[:, i] for i in range(6))
        if inverse is None:
            mean1 = (l0 + l1 + l2) / 3.0
            re1 = c1[0] * l0 + c1[1] * l1 + c1[2] * l2
            im1 = s1[0] * l0 + s1[1] * l1 + s1[2] * l2
            mean2 = (l3 + l4 + l5) / 3.0 - mean1
            re2 = c2[0] * l3 + c2[1] * l4 + c2[2] * l5 - beta * re1
            im2 = s2[0] * l3 + s2[1] * l4 + s2[2] * l5 - beta * im1
        else:
            mean1, re1, im1 = inverse[0] @ block[:, :3].T
            # segment 2's share of cables 4-6: subtract their path through segment 1
            through = (
                mean1 - beta * (np.outer(re1, ga.cos_sigma_21) + np.outer(im1, ga.sin_sigma_21)).T
            )
            mean2, re2, im2 = inverse[1] @ (block[:, 3:].T - through)
        total2 = (l3 + l4 + l5) / 3.0  # segment 2's moment is a difference of these sizes
        worst[0] = max(worst[0], _segment_from_z(mean1, re1, im1, d1, hin1, res[:, 0], mean1))
        worst[1] = max(worst[1], _segment_from_z(mean2, re2, im2, d2, hin2, res[:, 1], total2))
    if max(worst) > 1.0 + 1e-12:
        raise KinematicsError(
            "cable lengths differ more than any n-section arc allows "
            f"(kappa*mean/(2n) up to {max(worst):.6g} > 1)"
        )
    return out.reshape(*batch_shape, 2, 3)


def _compose(t1: FloatArray, t2: FloatArray) -> FloatArray:
    """``t1 @ t2`` for homogeneous transforms, written out (faster than batched matmul)."""
    out = np.zeros(np.broadcast_shapes(t1.shape, t2.shape))
    r1 = t1[..., :3, :3]
    out[..., :3, :3] = np.einsum("...ij,...jk->...ik", r1, t2[..., :3, :3])
    out[..., :3, 3] = np.einsum("...ij,...j->...i", r1, t2[..., :3, 3]) + t1[..., :3, 3]
    out[..., 3, 3] = 1.0
    return out


def segment_transforms(arcs: ArrayLike, geometry: RobotGeometry | None = None) -> FloatArray:
    """Poses (..., 2, 4, 4) of the two segment tips in the robot base frame.

    ``[..., 0]`` is ``T1`` (segment-1 tip), ``[..., 1]`` is ``T1 T2`` (the robot tip).
    ``geometry`` is not needed by the constant-curvature transform; it is accepted so all
    whole-robot functions share one signature.
    """
    a = _arcs(arcs)
    t = arc_transform(a[..., 0], a[..., 1], a[..., 2])  # (..., 2, 4, 4), local transforms
    out = np.empty_like(t)
    out[..., 0, :, :] = t[..., 0, :, :]
    out[..., 1, :, :] = _compose(t[..., 0, :, :], t[..., 1, :, :])
    return out


def _segment_rotation_position(
    s: FloatArray, kappa: FloatArray, phi: FloatArray
) -> tuple[tuple[FloatArray, ...], tuple[FloatArray, FloatArray, FloatArray]]:
    """Entries of one arc transform from the half bend angle ``h = kappa s / 2`` (one block).

    Returns the six distinct rotation entries ``(r00, r01, r02, r11, r12, r22)`` (``r10 =
    r01``, ``r20 = -r02``, ``r21 = -r12``) and the position. With ``sh, ch = sin h, cos h``
    and ``sinc h = sh / h``: ``cos(kappa s) - 1 = -2 sh^2``, ``sin(kappa s) = 2 sh ch``,
    ``(1 - cos(kappa s)) / kappa = s sh sinc(h)``, ``sin(kappa s) / kappa = s ch sinc(h)``:
    two trigonometric calls per segment, exact and branch-free at ``kappa = 0``.
    """
    h = 0.5 * kappa * s
    sh = np.sin(h)
    ch = np.cos(h)
    sinc_h = np.ones_like(h)
    np.divide(sh, h, out=sinc_h, where=h != 0.0)
    s_sinc = s * sinc_h
    cp = np.cos(phi)
    sp = np.sin(phi)
    cm1 = -2.0 * sh * sh
    n = 2.0 * sh * ch
    radial = s_sinc * sh
    cp_cm1 = cp * cm1
    rot = (cp_cm1 * cp + 1.0, cp_cm1 * sp, cp * n, sp * sp * cm1 + 1.0, sp * n, cm1 + 1.0)
    return rot, (cp * radial, sp * radial, s_sinc * ch)


def tip_transform(arcs: ArrayLike, geometry: RobotGeometry | None = None) -> FloatArray:
    """Pose (..., 4, 4) of the robot tip in the base frame: ``T_tip = T1 T2`` (metres).

    Evaluated block-wise on the flattened batch with the product written out entry by
    entry (no (..., 4, 4) intermediates).
    """
    a = _arcs(arcs)
    flat = a.reshape(-1, 2, 3)
    out = np.empty((flat.shape[0], 4, 4))
    for start in range(0, flat.shape[0], _CHUNK):
        block = flat[start : start + _CHUNK]
        res = out[start : start + _CHUNK]
        (a00, a01, a02, a11, a12, a22), p1 = _segment_rotation_position(
            block[:, 0, 0], block[:, 0, 1], block[:, 0, 2]
        )
        (b00, b01, b02, b11, b12, b22), p2 = _segment_rotation_position(
            block[:, 1, 0], block[:, 1, 1], block[:, 1, 2]
        )
        r1 = ((a00, a01, a02), (a01, a11, a12), (-a02, -a12, a22))
        # columns of R2: (b00, b01, -b02), (b01, b11, -b12), (b02, b12, b22)
        for i in range(3):
            x, y, z = r1[i]
            np.add(x * b00 + y * b01, -(z * b02), out=res[:, i, 0])
            np.add(x * b01 + y * b11, -(z * b12), out=res[:, i, 1])
            np.add(x * b02 + y * b12, z * b22, out=res[:, i, 2])
            np.add(x * p2[0] + y * p2[1] + z * p2[2], p1[i], out=res[:, i, 3])
        res[:, 3, :3] = 0.0
        res[:, 3, 3] = 1.0
    return out.reshape(*a.shape[:-2], 4, 4)


def _intervals(sections: int | None) -> int:
    return CONTINUOUS_DRAW_INTERVALS if sections is None else sections


def disc_frames(arcs: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Poses (..., n1 + 1 + n2, 4, 4) of every disc of both segments, base disc first.

    In the n-section model the ``n + 1`` discs of a segment lie on its constant-curvature
    arc at arc lengths ``j s / n`` (``j = 0..n``), each perpendicular to the arc (no-twist
    frame); sections are straight chords between consecutive discs. Segment 1 contributes
    its base disc (the identity) to its tip disc; segment 2 starts on segment 1's tip disc,
    so only its discs ``j = 1..n2`` follow. A continuous segment is drawn with
    :data:`CONTINUOUS_DRAW_INTERVALS` intervals.
    """
    a = _arcs(arcs)
    n1 = _intervals(geometry.segment1.sections)
    n2 = _intervals(geometry.segment2.sections)
    f1 = np.arange(n1 + 1) / n1  # (n1+1,)
    f2 = np.arange(1, n2 + 1) / n2
    seg1 = arc_transform(a[..., 0, 0, None] * f1, a[..., 0, 1, None], a[..., 0, 2, None])
    seg2_local = arc_transform(a[..., 1, 0, None] * f2, a[..., 1, 1, None], a[..., 1, 2, None])
    seg2 = _compose(seg1[..., -1:, :, :], seg2_local)
    return np.concatenate([seg1, seg2], axis=-3)


def cable_paths(arcs: ArrayLike, geometry: RobotGeometry) -> tuple[FloatArray, FloatArray]:
    """Points where the six cables pass the discs, in the base frame [m] (for drawing).

    Returns ``(cables_1, cables_2)``: ``cables_1`` has shape (..., 3, n1 + 1, 3), the holes
    of cables 1-3 in segment 1's discs; ``cables_2`` has shape (..., 3, n1 + n2 + 2, 3),
    cables 4-6 through segment 1's discs at radius ``d2_in_1`` and then through segment 2's
    discs (its base disc, shared with segment 1's tip, included again) at radius ``d2``.
    In the n-section model the straight pieces between consecutive points of one segment
    sum to that segment's part of the cable length; the step inside the shared disc is a
    radial move that the model does not count.
    """
    frames = disc_frames(arcs, geometry)
    g1, g2 = geometry.segments
    n1 = _intervals(g1.sections)
    seg1 = frames[..., : n1 + 1, :, :]
    seg2 = frames[..., n1:, :, :]  # shared disc + segment-2 discs

    def holes(discs: FloatArray, xy: tuple[FloatArray, FloatArray]) -> FloatArray:
        local = np.stack([xy[0], xy[1], np.zeros(3)], axis=-1)  # (3 cables, 3)
        # (..., discs, 3, 3) @ (cables, 3) -> (..., cables, discs, 3)
        pts: FloatArray = np.einsum("...dij,cj->...cdi", discs[..., :3, :3], local)
        return pts + discs[..., None, :, :3, 3]

    cables_1 = holes(seg1, g1.hole_xy_m())
    in_seg1 = holes(seg1, geometry.hole_xy_21_m())
    in_seg2 = holes(seg2, g2.hole_xy_m())
    return cables_1, np.concatenate([in_seg1, in_seg2], axis=-2)


def jacobian_curvature_vectors(u: ArrayLike, geometry: RobotGeometry | None = None) -> FloatArray:
    """Tip twist Jacobian (..., 6, 6) w.r.t. ``(s1, kx1, ky1, s2, kx2, ky2)``.

    ``u`` has shape (..., 2, 3) with rows ``(s, kx, ky)`` (see
    :func:`arcs_to_curvature_vectors`). Smooth and non-singular in the parameters also at
    the straight shape. Rows: tip velocity (3) and angular velocity (3) in the base frame.
    """
    a = _arcs(u)
    s, kx, ky = a[..., 0], a[..., 1], a[..., 2]  # (..., 2)
    rot, pos = segment_pose_u(s, kx, ky)
    dp, dw = segment_jacobian_u(s, kx, ky)
    r1 = rot[..., 0, :, :]
    arm = np.einsum("...ij,...j->...i", r1, pos[..., 1, :])  # R1 p2: tip relative to T1
    jac = np.empty((*a.shape[:-2], 6, 6))
    # segment 1 moves the whole segment 2 rigidly: v = dp1 + w1 x arm
    jac[..., :3, :3] = dp[..., 0, :, :] + cross_columns(dw[..., 0, :, :], arm[..., :, None])
    jac[..., 3:, :3] = dw[..., 0, :, :]
    jac[..., :3, 3:] = r1 @ dp[..., 1, :, :]
    jac[..., 3:, 3:] = r1 @ dw[..., 1, :, :]
    return jac


def jacobian_arcs(arcs: ArrayLike, geometry: RobotGeometry | None = None) -> FloatArray:
    """Tip twist Jacobian (..., 6, 6) w.r.t. the arc parameters ``(s1, k1, phi1, s2, k2, phi2)``.

    Columns follow ``arcs.reshape(..., 6)``. At ``kappa = 0`` the ``phi`` columns vanish (the
    bending direction of a straight segment has no effect); use
    :func:`jacobian_curvature_vectors` where a full-rank map is needed there.
    """
    a = _arcs(arcs)
    ju = jacobian_curvature_vectors(arcs_to_curvature_vectors(a), geometry)
    cp = np.cos(a[..., 2])
    sp = np.sin(a[..., 2])
    kappa = a[..., 1]
    out = np.empty_like(ju)
    for i in range(2):
        dkx = ju[..., :, 3 * i + 1]
        dky = ju[..., :, 3 * i + 2]
        c = cp[..., i, None]
        s_ = sp[..., i, None]
        out[..., :, 3 * i] = ju[..., :, 3 * i]
        out[..., :, 3 * i + 1] = c * dkx + s_ * dky
        out[..., :, 3 * i + 2] = kappa[..., i, None] * (c * dky - s_ * dkx)
    return out


def _lengths_u_and_jacobian(
    u: FloatArray, geometry: RobotGeometry
) -> tuple[FloatArray, FloatArray]:
    """Actuator lengths (..., 6) and their Jacobian (..., 6, 6) w.r.t. u = (s, kx, ky) x 2."""
    ga = geometry.arrays
    hin1, hin2 = ga.half_inv_sections
    s1, kx1, ky1 = u[..., 0, 0], u[..., 0, 1], u[..., 0, 2]
    s2, kx2, ky2 = u[..., 1, 0], u[..., 1, 1], u[..., 1, 2]
    d1, d2 = float(ga.cable_radius_m[0]), float(ga.cable_radius_m[1])
    args1 = (ga.cos_sigma[0], ga.sin_sigma[0], hin1)
    args21 = (ga.cos_sigma_21, ga.sin_sigma_21, hin1)
    args2 = (ga.cos_sigma[1], ga.sin_sigma[1], hin2)
    lengths = np.concatenate(
        [
            cable_lengths_u(s1, kx1, ky1, d1, *args1),
            cable_lengths_u(s1, kx1, ky1, ga.d2_in_1_m, *args21)
            + cable_lengths_u(s2, kx2, ky2, d2, *args2),
        ],
        axis=-1,
    )
    jac = np.zeros((*u.shape[:-2], 6, 6))
    jac[..., :3, :3] = cable_jacobian_u(s1, kx1, ky1, d1, *args1)
    jac[..., 3:, :3] = cable_jacobian_u(s1, kx1, ky1, ga.d2_in_1_m, *args21)
    jac[..., 3:, 3:] = cable_jacobian_u(s2, kx2, ky2, d2, *args2)
    return lengths, jac


def jacobian_lengths(arcs: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Tip twist Jacobian (..., 6, 6) w.r.t. the six actuator-side cable lengths [per m].

    Evaluated at the configuration ``arcs`` (obtain it from measured lengths with
    :func:`actuator_lengths_to_arcs`). Computed as ``J_u (dL/du)^-1`` in the smooth
    ``(s, kx, ky)`` parameters, so it is finite at the straight shape too. Column ``j`` is
    the tip twist per metre of extra length of cable ``j + 1`` (extensible segments: the
    six lengths are independent coordinates).
    """
    u = arcs_to_curvature_vectors(arcs)
    ju = jacobian_curvature_vectors(u, geometry)
    _, dl_du = _lengths_u_and_jacobian(u, geometry)
    # J_L = J_u M^-1  <=>  M^T J_L^T = J_u^T
    return np.swapaxes(np.linalg.solve(np.swapaxes(dl_du, -1, -2), np.swapaxes(ju, -1, -2)), -1, -2)


def lengths_to_positions(lengths_m: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Actuator positions (..., 6) [m] for actuator-side lengths: ``p = zero + L_rest + dL - L``.

    ``dL`` is the geometry's ``cable_length_offsets_m`` (zero for the drawing).
    """
    lengths = _lengths6(lengths_m)
    ga = geometry.arrays
    result: FloatArray = geometry.zero_position_m + ga.rest_lengths_m - lengths
    if geometry.cable_length_offsets_m != _NO_OFFSETS:
        result = result + ga.length_offsets_m
    return result


def positions_to_lengths(positions_m: ArrayLike, geometry: RobotGeometry) -> FloatArray:
    """Actuator-side lengths (..., 6) [m] for actuator positions: ``L = L_rest + dL - (p - zero)``.

    ``dL`` is the geometry's ``cable_length_offsets_m`` (zero for the drawing).
    """
    positions = _lengths6(positions_m)
    ga = geometry.arrays
    result: FloatArray = ga.rest_lengths_m - (positions - geometry.zero_position_m)
    if geometry.cable_length_offsets_m != _NO_OFFSETS:
        result = result + ga.length_offsets_m
    return result


#: How far a segment's backbone length implied by cable lengths may differ from its rest
#: length before the lengths count as impossible (the backbone is inextensible), m. The
#: daemon's ``limits.arc_length_tolerance_mm`` default is this value.
DEFAULT_ARC_LENGTH_TOLERANCE_M = 1e-3


def _limit_masks(
    arcs: FloatArray, geometry: RobotGeometry, tol: float, arc_length_tolerance_m: float
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_], FloatArray]:
    """Per-configuration ok masks: backbone length (..., 2), bend (..., 2), position (..., 6).

    The one definition of a valid configuration: :func:`within_limits`, :func:`check_lengths`
    (and through them the IK's final check and the daemon's target checks) use it.
    """
    rest = geometry.arrays.rest_length_m
    ok_len = np.abs(arcs[..., 0] - rest) <= arc_length_tolerance_m
    max_bend = np.array([g.max_bend_rad for g in geometry.segments])
    ok_bend = np.abs(arcs[..., 1] * arcs[..., 0]) <= max_bend + tol
    positions = lengths_to_positions(arcs_to_actuator_lengths(arcs, geometry), geometry)
    ok_pos = (positions >= geometry.slack_margin_m - tol) & (positions <= geometry.stroke_m + tol)
    return ok_len, ok_bend, ok_pos, positions


def within_limits(
    arcs: ArrayLike,
    geometry: RobotGeometry,
    *,
    tol: float = 1e-12,
    arc_length_tolerance_m: float = DEFAULT_ARC_LENGTH_TOLERANCE_M,
) -> NDArray[np.bool_]:
    """Whether configurations (...,) are valid: inextensible, bend limits, stroke, no slack.

    Each segment's arc length within ``arc_length_tolerance_m`` of its rest length (the
    backbone does not stretch), ``kappa_i s_i <= max_bend_i`` and every actuator position in
    ``[slack_margin_m, stroke_m]``, the last two with absolute tolerance ``tol`` (rad or m).
    """
    a = _arcs(arcs)
    ok_len, ok_bend, ok_pos, _ = _limit_masks(a, geometry, tol, arc_length_tolerance_m)
    result: NDArray[np.bool_] = (
        np.all(ok_len, axis=-1) & np.all(ok_bend, axis=-1) & np.all(ok_pos, axis=-1)
    )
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

    Raises :class:`~cablectl.errors.InvalidLengthsError` naming the first rule broken, in
    this order: the lengths fit no n-section arc (``"sections"``); a segment's implied
    backbone length differs from its rest length by more than ``tolerance_m`` (``"stretch"``:
    no inextensible shape takes them, e.g. slack cables; ``details["nearest_lengths_m"]``
    are the lengths of the same bends at the rest lengths); the bend limit (``"bend"``,
    unless ``bend=False``); an actuator outside ``[slack_margin_m, stroke_m]`` per the
    geometry's zero position (``"stroke"``, unless ``stroke=False``: the daemon checks the
    stroke through its own actuator map).
    """
    lengths = _lengths6(lengths_m)
    if lengths.shape != (6,):
        raise ValueError(f"check_lengths takes one set of six lengths, got shape {lengths.shape}")
    if not np.all(np.isfinite(lengths)):
        raise InvalidLengthsError("cable lengths must be finite", kind="sections")
    try:
        arcs = actuator_lengths_to_arcs(lengths, geometry)
    except KinematicsError as exc:
        raise InvalidLengthsError(
            f"no shape takes these cable lengths: {exc}", kind="sections"
        ) from None
    ok_len, ok_bend, ok_pos, positions = _limit_masks(arcs, geometry, tol, tolerance_m)
    rest = geometry.arrays.rest_length_m
    for seg in range(2):
        if not ok_len[seg]:
            s_m, rest_m = float(arcs[seg, 0]), float(rest[seg])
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
                    "nearest_lengths_m": arcs_to_actuator_lengths(nearest, geometry).tolist(),
                },
            )
    for seg in range(2):
        if bend and not ok_bend[seg]:
            angle = float(abs(arcs[seg, 0] * arcs[seg, 1]))
            limit = geometry.segments[seg].max_bend_rad
            raise InvalidLengthsError(
                f"segment {seg + 1}: bend angle {np.degrees(angle):.1f}° exceeds the limit "
                f"{np.degrees(limit):.1f}°",
                kind="bend",
                segment=seg + 1,
                details={"bend_rad": angle, "max_bend_rad": limit},
            )
    for cable in range(6):
        if stroke and not ok_pos[cable]:
            p = float(positions[cable])
            raise InvalidLengthsError(
                f"cable {cable + 1}: its actuator would be at {p * 1e3:.2f} mm, outside "
                f"{geometry.slack_margin_m * 1e3:g}…{geometry.stroke_m * 1e3:g} mm (stroke, "
                "no slack)",
                kind="stroke",
                cable=cable + 1,
                details={
                    "position_m": p,
                    "range_m": [geometry.slack_margin_m, geometry.stroke_m],
                },
            )
    return arcs
