"""Inverse kinematics: actuator lengths that put the tip at a target position.

The segments are inextensible (``s_i`` fixed at the rest length), leaving four unknowns,
the curvature vectors ``(kx_i, ky_i) = kappa_i (cos phi_i, sin phi_i)``, which are smooth
through the straight shape. A position target fixes three of them; the remaining degree of
freedom is resolved toward the given current configuration (or, with ``target_direction``,
toward aiming the tip's z axis along that direction, a secondary objective that never
trades tip position).

Method: a damped Gauss-Newton / Levenberg-Marquardt iteration on the tip position error,
batched over many targets. The damping is ``lambda^2 = c |b|`` (it fades as the residual
does, keeping quadratic convergence); the secondary objective acts through a step along the
null vector of the 3 x 4 position Jacobian, which the damped normal equations pass on
unchanged, so it never disturbs the primary task. Limits:

- bend angle ``kappa_i s_i <= max_bend_i``: exact projection after each step;
- actuator stroke and no-slack (every position in ``[slack_margin_m, stroke_m]``): stiff
  one-sided penalty rows on the cable lengths, aiming a small margin inside the bounds.

Targets that do not converge from the given start are retried from stored seed
configurations whose tips lie nearest the target. A result counts as converged only if the
tip error is below the tolerance and every limit holds exactly. Otherwise the result is the
nearest point found inside the limits (a local minimum of the tip distance).
:func:`solve_ik` raises :class:`~cablectl.errors.UnreachableError` then;
:func:`solve_ik_batch` never raises and flags such targets with ``converged = False``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cablectl.errors import UnreachableError, UsageError
from cablectl.kinematics._special import cross_columns
from cablectl.kinematics.arc import segment_jacobian_u, segment_pose_u
from cablectl.kinematics.geometry import RobotGeometry
from cablectl.kinematics.robot import _lengths_u_and_jacobian, lengths_to_positions

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

__all__ = ["IkBatchResult", "IkResult", "solve_ik", "solve_ik_batch"]

_PENALTY_WEIGHT = 300.0  # stiffness of the stroke/slack rows relative to the position rows
_LIMIT_MARGIN_M = 1e-6  # the penalty aims this far inside the stroke bounds
_INITIAL_DAMPING = 1e-3  # lambda^2 at the start, relative to the largest diagonal of J^T J
_DAMPING_MIN = 1e-14
_NEAR_M = 2e-2  # below this tip error: position-only Gauss-Newton + secondary objective
_NEAR_DAMPING = 1e-14  # [m^4] regularisation of J_p J_p^T in the near phase
_SECONDARY_BUDGET = 20  # near-phase steps spent on the secondary objective at most
_REFERENCE_WEIGHT = 1e-6  # [m^2] pull toward the reference configuration, secondary
_MAX_STEP = 3.0  # [1/m] trust region on the curvature-vector step
_MAX_NULL_STEP = 1.0  # [1/m] largest secondary step per iteration
_NULL_TOLERANCE = 1e-6  # [1/m] secondary step size below which the redundancy is resolved
_SEEDS_TRIED = 8


@dataclass(frozen=True, slots=True)
class IkResult:
    """Outcome of one IK solve (SI units).

    Attributes
    ----------
    arcs : ndarray, shape (2, 3)
        ``(s, kappa, phi)`` per segment of the solution (or of the nearest point found).
    lengths_m : ndarray, shape (6,)
        Actuator-side cable lengths [m].
    positions_m : ndarray, shape (6,)
        Actuator positions [m], within ``[slack_margin_m, stroke_m]``.
    tip_position_m : ndarray, shape (3,)
        Tip position achieved by ``arcs`` [m].
    tip_error_m : float
        Distance from the achieved tip to the target [m].
    direction_error_rad : float or None
        Angle between the tip z axis and ``target_direction`` (None without one).
    converged : bool
        Tip error below the tolerance with every limit respected.
    iterations : int
        Iterations used (summed over restarts).
    """

    arcs: FloatArray
    lengths_m: FloatArray
    positions_m: FloatArray
    tip_position_m: FloatArray
    tip_error_m: float
    direction_error_rad: float | None
    converged: bool
    iterations: int


@dataclass(frozen=True, slots=True)
class IkBatchResult:
    """Outcome of :func:`solve_ik_batch` for ``B`` targets; fields as :class:`IkResult`.

    Shapes: ``arcs`` (B, 2, 3), ``lengths_m``/``positions_m`` (B, 6), ``tip_position_m``
    (B, 3), ``tip_error_m``/``converged``/``iterations`` (B,), ``direction_error_rad`` (B,)
    or None.
    """

    arcs: FloatArray
    lengths_m: FloatArray
    positions_m: FloatArray
    tip_position_m: FloatArray
    tip_error_m: FloatArray
    direction_error_rad: FloatArray | None
    converged: BoolArray
    iterations: IntArray

    def __len__(self) -> int:
        return int(self.converged.shape[0])

    def __getitem__(self, index: int) -> IkResult:
        """The result for one target."""
        return IkResult(
            arcs=self.arcs[index],
            lengths_m=self.lengths_m[index],
            positions_m=self.positions_m[index],
            tip_position_m=self.tip_position_m[index],
            tip_error_m=float(self.tip_error_m[index]),
            direction_error_rad=None
            if self.direction_error_rad is None
            else float(self.direction_error_rad[index]),
            converged=bool(self.converged[index]),
            iterations=int(self.iterations[index]),
        )


# ---------------------------------------------------------------------------
# Model evaluation in q = (kx1, ky1, kx2, ky2) with s fixed at the rest lengths.
# ---------------------------------------------------------------------------


def _u_from_q(q: FloatArray, rest: FloatArray) -> FloatArray:
    u = np.empty((q.shape[0], 2, 3))
    u[:, :, 0] = rest
    u[:, 0, 1:] = q[:, 0:2]
    u[:, 1, 1:] = q[:, 2:4]
    return u


def _tip(q: FloatArray, rest: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Tip position (M, 3) and tip z axis (M, 3)."""
    u = _u_from_q(q, rest)
    rot, pos = segment_pose_u(u[..., 0], u[..., 1], u[..., 2])
    r1 = rot[:, 0]
    tip = pos[:, 0] + np.einsum("mij,mj->mi", r1, pos[:, 1])
    axis = np.einsum("mij,mj->mi", r1, rot[:, 1, :, 2])
    return tip, axis


