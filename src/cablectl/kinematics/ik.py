"""Inverse kinematics: actuator lengths that put the tip at a target position.

The segments are inextensible (``s_i`` fixed at the rest length), leaving four unknowns,
the curvature vectors ``(kx_i, ky_i) = kappa_i (cos phi_i, sin phi_i)``, which are smooth
through the straight shape. A position target fixes three of them; the remaining degree of
freedom is resolved toward the given current configuration (or, with ``target_direction``,
toward aiming the tip's z axis along that direction, a secondary objective that never
trades tip position).

Method, per target:

- far from the target (tip error >= 2 cm): Levenberg-Marquardt on the tip error plus stiff
  one-sided penalty rows on the cable lengths (actuator stroke and no-slack: every position
  in ``[slack_margin_m, stroke_m]``, aimed a small margin inside). The rows that count are
  those violated at the *end* of the step (a look-ahead of a few solves), so a step does
  not jump across a limit and bounce back;
- near the target: the minimum-norm Gauss-Newton step on the position plus a Newton step
  along the null vector of the 3 x 4 position Jacobian on the secondary objective (pull
  toward the current configuration or the direction error, plus the same look-ahead
  penalty). Its curvature includes the bending of the solution curve (the Hessian of the
  Lagrangian, from a central difference of the tip), which makes that part converge
  quadratically. The null-vector coefficient is boxed so the step keeps both bend angles
  ``kappa_i s_i <= max_bend_i``; every iterate is also projected onto those limits.

An attempt ends when it converges, after ``max_iterations``, or when it stops getting
nearer (a stall). Targets that do not converge from the given start are retried from the
straight shape (from where nearly every reachable target converges) and then stored seed
configurations whose tips lie nearest the target, eight restarts at most (shorter attempts; the
search stops once two restarts that ended within the limits found about the same nearest
point again, the mark of a target out of reach). A result
counts as converged only if the tip error is below the tolerance and every limit holds
exactly. Otherwise the result is the nearest point within the limits seen (a local minimum
of the tip distance). :func:`solve_ik` raises :class:`~cablectl.errors.UnreachableError`
then; :func:`solve_ik_batch` never raises and flags such targets with ``converged = False``.

One target (what :func:`solve_ik` and a batch of one do) runs the same iteration on Python
floats (:mod:`cablectl.kinematics._ik_scalar`), ~10x cheaper per iteration than numpy on
3 x 4 arrays; larger batches run it vectorised. Both give the same solutions up to
rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cablectl.errors import UnreachableError, UsageError
from cablectl.kinematics._ik_scalar import (
    Evaluation,
    ScalarModel,
    Vec3,
    Vec4,
    det3,
    dot3,
    dot4,
    scalar_model,
    solve_spd,
)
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
_FRUITLESS_RESTARTS = 2  # restarts that end at about the same nearest point end the search
_NEARER = 0.05  # a restart nearer by this fraction of the distance is progress
_AGREES = 1.5  # a restart no nearer and at most this factor farther: the same nearest point
_SEED_ITERATIONS = 30  # iteration cap of a restart (a seed near a reachable target needs few)
_CURVATURE_STEP = 1e-3  # [1/m] central difference along the null vector
_STALL_ITERATIONS = 8  # an attempt ends after this many steps without getting nearer
_STALL_GAIN = 1e-2  # ... by this fraction of the merit
_LOOK_AHEAD_SOLVES = 4  # solves per step while the predicted set of limit rows changes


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
    tip: FloatArray  # (M, 3)
    r: FloatArray  # tip - target (M, 3)
    jp: FloatArray  # (M, 3, 4)
    axis: FloatArray | None
    jaxis: FloatArray | None
    lengths: FloatArray  # (M, 6)
    c: FloatArray  # penalty residual (M, 6), 0 inside the bounds
    dl: FloatArray  # (M, 6, 4)
    limits_ok: BoolArray
    merit: FloatArray  # |r|^2 + w^2 |c|^2

    _FIELDS = ("q", "tip", "r", "jp", "axis", "jaxis", "lengths", "c", "dl", "limits_ok", "merit")

    def take(self, keep: NDArray[np.bool_] | NDArray[np.intp]) -> _State:
        return _State(
            self.q[keep],
            self.tip[keep],
            self.r[keep],
            self.jp[keep],
            None if self.axis is None else self.axis[keep],
            None if self.jaxis is None else self.jaxis[keep],
            self.lengths[keep],
            self.c[keep],
            self.dl[keep],
            self.limits_ok[keep],
            self.merit[keep],
        )

    def update(self, mask: BoolArray, other: _State) -> None:
        for name in self._FIELDS:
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
    return _State(q, tip, r, jp, axis, jaxis, lengths, c, dl, limits_ok, merit)


def _penalty_rows(
    side: FloatArray, lengths: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[BoolArray, FloatArray]:
    """Active rows (side != 0) and their residual ``L - bound`` (0 on inactive rows)."""
    act = side != 0
    e: FloatArray = np.where(side < 0, lengths - lo, lengths - hi) * act
    return act, e


def _side_of(lengths: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    result: FloatArray = np.where(lengths < lo, -1.0, np.where(lengths > hi, 1.0, 0.0))
    return result


def _far_steps(st: _State, lam2: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Batched :func:`_far_step_one`: LM steps with look-ahead penalty rows."""
    w2 = _PENALTY_WEIGHT**2
    base = np.einsum("mki,mkj->mij", st.jp, st.jp)
    base_b = np.einsum("mki,mk->mi", st.jp, st.r)
    damping = lam2[:, None, None] * np.eye(4)
    side = np.sign(st.c)
    for _ in range(_LOOK_AHEAD_SOLVES):
        act, e = _penalty_rows(side, st.lengths, lo, hi)
        jtj = base + w2 * np.einsum("mk,mki,mkj->mij", act, st.dl, st.dl)
        jtb = base_b + w2 * np.einsum("mki,mk->mi", st.dl, e)
        dq = np.linalg.solve(jtj + damping, -jtb[:, :, None])[:, :, 0]
        scale = np.minimum(1.0, _MAX_STEP / np.maximum(np.linalg.norm(dq, axis=1), 1e-300))
        predicted = st.lengths + scale[:, None] * np.einsum("mki,mi->mk", st.dl, dq)
        new_side = _side_of(predicted, lo, hi)
        if np.array_equal(new_side, side):
            break
        side = new_side
    return dq


