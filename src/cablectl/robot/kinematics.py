"""Constant-curvature kinematics of an N-segment robot with routed cables (pure numpy, SI).

Configurations are ``arcs`` of shape ``(..., N, 3)``, row ``j`` the arc ``(s, kappa, phi)`` of
segment ``j`` (0 = base), or curvature vectors ``u`` of the same shape, row ``(s, kx, ky)``
with ``(kx, ky) = kappa (cos phi, sin phi)``. Segment ``j``'s base frame is segment ``j-1``'s
tip frame (no-twist), so its ``phi`` and every cable hole angle in it are measured there
(``docs/kinematics.md`` §1-2, generalised from two segments to N).

A cable passes segments ``0 .. e`` (``e`` the segment it ends on) and in segment ``j`` runs
through the holes at ``(x_cj, y_cj)``; between two discs it is a straight chord, so its length
in segment ``j`` is ``S_j (1 - kx_j x_cj - ky_j y_cj)`` with ``S_j = s_j sinc(kappa_j s_j /
(2 n_j))`` (``S_j = s_j`` for a continuous backbone). Its actuator-side length is the sum over
the segments it passes; its length offset (a cable crimped long) shifts the actuator
position of the straight shape.

Jacobians are analytic; twists are in the robot's base frame: rows 0-2 the tip velocity (m
per unit parameter), rows 3-5 its angular velocity.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cablectl.errors import KinematicsError
from cablectl.kinematics._special import asin_over_x, dsinc_over_x, sinc
from cablectl.kinematics.arc import (
    STRAIGHT_KAPPA_PER_M,
    segment_jacobian_u,
    segment_pose_u,
)
from cablectl.kinematics.arc import cable_lengths_u as _segment_cable_lengths_u
from cablectl.robot.description import RobotDescription

__all__ = [
    "BEND_TOLERANCE_RAD",
    "CONTINUOUS_DRAW_INTERVALS",
    "RoutedModel",
    "arcs_to_curvatures",
    "arcs_to_u",
    "bend_angles",
    "bend_limits_rad",
    "cable_hole_points",
    "cable_lengths",
    "cable_lengths_jacobian_u",
    "cable_lengths_u",
    "curvatures_to_u",
    "disc_frames",
    "lengths_to_arcs",
    "lengths_to_positions_mm",
    "positions_mm_to_lengths",
    "routed_model",
    "sample_arcs",
    "segment_frames",
    "segment_frames_u",
    "segments_within_bend_limits",
    "tip_jacobian_arcs",
    "tip_jacobian_lengths",
    "tip_jacobian_u",
    "tip_transform",
    "u_to_arcs",
    "within_bend_limits",
]

FloatArray = NDArray[np.float64]

CONTINUOUS_DRAW_INTERVALS = 8
"""Disc intervals placed along a continuous segment by :func:`disc_frames`."""

BEND_TOLERANCE_RAD = 1e-9
"""A bend this much over a segment's limit is still within it (rounding), rad: the one
tolerance of the one bend limit (:func:`within_bend_limits`)."""


@dataclass(frozen=True, eq=False)
class RoutedModel:
    """A description as the arrays the vectorised kinematics use (read-only, built once)."""

    segment_count: int
    cable_count: int
    rest_length_m: FloatArray
    """(N,) rest arc lengths."""
    sections: tuple[int | None, ...]
    half_inv_sections: FloatArray
    """(N,) ``1/(2n)``, 0 for a continuous segment."""
    max_curvature_per_m: FloatArray
    """(N,) bend limit over rest length."""
    passes: NDArray[np.bool_]
    """(C, N) whether cable ``c`` runs through segment ``j``."""
    ends_on: NDArray[np.int64]
    """(C,) 0-based segment each cable ends on."""
    hole_x_m: FloatArray
    """(C, N) hole x in segment ``j``'s frame (0 where the cable does not pass)."""
    hole_y_m: FloatArray
    """(C, N) hole y."""
    length_offset_m: FloatArray
    """(C,) length at the zero position minus the nominal rest length."""
    zero_lengths_m: FloatArray
    """(C,) actuator-side length at each actuator's zero position: rest path plus offset."""
    sign: FloatArray
    """(C,) actuator sign."""
    zero_mm: FloatArray
    """(C,) actuator position of the straight shape."""
    usable_mm: FloatArray
    """(C, 2) lowest and highest allowed actuator position."""
    solve_matrices: tuple[FloatArray, ...]
    """Per segment the (3, C_j) pseudo-inverse taking the lengths of its own cables in it to
    ``(S, S kx, S ky)``."""
    own_cables: tuple[NDArray[np.int64], ...]
    """Per segment the indices of the cables ending on it."""