def _evaluate(
    q: FloatArray, geometry: RobotGeometry, want_axis: bool
) -> tuple[FloatArray, FloatArray, FloatArray | None, FloatArray | None, FloatArray, FloatArray]:
    """Tip (M,3), dtip/dq (M,3,4), axis, daxis/dq, lengths (M,6), dlengths/dq (M,6,4)."""
    rest = geometry.arrays.rest_length_m
    u = _u_from_q(q, rest)
    s, kx, ky = u[..., 0], u[..., 1], u[..., 2]
    rot, pos = segment_pose_u(s, kx, ky)
    dp, dw = segment_jacobian_u(s, kx, ky)
    r1 = rot[:, 0]
    arm = np.einsum("mij,mj->mi", r1, pos[:, 1])
    tip = pos[:, 0] + arm
    jp = np.empty((q.shape[0], 3, 4))
    jp[:, :, 0:2] = dp[:, 0, :, 1:] + cross_columns(dw[:, 0, :, 1:], arm[:, :, None])
    jp[:, :, 2:4] = r1 @ dp[:, 1, :, 1:]
    axis = jaxis = None
    if want_axis:
        axis = np.einsum("mij,mj->mi", r1, rot[:, 1, :, 2])
        jw = np.empty((q.shape[0], 3, 4))
        jw[:, :, 0:2] = dw[:, 0, :, 1:]
        jw[:, :, 2:4] = r1 @ dw[:, 1, :, 1:]
        jaxis = cross_columns(jw, axis[:, :, None])
    lengths, dl_du = _lengths_u_and_jacobian(u, geometry)
    dl_dq = dl_du[:, :, [1, 2, 4, 5]]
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


def _project_bend(q: FloatArray, kappa_max: FloatArray) -> FloatArray:
    out = q.copy()
    for i in range(2):
        k = np.hypot(q[:, 2 * i], q[:, 2 * i + 1])
        factor = np.minimum(1.0, kappa_max[i] / np.where(k > 0, k, 1.0))
        out[:, 2 * i : 2 * i + 2] *= factor[:, None]
    return out


