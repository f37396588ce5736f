"""Coordinated, speed- and acceleration-limited multi-axis motion profiles.

A :class:`MotionProfile` takes every axis from a start position (and start
velocity, for re-targeting mid-move) to a goal, all axes starting at the same
instant and arriving at the same instant ``start_time_s + duration``, then
holding. Each axis follows three phases: ramp at constant acceleration from its
start velocity to a cruise velocity ``vc``, cruise, ramp to rest at the goal.

* The duration is that of the slowest axis (largest time-optimal duration at
  ``max_speed_mm_s`` / ``max_accel_mm_s2``): it runs a trapezoid (or a triangle)
  at the limits.
* Every other axis runs the same duration. Its acceleration is first scaled by
  ``|distance| / |distance of the slowest axis|``; from rest this makes every
  phase boundary coincide and the axes move along a straight line in actuator
  space (the classic proportional scaling). When the start velocities make that
  impossible (re-targeting), the axis uses the full acceleration and only its
  cruise velocity is solved for the common duration.

For a fixed acceleration ``a`` and duration ``T`` the distance travelled is
``D(vc) = vc·T − (vc−v0)|vc−v0|/(2a) − vc|vc|/(2a)``; its derivative is the
cruise time (≥ 0), so ``D`` is monotone and ``vc`` is found in closed form on
the right quadratic piece.

Times are board time in seconds; positions in mm, velocities mm/s.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

from pydantic import BaseModel, ConfigDict, Field

from cablectl.errors import UsageError

__all__ = ["MotionProfile", "ProfileLimits", "min_move_time_s"]

# Relative slack when testing a solved cruise velocity against the feasible range.
_EPS = 1e-9


class ProfileLimits(BaseModel):
    """Speed and acceleration limits of the planned motion (per axis, actuator space)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_speed_mm_s: float = Field(
        default=5.4,
        gt=0.0,
        description=(
            "Largest planned speed of any axis, mm/s. Keep it a little below the actuators'"
            " 5.7 mm/s at full duty so the PID has headroom."
        ),
    )
    max_accel_mm_s2: float = Field(
        default=50.0,
        gt=0.0,
        description=(
            "Largest planned acceleration, mm/s². The actuators reach full speed in about"
            " 3 time constants (≈ 0.15 s), so 50 mm/s² costs about 0.1 s per move."
        ),
    )


def _rest_to_rest_time(distance: float, vmax: float, amax: float) -> float:
    """Time-optimal duration of a move of |distance| from rest to rest."""
    d = abs(distance)
    if d * amax <= vmax * vmax:
        return 2.0 * math.sqrt(d / amax)
    return d / vmax + vmax / amax


def min_move_time_s(distance: float, v0: float, vmax: float, amax: float) -> float:
    """Time-optimal duration of one axis moving ``distance`` from velocity ``v0`` to rest."""
    if distance < 0.0:
        distance, v0 = -distance, -v0
    if v0 < 0.0:
        # Stop first (moving away from the goal), then a rest-to-rest move back.
        t_stop = -v0 / amax
        return t_stop + _rest_to_rest_time(distance + v0 * v0 / (2.0 * amax), vmax, amax)
    stop_distance = v0 * v0 / (2.0 * amax)
    if stop_distance > distance:
        # Too fast to stop in time: overshoot, stop, come back.
        return v0 / amax + _rest_to_rest_time(stop_distance - distance, vmax, amax)
    peak = math.sqrt(amax * distance + 0.5 * v0 * v0)
    if peak <= vmax:
        return (2.0 * peak - v0) / amax
    # Ramp to (or down to) the speed limit, cruise, ramp to rest.
    ramp_distance = (abs(v0 * v0 - vmax * vmax) + vmax * vmax) / (2.0 * amax)
    return abs(vmax - v0) / amax + vmax / amax + (distance - ramp_distance) / vmax


def _distance(vc: float, v0: float, a: float, t: float) -> float:
    dv = vc - v0
    return vc * t - (dv * abs(dv) + vc * abs(vc)) / (2.0 * a)


