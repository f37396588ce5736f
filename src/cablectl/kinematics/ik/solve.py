"""The public entry points: :func:`solve_ik` and :func:`solve_ik_batch`."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from cablectl.errors import UnreachableError, UsageError
from cablectl.kinematics.geometry import RobotGeometry
from cablectl.kinematics.ik.batch import (
    _iterate,
    _nearest_search,
)
from cablectl.kinematics.ik.constants import (
    _AGREES,
    _FRUITLESS_RESTARTS,
    _NEARER,
    _SEED_ITERATIONS,
    BoolArray,
    FloatArray,
    IntArray,
)
from cablectl.kinematics.ik.limits import (
    _shrink_to_feasible,
    _straighten,
)
from cablectl.kinematics.ik.model import (
    _tip,
    _u_from_q,
)
from cablectl.kinematics.ik.results import (
    IkBatchResult,
    IkResult,
)
from cablectl.kinematics.ik.seeds import (
    _restart_starts,
)
from cablectl.kinematics.robot import lengths_to_positions, routed_model_of, within_limits
from cablectl.robot import kinematics as rk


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
    q = rk.arcs_to_curvatures(np.broadcast_to(a, (batch, 2, 3)))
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
    if restarts and not np.all(converged):
        failed = np.nonzero(~converged)[0]
        q[failed], reached, spent = _nearest_search(
            targets[failed],
            q[failed],
            q_ref[failed],
            None if directions is None else directions[failed],
            geometry,
            tolerance_m,
        )
        converged[failed[reached]] = True
        iterations[failed] += spent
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
    q = _straighten(q)
    u = _u_from_q(q, ga.rest_length_m)
    lengths = rk.cable_lengths_u(u, routed_model_of(geometry))
    tip, axis = _tip(q, ga.rest_length_m)
    arcs = rk.u_to_arcs(u)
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
        converged=converged & within_limits(arcs, geometry),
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