def _feasible(q: FloatArray, geometry: RobotGeometry, tol: float = 1e-12) -> BoolArray:
    ga = geometry.arrays
    u = _u_from_q(q, ga.rest_length_m)
    lengths, _ = _lengths_u_and_jacobian(u, geometry)
    ok_len = np.all(
        (lengths >= ga.min_lengths_m - tol) & (lengths <= ga.max_lengths_m + tol), axis=1
    )
    k1 = np.hypot(q[:, 0], q[:, 1])
    k2 = np.hypot(q[:, 2], q[:, 3])
    ok_bend = (k1 <= ga.max_curvature_per_m[0] * (1 + 1e-12)) & (
        k2 <= ga.max_curvature_per_m[1] * (1 + 1e-12)
    )
    result: BoolArray = ok_len & ok_bend
    return result


@dataclass(slots=True)
class _State:
    """Model values at the current iterate of the active targets."""

    q: FloatArray
    r: FloatArray  # tip - target (M, 3)
    jp: FloatArray  # (M, 3, 4)
    axis: FloatArray | None
    jaxis: FloatArray | None
    c: FloatArray  # penalty residual (M, 6), 0 inside the bounds
    dl: FloatArray  # (M, 6, 4)
    limits_ok: BoolArray
    merit: FloatArray  # |r|^2 + w^2 |c|^2

    def take(self, keep: NDArray[np.bool_] | NDArray[np.intp]) -> _State:
        return _State(
            self.q[keep],
            self.r[keep],
            self.jp[keep],
            None if self.axis is None else self.axis[keep],
            None if self.jaxis is None else self.jaxis[keep],
            self.c[keep],
            self.dl[keep],
            self.limits_ok[keep],
            self.merit[keep],
        )

    def update(self, mask: BoolArray, other: _State) -> None:
        for name in ("q", "r", "jp", "axis", "jaxis", "c", "dl", "limits_ok", "merit"):
            mine = getattr(self, name)
            if mine is not None:
                mine[mask] = getattr(other, name)[mask]


def _state(q: FloatArray, targets: FloatArray, geometry: RobotGeometry, want_axis: bool) -> _State:
    ga = geometry.arrays
    tip, jp, axis, jaxis, lengths, dl = _evaluate(q, geometry, want_axis)
    r = tip - targets
    c = lengths - np.clip(
        lengths, ga.min_lengths_m + _LIMIT_MARGIN_M, ga.max_lengths_m - _LIMIT_MARGIN_M
    )
    limits_ok = np.all((lengths >= ga.min_lengths_m) & (lengths <= ga.max_lengths_m), axis=1)
    merit = np.einsum("mk,mk->m", r, r) + _PENALTY_WEIGHT**2 * np.einsum("mk,mk->m", c, c)
    return _State(q, r, jp, axis, jaxis, c, dl, limits_ok, merit)