def _solve_cruise(distance: float, v0: float, a: float, t: float, vmax: float) -> float | None:
    """Cruise velocity making a 3-phase move of ``distance`` in exactly ``t``; None: infeasible."""
    h = a * t
    if abs(v0) > h * (1.0 + _EPS) + 1e-12:
        return None
    lo = max((v0 - h) / 2.0, -vmax)
    hi = min((v0 + h) / 2.0, vmax)
    if lo > hi:
        return None
    d_lo = _distance(lo, v0, a, t)
    d_hi = _distance(hi, v0, a, t)
    slack = _EPS * (abs(distance) + abs(d_hi) + abs(d_lo)) + 1e-12
    if distance <= d_lo:
        return lo if distance >= d_lo - slack else None
    if distance >= d_hi:
        return hi if distance <= d_hi + slack else None
    # Pieces of constant sign(vc − v0), sign(vc), split at 0 and v0.
    edges = sorted({lo, hi, *(x for x in (0.0, v0) if lo < x < hi)})
    for left, right in itertools.pairwise(edges):
        if _distance(right, v0, a, t) < distance:
            continue
        mid = 0.5 * (left + right)
        s1 = 1.0 if mid > v0 else -1.0
        s2 = 1.0 if mid > 0.0 else -1.0
        qa = -(s1 + s2) / (2.0 * a)
        qb = t + s1 * v0 / a
        qc = -s1 * v0 * v0 / (2.0 * a) - distance
        if qa == 0.0:
            root = -qc / qb if qb != 0.0 else mid
        else:
            disc = max(qb * qb - 4.0 * qa * qc, 0.0)
            sq = math.sqrt(disc)
            # Numerically stable pair of roots.
            q = -0.5 * (qb + math.copysign(sq, qb))
            candidates = [q / qa]
            if q != 0.0:
                candidates.append(qc / q)
            root = min(candidates, key=lambda r: 0.0 if left <= r <= right else abs(r - mid))
        return min(max(root, left), right)
    return hi


