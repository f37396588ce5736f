"""Per-axis fault detection: stall and end stop, slip, tracking error, holding effort.

:class:`FaultMonitor` watches what each axis is asked to do and what it does, one sample at a
time, and reports :class:`AxisFinding` values: *warnings* (an axis outside its expected band:
a slipping cable, a binding rod) and *faults* (past a limit: the robot must stop). It never
commands anything; the caller (the daemon's real-time loop) decides what a fault stops.

Detections, per axis (defaults in :class:`MonitorConfig`):

- **stall** — the applied duty stayed at or above ``stall_duty_permille`` in one direction
  for ``stall_window_s`` while the axis moved less than ``stall_progress_mm`` that way: a
  jammed rod, or an actuator pushing into its end stop.
- **slip** — the same, but the axis moved the *other* way by more than
  ``stall_progress_mm``: something drives it back (a slipping cable, a back-driven rod).
- **soft_limit** — the board's soft limit holds the axis while the loop keeps asking for
  ``stall_duty_permille`` or more, for ``stall_window_s``.
- **tracking** — while moving, the low-pass filtered distance to the setpoint exceeds
  ``track_warn_mm`` (warning) or ``track_fault_mm`` (fault).
- **effort** — while holding, the low-pass filtered duty exceeds ``hold_effort_warn_permille``
  (warning) or ``hold_effort_fault_permille`` (fault): holding still should take almost none.

Two watchers of the whole move beside them:

- :class:`MoveSupervisor` — **no_progress**: every move ends. Once a move has run past its
  planned end by ``no_progress_grace_s``, it must keep getting closer to its target: an axis
  outside the settle tolerance that has not come ``no_progress_mm`` closer for
  ``no_progress_window_s`` is a fault, and so is a move that creeps on past its deadline
  (``no_progress_deadline_s`` past the plan, or ``no_progress_deadline_fraction`` of it).
  Judged against the plan made at the start, never against a profile that slows down or waits.
- :class:`ChatterDetector` — sign flips of each axis's commanded duty at the loop rate; a burst
  of ``chatter_flips`` within ``chatter_window_s`` is a chatter event (reported, counted).

Pure code: time is the board's, passed in as ``now`` (s).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

Cause = Literal[
    "stall", "slip", "soft_limit", "tracking", "effort", "sensor_rail", "no_progress", "chatter"
]
Severity = Literal["warning", "fault"]


class MonitorConfig(BaseModel):
    """Bands and limits of the per-axis monitor."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    stall_duty_permille: float = Field(
        default=400.0, gt=0, le=1000, description="Duty (‰) that must produce motion."
    )
    stall_window_s: float = Field(
        default=0.4, gt=0, description="How long high duty without progress makes a stall, s."
    )
    stall_progress_mm: float = Field(
        default=0.15,
        gt=0,
        description="Least motion in the driven direction over the window, mm "
        "(at 400 ‰ an actuator normally covers about 0.8 mm in 0.4 s).",
    )
    track_warn_mm: float = Field(default=1.0, gt=0, description="Tracking-error warning, mm.")
    track_fault_mm: float = Field(default=3.0, gt=0, description="Tracking-error fault, mm.")
    hold_effort_warn_permille: float = Field(
        default=250.0, gt=0, description="Filtered duty while holding that warns, ‰."
    )
    hold_effort_fault_permille: float = Field(
        default=600.0, gt=0, description="Filtered duty while holding that faults, ‰."
    )
    filter_s: float = Field(
        default=0.5, gt=0, description="Time constant of the error and effort filters, s."
    )
    warning_interval_s: float = Field(
        default=10.0, gt=0, description="Repeat a standing warning at most this often, s."
    )
    no_progress_grace_s: float = Field(
        default=1.0,
        gt=0,
        description="How long a move may run past its planned end before it must show "
        "progress, s (the plan is within a few % of the truth; a loaded actuator is slower).",
    )
    no_progress_window_s: float = Field(
        default=3.0,
        gt=0,
        description="Past the grace, this long without getting closer to the target is a "
        "no_progress fault, s (the PID's last tenths of a millimetre on a lossy link are slow).",
    )
    no_progress_deadline_s: float = Field(
        default=20.0,
        gt=0,
        description="A move still not arrived this long past its planned end (or "
        "``no_progress_deadline_fraction`` of its plan, if longer) is a no_progress fault "
        "however it creeps, s: a time-optimal plan at the measured top speed leaves a sound "
        "robot seconds late, never this (a starved host, a failing actuator).",
    )
    no_progress_deadline_fraction: float = Field(
        default=0.5,
        gt=0,
        description="The deadline past the planned end as a fraction of the plan's length, "
        "when that is longer than ``no_progress_deadline_s``.",
    )
    no_progress_mm: float = Field(
        default=0.05,
        gt=0,
        description="How much closer (filtered distance, mm) counts as progress: about the "
        "SoftPot's noise, far less than an actuator covers in the window.",
    )
    chatter_flips: int = Field(
        default=4,
        ge=2,
        description="Sign flips of one axis's duty within chatter_window_s that make a "
        "chatter event.",
    )
    chatter_window_s: float = Field(
        default=0.25, gt=0, description="Window of the chatter count, s."
    )
    chatter_duty_permille: float = Field(
        default=100.0,
        ge=0,
        le=1000,
        description="A flip counts only between duties at least this large (‰) on both "
        "sides: smaller ones are inside the actuator's deadband and move nothing.",
    )