def _iterate(
    targets: FloatArray,
    q_start: FloatArray,
    q_ref: FloatArray,
    directions: FloatArray | None,
    geometry: RobotGeometry,
    tolerance_m: float,
    max_iterations: int,
) -> tuple[FloatArray, BoolArray, IntArray]:
    """Run the Levenberg-Marquardt iteration on a batch; return q, converged, iterations."""
    ga = geometry.arrays
    w2 = _PENALTY_WEIGHT**2
    want_axis = directions is not None
    q_out = _project_bend(q_start, ga.max_curvature_per_m)
    m_total = q_out.shape[0]
    converged = np.zeros(m_total, dtype=bool)
    iterations = np.zeros(m_total, dtype=np.int64)
    active = np.arange(m_total)
    st = _state(q_out.copy(), targets, geometry, want_axis)
    jtj0 = np.einsum("mki,mkj->mij", st.jp, st.jp)
    lam2 = _INITIAL_DAMPING * np.max(np.einsum("mii->mi", jtj0), axis=1) + _DAMPING_MIN
    nu = np.full(m_total, 2.0)
    eye = np.eye(4)
    force_far = np.zeros(m_total, dtype=bool)
    near_steps = np.zeros(m_total, dtype=np.int64)
    for _ in range(max_iterations + 1):
        n = _null_vectors(st.jp)
        err = np.sqrt(np.einsum("mk,mk->m", st.r, st.r))
        # Secondary objective, minimised along n: limit penalty + reference (or direction).
        mask = st.c != 0
        dq_ref = q_ref[active] - st.q
        grad = w2 * np.einsum("mki,mk->mi", st.dl, st.c) - _REFERENCE_WEIGHT * dq_ref
        dn = np.einsum("mki,mi->mk", st.dl, n)
        curv = w2 * np.einsum("mk,mk,mk->m", mask, dn, dn) + _REFERENCE_WEIGHT
        if directions is not None and st.axis is not None and st.jaxis is not None:
            grad = grad + np.einsum("mki,mk->mi", st.jaxis, st.axis - directions[active])
            jn = np.einsum("mki,mi->mk", st.jaxis, n)
            curv = curv + np.einsum("mk,mk->m", jn, jn)
        t = -np.einsum("mi,mi->m", n, grad) / curv
        # the secondary objective gets a budget of steps, then only the tip is polished
        t = np.where(near_steps < _SECONDARY_BUDGET, t, 0.0)
        done = (err < tolerance_m) & st.limits_ok & (np.abs(t) < _NULL_TOLERANCE)
        if np.any(done):
            converged[active[done]] = True
            q_out[active[done]] = st.q[done]
            keep = ~done
            active = active[keep]
            st = st.take(keep)
            n, t, err, mask = n[keep], t[keep], err[keep], mask[keep]
            lam2, nu, force_far = lam2[keep], nu[keep], force_far[keep]
            near_steps = near_steps[keep]
        if active.size == 0 or _ == max_iterations:
            break
        near = (err < _NEAR_M) & ~force_far
        # near: Gauss-Newton on the tip position alone (minimum-norm, row space of J_p),
        # plus the secondary step along the null vector
        jjt = np.einsum("mik,mjk->mij", st.jp, st.jp)
        y = np.linalg.solve(jjt + _NEAR_DAMPING * np.eye(3), st.r[:, :, None])[:, :, 0]
        t = np.clip(t, -_MAX_NULL_STEP, _MAX_NULL_STEP)
        dq_near = -np.einsum("mki,mk->mi", st.jp, y) + t[:, None] * n
        # far: Levenberg-Marquardt on tip error + stiff limit penalty rows
        jtj = np.einsum("mki,mkj->mij", st.jp, st.jp) + w2 * np.einsum(
            "mk,mki,mkj->mij", mask, st.dl, st.dl
        )
        jtb = np.einsum("mki,mk->mi", st.jp, st.r) + w2 * np.einsum("mki,mk->mi", st.dl, st.c)
        dq_far = np.linalg.solve(jtj + lam2[:, None, None] * eye, -jtb[:, :, None])[:, :, 0]
        dq = np.where(near[:, None], dq_near, dq_far)
        size = np.linalg.norm(dq, axis=1)
        dq *= np.minimum(1.0, _MAX_STEP / np.maximum(size, 1e-300))[:, None]
        pred = -2.0 * np.einsum("mi,mi->m", dq, jtb) - np.einsum("mi,mij,mj->m", dq, jtj, dq)
        q_trial = _project_bend(st.q + dq, ga.max_curvature_per_m)
        trial = _state(q_trial, targets[active], geometry, want_axis)
        trial_err2 = np.einsum("mk,mk->m", trial.r, trial.r)
        accept = np.where(near, trial_err2 < _NEAR_M**2, trial.merit < st.merit)
        rho = (st.merit - trial.merit) / np.maximum(pred, 1e-300)
        st.update(accept, trial)
        q_out[active] = st.q
        far_ok = ~near & accept & (pred > 0)
        shrink = np.maximum(1.0 / 3.0, 1.0 - (2.0 * np.clip(rho, 0.0, 1.0) - 1.0) ** 3)
        lam2 = np.where(far_ok, lam2 * shrink, lam2)
        far_bad = ~near & ~accept
        lam2 = np.clip(np.where(far_bad, lam2 * nu, lam2), _DAMPING_MIN, 1e6)
        nu = np.where(far_bad, nu * 2.0, np.where(far_ok, 2.0, nu))
        force_far = np.where(near, ~accept, force_far & ~far_ok)
        near_steps += near
        iterations[active] += 1
    return q_out, converged, iterations


# ---------------------------------------------------------------------------
# Seeds for restarts.
# ---------------------------------------------------------------------------


@lru_cache(maxsize=8)
def _seed_library(geometry: RobotGeometry) -> tuple[FloatArray, FloatArray]:
    """Feasible seed configurations q (S, 4) on a polar lattice and their tips (S, 3)."""
    ga = geometry.arrays
    rings1 = (0.0, 0.35, 0.7)
    rings2 = (0.0, 0.35, 0.7, 0.95)
    seeds = []
    for f1 in rings1:
        for a1 in np.arange(6) * np.pi / 3 if f1 else (0.0,):
            for f2 in rings2:
                for a2 in np.arange(6) * np.pi / 3 if f2 else (0.0,):
                    k1 = f1 * ga.max_curvature_per_m[0]
                    k2 = f2 * ga.max_curvature_per_m[1]
                    seeds.append(
                        [k1 * np.cos(a1), k1 * np.sin(a1), k2 * np.cos(a2), k2 * np.sin(a2)]
                    )
    q = np.array(seeds)
    # pull infeasible seeds radially toward the straight shape until they fit the stroke
    q = _shrink_to_feasible(q, geometry)
    tips, _ = _tip(q, ga.rest_length_m)
    q.setflags(write=False)
    tips.setflags(write=False)
    return q, tips


