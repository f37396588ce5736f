"""Tip-position IK for an N-segment robot: damped least squares with null-space posture.

The unknowns are the curvature vectors ``q = (kx_1, ky_1, ..., kx_N, ky_N)`` (2N values; the
arc lengths stay at their rest lengths). A tip position fixes three; for ``N >= 2`` the rest
is redundant and is resolved toward a comfort posture (straight by default) by a null-space
term. Each iteration takes a Levenberg-Marquardt step on the position error (the damping
adapted per target: halved after a step that lowers the error, raised after one that does
not), adds ``(I - J+ J) g (q_comfort - q)``, and projects every segment back inside its bend
limit (``|k_j| <= max_bend_j / s_j``); a segment on its limit whose descent points outward
slides along the limit (its radial direction leaves the Jacobian). Targets that have not
converged after ``max_iterations`` restart from random valid shapes (seeded), up to
``restarts`` times. All targets of a batch iterate together (vectorised).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cablectl.errors import UnreachableError
from cablectl.robot.checks import within_travel as checks_within_travel
from cablectl.robot.description import RobotDescription
from cablectl.robot.kinematics import (
    RoutedModel,
    arcs_to_u,
    cable_lengths,
    cable_lengths_jacobian_u,
    lengths_to_positions_mm,
    routed_model,
    sample_arcs,
    segment_frames,
    tip_jacobian_u,
    u_to_arcs,
)

__all__ = ["TipIkResult", "solve_tip_position", "solve_tip_position_one"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class TipIkResult:
    """Solutions of a batch of tip-position targets."""

    arcs: FloatArray
    """(B, N, 3) configurations (the best found where not converged)."""
    error_m: FloatArray
    """(B,) distance from the reached tip to the target."""
    converged: NDArray[np.bool_]
    """(B,) error below the tolerance (every solution is within the bend limits)."""
    iterations: NDArray[np.int64]
    """(B,) iterations used, restarts included."""

    @property
    def success_rate(self) -> float:
        """Fraction of converged targets."""
        return float(np.mean(self.converged)) if self.converged.size else 1.0


def _u(q: FloatArray, m: RoutedModel) -> FloatArray:
    u = np.empty((*q.shape[:-1], m.segment_count, 3))
    u[..., 0] = m.rest_length_m
    u[..., 1] = q[..., 0::2]
    u[..., 2] = q[..., 1::2]
    return u


def _project(q: FloatArray, m: RoutedModel) -> FloatArray:
    k = q.reshape(*q.shape[:-1], m.segment_count, 2)
    norm = np.hypot(k[..., 0], k[..., 1])
    scale = np.minimum(1.0, m.max_curvature_per_m / np.maximum(norm, 1e-300))
    result: FloatArray = (k * scale[..., None]).reshape(q.shape)
    return result


def _slide_on_limits(q: FloatArray, jac: FloatArray, err: FloatArray, m: RoutedModel) -> FloatArray:
    """The Jacobian without the outward radial direction of every segment on its bend limit.

    A segment counts as blocked when it sits on its limit and the descent direction
    ``J^T e`` points outward; the step then slides along the limit instead of being cut
    back by the projection (which stalls the iteration).
    """
    n = m.segment_count
    k = q.reshape(-1, n, 2)
    norm = np.hypot(k[..., 0], k[..., 1])
    radial = k / np.maximum(norm, 1e-300)[..., None]
    descent = (np.swapaxes(jac, -1, -2) @ err[..., None])[..., 0].reshape(-1, n, 2)
    blocked = (norm >= m.max_curvature_per_m * (1.0 - 1e-9)) & (
        np.sum(radial * descent, axis=-1) > 0.0
    )
    if not blocked.any():
        return jac
    r = (radial * blocked[..., None]).reshape(-1, 2 * n)
    # the radial directions of different segments are orthogonal: P = I - sum r r^T
    projected: FloatArray = jac - (jac @ r[..., None]) @ r[..., None, :]
    return projected


def _tip_and_jacobian(q: FloatArray, m: RoutedModel) -> tuple[FloatArray, FloatArray]:
    u = _u(q, m)
    tip = segment_frames(u_to_arcs(u))[..., -1, :3, 3]
    jac = tip_jacobian_u(u)[..., :3, :, 1:].reshape(*q.shape[:-1], 3, 2 * m.segment_count)
    return tip, jac


def _iterate(
    q: FloatArray,
    target: FloatArray,
    comfort: FloatArray,
    m: RoutedModel,
    *,
    tolerance_m: float,
    max_iterations: int,
    nullspace_gain: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Run the damped iteration on all rows; return ``q``, error and iterations used."""
    tip, jac = _tip_and_jacobian(q, m)
    err = np.linalg.norm(target - tip, axis=-1)
    scale = float(np.max(m.rest_length_m) * np.sum(m.rest_length_m))  # |dp/dk| ~ s * L
    lam = np.full(q.shape[0], 1e-2 * scale)
    gain = np.full(q.shape[0], nullspace_gain)
    used = np.zeros(q.shape[0])
    active = err > tolerance_m
    eye3 = np.eye(3)
    eye_q = np.eye(q.shape[-1])
    for _ in range(max_iterations):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        used[idx] += 1
        e = target[idx] - tip[idx]
        j = _slide_on_limits(q[idx], jac[idx], e, m)
        jt = np.swapaxes(j, -1, -2)
        damped = j @ jt + (lam[idx] ** 2)[:, None, None] * eye3
        solve = np.linalg.solve(damped, np.concatenate([e[..., None], j], axis=-1))
        step = (jt @ solve[..., :1])[..., 0]
        projector = eye_q - jt @ solve[..., 1:]
        step += gain[idx, None] * (projector @ (comfort[idx] - q[idx])[..., None])[..., 0]
        trial = _project(q[idx] + step, m)
        t_tip, t_jac = _tip_and_jacobian(trial, m)
        t_err = np.linalg.norm(target[idx] - t_tip, axis=-1)
        better = t_err < err[idx]
        good = idx[better]
        q[good], tip[good], jac[good], err[good] = (
            trial[better],
            t_tip[better],
            t_jac[better],
            t_err[better],
        )
        lam[good] *= 0.5
        lam[idx[~better]] *= 4.0
        # the posture term is second order in the error but not damped: after a failed step
        # it would dominate the shrunken task step, so it backs off with the damping
        gain[idx[~better]] *= 0.25
        active[idx] = (err[idx] > tolerance_m) & (lam[idx] < 1e6 * scale)
    return q, err, used