@dataclass(frozen=True, slots=True)
class AxisFinding:
    """One warning or fault on one axis."""

    axis: int
    cause: Cause
    severity: Severity
    message: str


class _Axis:
    __slots__ = ("effort", "error", "history", "last_warning")

    def __init__(self) -> None:
        # (t, position, applied duty, commanded duty) over the last window
        self.history: deque[tuple[float, float, float, float]] = deque()
        self.error = 0.0
        self.effort = 0.0
        self.last_warning: dict[str, float] = {}


class FaultMonitor:
    """Warnings and faults of six axes from their samples (see the module doc)."""

    def __init__(self, config: MonitorConfig | None = None, axes: int = 6) -> None:
        self.config = config or MonitorConfig()
        self._axes = [_Axis() for _ in range(axes)]
        self._last_now: float | None = None

    def reset(self) -> None:
        """Forget all history (a new connection, a new time base, a cleared fault)."""
        self._axes = [_Axis() for _ in self._axes]
        self._last_now = None

    def step(
        self,
        now: float,
        positions_mm: Sequence[float],
        applied_duty: Sequence[int],
        commanded_duty: Sequence[int],
        *,
        limit_mask: int = 0,
        setpoints_mm: Sequence[float] | None = None,
        moving: bool = False,
        holding: bool = False,
    ) -> list[AxisFinding]:
        """Add one sample; return the findings it raises (empty almost always).

        ``applied_duty`` is what the board applied at the sample (its telemetry),
        ``commanded_duty`` what the loop asks for now; ``setpoints_mm`` where the profile
        wants each axis (None while idle).
        """
        cfg = self.config
        last = self._last_now
        dt = 0.0 if last is None else max(0.0, now - last)
        self._last_now = now
        alpha = dt / (cfg.filter_s + dt) if dt > 0 else 0.0
        out: list[AxisFinding] = []
        horizon = now - cfg.stall_window_s
        for i, axis in enumerate(self._axes):
            p = positions_mm[i]
            if not math.isfinite(p):
                axis.history.clear()
                continue
            h = axis.history
            h.append((now, p, float(applied_duty[i]), float(commanded_duty[i])))
            while len(h) > 1 and h[1][0] <= horizon:
                h.popleft()
            found = self._stuck(i, h, horizon, limit_mask & (1 << i) != 0)
            if found is not None:
                out.append(found)
                h.clear()
                continue
            if moving and setpoints_mm is not None:
                axis.error += alpha * (abs(setpoints_mm[i] - p) - axis.error)
                band = (cfg.track_warn_mm, cfg.track_fault_mm)
                what = f"{axis.error:.2f} mm behind its path"
                if self._band(
                    out,
                    axis,
                    i,
                    now,
                    "tracking",
                    axis.error,
                    band,
                    what,
                    "mm",
                    "a binding rod, a weak supply?",
                ):
                    axis.error = 0.0
                    continue
            else:
                axis.error = 0.0
            if holding:
                axis.effort += alpha * (abs(applied_duty[i]) - axis.effort)
                band = (cfg.hold_effort_warn_permille, cfg.hold_effort_fault_permille)
                what = f"holding still takes {axis.effort:.0f} ‰ duty"
                if self._band(
                    out,
                    axis,
                    i,
                    now,
                    "effort",
                    axis.effort,
                    band,
                    what,
                    "‰",
                    "a slipping cable, a binding rod?",
                ):
                    axis.effort = 0.0
            else:
                axis.effort = 0.0
        return out

    def _stuck(
        self, i: int, h: deque[tuple[float, float, float, float]], horizon: float, at_limit: bool
    ) -> AxisFinding | None:
        """A stall, a slip or a soft-limit hold over the last window, if there is one."""
        cfg = self.config
        if h[0][0] > horizon:
            return None  # not a whole window of history yet
        limit = cfg.stall_duty_permille
        window = cfg.stall_window_s
        if at_limit:
            sign = 1.0 if h[0][3] > 0 else -1.0
            if all(c * sign >= limit for _t, _p, _a, c in h):
                return AxisFinding(
                    i,
                    "soft_limit",
                    "fault",
                    f"axis {i}: held by the board's soft limit for {window:g} s while the loop "
                    f"drives it at {h[-1][3]:+.0f} ‰ (a target past the calibrated stroke?)",
                )
        sign = 1.0 if h[0][2] > 0 else -1.0
        if not all(a * sign >= limit for _t, _p, a, _c in h):
            return None
        progress = (h[-1][1] - h[0][1]) * sign
        if progress >= cfg.stall_progress_mm:
            return None
        duty = h[-1][2]
        if progress <= -cfg.stall_progress_mm:
            return AxisFinding(
                i,
                "slip",
                "fault",
                f"axis {i}: driven at {duty:+.0f} ‰ for {window:g} s it moved "
                f"{-progress:.2f} mm the other way (a slipping cable or a back-driven rod)",
            )
        return AxisFinding(
            i,
            "stall",
            "fault",
            f"axis {i}: driven at {duty:+.0f} ‰ for {window:g} s it moved {progress:+.2f} mm "
            f"(less than {cfg.stall_progress_mm:g} mm): jammed, or against its end stop",
        )

    def _band(
        self,
        out: list[AxisFinding],
        axis: _Axis,
        i: int,
        now: float,
        cause: Cause,
        value: float,
        band: tuple[float, float],
        what: str,
        unit: str,
        hint: str,
    ) -> bool:
        """A filtered value against its (warning, fault) band; True when it faulted."""
        warn, fault = band
        if value > fault:
            text = f"axis {i}: {what} (limit {fault:g} {unit}): {hint}"
            out.append(AxisFinding(i, cause, "fault", text))
            return True
        if value > warn:
            self._warn(out, axis, i, now, cause, f"axis {i}: {what} ({hint})")
        return False

    def _warn(
        self, out: list[AxisFinding], axis: _Axis, i: int, now: float, cause: Cause, text: str
    ) -> None:
        last = axis.last_warning.get(cause)
        if last is None or now - last >= self.config.warning_interval_s:
            axis.last_warning[cause] = now
            out.append(AxisFinding(i, cause, "warning", text))