@lru_cache(maxsize=64)
def routed_model(description: RobotDescription) -> RoutedModel:
    """Build (and cache) the arrays of ``description``."""
    segs = description.segments
    cables = description.cables
    n, c = len(segs), len(cables)
    passes = np.zeros((c, n), dtype=bool)
    hx = np.zeros((c, n))
    hy = np.zeros((c, n))
    for i, cab in enumerate(cables):
        for j, hole in enumerate(cab.route):
            passes[i, j] = True
            hx[i, j], hy[i, j] = hole.xy_m
    rest = np.array([s.rest_length_m for s in segs])
    offsets = np.array([cab.length_offset_m for cab in cables])
    ends = np.array([cab.ends_on_segment - 1 for cab in cables], dtype=np.int64)
    own = tuple(np.flatnonzero(ends == j) for j in range(n))
    solve = tuple(
        np.linalg.pinv(np.stack([np.ones(len(idx)), -hx[idx, j], -hy[idx, j]], axis=1))
        for j, idx in enumerate(own)
    )
    model = RoutedModel(
        segment_count=n,
        cable_count=c,
        rest_length_m=rest,
        sections=tuple(s.sections for s in segs),
        half_inv_sections=np.array([0.0 if s.sections is None else 0.5 / s.sections for s in segs]),
        max_curvature_per_m=np.array([s.max_bend_rad / s.rest_length_m for s in segs]),
        passes=passes,
        ends_on=ends,
        hole_x_m=hx,
        hole_y_m=hy,
        length_offset_m=offsets,
        zero_lengths_m=passes.astype(np.float64) @ rest + offsets,
        sign=np.array([float(cab.actuator.sign) for cab in cables]),
        zero_mm=np.array([cab.actuator.zero_mm for cab in cables]),
        usable_mm=np.array([cab.actuator.usable_mm for cab in cables]),
        solve_matrices=solve,
        own_cables=own,
    )
    for a in (model.rest_length_m, model.hole_x_m, model.hole_y_m, model.zero_lengths_m):
        a.setflags(write=False)
    return model


def _model(robot: RobotDescription | RoutedModel) -> RoutedModel:
    return robot if isinstance(robot, RoutedModel) else routed_model(robot)


def _config(arcs: ArrayLike, model: RoutedModel) -> FloatArray:
    a = np.asarray(arcs, dtype=np.float64)
    if a.shape[-2:] != (model.segment_count, 3):
        raise ValueError(f"expected shape (..., {model.segment_count}, 3), got {a.shape}")
    return a


def arcs_to_u(arcs: ArrayLike) -> FloatArray:
    """``(s, kappa, phi)`` -> ``(s, kx, ky)``, any (..., N, 3)."""
    a = np.asarray(arcs, dtype=np.float64)
    out = np.empty_like(a)
    out[..., 0] = a[..., 0]
    out[..., 1] = a[..., 1] * np.cos(a[..., 2])
    out[..., 2] = a[..., 1] * np.sin(a[..., 2])
    return out


def u_to_arcs(u: ArrayLike) -> FloatArray:
    """``(s, kx, ky)`` -> ``(s, kappa, phi)`` with ``kappa >= 0``; straight is ``phi = 0``."""
    a = np.asarray(u, dtype=np.float64)
    out = np.empty_like(a)
    out[..., 0] = a[..., 0]
    kappa = np.hypot(a[..., 1], a[..., 2])
    straight = kappa < STRAIGHT_KAPPA_PER_M
    out[..., 1] = np.where(straight, 0.0, kappa)
    out[..., 2] = np.where(straight, 0.0, np.arctan2(a[..., 2], a[..., 1]))
    return out