def _shrink_to_feasible(q: FloatArray, geometry: RobotGeometry) -> FloatArray:
    """Scale each configuration toward straight (always feasible) until it respects limits."""
    ok = _feasible(q, geometry)
    if np.all(ok):
        return q
    lo = np.zeros(q.shape[0])
    hi = np.ones(q.shape[0])
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        fits = _feasible(q * mid[:, None], geometry)
        lo = np.where(fits, mid, lo)
        hi = np.where(fits, hi, mid)
    out: FloatArray = np.where(ok[:, None], q, q * lo[:, None])
    return out


# ---------------------------------------------------------------------------
# Public API.
# ---------------------------------------------------------------------------


def _as_batch(name: str, value: ArrayLike, width: int) -> FloatArray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != width:
        raise UsageError(f"{name} must have shape ({width},) or (B, {width}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise UsageError(f"{name} must be finite")
    return a


def _q_from_arcs(arcs: ArrayLike, batch: int) -> FloatArray:
    a = np.asarray(arcs, dtype=np.float64)
    if a.shape[-2:] != (2, 3):
        raise UsageError(f"initial_arcs must have shape (2, 3) or (B, 2, 3), got {a.shape}")
    a = np.broadcast_to(a, (batch, 2, 3))
    q = np.empty((batch, 4))
    q[:, 0] = a[:, 0, 1] * np.cos(a[:, 0, 2])
    q[:, 1] = a[:, 0, 1] * np.sin(a[:, 0, 2])
    q[:, 2] = a[:, 1, 1] * np.cos(a[:, 1, 2])
    q[:, 3] = a[:, 1, 1] * np.sin(a[:, 1, 2])
    if not np.all(np.isfinite(q)):
        raise UsageError("initial_arcs must be finite")
    return q


def solve_ik_batch(
    target_positions_m: ArrayLike,
    geometry: RobotGeometry,
    *,
    initial_arcs: ArrayLike | None = None,
    target_directions: ArrayLike | None = None,
    tolerance_m: float = 1e-9,
    max_iterations: int = 60,
    restarts: bool = True,
) -> IkBatchResult:
    """Solve the IK for ``B`` tip targets at once (vectorised; never raises on unreachable).

    Parameters
    ----------
    target_positions_m : array-like, shape (B, 3) or (3,)
        Tip targets in the robot base frame [m].
    geometry : RobotGeometry
        Robot geometry and limits.
    initial_arcs : array-like, shape (2, 3) or (B, 2, 3), optional
        Current configuration: the start of the iteration and the configuration the
        redundancy is resolved toward. Only its curvatures and directions are used (the
        segments keep their rest lengths). Default: the straight shape.
    target_directions : array-like, shape (B, 3) or (3,), optional
        Desired direction of the tip z axis (normalised here); a secondary objective.
    tolerance_m : float
        Tip position tolerance [m] for ``converged``.
    max_iterations : int
        Iteration cap per attempt.
    restarts : bool
        Retry targets that fail from the start with up to four stored seeds.

    Returns
    -------
    IkBatchResult
        Per-target solutions; ``converged`` False marks targets that are unreachable
        within the limits (their fields then describe the nearest point found).
    """
    targets = _as_batch("target_positions_m", target_positions_m, 3)
    batch = targets.shape[0]
    ga = geometry.arrays
    q_ref = np.zeros((batch, 4)) if initial_arcs is None else _q_from_arcs(initial_arcs, batch)
    directions = None
    if target_directions is not None:
        directions = np.broadcast_to(
            _as_batch("target_directions", target_directions, 3), (batch, 3)
        )
        norms = np.linalg.norm(directions, axis=1, keepdims=True)
        if np.any(norms == 0):
            raise UsageError("target_directions must be non-zero vectors")
        directions = directions / norms
    q, converged, iterations = _iterate(
        targets, q_ref, q_ref, directions, geometry, tolerance_m, max_iterations
    )
    if restarts and not np.all(converged):
        seeds, seed_tips = _seed_library(geometry)
        failed = np.nonzero(~converged)[0]
        dist = np.linalg.norm(targets[failed, None, :] - seed_tips[None, :, :], axis=2)
        order = np.argsort(dist, axis=1)[:, :_SEEDS_TRIED]
        for attempt in range(order.shape[1]):
            if failed.size == 0:
                break
            q_try, ok, it = _iterate(
                targets[failed],
                seeds[order[:, attempt]],
                q_ref[failed],
                None if directions is None else directions[failed],
                geometry,
                tolerance_m,
                max_iterations,
            )
            iterations[failed] += it
            better = ok | (
                np.linalg.norm(_tip(q_try, ga.rest_length_m)[0] - targets[failed], axis=1)
                < np.linalg.norm(_tip(q[failed], ga.rest_length_m)[0] - targets[failed], axis=1)
            )
            q[failed[better]] = q_try[better]
            converged[failed[ok]] = True
            order = order[~ok]
            failed = failed[~ok]
    # the nearest point of a failed target must itself respect the limits
    if not np.all(converged):
        bad = np.nonzero(~converged)[0]
        q[bad] = _shrink_to_feasible(q[bad], geometry)
    return _package(q, targets, directions, converged, iterations, geometry)


def _package(
    q: FloatArray,
    targets: FloatArray,
    directions: FloatArray | None,
    converged: BoolArray,
    iterations: IntArray,
    geometry: RobotGeometry,
) -> IkBatchResult:
    ga = geometry.arrays
    u = _u_from_q(q, ga.rest_length_m)
    lengths, _ = _lengths_u_and_jacobian(u, geometry)
    tip, axis = _tip(q, ga.rest_length_m)
    arcs = np.empty_like(u)
    arcs[:, :, 0] = u[:, :, 0]
    arcs[:, :, 1] = np.hypot(u[:, :, 1], u[:, :, 2])
    arcs[:, :, 2] = np.arctan2(u[:, :, 2], u[:, :, 1])
    dir_err = None
    if directions is not None:
        dir_err = np.arccos(np.clip(np.einsum("mi,mi->m", axis, directions), -1.0, 1.0))
    error = np.linalg.norm(tip - targets, axis=1)
    return IkBatchResult(
        arcs=arcs,
        lengths_m=lengths,
        positions_m=lengths_to_positions(lengths, geometry),
        tip_position_m=tip,
        tip_error_m=error,
        direction_error_rad=dir_err,
        converged=converged & _feasible(q, geometry),
        iterations=iterations,
    )


def solve_ik(
    target_position_m: ArrayLike,
    geometry: RobotGeometry,
    *,
    initial_arcs: ArrayLike | None = None,
    target_direction: ArrayLike | None = None,
    tolerance_m: float = 1e-9,
    max_iterations: int = 60,
) -> IkResult:
    """Solve the IK for one tip target; raise when it is unreachable within the limits.

    Parameters are those of :func:`solve_ik_batch` for a single target; ``initial_arcs``
    (shape (2, 3)) is the current configuration the solution should stay near.

    Returns
    -------
    IkResult
        The converged solution.

    Raises
    ------
    UnreachableError
        When no configuration within the limits puts the tip within ``tolerance_m`` of
        the target; ``nearest_position_m`` is the nearest tip position found.
    """
    target = np.asarray(target_position_m, dtype=np.float64)
    if target.shape != (3,):
        raise UsageError(f"target_position_m must have shape (3,), got {target.shape}")
    if initial_arcs is not None and np.asarray(initial_arcs).shape != (2, 3):
        raise UsageError("initial_arcs must have shape (2, 3)")
    batch = solve_ik_batch(
        target,
        geometry,
        initial_arcs=initial_arcs,
        target_directions=target_direction,
        tolerance_m=tolerance_m,
        max_iterations=max_iterations,
    )
    result = batch[0]
    if not result.converged:
        nearest = result.tip_position_m
        raise UnreachableError(
            "target ({:.4f}, {:.4f}, {:.4f}) m is out of reach within the limits; nearest "
            "reachable point found ({:.4f}, {:.4f}, {:.4f}) m, {:.1f} mm away".format(
                *target, *nearest, 1e3 * result.tip_error_m
            ),
            nearest_position_m=[float(v) for v in nearest],
        )
    return result