class MoveSupervisor:
    """Ends every move: past its plan and its grace, no progress for a window is a fault.

    Fed once per cycle with the loop's state. ``move_start_s`` tells one move from the next
    (a new move starts the watch afresh); ``move_end_s`` is the planned arrival, board time.
    From the planned arrival on, each axis's distance to its target (low-pass filtered over
    0.1 s, so sensor noise alone does not look like progress) must keep shrinking: a move
    that is still ``moving`` at ``move_end_s + no_progress_grace_s`` and has come no
    ``no_progress_mm`` closer on any axis outside the tolerance for ``no_progress_window_s``
    is a fault. What happened before the planned end (a trajectory that passes near its
    last point early) does not count.
    """

    _FILTER_S = 0.1

    def __init__(self, config: MonitorConfig | None = None, axes: int = 6) -> None:
        self.config = config or MonitorConfig()
        self._axes = axes
        self._start: float | None = None
        self._dist: list[float] = []
        self._best: list[float] = []
        self._last_progress = math.nan
        self._last_now = math.nan

    def reset(self) -> None:
        """Forget the present move (a new connection, a cleared fault)."""
        self._start = None

    def step(
        self,
        now: float,
        *,
        moving: bool,
        move_start_s: float | None,
        move_end_s: float | None,
        positions_mm: Sequence[float],
        targets_mm: Sequence[float] | None,
        tolerance_mm: float,
    ) -> AxisFinding | None:
        """One cycle; a ``no_progress`` fault when the move has stopped getting closer."""
        if not moving or move_start_s is None or move_end_s is None or targets_mm is None:
            self._start = None
            return None
        dist = [abs(t - p) for t, p in zip(targets_mm, positions_mm, strict=True)]
        if self._start != move_start_s:
            self._start = move_start_s
            self._dist = [d if math.isfinite(d) else math.inf for d in dist]
            self._best = []  # the watch starts at the planned end
            self._last_now = now
            return None
        dt = max(now - self._last_now, 0.0)
        self._last_now = now
        alpha = dt / (self._FILTER_S + dt) if dt > 0.0 else 0.0
        for i, d in enumerate(dist):
            if math.isfinite(d):  # an axis without a reading: the sensor checks deal with it
                f = self._dist[i]
                self._dist[i] = d if not math.isfinite(f) else f + alpha * (d - f)
        if now < move_end_s:
            return None
        cfg = self.config
        if not self._best:
            self._best = list(self._dist)
            self._last_progress = now
        for i, f in enumerate(self._dist):
            if f < self._best[i] - cfg.no_progress_mm:
                self._best[i] = f
                if f > tolerance_mm:
                    self._last_progress = now
        if now < move_end_s + cfg.no_progress_grace_s:
            return None
        late = now - move_end_s
        limit = max(
            cfg.no_progress_deadline_s,
            cfg.no_progress_deadline_fraction * (move_end_s - move_start_s),
        )
        overdue = late >= limit
        if not overdue and now - self._last_progress < cfg.no_progress_window_s:
            return None
        out = [i for i, f in enumerate(self._dist) if f > tolerance_mm]
        if not out:  # every axis in tolerance, yet the move never settles: name the worst
            out = [max(range(len(self._dist)), key=self._dist.__getitem__)]
        names = ", ".join(str(i) for i in out)
        worst = max(self._dist[i] for i in out)
        self._start = None
        why = (
            f"has not arrived by its limit of {limit:g} s past it"
            if overdue
            else f"has come no closer to its target for {cfg.no_progress_window_s:g} s"
        )
        return AxisFinding(
            out[0],
            "no_progress",
            "fault",
            f"axes {names}: the move is {late:.2f} s past its plan and {why} "
            f"(up to {worst:.2f} mm away)",
        )