_TRAVEL_MARGIN_MM = 0.5  # the travel step aims this far inside the usable travel
_TRAVEL_STEPS = 40
_MAX_TRAVEL_STEP = 0.5  # [1/m] largest curvature change of one travel step


def _positions_and_jacobian(q: FloatArray, m: RoutedModel) -> tuple[FloatArray, FloatArray]:
    """Actuator positions (B, C) mm and their derivatives (B, C, 2N) w.r.t. ``q``."""
    u = _u(q, m)
    positions = lengths_to_positions_mm(cable_lengths(u_to_arcs(u), m), m)
    dl = cable_lengths_jacobian_u(u, m)[..., 1:].reshape(*q.shape[:-1], m.cable_count, -1)
    dp: FloatArray = -1e3 * m.sign[:, None] * dl
    return positions, dp


def _into_travel(
    q: FloatArray, target: FloatArray, m: RoutedModel, tolerance_m: float
) -> FloatArray:
    """Move solved rows whose actuators leave their travel along the tip's null space.

    Each step asks the cables outside ``usable_mm`` (less a small margin) back in through
    the null space of the tip Jacobian (damped least squares: the tip stays put to first
    order), projects the bend limits, and re-converges the tip; rows inside stop.
    """
    lo = m.usable_mm[:, 0] + _TRAVEL_MARGIN_MM
    hi = m.usable_mm[:, 1] - _TRAVEL_MARGIN_MM
    eye3 = np.eye(3)
    eye_q = np.eye(q.shape[-1])
    for _ in range(_TRAVEL_STEPS):
        positions, dp = _positions_and_jacobian(q, m)
        want = np.clip(positions, lo, hi) - positions  # (B, C) mm
        idx = np.flatnonzero(np.any(np.abs(want) > 1e-9, axis=-1))
        if idx.size == 0:
            break
        _, jac = _tip_and_jacobian(q[idx], m)
        jt = np.swapaxes(jac, -1, -2)
        null = eye_q - jt @ np.linalg.solve(jac @ jt + 1e-12 * eye3, jac)
        a = dp[idx] @ null  # (b, C, 2N)
        w = want[idx]
        live = (np.abs(w) > 1e-9)[..., None]
        a = a * live  # only the cables outside ask for a change
        at = np.swapaxes(a, -1, -2)
        damping = 1e-3 * np.max(np.abs(a), axis=(-1, -2), keepdims=True) ** 2 + 1e-12
        step = (at @ np.linalg.solve(a @ at + damping * np.eye(m.cable_count), w[..., None]))[
            ..., 0
        ]
        size = np.linalg.norm(step, axis=-1, keepdims=True)
        step *= np.minimum(1.0, _MAX_TRAVEL_STEP / np.maximum(size, 1e-300))
        moved = _project(q[idx] + step, m)
        moved, _, _ = _iterate(
            moved,
            target[idx],
            moved.copy(),
            m,
            tolerance_m=tolerance_m,
            max_iterations=20,
            nullspace_gain=0.0,
        )
        q[idx] = moved
    return q