def curvatures_to_u(q: ArrayLike, robot: RobotDescription | RoutedModel) -> FloatArray:
    """Curvature vectors ``(s, kx, ky)`` (..., N, 3) of the inextensible robot from ``q``.

    Parameters
    ----------
    q : array-like, shape (..., 2N)
        ``(kx_1, ky_1, ..., kx_N, ky_N)`` [1/m], the unknowns of the IK and the paths.
    robot : RobotDescription or RoutedModel

    Returns
    -------
    u : ndarray, shape (..., N, 3)
        Every backbone at its rest length.
    """
    m = _model(robot)
    qa = np.asarray(q, dtype=np.float64)
    if qa.shape[-1:] != (2 * m.segment_count,):
        raise ValueError(f"expected shape (..., {2 * m.segment_count}), got {qa.shape}")
    u = np.empty((*qa.shape[:-1], m.segment_count, 3))
    u[..., 0] = m.rest_length_m
    u[..., 1] = qa[..., 0::2]
    u[..., 2] = qa[..., 1::2]
    return u


def arcs_to_curvatures(arcs: ArrayLike) -> FloatArray:
    """``q = (kx_1, ky_1, ..., kx_N, ky_N)`` (..., 2N) of configurations (..., N, 3)."""
    u = arcs_to_u(arcs)
    result: FloatArray = u[..., 1:].reshape(*u.shape[:-2], 2 * u.shape[-2])
    return result


def bend_angles(arcs: ArrayLike) -> FloatArray:
    """Bend angle ``kappa s`` (..., N) of every segment."""
    a = np.asarray(arcs, dtype=np.float64)
    result: FloatArray = a[..., 0] * np.abs(a[..., 1])
    return result


def bend_limits_rad(robot: RobotDescription | RoutedModel) -> FloatArray:
    """Every segment's bend limit, the largest ``|kappa| s`` (N,) [rad]: the one definition."""
    m = _model(robot)
    result: FloatArray = m.max_curvature_per_m * m.rest_length_m
    return result


def segments_within_bend_limits(
    arcs: ArrayLike, robot: RobotDescription | RoutedModel
) -> NDArray[np.bool_]:
    """Whether each segment's bend ``|kappa| s`` is within its limit, (..., N): the one check.

    Parameters
    ----------
    arcs : array-like, shape (..., N, 3)
    robot : RobotDescription or RoutedModel

    Returns
    -------
    ok : ndarray of bool, shape (..., N)
        ``|kappa| s <= limit + BEND_TOLERANCE_RAD`` per segment (:func:`bend_limits_rad`).
    """
    m = _model(robot)
    limits = bend_limits_rad(m) + BEND_TOLERANCE_RAD
    result: NDArray[np.bool_] = bend_angles(_config(arcs, m)) <= limits
    return result


def within_bend_limits(arcs: ArrayLike, robot: RobotDescription | RoutedModel) -> NDArray[np.bool_]:
    """Whether every segment of configurations (..., N, 3) is within its bend limit, (...,)."""
    result: NDArray[np.bool_] = np.all(segments_within_bend_limits(arcs, robot), axis=-1)
    return result


def sample_arcs(
    robot: RobotDescription | RoutedModel, rng: np.random.Generator, count: int
) -> FloatArray:
    """Random valid shapes (count, N, 3) at rest length: bend uniform over each limit's disc."""
    m = _model(robot)
    n = m.segment_count
    out = np.empty((count, n, 3))
    out[..., 0] = m.rest_length_m
    out[..., 1] = m.max_curvature_per_m * np.sqrt(rng.uniform(0.0, 1.0, (count, n)))
    out[..., 2] = rng.uniform(-np.pi, np.pi, (count, n))
    return out


def _segment_lengths_u(u: FloatArray, m: RoutedModel, j: int) -> FloatArray:
    """Length (..., C) of every cable's part in segment ``j`` (zero where it does not pass)."""
    part = _segment_cable_lengths_u(
        u[..., j, 0],
        u[..., j, 1],
        u[..., j, 2],
        1.0,
        m.hole_x_m[:, j],
        m.hole_y_m[:, j],
        float(m.half_inv_sections[j]),
    )
    result: FloatArray = part * m.passes[:, j]
    return result


