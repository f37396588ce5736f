"""Time-optimal coordinated motion along a path in actuator space (pure, sans-I/O).

A move is a geometric path ``P(u)``, ``u ∈ [0, 1]``, through six actuator positions
(mm), sampled at ``N ≥ 2`` evenly spaced values of ``u`` and linear in between
(:class:`SampledPath`; a point-to-point move is the straight path ``N = 2``). Only
the *time scaling* ``u(t)`` is decided here, so intermediate shapes stay on the path.

Time-optimal scaling with the lead axis at full duty
----------------------------------------------------
Each actuator is, to first order, a speed source behind a lag: at duty ``d`` its
speed tends to ``V·d/1000`` with time constant ``τ``. ``V`` (its real top speed,
per direction, which changes with load) is measured online by
:class:`TopSpeedEstimator` whenever the axis runs at full duty, and ``τ`` (which
here includes the command latency) from the first half second of a move from rest.

* The **lead** is the axis that limits progress: the largest ``|dP_i/du| / V_i``.
  The progress rate it allows is ``W = min_i V_i / |dP_i/du|``. The commanded rate
  ``w_c`` is ``W`` (times a slow-down factor ``r ≤ 1``, below), so the lead's
  feed-forward is exactly full duty and every other axis gets the proportional
  share ``dP_i/du · w_c / V_i``. All six see the same duty *shape* through the
  same kind of lag, so they stay proportional while they accelerate and brake.
* The **progress** ``u`` is measured, not assumed: every sample an α–β observer
  corrects it toward the lead's measured position projected onto the path.
  Followers are commanded at ``P_i(u)``: they are slaved to the lead's actual
  progress, whatever speed the lead really has.
* **Braking** is bang-bang on the lag model: progress velocity ``w`` obeys
  ``τ ẇ = w_c − w``. Reversing at full duty (``w_c = −W_r``) from ``w`` stops
  after ``t_r = τ ln(1 + w/W_r)`` having covered ``τ (w − W_r ln(1 + w/W_r))``;
  the reversal starts when the remaining progress reaches that distance (checked
  one sample ahead), then every axis holds its goal with its PID.
* **Slow-down**: if any axis trails its slaved setpoint by more than
  ``slowdown_error_mm``, ``r`` falls linearly to 0 at ``stall_error_mm`` (an
  actuator that cannot keep up holds the others back; the lead then also runs
  below full duty).

The time of a rest-to-rest move of ``D`` mm on the lag model is
``D/V + 2 τ ln 2`` (``τ ln 2`` lost while accelerating, ``τ ln 2`` gained back by
the reversal minus its own ``τ ln 2``); see :func:`bang_bang_time_s` for short moves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from cablectl.errors import UsageError

__all__ = [
    "MovePhase",
    "MovePlan",
    "PathMove",
    "SampledPath",
    "TopSpeedEstimator",
    "bang_bang_time_s",
    "stop_distance",
]

MovePhase = Literal["run", "brake", "done"]
_MIN_SLOPE = 1e-12
_NOISE_MM = 0.05  # a position difference smaller than this is sensor noise
_SWITCH_MM = 0.06
_BEHIND_FILTER_S = 0.2
_RATE_REFRESH = 10
_TIE = 0.03  # axes this close (relative) to the bottleneck's need are tied for the lead
_MIN_FADE_PIECES = 32  # grid of a start offset's fade on a coarse path


def stop_distance(w: float, w_reverse: float, tau_s: float) -> float:
    """Distance covered by a first-order-lag speed ``w`` reversed at full ``w_reverse``."""
    if w <= 0.0:
        return 0.0
    return tau_s * (w - w_reverse * math.log1p(w / w_reverse))


def bang_bang_time_s(distance_mm: float, speed_mm_s: float, tau_s: float) -> float:
    """Shortest rest-to-rest time of a first-order-lag actuator over ``distance_mm``.

    Full duty for ``t1``, full reverse until at rest: the floor for any controller
    on that plant (short moves never reach full speed). Solved by bisection on ``t1``.
    """
    d = abs(distance_mm)
    if d == 0.0:
        return 0.0
    v = speed_mm_s

    def covered(t1: float) -> tuple[float, float]:
        e = math.exp(-t1 / tau_s)
        w0 = v * (1.0 - e)
        run = v * (t1 - tau_s * (1.0 - e))
        return run + stop_distance(w0, v, tau_s), t1 + tau_s * math.log1p(w0 / v)

    lo, hi = 0.0, d / v + 10.0 * tau_s
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if covered(mid)[0] < d:
            lo = mid
        else:
            hi = mid
    return covered(hi)[1]


class SampledPath:
    """A path through actuator space: ``N`` positions (mm) at ``u = k/(N−1)``, linear between.

    Repeated consecutive samples are dropped (``u`` is only a parameter of the geometry).
    """

    __slots__ = ("_n", "_points", "_slopes")

    def __init__(self, points_mm: Sequence[Sequence[float]] | npt.ArrayLike) -> None:
        arr = np.asarray(points_mm, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] < 1:
            raise UsageError(f"a path needs shape (N >= 2, axes), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise UsageError("path positions must be finite")
        # Pieces of zero length carry no geometry (and no rate limit): drop repeats.
        keep = np.concatenate([[True], np.abs(np.diff(arr, axis=0)).max(axis=1) > 1e-9])
        arr = arr[keep] if keep.sum() >= 2 else arr[[0, -1]]
        self._n: int = int(arr.shape[0]) - 1
        self._points = [tuple(float(x) for x in row) for row in arr]
        self._slopes = [
            tuple(float(x) for x in row) for row in (np.diff(arr, axis=0) * float(self._n))
        ]

    @classmethod
    def straight(cls, start_mm: Sequence[float], goal_mm: Sequence[float]) -> SampledPath:
        """The straight line from ``start_mm`` to ``goal_mm``."""
        return cls([list(start_mm), list(goal_mm)])

    @classmethod
    def from_start(
        cls, start_mm: Sequence[float], points_mm: Sequence[Sequence[float]] | npt.ArrayLike
    ) -> SampledPath:
        """The path ``points_mm`` moved to begin at ``start_mm``, the offset faded out early on.

        ``P'(u) = P(u) + w(u) (start − P(0))`` with ``w`` falling linearly from 1 at ``u = 0``
        to 0 at ``u_f`` (on the path's grid, refined if it is coarse). Where the axes are is
        not quite where the path begins (sensor noise, a shape measured off the
        constant-curvature manifold, a re-plan after a gap); a piece from ``start`` to
        ``P(0)`` in front of the path would fold it back on itself whenever that piece and the
        next drive an axis in opposite directions: the lead's position then maps to two
        places on the path, and progress measured from it chatters at the fold for ever.
        ``u_f`` is the least at which the fade adds at most half the fastest axis's slope to
        any axis, so an axis the fade turns round is never the lead (and where the offset
        is small, the path is back on ``P`` within a few per cent of the move).
        """
        arr = np.asarray(points_mm, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] < 2:
            raise UsageError(f"a path needs shape (N >= 2, axes), got {arr.shape}")
        offset = np.asarray(start_mm, dtype=np.float64) - arr[0]
        pieces = arr.shape[0] - 1
        if pieces < _MIN_FADE_PIECES:  # refine the grid (the old samples stay on it)
            r = -(-_MIN_FADE_PIECES // pieces)
            u_old = np.linspace(0.0, 1.0, pieces + 1)
            u_new = np.linspace(0.0, 1.0, pieces * r + 1)
            arr = np.stack([np.interp(u_new, u_old, arr[:, i]) for i in range(arr.shape[1])], 1)
            pieces *= r
        fastest = float(np.abs(np.diff(arr, axis=0)).max()) * pieces
        reach = float(np.abs(offset).max())
        u_f = 1.0 if fastest <= 0.0 else min(1.0, 2.0 * reach / fastest)
        k_f = max(1, math.ceil(u_f * pieces - 1e-9))
        w = np.clip(1.0 - np.arange(pieces + 1) / k_f, 0.0, 1.0)[:, None]
        return cls(arr + w * offset)

    @property
    def axes(self) -> int:
        """Number of axes."""
        return len(self._points[0])

    @property
    def segments(self) -> int:
        """Number of linear pieces (N − 1)."""
        return int(self._n)

    @property
    def start_mm(self) -> tuple[float, ...]:
        """``P(0)``."""
        return self._points[0]

    @property
    def goal_mm(self) -> tuple[float, ...]:
        """``P(1)``."""
        return self._points[-1]

    def points(self) -> npt.NDArray[np.float64]:
        """The samples, shape (N, axes)."""
        return np.array(self._points)

    def segment_of(self, u: float) -> int:
        """Index of the piece containing ``u`` (clamped)."""
        k = int(u * self._n)
        return 0 if k < 0 else (self._n - 1 if k >= self._n else k)

    def at(self, u: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """``(P(u), dP/du)`` with ``u`` clamped to [0, 1]."""
        u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
        k = self.segment_of(u)
        base = self._points[k]
        slope = self._slopes[k]
        du = u - k / self._n
        return tuple(b + s * du for b, s in zip(base, slope, strict=True)), slope

    def slope(self, k: int) -> tuple[float, ...]:
        """``dP/du`` on piece ``k``."""
        return self._slopes[k]

    def length_mm(self) -> tuple[float, ...]:
        """Total travel of each axis along the path, mm."""
        n = self._n
        return tuple(sum(abs(s[i]) for s in self._slopes) / n for i in range(self.axes))


class TopSpeedEstimator:
    """Online estimate of one axis's speed at full duty, per direction, mm/s.

    While the commanded duty stays at ±full for longer than ``settle_s`` (the lag
    has died out), a least-squares slope of position over time with exponential
    forgetting (``memory_s``) is the top speed in that direction; it is adopted
    once ``min_window_s`` of such samples exist, if within ``bounds`` × nominal
    (a stalled axis is not a slow one).
    Outside, the last estimate stays.
    """

    __slots__ = (
        "_dir",
        "_hi",
        "_lo",
        "_memory",
        "_min_window",
        "_n",
        "_settle",
        "_since",
        "_st",
        "_stt",
        "_stx",
        "_sw",
        "_sx",
        "_t0",
        "speed_mm_s",
    )

    def __init__(
        self,
        nominal_mm_s: float,
        *,
        settle_s: float = 0.15,
        memory_s: float = 1.0,
        min_window_s: float = 0.5,
        bounds: tuple[float, float] = (0.5, 1.15),
    ) -> None:
        self.speed_mm_s = [float(nominal_mm_s), float(nominal_mm_s)]
        self._lo = bounds[0] * nominal_mm_s
        self._hi = bounds[1] * nominal_mm_s
        """[toward higher positions, toward lower positions], mm/s (both > 0)."""
        self._settle = settle_s
        self._memory = memory_s
        self._min_window = min_window_s
        self._dir = 0
        self._since = math.nan
        self._reset_sums(0.0)

    def _reset_sums(self, t0: float) -> None:
        self._t0 = t0
        self._sw = self._st = self._sx = self._stt = self._stx = 0.0
        self._n = 0

    def speed(self, direction: float) -> float:
        """The estimate for motion in the sign of ``direction``."""
        return self.speed_mm_s[0] if direction >= 0.0 else self.speed_mm_s[1]

    def feed_forward(self, velocity_mm_s: float, nominal_mm_s: float) -> float:
        """The speed (mm/s) to feed forward for ``velocity_mm_s`` on this actuator.

        Scaled by ``nominal / estimated top speed``, so that a PID whose feed-forward
        inverts a ``nominal_mm_s`` actuator commands the duty this one needs.
        """
        if velocity_mm_s == 0.0:
            return 0.0
        return velocity_mm_s * nominal_mm_s / self.speed(velocity_mm_s)

    def observe(self, now: float, position_mm: float, duty: float, dt: float) -> None:
        """One sample: the position measured at ``now`` under the duty commanded before it."""
        direction = 1 if duty >= 1000.0 else (-1 if duty <= -1000.0 else 0)
        if direction == 0 or direction != self._dir or not math.isfinite(position_mm):
            self._dir = direction
            self._since = now
            self._n = -1
            return
        if now - self._since < self._settle:
            return
        if self._n < 0:
            self._reset_sums(now)
        keep = math.exp(-dt / self._memory) if dt > 0.0 else 1.0
        t = now - self._t0
        x = position_mm
        self._sw = self._sw * keep + 1.0
        self._st = self._st * keep + t
        self._sx = self._sx * keep + x
        self._stt = self._stt * keep + t * t
        self._stx = self._stx * keep + t * x
        self._n += 1
        if t < self._min_window:
            return
        var = self._stt * self._sw - self._st * self._st
        if var <= 0.0:
            return
        slope = (self._stx * self._sw - self._st * self._sx) / var
        v = slope * direction
        # A blocked or jammed axis is not a slow one: implausible figures teach nothing.
        if self._lo <= v <= self._hi:
            self.speed_mm_s[0 if direction > 0 else 1] = v


@dataclass(frozen=True, slots=True)
class MovePlan:
    """What a move expects at its start (board time, s): the daemon reports it."""

    start_time_s: float
    duration: float
    """Predicted duration on the lag model at the estimated top speeds, s."""
    start_mm: tuple[float, ...]
    goal_mm: tuple[float, ...]
    lead_axis: int

    @property
    def end_time_s(self) -> float:
        """Predicted arrival (end of braking), board time s."""
        return self.start_time_s + self.duration


class PathMove:
    """The time scaling of one move along a :class:`SampledPath` (see the module doc).

    Call :meth:`step` once per sample; it returns the six setpoints and the
    feed-forward speeds (mm/s, already divided by each axis's estimated top speed
    and multiplied by ``nominal_mm_s``, so that a PID whose feed-forward inverts
    a ``nominal_mm_s`` actuator commands the intended duty).
    """

    __slots__ = (
        "_alpha",
        "_behind",
        "_beta",
        "_brake_end",
        "_goal_u",
        "_lead",
        "_margin",
        "_nominal",
        "_path",
        "_rate",
        "_rates",
        "_speeds",
        "_steps",
        "_tau",
        "phase",
        "start_time_s",
        "u",
        "w",
        "wc",
    )

    def __init__(
        self,
        path: SampledPath,
        now: float,
        speeds: Sequence[TopSpeedEstimator],
        tau_s: float,
        nominal_mm_s: float,
        *,
        start_rate: float = 0.0,
        observer_gain: float = 0.2,
        brake_margin_mm: float = 0.03,
    ) -> None:
        if len(speeds) != path.axes:
            raise UsageError("one speed estimator per path axis is needed")
        self._path = path
        self._speeds = speeds
        self._tau = tau_s
        self._nominal = nominal_mm_s
        self._margin = brake_margin_mm
        self._alpha = observer_gain
        self._beta = 0.25 * observer_gain * observer_gain
        self.start_time_s = now
        self.u = 0.0
        """Progress along the path, 0…1."""
        self.w = max(start_rate, 0.0)
        """Modelled progress rate, 1/s."""
        self.wc = 0.0
        """Commanded progress rate of the last step, 1/s."""
        self.phase: MovePhase = "run"
        self._brake_end = math.inf
        self._goal_u = 1.0
        self._rate = 1.0
        self._behind = [0.0] * path.axes
        self._rates: dict[tuple[int, float], tuple[float, int]] = {}
        self._steps = 0
        self._lead = self._lead_of(0)

    @property
    def path(self) -> SampledPath:
        """The geometric path."""
        return self._path

    @property
    def lead_axis(self) -> int:
        """The axis limiting progress on the current piece."""
        return self._lead

    @property
    def goal_mm(self) -> tuple[float, ...]:
        """Where the move ends (the path's end, or where a stop ends)."""
        return self._path.at(self._goal_u)[0]

    def _lead_of(self, k: int) -> int:
        slope = self._path.slope(k)
        best, lead = -1.0, 0
        for i, s in enumerate(slope):
            need = abs(s) / self._speeds[i].speed(s)
            if need > best:
                best, lead = need, i
        return lead

    def _choose_lead(self, k: int, measured: Sequence[float], dt: float) -> int:
        """The bottleneck axis; among (near-)ties the one furthest behind on the path.

        Axes within ``_TIE`` of the largest ``|dP_i/du| / V_i`` are equally limiting;
        the one that is behind would arrive last, so it leads (and the others, which
        then have headroom, are slaved to it). Switching needs a lag of more than
        ``_SWITCH_MM`` over the present lead (ten times the filtered sensor noise), low-pass
        filtered over ``_BEHIND_FILTER_S``.
        """
        slope = self._path.slope(k)
        needs = [abs(s) / self._speeds[i].speed(s) for i, s in enumerate(slope)]
        best = max(needs)
        if best <= 0.0:
            return self._lead
        p = self._path.at(self.u)[0]
        current = self._lead
        alpha = dt / (_BEHIND_FILTER_S + dt) if dt > 0.0 else 0.0
        lead, lag_lead = -1, -math.inf
        for i, s in enumerate(slope):
            m = measured[i]
            if needs[i] < (1.0 - _TIE) * best or m - m != 0.0:
                continue
            # How far behind its slaved position this axis is, mm along its motion (filtered).
            raw = (p[i] - m) if s > 0.0 else (m - p[i])
            behind = self._behind[i] = self._behind[i] + alpha * (raw - self._behind[i])
            if i == current:
                behind += _SWITCH_MM
            if behind > lag_lead:
                lead, lag_lead = i, behind
        if lead < 0:
            lead = max(range(len(needs)), key=needs.__getitem__)
        return lead

    def _cached_rate(self, k: int, sign: float) -> float:
        """:meth:`max_rate`, recomputed every ``_RATE_REFRESH`` steps (the speeds drift slowly)."""
        key = (k, sign)
        hit = self._rates.get(key)
        if hit is not None and self._steps - hit[1] < _RATE_REFRESH:
            return hit[0]
        w = self.max_rate(k, sign)
        self._rates[key] = (w, self._steps)
        return w

    def max_rate(self, k: int, sign: float = 1.0) -> float:
        """Largest progress rate (1/s) every axis allows on piece ``k`` at full duty."""
        slope = self._path.slope(k)
        w = math.inf
        for i, s in enumerate(slope):
            a = abs(s)
            if a > _MIN_SLOPE:
                v = self._speeds[i].speed(s * sign) / a
                if v < w:
                    w = v
        return w

    def plan(self) -> MovePlan:
        """The predicted duration on the lag model from the present state."""
        total = 0.0
        n = self._path.segments
        for k in range(n):
            w = self.max_rate(k)
            if math.isfinite(w):
                total += (1.0 / n) / w
        if total > 0.0:
            v_eff = 1.0 / total  # mean progress rate
            dur = bang_bang_time_s(1.0, v_eff, self._tau)
        else:
            dur = 0.0
        return MovePlan(
            start_time_s=self.start_time_s,
            duration=dur,
            start_mm=self._path.start_mm,
            goal_mm=self._path.goal_mm,
            lead_axis=self._lead,
        )

    def set_rate_limit(self, rate: float) -> None:
        """The slow-down factor ``r`` (0…1) applied to the commanded rate from now on."""
        self._rate = min(max(rate, 0.0), 1.0)

    def stop(self, now: float) -> None:
        """Brake now at full reverse; the move then ends where braking ends."""
        if self.phase == "done":
            self._goal_u = self.u
            return
        k = self._path.segment_of(self.u)
        w_rev = self.max_rate(k, -1.0)
        w = max(self.w, 0.0)
        if not math.isfinite(w_rev) or w <= 0.0:
            self.phase = "done"
            self._goal_u = self.u
            return
        self.phase = "brake"
        self._brake_end = now + self._tau * math.log1p(w / w_rev)
        self._goal_u = min(1.0, self.u + stop_distance(w, w_rev, self._tau))

    def project(self, measured: Sequence[float]) -> float:
        """Progress of the lead's measured position along the path, near ``u``.

        The lead alone defines progress (every other axis is slaved to it); if its
        reading is not finite, the least-squares projection of the others (weights
        ``1/V_i²``) stands in.
        """
        path = self._path
        u = self.u
        speeds = self._speeds
        lead = self._lead
        use_lead = measured[lead] - measured[lead] == 0.0
        for _ in range(3):
            p, slope = path.at(u)
            num = den = 0.0
            for i, s in enumerate(slope):
                m = measured[i]
                if m - m != 0.0 or (use_lead and i != lead):
                    continue
                v = speeds[i].speed(s)
                c = 1.0 / (v * v)
                num += c * s * (m - p[i])
                den += c * s * s
            if den <= 0.0:
                return u
            new = u + num / den
            new = 0.0 if new < 0.0 else (1.0 if new > 1.0 else new)
            k_old, k_new = path.segment_of(u), path.segment_of(new)
            u = new
            if k_old == k_new:
                break
        return u

    def step(
        self, now: float, dt: float, measured: Sequence[float]
    ) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Advance one sample: return (setpoints mm, feed-forward speeds mm/s)."""
        path = self._path
        tau = self._tau
        if self.phase == "done":
            goal = path.at(self._goal_u)[0]
            return goal, (0.0,) * len(goal)
        # Observer: predict with the model rate, correct toward the measured progress.
        self._steps += 1
        u_pred = self.u + self.w * dt
        self._lead = self._choose_lead(path.segment_of(self.u), measured, dt)
        u_meas = self.project(measured) if self.u < 1.0 else 1.0
        innov = u_meas - u_pred
        u = u_pred + self._alpha * innov
        if dt > 0.0:
            self.w += self._beta * innov / dt
        u = 0.0 if u < 0.0 else (self._goal_u if u > self._goal_u else u)
        self.u = u
        k = path.segment_of(u)
        if self.phase == "run":
            w_fwd = self._cached_rate(k, 1.0) * self._rate
            w_rev = self._cached_rate(path.segments - 1, -1.0)
            remaining = self._goal_u - u
            w = max(self.w, 0.0)
            # Brake now if waiting one more sample would carry past the goal.
            w_next = w_fwd + (w - w_fwd) * math.exp(-dt / tau) if dt > 0.0 else w
            ahead = 0.5 * (w + w_next) * dt
            lead_slope = abs(path.slope(k)[self._lead])
            if lead_slope > _MIN_SLOPE:
                ahead += self._margin / lead_slope
            if not math.isfinite(w_fwd) or remaining <= ahead + stop_distance(w_next, w_rev, tau):
                if math.isfinite(w_rev) and w > 0.0:
                    self.phase = "brake"
                    self._brake_end = now + tau * math.log1p(w / w_rev)
                else:
                    self.phase = "done"
            else:
                self.wc = w_fwd
        if self.phase == "brake":
            if now >= self._brake_end or self.w <= 0.0:
                self.phase = "done"
                self._goal_u = max(self.u, min(self._goal_u, 1.0))
            else:
                self.wc = -self._cached_rate(path.segments - 1, -1.0)
        if self.phase == "done":
            self.wc = 0.0
            self.w = 0.0
            goal = path.at(self._goal_u)[0]
            return goal, (0.0,) * len(goal)
        # Model of the progress rate behind the actuators' lag, for the next sample.
        wc = self.wc
        self.w = wc + (self.w - wc) * math.exp(-dt / tau) if dt > 0.0 else self.w
        setpoints, slope = path.at(u)
        nominal = self._nominal
        ff = tuple(
            est.feed_forward(s * wc, nominal) for est, s in zip(self._speeds, slope, strict=True)
        )
        return setpoints, ff