def solve_tip_position(
    targets_m: ArrayLike,
    robot: RobotDescription | RoutedModel,
    *,
    initial_arcs: ArrayLike | None = None,
    comfort_arcs: ArrayLike | None = None,
    tolerance_m: float = 1e-6,
    max_iterations: int = 100,
    restarts: int = 20,
    nullspace_gain: float = 0.05,
    seed: int = 0,
    within_travel: bool = False,
) -> TipIkResult:
    """Configurations whose tips reach ``targets_m``, vectorised over the batch; never raises.

    Parameters
    ----------
    targets_m : array-like, shape (B, 3)
        Tip positions in the robot base frame.
    robot : RobotDescription or RoutedModel
    initial_arcs : array-like, shape (B, N, 3) or (N, 3), optional
        Start configurations (default: the comfort posture).
    comfort_arcs : array-like, shape (N, 3), optional
        The posture the redundancy is resolved toward (default straight).
    tolerance_m : float
        Converged when the tip is this close to the target.
    max_iterations, restarts : int
        Iterations per attempt; further attempts from random valid shapes.
    nullspace_gain : float
        Fraction of the way to the comfort posture taken per iteration, in the null space.
    seed : int
        Seed of the restart shapes.
    within_travel : bool
        Count a solution as converged only if every actuator is within its usable travel
        (the actuator maps' ``usable_mm``, what the daemon's target check allows); the
        restarts then also look for a redundant solution inside the travel.

    Returns
    -------
    TipIkResult
    """
    m = robot if isinstance(robot, RoutedModel) else routed_model(robot)
    target = np.atleast_2d(np.asarray(targets_m, dtype=np.float64))
    batch = target.shape[0]

    def to_q(arcs: ArrayLike) -> FloatArray:
        q: FloatArray = arcs_to_u(arcs)[..., 1:].reshape(*np.shape(arcs)[:-2], 2 * m.segment_count)
        return q

    comfort = (
        np.zeros(2 * m.segment_count) if comfort_arcs is None else to_q(comfort_arcs)
    ) * np.ones((batch, 1))
    q = comfort.copy() if initial_arcs is None else to_q(initial_arcs) * np.ones((batch, 1))
    q = _project(q, m)
    q, err, used = _iterate(
        q,
        target,
        comfort,
        m,
        tolerance_m=tolerance_m,
        max_iterations=max_iterations,
        nullspace_gain=nullspace_gain,
    )

    def score(q: FloatArray, err: FloatArray) -> FloatArray:
        if not within_travel:
            return err
        ok = checks_within_travel(u_to_arcs(_u(q, m)), m)
        result: FloatArray = np.where(ok, err, err + 1.0)  # any shape inside beats any outside
        return result

    if within_travel:
        q = _into_travel(q, target, m, tolerance_m)
        err = np.linalg.norm(target - _tip_and_jacobian(q, m)[0], axis=-1)
    err = score(q, err)
    rng = np.random.default_rng(seed)
    for _ in range(restarts):
        idx = np.flatnonzero(err > tolerance_m)
        if idx.size == 0:
            break
        start = to_q(sample_arcs(m, rng, idx.size))
        q2, err2, used2 = _iterate(
            start,
            target[idx],
            comfort[idx],
            m,
            tolerance_m=tolerance_m,
            max_iterations=max_iterations,
            nullspace_gain=nullspace_gain,
        )
        used[idx] += used2
        if within_travel:
            q2 = _into_travel(q2, target[idx], m, tolerance_m)
            err2 = np.linalg.norm(target[idx] - _tip_and_jacobian(q2, m)[0], axis=-1)
        err2 = score(q2, err2)
        better = err2 < err[idx]
        q[idx[better]], err[idx[better]] = q2[better], err2[better]
    arcs = u_to_arcs(_u(q, m))
    return TipIkResult(
        arcs=arcs,
        error_m=np.linalg.norm(segment_frames(arcs)[:, -1, :3, 3] - target, axis=-1),
        converged=err <= tolerance_m,
        iterations=used.astype(np.int64),
    )


def solve_tip_position_one(
    target_m: ArrayLike,
    robot: RobotDescription | RoutedModel,
    *,
    initial_arcs: ArrayLike | None = None,
    comfort_arcs: ArrayLike | None = None,
    tolerance_m: float = 1e-6,
) -> FloatArray:
    """One target: the configuration (N, 3), or :class:`UnreachableError` with the nearest tip."""
    result = solve_tip_position(
        np.asarray(target_m, dtype=np.float64)[None, :],
        robot,
        initial_arcs=None if initial_arcs is None else np.asarray(initial_arcs)[None],
        comfort_arcs=comfort_arcs,
        tolerance_m=tolerance_m,
    )
    if not result.converged[0]:
        nearest = segment_frames(result.arcs[0])[-1, :3, 3]
        raise UnreachableError(
            f"no configuration within the bend limits reaches the target "
            f"(nearest found {result.error_m[0] * 1e3:.3f} mm away)",
            nearest_position_m=nearest.tolist(),
        )
    out: FloatArray = result.arcs[0]
    return out