def cable_lengths_u(u: ArrayLike, robot: RobotDescription | RoutedModel) -> FloatArray:
    """Actuator-side length (..., C) of every cable [m] from curvature vectors (..., N, 3).

    The same as :func:`cable_lengths` of ``u_to_arcs(u)``, without the round trip.
    """
    m = _model(robot)
    v = _config(u, m)
    total = np.zeros((*v.shape[:-2], m.cable_count))
    for j in range(m.segment_count):
        total += _segment_lengths_u(v, m, j)
    return total


def cable_lengths(arcs: ArrayLike, robot: RobotDescription | RoutedModel) -> FloatArray:
    """Actuator-side length (..., C) of every cable [m] for a configuration (..., N, 3).

    Parameters
    ----------
    arcs : array-like, shape (..., N, 3)
        ``(s, kappa, phi)`` per segment, base first.
    robot : RobotDescription or RoutedModel

    Returns
    -------
    lengths : ndarray, shape (..., C)
        Sum over the segments each cable passes of its chord length there (the path; the
        length offsets enter at the actuator, :func:`lengths_to_positions_mm`).
    """
    m = _model(robot)
    return cable_lengths_u(arcs_to_u(_config(arcs, m)), m)


def cable_lengths_jacobian_u(u: ArrayLike, robot: RobotDescription | RoutedModel) -> FloatArray:
    """Derivatives of the cable lengths w.r.t. ``(s, kx, ky)`` of every segment.

    Parameters
    ----------
    u : array-like, shape (..., N, 3)
    robot : RobotDescription or RoutedModel

    Returns
    -------
    jacobian : ndarray, shape (..., C, N, 3)
        ``jacobian[..., c, j, k]`` = d length_c / d u[..., j, k].
    """
    m = _model(robot)
    v = _config(u, m)
    out = np.empty((*v.shape[:-2], m.cable_count, m.segment_count, 3))
    for j in range(m.segment_count):
        s, kx, ky = v[..., j, 0, None], v[..., j, 1, None], v[..., j, 2, None]
        h = float(m.half_inv_sections[j])
        x = s * np.hypot(kx, ky) * h
        chord = s * sinc(x)
        factor = 1.0 - kx * m.hole_x_m[:, j] - ky * m.hole_y_m[:, j]
        # d/dk [s sinc(s |k| h)] = s^3 h^2 (sinc'(x)/x) k
        coef = s**3 * h * h * dsinc_over_x(x)
        live = m.passes[:, j]
        out[..., j, 0] = np.cos(x) * factor * live
        out[..., j, 1] = (coef * kx * factor - chord * m.hole_x_m[:, j]) * live
        out[..., j, 2] = (coef * ky * factor - chord * m.hole_y_m[:, j]) * live
    return out


