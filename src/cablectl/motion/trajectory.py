"""``follow_trajectory``: params, conversion to actuator positions, interpolation, checks.

Params (JSON-RPC, protocol.md): ``{"points": [{"t_s": T, and one of "lengths_mm": [C] |
"arcs": [[kappa_per_m, phi_rad], …] (N pairs) | "tip_m": [3]}, …],
"interpolation": "linear" | "cubic"}`` (cubic by default). Strict: numbers only (no
strings or booleans), finite, times strictly increasing from 0.

Interpolation space: when every point is an ``arcs`` or ``tip_m`` point the curve runs
through the points' curvature vectors ``(kx, ky) = κ (cos φ, sin φ)`` per segment, so
every intermediate shape is an inextensible constant-curvature shape; otherwise (any
``lengths_mm`` point) through the actuator positions. ``cubic`` is a natural cubic
spline in time through the points (zero second derivative at both ends), ``linear`` is
piecewise linear. Tip points are solved by the IK (the daemon's, which solves within the
actuators' travel; by default :func:`cablectl.kinematics.ik.solve_ik` on a two-segment
geometry), each starting from the previous point's shape so the redundancy is resolved
continuously. The robot is a description (N segments, C cables) or today's geometry.

The result, :class:`Trajectory`, is a dense table (every ``grid_s``) of actuator
positions and velocities: cheap to sample in the real-time loop (it is a
:class:`cablectl.control.loop.Reference`). :func:`build_trajectory` refuses the whole
trajectory with :class:`TrajectoryError` naming the first bad point: beyond
:data:`MAX_DURATION_S`, out of stroke,
over a bend limit, unreachable, or faster than ``max_speed_mm_s`` anywhere on the grid,
including between points.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from cablectl.control.axes import AxisGeometry, AxisMap, StrokeLimitError
from cablectl.errors import InvalidLengthsError, UnreachableError, UsageError
from cablectl.kinematics import DEFAULT_ARC_LENGTH_TOLERANCE_M, RobotGeometry
from cablectl.kinematics.ik import solve_ik
from cablectl.motion.paths import (
    curvature_vectors,
    manifold_deviation_mm,
    positions_for_curvatures,
)
from cablectl.robot import checks
from cablectl.robot import kinematics as rk
from cablectl.robot.legacy import Robot, as_description

FloatArray = npt.NDArray[np.float64]
#: Solves a tip target (3,) from a start shape (N, 3) or None: the shape (N, 3); raises
#: :class:`UnreachableError`.
TipSolver = Callable[[npt.ArrayLike, FloatArray | None], FloatArray]

__all__ = [
    "MAX_DURATION_S",
    "FollowTrajectoryParams",
    "Trajectory",
    "TrajectoryError",
    "TrajectoryPoint",
    "build_trajectory",
    "natural_cubic",
]

#: The longest trajectory accepted, s (protocol.md §2.3): its table, every 10 ms, is 9.6 kB per
#: second (17 MB at the limit) held by both daemon processes.
MAX_DURATION_S = 1800.0

StrictFinite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
_STRICT = ConfigDict(extra="forbid", frozen=True, strict=True)


class TrajectoryError(UsageError):
    """A trajectory was refused; ``point_index`` is the first bad point (0-based)."""

    def __init__(self, point_index: int, reason: str) -> None:
        super().__init__(f"trajectory point {point_index}: {reason}")
        self.point_index = point_index
        self.reason = reason


class TrajectoryPoint(BaseModel):
    """One point: its time and exactly one of cable lengths, arcs or a tip position."""

    model_config = _STRICT
    t_s: StrictFinite = Field(ge=0.0, description="Time from the trajectory's start, s.")
    lengths_mm: list[StrictFinite] | None = Field(
        default=None, min_length=1, max_length=64, description="One length per cable, mm."
    )
    arcs: list[Annotated[list[StrictFinite], Field(min_length=2, max_length=2)]] | None = Field(
        default=None,
        min_length=1,
        max_length=5,
        description="[[kappa_per_m, phi_rad], …]: one pair per segment, segment 1 first.",
    )
    tip_m: list[StrictFinite] | None = Field(
        default=None, min_length=3, max_length=3, description="Tip position in the base frame, m."
    )

    @model_validator(mode="after")
    def _one_kind(self) -> TrajectoryPoint:
        given = [k for k in ("lengths_mm", "arcs", "tip_m") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of lengths_mm, arcs, tip_m (got {given or 'none'})")
        if self.arcs is not None and any(kp[0] < 0.0 for kp in self.arcs):
            raise ValueError("kappa_per_m must be >= 0 (phi gives the direction)")
        return self

    @property
    def kind(self) -> Literal["lengths_mm", "arcs", "tip_m"]:
        """Which of the three forms this point uses."""
        if self.lengths_mm is not None:
            return "lengths_mm"
        return "arcs" if self.arcs is not None else "tip_m"


class FollowTrajectoryParams(BaseModel):
    """``follow_trajectory`` params (see the module doc)."""

    model_config = _STRICT
    points: list[TrajectoryPoint] = Field(min_length=2, description="At least two points.")
    interpolation: Literal["linear", "cubic"] = Field(
        default="cubic", description="'cubic' (natural spline in time) or 'linear'."
    )

    @model_validator(mode="after")
    def _times(self) -> FollowTrajectoryParams:
        if self.points[0].t_s != 0.0:
            raise ValueError("the first point must be at t_s = 0")
        for k in range(1, len(self.points)):
            if not self.points[k].t_s > self.points[k - 1].t_s:
                raise ValueError(f"point {k}: t_s must increase (strictly)")
        return self


def natural_cubic(t: FloatArray, y: FloatArray, tq: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Natural cubic spline through (t, y (n, m)) evaluated at ``tq``: (values, derivatives)."""
    n = t.size
    h = np.diff(t)
    m2 = np.zeros_like(y)  # second derivatives at the knots; natural: 0 at both ends
    if n > 2:
        diag = 2.0 * (h[:-1] + h[1:])
        rhs = 6.0 * (np.diff(y[1:], axis=0) / h[1:, None] - np.diff(y[:-1], axis=0) / h[:-1, None])
        # Thomas algorithm on the symmetric tridiagonal system.
        c = h[1:-1].copy()
        d = diag.copy()
        r = rhs.copy()
        for i in range(1, n - 2):
            w = c[i - 1] / d[i - 1]
            d[i] -= w * c[i - 1]
            r[i] -= w * r[i - 1]
        sol = np.zeros_like(r)
        sol[-1] = r[-1] / d[-1]
        for i in range(n - 4, -1, -1):
            sol[i] = (r[i] - c[i] * sol[i + 1]) / d[i]
        m2[1:-1] = sol
    k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, n - 2)
    hk = h[k][:, None]
    a = (t[k + 1][:, None] - tq[:, None]) / hk
    b = (tq[:, None] - t[k][:, None]) / hk
    y0, y1, s0, s1 = y[k], y[k + 1], m2[k], m2[k + 1]
    val = a * y0 + b * y1 + ((a**3 - a) * s0 + (b**3 - b) * s1) * hk * hk / 6.0
    der = (y1 - y0) / hk + ((1.0 - 3.0 * a * a) * s0 + (3.0 * b * b - 1.0) * s1) * hk / 6.0
    return val, der