class ChatterDetector:
    """Counts sign flips of each axis's duty; a burst of them is a chatter event."""

    def __init__(self, config: MonitorConfig | None = None, axes: int = 6) -> None:
        self.config = config or MonitorConfig()
        self.sign_flips = [0] * axes
        """Flips counted per axis since start (duties past the deadband on both sides)."""
        self.events = [0] * axes
        """Chatter events per axis since start."""
        self.last_event_s: float | None = None
        self.last_event_axis: int | None = None
        self._sign = [0] * axes
        self._recent: list[deque[float]] = [deque() for _ in range(axes)]

    def step(self, now: float, duties: Sequence[int]) -> list[int]:
        """One cycle's commanded duties; return the axes whose chatter event this is."""
        cfg = self.config
        floor = cfg.chatter_duty_permille
        horizon = now - cfg.chatter_window_s
        hits: list[int] = []
        for i, d in enumerate(duties):
            sign = 1 if d >= floor else (-1 if d <= -floor else 0)
            if sign == 0:
                continue  # inside the deadband: keep the last real direction
            last = self._sign[i]
            self._sign[i] = sign
            if last == 0 or last == sign:
                continue
            self.sign_flips[i] += 1
            recent = self._recent[i]
            recent.append(now)
            while recent and recent[0] < horizon:
                recent.popleft()
            if len(recent) >= cfg.chatter_flips:
                recent.clear()
                self.events[i] += 1
                self.last_event_s = now
                self.last_event_axis = i
                hits.append(i)
        return hits

    def summary(self) -> dict[str, object]:
        """The counters as JSON-ready values."""
        return {
            "sign_flips": list(self.sign_flips),
            "events": list(self.events),
            "last_event_board_time_us": None
            if self.last_event_s is None
            else round(self.last_event_s * 1e6),
            "last_event_axis": self.last_event_axis,
        }