def _model_merits(st: _State, step: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Batched :func:`_model_merit_one`."""
    r = st.r + np.einsum("mki,mi->mk", st.jp, step)
    lengths = st.lengths + np.einsum("mki,mi->mk", st.dl, step)
    c = lengths - np.clip(lengths, lo, hi)
    result: FloatArray = np.einsum("mk,mk->m", r, r) + _PENALTY_WEIGHT**2 * np.einsum(
        "mk,mk->m", c, c
    )
    return result


def _secondary_steps(
    st: _State,
    n: FloatArray,
    slope: FloatArray,
    curv: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
) -> FloatArray:
    """Batched :func:`_secondary_step_one`."""
    w2 = _PENALTY_WEIGHT**2
    along = np.einsum("mki,mi->mk", st.dl, n)
    side = np.sign(st.c)
    for _ in range(_LOOK_AHEAD_SOLVES):
        act, e = _penalty_rows(side, st.lengths, lo, hi)
        g = slope + w2 * np.einsum("mk,mk->m", along, e)
        h = curv + w2 * np.einsum("mk,mk,mk->m", act, along, along)
        t: FloatArray = -g / h
        new_side = _side_of(st.lengths + along * t[:, None], lo, hi)
        if np.array_equal(new_side, side):
            break
        side = new_side
    return t


def _manifold_bends(
    st: _State, n: FloatArray, grad: FloatArray, jjt: FloatArray, rest: FloatArray
) -> FloatArray:
    """Batched :func:`_manifold_bend` (for every row; the caller keeps the near ones)."""
    full = grad + _PENALTY_WEIGHT**2 * np.einsum("mki,mk->mi", st.dl, st.c)
    lam = -np.linalg.solve(jjt, np.einsum("mik,mk->mi", st.jp, full)[:, :, None])[:, :, 0]
    eps = _CURVATURE_STEP
    plus = _tip(st.q + eps * n, rest)[0]
    minus = _tip(st.q - eps * n, rest)[0]
    result: FloatArray = np.einsum("mk,mk->m", lam, plus + minus - 2.0 * st.tip) / (eps * eps)
    return result


def _bend_boxes(
    q: FloatArray, dq0: FloatArray, n: FloatArray, t: FloatArray, kmax: FloatArray
) -> FloatArray:
    """Batched :func:`_bend_box_one`."""
    lo = np.full(t.shape, -np.inf)
    hi = np.full(t.shape, np.inf)
    active = np.zeros((t.shape[0], 2), dtype=bool)
    for _ in range(2):
        grown = np.zeros(t.shape, dtype=bool)
        for seg in range(2):
            a, b = 2 * seg, 2 * seg + 1
            base_x, base_y = q[:, a] + dq0[:, a], q[:, b] + dq0[:, b]
            px, py = base_x + t * n[:, a], base_y + t * n[:, b]
            size = np.hypot(px, py)
            hit = ~active[:, seg] & (size > kmax[seg])
            inv = np.where(hit, 1.0 / np.where(hit, size, 1.0), 0.0)
            ux, uy = px * inv, py * inv
            rate = ux * n[:, a] + uy * n[:, b]
            hit &= rate != 0.0
            bound = (kmax[seg] - ux * base_x - uy * base_y) / np.where(hit, rate, 1.0)
            hi = np.where(hit & (rate > 0.0), np.minimum(hi, bound), hi)
            lo = np.where(hit & (rate < 0.0), np.maximum(lo, bound), lo)
            active[:, seg] |= hit
            grown |= hit
        if not np.any(grown):
            break
        empty = lo > hi  # then both bounds are finite
        middle = 0.5 * (np.where(empty, lo, 0.0) + np.where(empty, hi, 0.0))
        boxed = np.where(empty, middle, np.clip(t, lo, hi))
        t = np.where(grown, boxed, t)
    return t


def _iterate(
    targets: FloatArray,
    q_start: FloatArray,
    q_ref: FloatArray,
    directions: FloatArray | None,
    geometry: RobotGeometry,
    tolerance_m: float,
    max_iterations: int,
) -> tuple[FloatArray, BoolArray, IntArray, BoolArray]:
    """Run the Levenberg-Marquardt iteration on a batch.

    Returns q, converged, iterations and whether the last iterate was within the limits.
    A target that is not reached returns the nearest point within the limits seen during
    the iteration (or the last iterate if none was within them).
    """
    ga = geometry.arrays
    lo = ga.min_lengths_m + _LIMIT_MARGIN_M
    hi = ga.max_lengths_m - _LIMIT_MARGIN_M
    kmax = ga.max_curvature_per_m
    want_axis = directions is not None
    q_out = _project_bend(q_start, kmax)
    m_total = q_out.shape[0]
    converged = np.zeros(m_total, dtype=bool)
    inside = np.zeros(m_total, dtype=bool)
    iterations = np.zeros(m_total, dtype=np.int64)
    active = np.arange(m_total)
    st = _state(q_out.copy(), targets, geometry, want_axis)
    # nearest feasible point seen per target, and the stall counters (see _iterate_one)
    best_q = q_out.copy()
    best_err2 = np.where(st.limits_ok, np.einsum("mk,mk->m", st.r, st.r), np.inf)
    jtj0 = np.einsum("mki,mkj->mij", st.jp, st.jp)
    per = {  # per-active-target state besides st
        "lam2": _INITIAL_DAMPING * np.max(np.einsum("mii->mi", jtj0), axis=1) + _DAMPING_MIN,
        "nu": np.full(m_total, 2.0),
        "force_far": np.zeros(m_total, dtype=bool),
        "near_steps": np.zeros(m_total, dtype=np.int64),
        "best_merit": st.merit.copy(),
        "stalled": np.zeros(m_total, dtype=np.int64),
    }

    def retire(mask: BoolArray, reached: bool) -> None:
        nonlocal active, st
        ids = active[mask]
        inside[ids] = st.limits_ok[mask]
        if reached:
            converged[ids] = True
            q_out[ids] = st.q[mask]
        else:
            found = np.isfinite(best_err2[ids])
            q_out[ids] = np.where(found[:, None], best_q[ids], st.q[mask])
        keep = ~mask
        active = active[keep]
        st = st.take(keep)
        for key in per:
            per[key] = per[key][keep]

    for _ in range(max_iterations + 1):
        n = _null_vectors(st.jp)
        err = np.sqrt(np.einsum("mk,mk->m", st.r, st.r))
        # Secondary objective, minimised along n: reference (or direction) + limit penalty.
        grad = _REFERENCE_WEIGHT * (st.q - q_ref[active])
        curv = np.full(active.size, _REFERENCE_WEIGHT)
        if directions is not None and st.axis is not None and st.jaxis is not None:
            grad = grad + np.einsum("mki,mk->mi", st.jaxis, st.axis - directions[active])
            jn = np.einsum("mki,mi->mk", st.jaxis, n)
            curv = curv + np.einsum("mk,mk->m", jn, jn)
        near = (err < _NEAR_M) & ~per["force_far"]
        jjt = np.einsum("mik,mjk->mij", st.jp, st.jp) + _NEAR_DAMPING * np.eye(3)
        bends = near & np.any(n != 0, axis=1)
        if np.any(bends):
            bend = _manifold_bends(st, n, grad, jjt, ga.rest_length_m)
            curv = np.where(bends, np.maximum(curv + bend, 0.2 * curv), curv)
        t = _secondary_steps(st, n, np.einsum("mi,mi->m", n, grad), curv, lo, hi)
        # the secondary objective gets a budget of steps, then only the tip is polished
        t = np.where(per["near_steps"] < _SECONDARY_BUDGET, t, 0.0)
        # near: Gauss-Newton on the tip position alone (minimum-norm, row space of J_p),
        # plus the secondary step along the null vector, boxed by the bend limits
        y = np.linalg.solve(jjt, st.r[:, :, None])[:, :, 0]
        gauss_newton = -np.einsum("mki,mk->mi", st.jp, y)
        t = np.where(near, _bend_boxes(st.q, gauss_newton, n, t, kmax), t)
        done = (err < tolerance_m) & st.limits_ok & (np.abs(t) < _NULL_TOLERANCE)
        if np.any(done):
            keep = ~done
            n, t, near, gauss_newton = n[keep], t[keep], near[keep], gauss_newton[keep]
            retire(done, True)
        if active.size == 0 or _ == max_iterations:
            break
        t = np.clip(t, -_MAX_NULL_STEP, _MAX_NULL_STEP)
        dq_near = gauss_newton + t[:, None] * n
        # far: Levenberg-Marquardt on tip error + stiff limit penalty rows
        dq_far = _far_steps(st, per["lam2"], lo, hi)
        dq = np.where(near[:, None], dq_near, dq_far)
        size = np.linalg.norm(dq, axis=1)
        dq *= np.minimum(1.0, _MAX_STEP / np.maximum(size, 1e-300))[:, None]
        pred = st.merit - _model_merits(st, dq, lo, hi)
        q_trial = _project_bend(st.q + dq, kmax)
        trial = _state(q_trial, targets[active], geometry, want_axis)
        trial_err2 = np.einsum("mk,mk->m", trial.r, trial.r)
        accept = np.where(near, trial_err2 < _NEAR_M**2, trial.merit < st.merit)
        rho = (st.merit - trial.merit) / np.maximum(pred, 1e-300)
        st.update(accept, trial)
        lam2, nu = per["lam2"], per["nu"]
        far_ok = ~near & accept & (pred > 0)
        shrink = np.maximum(1.0 / 3.0, 1.0 - (2.0 * np.clip(rho, 0.0, 1.0) - 1.0) ** 3)
        lam2 = np.where(far_ok, lam2 * shrink, lam2)
        far_bad = ~near & ~accept
        per["lam2"] = np.clip(np.where(far_bad, lam2 * nu, lam2), _DAMPING_MIN, 1e6)
        per["nu"] = np.where(far_bad, nu * 2.0, np.where(far_ok, 2.0, nu))
        per["force_far"] = np.where(near, ~accept, per["force_far"] & ~far_ok)
        per["near_steps"] += near
        iterations[active] += 1
        err2 = np.einsum("mk,mk->m", st.r, st.r)
        nearer = st.limits_ok & (err2 < best_err2[active])
        best_q[active[nearer]] = st.q[nearer]
        best_err2[active[nearer]] = err2[nearer]
        progress = (
            (st.merit < per["best_merit"] * (1.0 - _STALL_GAIN))
            | (st.limits_ok & (err2 < tolerance_m * tolerance_m))
            | (near & (np.abs(t) >= _NULL_TOLERANCE))
        )
        per["best_merit"] = np.where(
            progress, np.minimum(per["best_merit"], st.merit), per["best_merit"]
        )
        per["stalled"] = np.where(progress, 0, per["stalled"] + 1)
        stop = per["stalled"] >= _STALL_ITERATIONS
        if np.any(stop):
            retire(stop, False)
            if active.size == 0:
                break
    if active.size:
        retire(np.ones(active.size, dtype=bool), False)
    return q_out, converged, iterations, inside


# ---------------------------------------------------------------------------
# The same iteration for one target on Python floats (see _ik_scalar.py for why).
# ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _OneState:
    """Model values at the current iterate of a single target."""

    q: Vec4
    ev: Evaluation
    r: Vec3
    c: tuple[float, ...]
    limits_ok: bool
    merit: float


def _one_state(model: ScalarModel, q: Vec4, target: Vec3, want_axis: bool) -> _OneState:
    ev = model.evaluate(q, want_axis)
    tip = ev.tip
    r = (tip[0] - target[0], tip[1] - target[1], tip[2] - target[2])
    merit = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    limits_ok = True
    c = _NO_PENALTY
    lengths = ev.lengths
    for k in range(6):
        value = lengths[k]
        if not model.inner_min[k] <= value <= model.inner_max[k]:
            c = tuple(
                v - lo if v < lo else (v - hi if v > hi else 0.0)
                for v, lo, hi in zip(lengths, model.inner_min, model.inner_max, strict=True)
            )
            merit += _PENALTY_WEIGHT**2 * sum(ck * ck for ck in c)
            limits_ok = all(
                lo <= v <= hi
                for v, lo, hi in zip(lengths, model.min_lengths, model.max_lengths, strict=True)
            )
            break
    return _OneState(q, ev, r, c, limits_ok, merit)


_NO_PENALTY: tuple[float, ...] = (0.0,) * 6


def _null_vector_one(jp: tuple[Vec3, Vec3, Vec3, Vec3]) -> Vec4:
    """Unit null vector of one 3 x 4 Jacobian given by columns (0 where the rank is below 3)."""
    c0, c1, c2, c3 = jp
    n = (det3(c1, c2, c3), -det3(c0, c2, c3), det3(c0, c1, c3), -det3(c0, c1, c2))
    norm = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2] + n[3] * n[3])
    scale = max(map(abs, (*c0, *c1, *c2, *c3))) ** 3
    if not norm > 1e-9 * scale:
        return (0.0, 0.0, 0.0, 0.0)
    return (n[0] / norm, n[1] / norm, n[2] / norm, n[3] / norm)


def _iterate_one(
    model: ScalarModel,
    target: Vec3,
    q_start: Vec4,
    q_ref: Vec4,
    direction: Vec3 | None,
    tolerance_m: float,
    max_iterations: int,
) -> tuple[Vec4, bool, int, bool]:
    """:func:`_iterate` for one target; return q, converged, iterations, ended inside."""
    w2 = _PENALTY_WEIGHT**2
    want_axis = direction is not None
    st = _one_state(model, model.project_bend(q_start), target, want_axis)
    lam2 = _INITIAL_DAMPING * max(dot3(col, col) for col in st.ev.jp) + _DAMPING_MIN
    nu = 2.0
    force_far = False
    near_steps = 0
    iterations = 0
    # the nearest feasible point seen (returned when the target is not reached), and
    # the stall counter that ends an attempt which no longer gets any nearer
    best_q, best_err2 = (st.q, dot3(st.r, st.r)) if st.limits_ok else (None, math.inf)
    best_merit = st.merit
    stalled = 0
    for it in range(max_iterations + 1):
        q, r, c, ev = st.q, st.r, st.c, st.ev
        jp, dl = ev.jp, ev.dl
        n = _null_vector_one(jp)
        err = math.sqrt(dot3(r, r))
        # secondary objective along n: reference (or direction) + limit penalty
        grad = [_REFERENCE_WEIGHT * (q[i] - q_ref[i]) for i in range(4)]
        curv = _REFERENCE_WEIGHT
        if direction is not None and ev.jaxis is not None:
            ja = ev.jaxis
            diff = (ev.axis[0] - direction[0], ev.axis[1] - direction[1], ev.axis[2] - direction[2])
            for i in range(4):
                grad[i] += dot3(ja[i], diff)
            jn = [sum(ja[i][k] * n[i] for i in range(4)) for k in range(3)]
            curv += jn[0] * jn[0] + jn[1] * jn[1] + jn[2] * jn[2]
        near = err < _NEAR_M and not force_far
        if near:
            rows = [(jp[0][a], jp[1][a], jp[2][a], jp[3][a]) for a in range(3)]
            jjt = [[dot4(rows[a], rows[b]) for b in range(3)] for a in range(3)]
            for a in range(3):
                jjt[a][a] += _NEAR_DAMPING
            y = solve_spd(jjt, list(r))
            if n[0] or n[1] or n[2] or n[3]:
                full = grad[:]
                if c is not _NO_PENALTY:
                    for k in range(6):
                        if c[k] != 0.0:
                            for i in range(4):
                                full[i] += w2 * c[k] * dl[k][i]
                bend = _manifold_bend(model, q, ev.tip, n, jjt, rows, full)
                curv = max(curv + bend, 0.2 * curv)
        t = _secondary_step_one(st, model, n, dot4(n, grad), curv)
        if near_steps >= _SECONDARY_BUDGET:
            t = 0.0
        if near:
            gauss_newton = [-dot3(jp[i], y) for i in range(4)]
            t = _bend_box_one(model, q, gauss_newton, n, t)
        if err < tolerance_m and st.limits_ok and abs(t) < _NULL_TOLERANCE:
            return q, True, iterations, True
        if it == max_iterations:
            break
        if near:
            t = min(max(t, -_MAX_NULL_STEP), _MAX_NULL_STEP)
            dq = [gauss_newton[i] + t * n[i] for i in range(4)]
        else:
            dq = _far_step_one(st, model, lam2)
        size = math.sqrt(dot4(dq, dq))
        scale = min(1.0, _MAX_STEP / max(size, 1e-300))
        step = (dq[0] * scale, dq[1] * scale, dq[2] * scale, dq[3] * scale)
        q_trial = model.project_bend(
            (q[0] + step[0], q[1] + step[1], q[2] + step[2], q[3] + step[3])
        )
        trial = _one_state(model, q_trial, target, want_axis)
        if near:
            accept = dot3(trial.r, trial.r) < _NEAR_M**2
            force_far = not accept
            near_steps += 1
        else:
            pred = st.merit - _model_merit_one(st, model, step)
            accept = trial.merit < st.merit
            if accept and pred > 0:
                rho = (st.merit - trial.merit) / max(pred, 1e-300)
                lam2 *= max(1.0 / 3.0, 1.0 - (2.0 * min(max(rho, 0.0), 1.0) - 1.0) ** 3)
                nu = 2.0
                force_far = False
            elif not accept:
                lam2 *= nu
                nu *= 2.0
        lam2 = min(max(lam2, _DAMPING_MIN), 1e6)
        if accept:
            st = trial
        iterations += 1
        err2 = dot3(st.r, st.r)
        if st.limits_ok and err2 < best_err2:
            best_q, best_err2 = st.q, err2
        # no stall while the position is reached or the redundancy is still moving
        if (
            st.merit < best_merit * (1.0 - _STALL_GAIN)
            or (st.limits_ok and err2 < tolerance_m * tolerance_m)
            or (near and abs(t) >= _NULL_TOLERANCE)
        ):
            best_merit = min(best_merit, st.merit)
            stalled = 0
        else:
            stalled += 1
            if stalled >= _STALL_ITERATIONS:
                break
    return (st.q if best_q is None else best_q), False, iterations, st.limits_ok


def _manifold_bend(
    model: ScalarModel,
    q: Vec4,
    st_tip: Vec3,
    n: Vec4,
    jjt: list[list[float]],
    rows: list[Vec4],
    grad: list[float],
) -> float:
    """Curvature the solution curve adds to the secondary objective along ``n``.

    Moving along the null vector also bends away from the curve of exact solutions, which
    adds ``lambda . d2tip/dt2`` to ``n^T H n`` with the multipliers ``lambda = -(J J^T)^-1
    J grad`` (the Hessian of the Lagrangian); without it the secondary iteration converges
    only linearly. The second derivative of the tip along ``n`` is a central difference.
    """
    lam = solve_spd([row[:] for row in jjt], [-dot4(row, grad) for row in rows])
    eps = _CURVATURE_STEP
    plus = model.tip_position(
        (q[0] + eps * n[0], q[1] + eps * n[1], q[2] + eps * n[2], q[3] + eps * n[3])
    )
    minus = model.tip_position(
        (q[0] - eps * n[0], q[1] - eps * n[1], q[2] - eps * n[2], q[3] - eps * n[3])
    )
    centre = st_tip
    return sum(lam[a] * (plus[a] + minus[a] - 2.0 * centre[a]) for a in range(3)) / (eps * eps)


def _secondary_step_one(
    st: _OneState, model: ScalarModel, n: Vec4, slope: float, curv: float
) -> float:
    """Newton step along the null vector on the secondary objective + one-sided penalty.

    ``slope``/``curv`` are those of the objective without the limit penalty. The penalty
    rows that count are those violated at the *end* of the step (a few passes of a 1-D
    semi-smooth Newton): otherwise a step toward the reference jumps over a limit, the next
    one jumps back, and the iteration alternates until its budget is spent.
    """
    w2 = _PENALTY_WEIGHT**2
    lengths, dl, c = st.ev.lengths, st.ev.dl, st.c
    lo, hi = model.inner_min, model.inner_max
    side = tuple((-1 if ck < 0.0 else (1 if ck > 0.0 else 0)) for ck in c)
    along = [dot4(dl[k], n) for k in range(6)]
    t = 0.0
    for _ in range(_LOOK_AHEAD_SOLVES):
        g, h = slope, curv
        for k in range(6):
            if side[k]:
                e = lengths[k] - (lo[k] if side[k] < 0 else hi[k])
                g += w2 * along[k] * e
                h += w2 * along[k] * along[k]
        t = -g / h
        new_side = []
        for k in range(6):
            predicted = lengths[k] + along[k] * t
            new_side.append(-1 if predicted < lo[k] else (1 if predicted > hi[k] else 0))
        if tuple(new_side) == side:
            break
        side = tuple(new_side)
    return t


def _bend_box_one(model: ScalarModel, q: Vec4, dq0: list[float], n: Vec4, t: float) -> float:
    """Clamp the null-vector coefficient so the near step respects the bend limits.

    The near step is ``dq0 + t n``. A segment that this step would bend past its limit gets
    the linearised constraint ``u . (k + dk) <= kappa_max`` (``u`` the unit direction of
    the predicted curvature vector), an interval for ``t``; the redundancy then serves the
    limit instead of the secondary objective. Two passes, as clamping for one segment can
    push the other one out. Without this, steps along a bend limit are cut back by the
    projection each time and the iteration only creeps along it.
    """
    kmax = (model.kmax1, model.kmax2)
    lo, hi = -math.inf, math.inf
    active = [False, False]
    for _ in range(2):
        grown = False
        for seg in range(2):
            if active[seg]:
                continue
            a, b = 2 * seg, 2 * seg + 1
            base_x, base_y = q[a] + dq0[a], q[b] + dq0[b]
            px, py = base_x + t * n[a], base_y + t * n[b]
            size = math.hypot(px, py)
            if size <= kmax[seg]:
                continue
            ux, uy = px / size, py / size
            rate = ux * n[a] + uy * n[b]
            if rate == 0.0:
                continue
            bound = (kmax[seg] - ux * base_x - uy * base_y) / rate
            if rate > 0.0:
                hi = min(hi, bound)
            else:
                lo = max(lo, bound)
            active[seg] = True
            grown = True
        if not grown:
            break
        t = 0.5 * (lo + hi) if lo > hi else min(max(t, lo), hi)
    return t


def _far_step_one(st: _OneState, model: ScalarModel, lam2: float) -> list[float]:
    """Levenberg-Marquardt step on tip error + one-sided limit penalty rows.

    The penalty rows that count are those the *step* leaves violated (semi-smooth Newton
    on the piecewise-quadratic model, a few solves): without that look-ahead a step
    ignores the limits it is about to cross and the iteration chatters along them.
    """
    w2 = _PENALTY_WEIGHT**2
    jp, dl, lengths, r = st.ev.jp, st.ev.dl, st.ev.lengths, st.r
    lo, hi = model.inner_min, model.inner_max
    base = [[dot3(jp[i], jp[j]) for j in range(i + 1)] for i in range(4)]  # lower triangle
    for i in range(4):
        base[i][i] += lam2
    base_b = [dot3(jp[i], r) for i in range(4)]
    side = tuple((-1 if ck < 0.0 else (1 if ck > 0.0 else 0)) for ck in st.c)
    for _ in range(_LOOK_AHEAD_SOLVES):
        damped = [row[:] for row in base]
        rhs = [-v for v in base_b]
        for k in range(6):
            if side[k]:
                row = dl[k]
                e = w2 * (lengths[k] - (lo[k] if side[k] < 0 else hi[k]))
                for i in range(4):
                    rhs[i] -= e * row[i]
                    wi = w2 * row[i]
                    target_row = damped[i]
                    for j in range(i + 1):
                        target_row[j] += wi * row[j]
        dq = solve_spd(damped, rhs)
        # look ahead along the step actually taken (after the trust-region cut)
        scale = min(1.0, _MAX_STEP / max(math.sqrt(dot4(dq, dq)), 1e-300))
        new_side = []
        for k in range(6):
            predicted = lengths[k] + scale * dot4(dl[k], dq)
            new_side.append(-1 if predicted < lo[k] else (1 if predicted > hi[k] else 0))
        if tuple(new_side) == side:
            break
        side = tuple(new_side)
    return dq


def _model_merit_one(st: _OneState, model: ScalarModel, step: Vec4) -> float:
    """Merit predicted by the linearised model after ``step`` (one-sided penalty rows)."""
    jp, dl, lengths, r = st.ev.jp, st.ev.dl, st.ev.lengths, st.r
    total = 0.0
    for a in range(3):
        v = r[a] + jp[0][a] * step[0] + jp[1][a] * step[1] + jp[2][a] * step[2] + jp[3][a] * step[3]
        total += v * v
    penalty = 0.0
    for k in range(6):
        value = lengths[k] + dot4(dl[k], step)
        lo, hi = model.inner_min[k], model.inner_max[k]
        ck = value - lo if value < lo else (value - hi if value > hi else 0.0)
        penalty += ck * ck
    return total + _PENALTY_WEIGHT**2 * penalty


def _shrink_to_feasible_one(model: ScalarModel, q: Vec4) -> Vec4:
    """:func:`_shrink_to_feasible` for one configuration."""
    if model.feasible(q):
        return q
    lo, hi = 0.0, 1.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if model.feasible((q[0] * mid, q[1] * mid, q[2] * mid, q[3] * mid)):
            lo = mid
        else:
            hi = mid
    return (q[0] * lo, q[1] * lo, q[2] * lo, q[3] * lo)


def _solve_one(
    target_a: FloatArray,
    q_ref_a: FloatArray,
    direction_a: FloatArray | None,
    geometry: RobotGeometry,
    tolerance_m: float,
    max_iterations: int,
    restarts: bool,
) -> IkBatchResult:
    """:func:`solve_ik_batch` for one target (inputs validated, shapes (1, 3) / (1, 4))."""
    model = scalar_model(geometry, _LIMIT_MARGIN_M)
    target: Vec3 = tuple(target_a[0].tolist())
    q_ref: Vec4 = tuple(q_ref_a[0].tolist())
    direction: Vec3 | None = None
    if direction_a is not None:
        direction = tuple(direction_a[0].tolist())
    q, converged, iterations, _ = _iterate_one(
        model, target, q_ref, q_ref, direction, tolerance_m, max_iterations
    )
    if not converged:
        q = _shrink_to_feasible_one(model, q)  # compare nearest points within the limits
    if restarts and not converged:
        starts = _restart_starts(target_a, q_ref_a, geometry)[0]
        best = _distance(model.tip(q)[0], target)
        fruitless = 0  # restarts that ended at about the same nearest point (since progress)
        for start in starts.tolist():
            q_try, ok, it, ended_inside = _iterate_one(
                model,
                target,
                tuple(start),
                q_ref,
                direction,
                tolerance_m,
                min(max_iterations, _SEED_ITERATIONS),
            )
            iterations += it
            # an attempt that ended outside the limits (it met the position, not the
            # limits) says nothing about the nearest point: it does not count as fruitless
            if not ok:
                q_try = _shrink_to_feasible_one(model, q_try)
            dist = _distance(model.tip(q_try)[0], target)
            if dist < (1.0 - _NEARER) * best:
                fruitless = 0
            elif ended_inside and dist <= _AGREES * best:
                fruitless += 1  # about the same nearest point as before
            if ok or dist < best:
                q, best = q_try, dist
            if ok:
                converged = True
                break
            if fruitless >= _FRUITLESS_RESTARTS:
                break  # the same nearest point again and again: out of reach
    tip, axis = model.tip(q)
    lengths = np.array([model.lengths(q)])
    dir_err = None
    if direction is not None:
        cos_angle = min(max(dot3(axis, direction), -1.0), 1.0)
        dir_err = np.array([math.acos(cos_angle)])
    arcs = np.array(
        [
            [
                [model.s1, math.hypot(q[0], q[1]), math.atan2(q[1], q[0])],
                [model.s2, math.hypot(q[2], q[3]), math.atan2(q[3], q[2])],
            ]
        ]
    )
    return IkBatchResult(
        arcs=arcs,
        lengths_m=lengths,
        positions_m=lengths_to_positions(lengths, geometry),
        tip_position_m=np.array([tip]),
        tip_error_m=np.array([_distance(tip, target)]),
        direction_error_rad=dir_err,
        converged=np.array([converged and model.feasible(q)]),
        iterations=np.array([iterations], dtype=np.int64),
    )


def _distance(a: Vec3, b: Vec3) -> float:
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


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
    # pull infeasible seeds radially toward the straight shape until they fit the stroke,
    # and a little further: strictly inside, an attempt starts from a feasible point
    fits = _feasible(q, geometry)
    q = np.where(fits[:, None], q, _shrink_to_feasible(q, geometry) * (1.0 - 1e-6))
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


def _restart_starts(targets: FloatArray, q_ref: FloatArray, geometry: RobotGeometry) -> FloatArray:
    """Start configurations (B, _SEEDS_TRIED, 4) of the restarts of ``B`` targets.

    The straight shape first (unless the first attempt started there: from straight the
    iteration reaches nearly every reachable target), then the stored seeds whose tips lie
    nearest the target.
    """
    seeds, seed_tips = _seed_library(geometry)
    dist = np.linalg.norm(targets[:, None, :] - seed_tips[None, :, :], axis=2)
    order = np.argsort(dist, axis=1)[:, :_SEEDS_TRIED]
    nearest = seeds[order]  # (B, S, 4)
    with_straight = np.concatenate([np.zeros_like(nearest[:, :1]), nearest[:, :-1]], axis=1)
    from_straight = np.all(q_ref == 0.0, axis=1)
    result: FloatArray = np.where(from_straight[:, None, None], nearest, with_straight)
    return result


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
        Retry targets that fail from the start from the straight shape and stored seeds,
        eight restarts at most (see the module docstring).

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
    if batch == 1:
        return _solve_one(
            targets, q_ref, directions, geometry, tolerance_m, max_iterations, restarts
        )
    q, converged, iterations, _ = _iterate(
        targets, q_ref, q_ref, directions, geometry, tolerance_m, max_iterations
    )
    # compare (and return) nearest points within the limits
    if not np.all(converged):
        bad = np.nonzero(~converged)[0]
        q[bad] = _shrink_to_feasible(q[bad], geometry)
    if restarts and not np.all(converged):
        failed = np.nonzero(~converged)[0]
        starts = _restart_starts(targets[failed], q_ref[failed], geometry)
        best = np.linalg.norm(_tip(q[failed], ga.rest_length_m)[0] - targets[failed], axis=1)
        fruitless = np.zeros(failed.size, dtype=np.int64)
        for attempt in range(starts.shape[1]):
            if failed.size == 0:
                break
            q_try, ok, it, ended_inside = _iterate(
                targets[failed],
                starts[:, attempt],
                q_ref[failed],
                None if directions is None else directions[failed],
                geometry,
                tolerance_m,
                min(max_iterations, _SEED_ITERATIONS),
            )
            iterations[failed] += it
            if not np.all(ok):
                q_try[~ok] = _shrink_to_feasible(q_try[~ok], geometry)
            reached = np.linalg.norm(_tip(q_try, ga.rest_length_m)[0] - targets[failed], axis=1)
            fruitless = np.where(
                reached < (1.0 - _NEARER) * best,
                0,
                np.where(ended_inside & (reached <= _AGREES * best), fruitless + 1, fruitless),
            )
            better = ok | (reached < best)
            q[failed[better]] = q_try[better]
            best = np.where(better, reached, best)
            converged[failed[ok]] = True
            go_on = ~ok & (fruitless < _FRUITLESS_RESTARTS)
            starts, failed, best, fruitless = (
                starts[go_on],
                failed[go_on],
                best[go_on],
                fruitless[go_on],
            )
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