class MotionProfile:
    """A coordinated move of every axis from a start state to a goal (see the module doc).

    Build one with :meth:`plan` or :meth:`hold`; sample it with :meth:`sample`.
    Before ``start_time_s`` it returns the start positions; after the end it
    holds the goal exactly, with zero velocity.
    """

    __slots__ = (
        "_axes",
        "_duration",
        "_end_time",
        "_goal",
        "_start",
        "_start_time",
        "_start_velocity",
    )

    def __init__(
        self,
        start_time_s: float,
        start_mm: tuple[float, ...],
        start_velocity_mm_s: tuple[float, ...],
        goal_mm: tuple[float, ...],
        duration_s: float,
        axes: tuple[tuple[float, float, float, float, float], ...],
    ) -> None:
        # axes[i] = (a1, t1, vc, t_decel_start, a3): accel of phase 1, its end, cruise velocity,
        # start of phase 3, accel of phase 3.
        self._start_time = start_time_s
        self._start = start_mm
        self._start_velocity = start_velocity_mm_s
        self._goal = goal_mm
        self._duration = duration_s
        self._end_time = start_time_s + duration_s
        self._axes = axes

    @classmethod
    def hold(cls, positions_mm: Sequence[float], now: float) -> MotionProfile:
        """A profile that stays at ``positions_mm`` (already done at ``now``)."""
        p = tuple(float(x) for x in positions_mm)
        zero = (0.0,) * len(p)
        return cls(now, p, zero, p, 0.0, tuple((0.0, 0.0, 0.0, 0.0, 0.0) for _ in p))

    @classmethod
    def plan(
        cls,
        start_mm: Sequence[float],
        goal_mm: Sequence[float],
        now: float,
        limits: ProfileLimits | None = None,
        start_velocity_mm_s: Sequence[float] | None = None,
        min_duration_s: float = 0.0,
    ) -> MotionProfile:
        """Plan a coordinated move starting at ``now``; ``duration`` ≥ ``min_duration_s``."""
        lim = limits if limits is not None else ProfileLimits()
        vmax, amax = lim.max_speed_mm_s, lim.max_accel_mm_s2
        p0 = tuple(float(x) for x in start_mm)
        goal = tuple(float(x) for x in goal_mm)
        n = len(p0)
        v0 = (0.0,) * n if start_velocity_mm_s is None else tuple(map(float, start_velocity_mm_s))
        if len(goal) != n or len(v0) != n:
            raise UsageError(
                f"start, goal and velocity need the same axis count ({n}, {len(goal)}, {len(v0)})"
            )
        if not all(math.isfinite(x) for x in (*p0, *goal, *v0, now, min_duration_s)):
            raise UsageError("profile inputs must be finite numbers")
        dist = [g - p for g, p in zip(goal, p0, strict=True)]
        times = [min_move_time_s(d, v, vmax, amax) for d, v in zip(dist, v0, strict=True)]
        duration = max([min_duration_s, *times])
        slowest = max(range(n), key=times.__getitem__) if n else 0
        ref = abs(dist[slowest]) if n else 0.0
        axes = []
        for d, v in zip(dist, v0, strict=True):
            if d == 0.0 and v == 0.0:
                axes.append((0.0, 0.0, 0.0, 0.0, 0.0))
                continue
            vc: float | None = None
            a = amax
            if ref > 0.0 and d != 0.0:
                a_scaled = amax * min(abs(d) / ref, 1.0)
                # (A vanishing distance would underflow the scaled acceleration.)
                if a_scaled > 1e-9 * amax:
                    vc = _solve_cruise(d, v, a_scaled, duration, vmax)
                if vc is not None:
                    a = a_scaled
                    if vc * v < 0.0:
                        # The gentler ramp would reverse the axis; prefer the full ramp
                        # when that keeps its direction.
                        vc_full = _solve_cruise(d, v, amax, duration, vmax)
                        if vc_full is not None and vc_full * v >= 0.0:
                            vc, a = vc_full, amax
            if vc is None:
                vc = _solve_cruise(d, v, amax, duration, vmax)
            if vc is None:  # pragma: no cover - duration >= every axis's minimum time
                raise UsageError("internal error: no feasible profile for an axis")
            t1 = abs(vc - v) / a
            t3 = abs(vc) / a
            t_dec = max(duration - t3, t1)
            a1 = math.copysign(a, vc - v) if vc != v else 0.0
            a3 = -math.copysign(a, vc) if vc != 0.0 else 0.0
            axes.append((a1, t1, vc, t_dec, a3))
        return cls(now, p0, v0, goal, duration, tuple(axes))

    @property
    def start_time_s(self) -> float:
        """Board time at which the move starts, s."""
        return self._start_time

    @property
    def duration(self) -> float:
        """Duration of the move, s (0 for a hold)."""
        return self._duration

    @property
    def end_time_s(self) -> float:
        """Board time at which every axis arrives, s."""
        return self._end_time

    @property
    def start_mm(self) -> tuple[float, ...]:
        """Start positions, mm."""
        return self._start

    @property
    def goal_mm(self) -> tuple[float, ...]:
        """Goal positions, mm."""
        return self._goal

    def done(self, now: float) -> bool:
        """Whether the profile has reached its goal at board time ``now``."""
        return now >= self._end_time

    def sample(self, now: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Return (positions mm, velocities mm/s) at board time ``now``."""
        if now >= self._end_time:
            return self._goal, (0.0,) * len(self._goal)
        t = now - self._start_time
        if t <= 0.0:
            return self._start, self._start_velocity
        duration = self._duration
        pos = []
        vel = []
        for p0, v0, goal, (a1, t1, vc, t_dec, a3) in zip(
            self._start, self._start_velocity, self._goal, self._axes, strict=True
        ):
            if t >= t_dec:
                # Final ramp referenced to the goal: exact arrival.
                r = duration - t
                pos.append(goal + 0.5 * a3 * r * r)
                vel.append(-a3 * r)
            elif t <= t1:
                pos.append(p0 + (v0 + 0.5 * a1 * t) * t)
                vel.append(v0 + a1 * t)
            else:
                pos.append(p0 + (v0 + 0.5 * a1 * t1) * t1 + vc * (t - t1))
                vel.append(vc)
        return tuple(pos), tuple(vel)