def _segment_poses(u: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Local rotations (..., N, 3, 3) and positions (..., N, 3) of every segment tip."""
    return segment_pose_u(u[..., 0], u[..., 1], u[..., 2])


def segment_frames_u(u: ArrayLike) -> FloatArray:
    """Base frame and every segment's tip frame, (..., N + 1, 4, 4), from curvature vectors.

    Parameters
    ----------
    u : array-like, shape (..., N, 3)
        ``(s, kx, ky)`` per segment.

    Returns
    -------
    frames : ndarray, shape (..., N + 1, 4, 4)
        ``frames[..., 0]`` is the identity, ``frames[..., j + 1]`` = T_1 ... T_{j+1} [m].
    """
    v = np.asarray(u, dtype=np.float64)
    rot, pos = _segment_poses(v)
    n = v.shape[-2]
    out = np.zeros((*v.shape[:-2], n + 1, 4, 4))
    out[..., :, 3, 3] = 1.0
    r = np.broadcast_to(np.eye(3), (*v.shape[:-2], 3, 3)).copy()
    p = np.zeros((*v.shape[:-2], 3))
    out[..., 0, :3, :3] = r
    for j in range(n):
        p = p + np.einsum("...ik,...k->...i", r, pos[..., j, :])
        r = r @ rot[..., j, :, :]
        out[..., j + 1, :3, :3] = r
        out[..., j + 1, :3, 3] = p
    return out


def segment_frames(arcs: ArrayLike) -> FloatArray:
    """Base frame and every segment's tip frame in the robot base frame, (..., N + 1, 4, 4).

    Parameters
    ----------
    arcs : array-like, shape (..., N, 3)

    Returns
    -------
    frames : ndarray, shape (..., N + 1, 4, 4)
        ``frames[..., 0]`` is the identity, ``frames[..., j + 1]`` = T_1 ... T_{j+1}.
    """
    return segment_frames_u(arcs_to_u(arcs))


def _compose3(r: FloatArray, s: FloatArray) -> FloatArray:
    """``r @ s`` for batches of 3 x 3 rotations, written out (faster than batched matmul)."""
    out = np.empty(np.broadcast_shapes(r.shape, s.shape))
    for i in range(3):
        for k in range(3):
            out[..., i, k] = r[..., i, 0] * s[..., 0, k] + r[..., i, 1] * s[..., 1, k]
            out[..., i, k] += r[..., i, 2] * s[..., 2, k]
    return out


def tip_transform(arcs: ArrayLike) -> FloatArray:
    """Tip pose (..., 4, 4) in the robot base frame for a configuration (..., N, 3).

    The last of :func:`segment_frames`, chained without keeping the frames between.
    """
    a = np.asarray(arcs, dtype=np.float64)
    rot, pos = _segment_poses(arcs_to_u(a))
    r, p = rot[..., 0, :, :], pos[..., 0, :]
    for j in range(1, a.shape[-2]):
        q = pos[..., j, :]
        p = (
            p
            + r[..., 0] * q[..., 0, None]
            + r[..., 1] * q[..., 1, None]
            + r[..., 2] * q[..., 2, None]
        )
        r = _compose3(r, rot[..., j, :, :])
    out = np.zeros((*a.shape[:-2], 4, 4))
    out[..., :3, :3] = r
    out[..., :3, 3] = p
    out[..., 3, 3] = 1.0
    return out


def disc_frames(arcs: ArrayLike, robot: RobotDescription | RoutedModel) -> FloatArray:
    """Frames of every disc, base disc first, (..., D, 4, 4) with ``D = 1 + sum_j n_j``.

    Segment ``j``'s ``n_j + 1`` discs sit at arc lengths ``i s_j / n_j``; its first disc is the
    previous segment's last (counted once). A continuous segment gets
    :data:`CONTINUOUS_DRAW_INTERVALS` intervals.
    """
    m = _model(robot)
    a = _config(arcs, m)
    base = segment_frames(a)
    frames = [base[..., 0, :, :]]
    for j, n in enumerate(m.sections):
        k = CONTINUOUS_DRAW_INTERVALS if n is None else n
        part = a[..., j, :][..., None, :] * np.array([1.0, 1.0, 1.0])
        fractions = np.arange(1, k + 1) / k
        local = np.broadcast_to(part, (*a.shape[:-2], k, 3)).copy()
        local[..., 0] = local[..., 0] * fractions
        u = arcs_to_u(local)
        rot, pos = segment_pose_u(u[..., 0], u[..., 1], u[..., 2])
        t = np.zeros((*local.shape[:-1], 4, 4))
        t[..., :3, :3] = rot
        t[..., :3, 3] = pos
        t[..., 3, 3] = 1.0
        start = base[..., j, :, :][..., None, :, :]
        chained = start @ t
        frames.extend(chained[..., i, :, :] for i in range(k))
    return np.stack(frames, axis=-3)


def cable_hole_points(
    arcs: ArrayLike, robot: RobotDescription | RoutedModel
) -> tuple[FloatArray, ...]:
    """Where every cable passes the discs, in the base frame [m] (for drawing), one per cable.

    Cable ``c`` gets shape (..., P_c, 3): for each segment it passes, base first, its hole in
    that segment's ``n_j + 1`` discs (a disc shared by two segments appears twice, once with
    each segment's hole: the radial step inside it is not part of the modelled length). In
    the n-section model the straight pieces between consecutive points of one segment sum to
    the cable's length in that segment. A continuous segment gets
    :data:`CONTINUOUS_DRAW_INTERVALS` intervals.
    """
    m = _model(robot)
    a = _config(arcs, m)
    frames = disc_frames(a, m)
    counts = [CONTINUOUS_DRAW_INTERVALS if n is None else n for n in m.sections]
    first = np.concatenate([[0], np.cumsum(counts)])  # disc index of each segment's base
    out = []
    for c in range(m.cable_count):
        parts = []
        for j in np.flatnonzero(m.passes[c]):
            discs = frames[..., first[j] : first[j] + counts[j] + 1, :, :]
            hole = np.array([m.hole_x_m[c, j], m.hole_y_m[c, j], 0.0])
            pts = np.einsum("...dij,j->...di", discs[..., :3, :3], hole) + discs[..., :3, 3]
            parts.append(pts)
        out.append(np.concatenate(parts, axis=-2))
    return tuple(out)


def tip_jacobian_u(u: ArrayLike) -> FloatArray:
    """Tip twist per unit change of every ``(s, kx, ky)``, analytic, in the base frame.

    Parameters
    ----------
    u : array-like, shape (..., N, 3)

    Returns
    -------
    jacobian : ndarray, shape (..., 6, N, 3)
        Rows 0-2 tip velocity, rows 3-5 angular velocity, per segment ``j`` and parameter ``k``.
    """
    v = np.asarray(u, dtype=np.float64)
    n = v.shape[-2]
    rot, pos = _segment_poses(v)
    dp, dw = segment_jacobian_u(v[..., 0], v[..., 1], v[..., 2])  # (..., N, 3, 3)
    # world rotation of each segment's base frame and position of each segment tip
    r_base = []
    tips = []
    r = np.broadcast_to(np.eye(3), (*v.shape[:-2], 3, 3))
    p = np.zeros((*v.shape[:-2], 3))
    for j in range(n):
        r_base.append(r)
        p = p + np.einsum("...ik,...k->...i", r, pos[..., j, :])
        tips.append(p)
        r = r @ rot[..., j, :, :]
    tip = tips[-1]
    out = np.empty((*v.shape[:-2], 6, n, 3))
    for j in range(n):
        rj = r_base[j]
        lin = rj @ dp[..., j, :, :]  # (..., 3, 3): segment tip velocity, world frame
        ang = rj @ dw[..., j, :, :]
        # the rest of the robot beyond segment j moves rigidly with its tip
        arm = tip - tips[j]
        cross = np.cross(ang, arm[..., None, :], axisa=-2, axisb=-1, axisc=-2)
        out[..., :3, j, :] = lin + cross
        out[..., 3:, j, :] = ang
    return out


def tip_jacobian_arcs(arcs: ArrayLike) -> FloatArray:
    """Tip twist per unit change of every arc parameter ``(s, kappa, phi)``, (..., 6, N, 3).

    The chain rule on :func:`tip_jacobian_u`; at ``kappa = 0`` the ``phi`` columns vanish
    (a straight segment has no bending direction): use the curvature-vector form where a
    full-rank map is needed there.
    """
    a = np.asarray(arcs, dtype=np.float64)
    ju = tip_jacobian_u(arcs_to_u(a))
    c = np.cos(a[..., 2])[..., None, :]  # (..., 1, N)
    s_ = np.sin(a[..., 2])[..., None, :]
    kappa = a[..., 1][..., None, :]
    dkx, dky = ju[..., 1], ju[..., 2]
    out = np.empty_like(ju)
    out[..., 0] = ju[..., 0]
    out[..., 1] = c * dkx + s_ * dky
    out[..., 2] = kappa * (c * dky - s_ * dkx)
    return out


def tip_jacobian_lengths(arcs: ArrayLike, robot: RobotDescription | RoutedModel) -> FloatArray:
    """Tip twist per metre of extra actuator-side length of every cable, (..., 6, C).

    ``J_u (dL/du)^+`` in the smooth ``(s, kx, ky)`` parameters (finite at the straight shape
    too): the cable lengths as independent coordinates of the extensible robot. With
    ``C = 3N`` the map is square and this is its inverse; with more cables the
    least-squares (minimum-norm) one.
    """
    m = _model(robot)
    u = arcs_to_u(_config(arcs, m))
    batch = u.shape[:-2]
    ju = tip_jacobian_u(u).reshape(*batch, 6, 3 * m.segment_count)
    dl = cable_lengths_jacobian_u(u, m).reshape(*batch, m.cable_count, 3 * m.segment_count)
    if m.cable_count == 3 * m.segment_count:
        # J_L = J_u M^-1  <=>  M^T J_L^T = J_u^T
        solved = np.linalg.solve(np.swapaxes(dl, -1, -2), np.swapaxes(ju, -1, -2))
        result: FloatArray = np.swapaxes(solved, -1, -2)
        return result
    out: FloatArray = ju @ np.linalg.pinv(dl)
    return out


def lengths_to_arcs(
    lengths_m: ArrayLike,
    robot: RobotDescription | RoutedModel,
    *,
    any_backbone: bool = False,
) -> FloatArray:
    """Configuration (..., N, 3) from the actuator-side cable lengths (..., C) [m].

    Segment by segment from the base: the known parts of the cables ending on segment ``j``
    in the segments below are subtracted; what is left is linear in ``(S_j, S_j kx_j,
    S_j ky_j)`` (least squares when more than three cables end there); ``k = (S kx, S ky)/S``
    and ``s = S asin(x)/x`` with ``x = kappa S/(2n)``.

    ``any_backbone``: answer for lengths that imply a backbone of zero or negative length
    too (its ``s <= 0``), for a check that says by how much (``checks.check_lengths``, rule
    ``"stretch"``) rather than refusing them outright.

    Raises
    ------
    KinematicsError
        If no n-section arc (of positive length, unless ``any_backbone``) has the lengths of
        some segment.
    """
    m = _model(robot)
    lengths = np.asarray(lengths_m, dtype=np.float64)
    if lengths.shape[-1:] != (m.cable_count,):
        raise ValueError(f"expected shape (..., {m.cable_count}), got {lengths.shape}")
    remaining = lengths
    u = np.empty((*lengths.shape[:-1], m.segment_count, 3))
    for j in range(m.segment_count):
        idx = m.own_cables[j]
        chord, skx, sky = np.moveaxis(
            np.einsum("ik,...k->...i", m.solve_matrices[j], remaining[..., idx]), -1, 0
        )
        if not any_backbone and np.any(chord <= 0.0):
            raise KinematicsError(f"segment {j + 1}: the cable lengths imply a backbone <= 0")
        safe = np.where(chord == 0.0, 1.0, chord)
        kx, ky = skx / safe, sky / safe
        x = np.hypot(kx, ky) * np.abs(chord) * m.half_inv_sections[j]
        if np.any(x > 1.0):
            raise KinematicsError(
                f"segment {j + 1}: no n-section arc (n = {m.sections[j]}) has these cable "
                f"lengths (kappa S / (2n) up to {float(np.max(x)):.6g} > 1)"
            )
        u[..., j, 0] = chord * asin_over_x(x)
        u[..., j, 1] = kx
        u[..., j, 2] = ky
        remaining = remaining - _segment_lengths_u(u, m, j)
    return u_to_arcs(u)


def lengths_to_positions_mm(
    lengths_m: ArrayLike, robot: RobotDescription | RoutedModel
) -> FloatArray:
    """Actuator positions (..., C) [mm] for cable lengths (..., C) [m]."""
    m = _model(robot)
    result: FloatArray = m.zero_mm + m.sign * 1e3 * (
        m.zero_lengths_m - np.asarray(lengths_m, dtype=np.float64)
    )
    return result


def positions_mm_to_lengths(
    positions_mm: ArrayLike, robot: RobotDescription | RoutedModel
) -> FloatArray:
    """Cable lengths (..., C) [m] for actuator positions (..., C) [mm]."""
    m = _model(robot)
    result: FloatArray = m.zero_lengths_m - m.sign * 1e-3 * (
        np.asarray(positions_mm, dtype=np.float64) - m.zero_mm
    )
    return result