def _linear(t: FloatArray, y: FloatArray, tq: FloatArray) -> tuple[FloatArray, FloatArray]:
    k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, t.size - 2)
    h = (t[k + 1] - t[k])[:, None]
    b = (tq - t[k])[:, None] / h
    slope = (y[k + 1] - y[k]) / h
    return y[k] + b * (y[k + 1] - y[k]), slope


@dataclass(frozen=True, slots=True)
class Trajectory:
    """A validated trajectory as a dense table (a :class:`cablectl.control.loop.Reference`)."""

    point_times_s: tuple[float, ...]
    grid_s: float
    positions_mm: FloatArray
    """(M, C) actuator positions every ``grid_s`` from 0 to the duration."""
    velocities_mm_s: FloatArray
    space: Literal["actuator", "arc"]
    interpolation: Literal["linear", "cubic"]
    point_positions_mm: FloatArray
    """(points, C) actuator positions of the given points."""

    @property
    def duration_s(self) -> float:
        """Time of the last point, s."""
        return self.point_times_s[-1]

    @property
    def point_count(self) -> int:
        """Number of points."""
        return len(self.point_times_s)

    def point_index(self, t_s: float) -> int:
        """The last point whose time is ≤ ``t_s``."""
        return max(bisect.bisect_right(self.point_times_s, t_s) - 1, 0)

    def sample(self, t_s: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(positions mm, velocities mm/s) at ``t_s``, linear in the table (clamped)."""
        m = self.positions_mm.shape[0]
        x = t_s / self.grid_s
        if not x > 0.0:
            return tuple(self.positions_mm[0].tolist()), tuple(self.velocities_mm_s[0].tolist())
        k = int(x)
        if k >= m - 1:
            return tuple(self.positions_mm[-1].tolist()), (0.0,) * self.positions_mm.shape[1]
        f = x - k
        p = self.positions_mm[k] + f * (self.positions_mm[k + 1] - self.positions_mm[k])
        v = self.velocities_mm_s[k] + f * (self.velocities_mm_s[k + 1] - self.velocities_mm_s[k])
        return tuple(p.tolist()), tuple(v.tolist())

    def max_speed_mm_s(self) -> FloatArray:
        """Largest |velocity| per axis on the table, mm/s."""
        result: FloatArray = np.abs(self.velocities_mm_s).max(axis=0)
        return result

    def manifold_deviation_mm(self, geometry: Robot, axis_map: AxisMap | None = None) -> float:
        """Largest backbone-length error of any table sample (0 on the manifold), mm."""
        return float(manifold_deviation_mm(self.positions_mm, geometry, axis_map).max())


def _legacy_solver(geometry: RobotGeometry) -> TipSolver:
    def solve(tip: npt.ArrayLike, start: FloatArray | None) -> FloatArray:
        result = solve_ik(np.asarray(tip), geometry, initial_arcs=start, tolerance_m=1e-6)
        return np.asarray(result.arcs, dtype=np.float64)

    return solve


def _point_positions(
    params: FollowTrajectoryParams,
    robot: Robot,
    axis_map: AxisMap,
    initial_arcs: npt.ArrayLike | None,
    arc_length_tolerance_m: float,
    solve_tip: TipSolver | None,
) -> tuple[FloatArray, FloatArray | None]:
    """Positions (P, C) mm of the points, and their curvature vectors (P, 2N) if all have one."""
    d = as_description(robot)
    n, c = d.segment_count, d.cable_count
    if solve_tip is None and isinstance(robot, RobotGeometry):
        solve_tip = _legacy_solver(robot)
    positions = []
    qs: list[FloatArray] = []
    prev_arcs = None if initial_arcs is None else np.asarray(initial_arcs, dtype=np.float64)
    for k, pt in enumerate(params.points):
        try:
            if pt.lengths_mm is not None:
                if len(pt.lengths_mm) != c:
                    raise TrajectoryError(k, f"the robot has {c} cables, the point gives "
                                             f"{len(pt.lengths_mm)} lengths")  # fmt: skip
                positions.append(axis_map.lengths_to_positions(pt.lengths_mm))
                try:
                    checks.check_lengths(
                        np.asarray(pt.lengths_mm) * 1e-3, d, arc_length_tolerance_m
                    )
                except InvalidLengthsError as exc:
                    raise TrajectoryError(k, str(exc)) from None
                continue
            if pt.arcs is not None:
                if len(pt.arcs) != n:
                    raise TrajectoryError(
                        k, f"the robot has {n} segments, the point gives {len(pt.arcs)} arcs"
                    )
                arcs = checks.arcs_from_kappa_phi(pt.arcs, d)
                try:
                    checks.check_bends(arcs, d)
                except InvalidLengthsError as exc:
                    raise TrajectoryError(k, str(exc)) from None
            else:
                assert pt.tip_m is not None
                if solve_tip is None:
                    raise TrajectoryError(k, "tip points need an IK for this robot (solve_tip)")
                try:
                    arcs = solve_tip(np.asarray(pt.tip_m), prev_arcs)
                except UnreachableError as exc:
                    raise TrajectoryError(k, f"unreachable: {exc}") from None
            prev_arcs = arcs
            q = curvature_vectors(arcs)
            qs.append(q)
            positions.append(tuple(positions_for_curvatures(q[None, :], d, axis_map)[0]))
        except StrokeLimitError as exc:
            raise TrajectoryError(k, f"out of stroke: {exc}") from None
    q_all = np.array(qs) if len(qs) == len(params.points) else None
    return np.array(positions, dtype=np.float64), q_all


def build_trajectory(
    params: FollowTrajectoryParams,
    *,
    geometry: Robot | None = None,
    axis_map: AxisMap | None = None,
    max_speed_mm_s: float = 5.4,
    grid_s: float = 0.01,
    initial_arcs: npt.ArrayLike | None = None,
    arc_length_tolerance_m: float = DEFAULT_ARC_LENGTH_TOLERANCE_M,
    solve_tip: TipSolver | None = None,
) -> Trajectory:
    """Convert, interpolate and validate (see the module doc); raise :class:`TrajectoryError`.

    ``max_speed_mm_s``: the fastest any axis may be asked to move (keep it below the
    actuators' top speed so the PID has headroom); ``initial_arcs``: the present shape,
    where the IK of the first tip point starts. A ``lengths_mm`` point must be a shape
    :func:`cablectl.kinematics.check_lengths` accepts (the backbone within
    ``arc_length_tolerance_m`` of its rest length, the bend limits), as for
    ``set_cable_lengths``. Between such points the curve stays on those shapes: a segment's
    backbone length is (for constant curvature exactly) the mean of its cables' lengths, and
    the spline's weights sum to one. ``geometry`` is the robot (a description or today's
    geometry); ``solve_tip`` the IK of tip points (default: the two-segment IK).
    """
    geom: Robot = geometry or RobotGeometry()
    desc = as_description(geom)
    amap = axis_map or AxisMap()
    times = np.array([p.t_s for p in params.points])
    if times[-1] > MAX_DURATION_S:
        beyond = int(np.argmax(times > MAX_DURATION_S))
        raise TrajectoryError(
            beyond,
            f"the trajectory lasts {times[-1]:g} s, longer than the limit of"
            f" {MAX_DURATION_S:g} s: split it",
        )
    point_pos, q = _point_positions(
        params, geom, amap, initial_arcs, arc_length_tolerance_m, solve_tip
    )
    n_grid = math.ceil(times[-1] / grid_s - 1e-9) + 1
    tq = np.minimum(np.arange(n_grid) * grid_s, times[-1])
    interp = natural_cubic if params.interpolation == "cubic" else _linear

    def bad_point(sample: int) -> int:
        return max(int(np.searchsorted(times, tq[sample], side="right")) - 1, 0)

    if q is not None:
        qv, qd = interp(times, q, tq)
        # Positions through the kinematics at every sample; velocities by the chain rule
        # (central differences of the mapped positions in q along the curve's tangent).
        try:
            pos = positions_for_curvatures(qv, geom, amap)
        except StrokeLimitError as exc:
            ok = _first_out_of_stroke(qv, geom, amap)
            raise TrajectoryError(bad_point(ok), f"between points: out of stroke: {exc}") from None
        eps = 1e-4
        ahead = positions_for_curvatures(qv + eps * qd, geom, AxisMap(axes=_unbounded(amap)))
        behind = positions_for_curvatures(qv - eps * qd, geom, AxisMap(axes=_unbounded(amap)))
        vel = (ahead - behind) / (2.0 * eps)
        limits = rk.bend_limits_rad(desc)
        shapes = rk.u_to_arcs(rk.curvatures_to_u(qv, desc))
        within = rk.segments_within_bend_limits(shapes, desc)  # (M, N)
        if not within.all():
            sample, seg = (int(v[0]) for v in np.nonzero(~within))
            raise TrajectoryError(
                bad_point(sample),
                f"between points: segment {seg + 1} exceeds its bend limit"
                f" {math.degrees(limits[seg]):.1f}° at t = {tq[sample]:.3f} s",
            )
        space: Literal["actuator", "arc"] = "arc"
    else:
        pos, vel = interp(times, point_pos, tq)
        for s_idx in range(pos.shape[0]):
            try:
                amap.check_positions(pos[s_idx].tolist())
            except StrokeLimitError as exc:
                raise TrajectoryError(
                    bad_point(s_idx),
                    f"between points: out of stroke at t = {tq[s_idx]:.3f} s: {exc}",
                ) from None
        space = "actuator"
    speed = np.abs(vel)
    fast = np.nonzero(speed.max(axis=1) > max_speed_mm_s)[0]
    if fast.size:
        s_idx = int(fast[0])
        axis = int(np.argmax(speed[s_idx]))
        raise TrajectoryError(
            bad_point(s_idx),
            f"faster than the actuators: axis {axis} needs {speed[s_idx, axis]:.2f} mm/s at"
            f" t = {tq[s_idx]:.3f} s (at most {max_speed_mm_s:g} mm/s)",
        )
    vel[-1] = 0.0 if params.interpolation == "linear" else vel[-1]
    return Trajectory(
        point_times_s=tuple(float(t) for t in times),
        grid_s=grid_s,
        positions_mm=pos,
        velocities_mm_s=vel,
        space=space,
        interpolation=params.interpolation,
        point_positions_mm=point_pos,
    )


def _unbounded(amap: AxisMap) -> tuple[AxisGeometry, ...]:
    """The same geometries with the stroke opened up (for finite differences at the ends)."""
    return tuple(
        g.model_copy(update={"stroke_min_mm": -1e9, "stroke_max_mm": 1e9}) for g in amap.axes
    )


def _first_out_of_stroke(qv: FloatArray, geom: Robot, amap: AxisMap) -> int:
    for i in range(qv.shape[0]):
        try:
            positions_for_curvatures(qv[i : i + 1], geom, amap)
        except StrokeLimitError:
            return i
    return 0


def trajectory_from_rows(
    times_s: Sequence[float],
    kind: Literal["lengths_mm", "arcs", "tip_m"],
    rows: Sequence[Sequence[float]],
) -> dict[str, object]:
    """``follow_trajectory`` params (a dict) from table rows (CSV columns after ``t_s``)."""
    points: list[dict[str, object]] = []
    for t, row in zip(times_s, rows, strict=True):
        vals = [float(v) for v in row]
        if kind == "arcs":
            pairs = [vals[i : i + 2] for i in range(0, len(vals), 2)]
            points.append({"t_s": float(t), "arcs": pairs})
        else:
            points.append({"t_s": float(t), kind: vals})
    return {"points": points}
