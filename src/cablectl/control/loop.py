"""The sans-I/O six-axis position loop: one TELEMETRY sample in, one MOTOR command out.

Inputs per sample (:meth:`ControlLoop.step`):

* ``now``: the sample's board time in **seconds** as a float — the daemon
  unwraps the u32 ``board_time_us`` counter into a monotone integer and passes
  ``unwrapped_us / 1e6``. Nothing here reads a clock.
* ``positions_mm``: the six *actuator positions* in mm, already calibrated
  (``Calibration.raw_to_mm(telemetry.raw)``). A non-finite position (e.g. a
  channel the daemon knows to be faulted) drives that axis with duty 0.
* ``lost_samples``: telemetry frames lost before this one, from SEQ gaps.

Output: six integer duties in ‰, each within ±1000, positive when the position
should rise — multiplied by the axis's ``duty_sign`` (−1 where positive duty
lowers the calibrated position, e.g. a reversed SoftPot without ``invert_mask``).

Modes: **idle** (no target yet, or after :meth:`ControlLoop.disable`): duties 0.
**moving**: a time-optimal move along a path (:meth:`ControlLoop.set_target`,
:meth:`ControlLoop.move_along`; :mod:`cablectl.control.path`: the lead axis at
full duty, the others slaved to its measured progress, bang-bang braking) or a
timed trajectory (:meth:`ControlLoop.follow`: position + velocity feed-forward
from a :class:`Reference` with ``t_s = 0`` at a given board time).
**holding**: the move or trajectory has ended; the PIDs hold the target.

Per step and axis the loop computes a setpoint and a feed-forward speed, runs
the PID, and records setpoint, feed-forward, measurement, measured velocity,
duty and error in a :class:`StepSample` — the one place a per-axis monitor
(:class:`AxisMonitor`, e.g. stall / end-stop detection) plugs in.

Arrival: the ``moving`` flag is true from the start of a move until, after it
has ended, every axis's low-pass-filtered (``settle_filter_s``) |target −
measured| has stayed below ``settle_tolerance_mm`` for ``settle_samples``
consecutive samples; it then stays false (holding) until the next target.

Timing: a board-time gap larger than 1.5 nominal periods counts the missing
samples (``round(gap/period) − 1``, or ``lost_samples`` if larger). A gap longer
than ``replan_gap_s`` resets the PIDs and re-plans a move from the measured
positions along the rest of its path: the plan's timing no longer matches the
motion (the loop sent nothing the board could act on for that long, and the
board stops its outputs after ``watchdog_ms`` without a valid MOTOR, protocol.md
R-WATCHDOG). A sample whose time does not advance is refused (duties of the previous
sample, counted). The caller reports compute-deadline misses with
:meth:`ControlLoop.note_overrun`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from cablectl.control.path import MovePhase, MovePlan, PathMove, SampledPath, TopSpeedEstimator
from cablectl.control.pid import PidController, PidGains
from cablectl.control.profile import ProfileLimits
from cablectl.errors import UsageError

__all__ = [
    "AXIS_COUNT",
    "AxisMonitor",
    "ControlConfig",
    "ControlLoop",
    "ControlStatus",
    "LoopMode",
    "LoopStats",
    "Reference",
    "StepSample",
    "TargetOutOfRangeError",
    "TrajectoryProgress",
]

AXIS_COUNT = 6
"""Today's robot's axis count: the default length of ``duty_sign``, which sets the loop's."""
MAX_AXES = 64
LoopMode = Literal["idle", "moving", "holding"]
STALLED_TIME_SCALE = 0.05
"""A move slowed to or below this fraction of its top rate is 'stalled'."""


class TargetOutOfRangeError(UsageError):
    """A position target lies outside the configured actuator range."""


class ControlConfig(BaseModel):
    """Configuration of the six-axis position loop (embedded in the daemon's TOML config)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    sample_rate_hz: float = Field(
        default=200.0,
        gt=0.0,
        le=1000.0,
        description="Nominal telemetry rate, Hz; sets the period used to count missed samples.",
    )
    gains: PidGains = Field(
        default_factory=PidGains, description="PID gains applied to every axis."
    )
    axis_gains: dict[int, PidGains] = Field(
        default_factory=dict,
        description=(
            "Per-axis overrides keyed by channel 0-5; fields not given are taken from `gains`"
            " (in TOML: [control.axis_gains.2] kp = 700)."
        ),
    )
    profile: ProfileLimits = Field(
        default_factory=ProfileLimits,
        description=(
            "Speed and acceleration a timed trajectory may ask of an axis (checked before it"
            " runs); point-to-point moves run at the actuators' measured top speed instead."
        ),
    )
    nominal_speed_mm_s: float = Field(
        default=5.7,
        gt=0.0,
        description=(
            "The actuators' rated speed at full duty, mm/s: the first estimate of each axis's"
            " top speed, refined online while the axis runs at full duty."
        ),
    )
    time_constant_s: float = Field(
        default=0.05,
        gt=0.0,
        le=0.5,
        description=(
            "First estimate of the actuators' speed time constant (with the command latency),"
            " s; refined from the start of every move from rest. Sets when braking starts."
        ),
    )
    brake_margin_mm: float = Field(
        default=0.03,
        ge=0.0,
        description=(
            "Braking aims this far (mm of the lead axis) short of the goal, so the spread of"
            " the actuators' lag does not carry any axis past it; the PIDs close the rest."
        ),
    )
    learn_time_constant: bool = Field(
        default=False,
        description=(
            "Refine time_constant_s online from the lead axis's start of each move (off by"
            " default: on a noisy SoftPot the estimate scatters by ±10 ms, which moves the"
            " braking point; configure the measured value instead, e.g. from a full-duty step)."
        ),
    )
    settle_tolerance_mm: float = Field(
        default=0.1,
        gt=0.0,
        description="An axis is in position when |target − measured| is below this, mm.",
    )
    settle_samples: int = Field(
        default=4,
        ge=1,
        description=(
            "Consecutive in-position samples (all axes) after the move ends that count as arrived."
        ),
    )
    position_min_mm: float = Field(
        default=0.0, description="Lowest actuator position a target may ask for, mm."
    )
    position_max_mm: float = Field(
        default=150.0, description="Highest actuator position a target may ask for, mm."
    )
    duty_sign: tuple[int, ...] = Field(
        default=(1,) * AXIS_COUNT,
        min_length=1,
        max_length=MAX_AXES,
        description=(
            "Per axis +1 if positive duty raises the calibrated position, -1 if it lowers it "
            "(one entry per cable of the robot; omitted: +1 for every axis)."
        ),
    )
    velocity_lead_s: float | None = Field(
        default=None,
        ge=0.0,
        le=0.5,
        description=(
            "A trajectory's velocity feed-forward is its velocity this far ahead, s, so the"
            " lagging actuator is on time (omitted: the estimated time constant plus half a"
            " sample period)."
        ),
    )
    settle_filter_s: float = Field(
        default=0.01,
        ge=0.0,
        description=(
            "Time constant of the low-pass on |target − measured| used by the settle test, s,"
            " so sensor noise alone does not keep an axis 'moving' (0: unfiltered)."
        ),
    )
    park_band_mm: float = Field(
        default=0.0,
        ge=0.0,
        description=(
            "After a move has arrived, an axis whose filtered error (park_filter_s) is within"
            " this, mm, is parked: duty 0, its PID paused (the actuators are self-locking, so"
            " it stays put; 0, the default: never park, hold with the PID). A parked cable stays"
            " up to this far off, and 0.015 mm of cable moves the tip by ~0.2 mm: the calibrated"
            " demo's tip error went from 0.1 to 0.3 mm with it; the measurement observer alone"
            " keeps the holding duty below the actuators' deadband."
        ),
    )
    unpark_band_mm: float = Field(
        default=0.05,
        gt=0.0,
        description="A parked axis whose filtered error exceeds this, mm, is driven again.",
    )
    park_filter_s: float = Field(
        default=0.05,
        gt=0.0,
        description=(
            "Time constant of the low-pass on the error used to park and unpark, s (sensor"
            " noise alone must neither unpark an axis nor keep one from parking)."
        ),
    )
    slowdown_error_mm: float = Field(
        default=0.5,
        gt=0.0,
        description=(
            "When any axis trails its setpoint by more than this (mm), the whole move is"
            " slowed down (the lead too), so an actuator that cannot keep up (load, low"
            " supply) keeps the six axes coordinated instead of falling behind (inf: never)."
        ),
    )
    stall_error_mm: float = Field(
        default=2.0,
        gt=0.0,
        description=(
            "Tracking error (mm) at which the move stops progressing altogether; between"
            " slowdown_error_mm and this its speed falls linearly."
        ),
    )
    replan_gap_s: float = Field(
        default=0.1,
        gt=0.0,
        description=(
            "A gap in board time longer than this (s) resets the PIDs and re-plans the move"
            " from the measured positions (the axes may have been stopped by the board's"
            " watchdog meanwhile: the plan's timing no longer holds)."
        ),
    )

    @field_validator("duty_sign")
    @classmethod
    def _check_signs(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if any(s not in (1, -1) for s in v):
            raise ValueError("duty_sign entries must be +1 or -1")
        return v

    @model_validator(mode="after")
    def _check_range(self) -> ControlConfig:
        bad = [k for k in self.axis_gains if not 0 <= k < len(self.duty_sign)]
        if bad:
            raise ValueError(f"axis_gains keys must be axes 0-{len(self.duty_sign) - 1}, got {bad}")
        if not self.position_min_mm < self.position_max_mm:
            raise ValueError("position_min_mm must be below position_max_mm")
        if self.park_band_mm >= self.unpark_band_mm:
            raise ValueError("park_band_mm must be below unpark_band_mm")
        if not (self.slowdown_error_mm < self.stall_error_mm or math.isinf(self.slowdown_error_mm)):
            raise ValueError("slowdown_error_mm must be below stall_error_mm")
        return self

    def gains_for(self, axis: int) -> PidGains:
        """The effective gains of one channel: `gains` updated by its override's given fields."""
        override = self.axis_gains.get(axis)
        if override is None:
            return self.gains
        update = {name: getattr(override, name) for name in override.model_fields_set}
        return self.gains.model_copy(update=update)


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Counters since construction (errors: since the last target)."""

    samples: int
    missed_samples: int
    overruns: int
    refused_samples: int
    invalid_positions: int
    replans: int
    guarded_pid_steps: int
    max_abs_error_mm: tuple[float, ...]
    rms_error_mm: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class TrajectoryProgress:
    """Where a timed trajectory is: for status and subscribers.

    ``point_index``: the last trajectory point whose time has passed;
    ``tracking_error_mm``: reference − measured per axis now; ``max_abs_error_mm``
    and ``rms_error_mm``: over the run so far (after ``settle_in_s``); ``done``: the
    last point reached and settled; ``cancelled``: stopped before its end.
    """

    start_time_s: float
    duration_s: float
    elapsed_s: float
    point_index: int
    point_count: int
    tracking_error_mm: tuple[float, ...]
    max_abs_error_mm: tuple[float, ...]
    rms_error_mm: tuple[float, ...]
    done: bool
    cancelled: bool


@dataclass(frozen=True, slots=True)
class ControlStatus:
    """A snapshot of the loop after its last sample.

    ``targets_mm``: the goal; ``setpoints_mm``: where the move's reference is now;
    ``errors_mm`` = setpoint − measured (what the PIDs see); ``target_errors_mm``
    = target − measured; ``in_position``: every filtered target error within the
    settle tolerance; ``time_scale``: the slow-down factor of a move (1 = the lead
    at full duty); ``move_end_s``: predicted arrival in board time; ``phase``: of
    a move ('run', 'brake', 'done'); ``progress``: 0…1 along a move's path;
    ``lead_axis``: the axis limiting it. All ``None`` while idle.
    """

    time_s: float
    mode: LoopMode
    moving: bool
    in_position: bool
    targets_mm: tuple[float, ...] | None
    setpoints_mm: tuple[float, ...] | None
    measured_mm: tuple[float, ...] | None
    errors_mm: tuple[float, ...] | None
    target_errors_mm: tuple[float, ...] | None
    duties: tuple[int, ...]
    time_scale: float
    stalled: bool
    move_start_s: float | None
    move_end_s: float | None
    stats: LoopStats
    phase: MovePhase | None = None
    progress: float | None = None
    lead_axis: int | None = None
    trajectory: TrajectoryProgress | None = None
    top_speeds_mm_s: tuple[tuple[float, float], ...] = ()
    """Per axis (toward higher, toward lower positions) estimated top speed, mm/s."""
    time_constant_s: float = math.nan
    """The estimated actuator time constant in use, s."""


@dataclass(frozen=True, slots=True)
class StepSample:
    """Per-axis values of one control step (what a monitor sees), mm, mm/s, ‰."""

    time_s: float
    dt_s: float
    setpoints_mm: tuple[float, ...]
    velocity_ff_mm_s: tuple[float, ...]
    measured_mm: tuple[float, ...]
    velocities_mm_s: tuple[float, ...]
    """Measured velocities (filtered finite differences)."""
    duties: tuple[int, ...]
    """The duties sent (with ``duty_sign``)."""
    errors_mm: tuple[float, ...]
    lead_axis: int | None
    phase: MovePhase | None


class AxisMonitor(Protocol):
    """Plugged into :class:`ControlLoop`: sees every step's per-axis values."""

    def observe(self, sample: StepSample) -> None:
        """Called once per accepted sample after the duties are computed (not while idle)."""
        ...


class Reference(Protocol):
    """A timed reference in actuator space (a trajectory), ``t_s`` from its start."""

    @property
    def duration_s(self) -> float:
        """Time of its last point, s."""
        ...

    @property
    def point_count(self) -> int:
        """Number of points it was built from."""
        ...

    def sample(self, t_s: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(positions mm, velocities mm/s) at ``t_s`` (clamped to the ends)."""
        ...

    def point_index(self, t_s: float) -> int:
        """The last point whose time is ≤ ``t_s``."""
        ...


@dataclass(slots=True)
class _Trajectory:
    reference: Reference
    start_time_s: float
    settle_in_s: float
    err_max: list[float]
    err_sq: list[float]
    n: int = 0
    done: bool = False
    cancelled: bool = False
    last_error: tuple[float, ...] = ()
    elapsed_s: float = 0.0


class ControlLoop:
    """One PID per axis (``len(duty_sign)``) following a time-optimal move or a timed trajectory."""

    def __init__(
        self, config: ControlConfig | None = None, monitors: Sequence[AxisMonitor] = ()
    ) -> None:
        self._config = config if config is not None else ControlConfig()
        cfg = self._config
        self._n = n = len(cfg.duty_sign)
        self._pids = [PidController(cfg.gains_for(i)) for i in range(n)]
        self._signs = tuple(float(s) for s in cfg.duty_sign)
        self._period = 1.0 / cfg.sample_rate_hz
        self._monitors = list(monitors)
        self._speeds = [TopSpeedEstimator(cfg.nominal_speed_mm_s) for _ in range(self._n)]
        self._tau = cfg.time_constant_s
        self._mode: LoopMode = "idle"
        self._move: PathMove | None = None
        self._plan: MovePlan | None = None
        self._traj: _Trajectory | None = None
        self._last_traj: _Trajectory | None = None
        self._targets: tuple[float, ...] | None = None
        self._setpoints: tuple[float, ...] | None = None
        self._vff: tuple[float, ...] = (0.0,) * self._n
        self._measured: tuple[float, ...] | None = None
        self._velocity = [0.0] * self._n
        self._raw_out = [0.0] * self._n  # PID outputs before duty_sign
        self._duties: tuple[int, ...] = (0,) * self._n
        self._errors: tuple[float, ...] = (0.0,) * self._n
        self._last_time: float | None = None
        self._last_dt = 0.0
        self._rate = 1.0
        self._lag_mm = 0.0
        self._tau_probe: tuple[float, int, float] | None = None  # (t0, lead, start position)
        self._stuck_since = math.nan
        self._moving = False
        self._settle_count = 0
        self._settle_err: list[float] | None = None
        self._in_position = False
        self._parked = [False] * self._n
        self._park_blocked = [False] * self._n  # drifted while parked: a load back-drives it
        self._park_err = [0.0] * self._n
        self._samples = 0
        self._missed = 0
        self._overruns = 0
        self._refused = 0
        self._invalid = 0
        self._replans = 0
        self._err_max = [0.0] * self._n
        self._err_sq = [0.0] * self._n
        self._err_n = 0

    @property
    def config(self) -> ControlConfig:
        """The configuration in use."""
        return self._config

    @property
    def mode(self) -> LoopMode:
        """'idle', 'moving' or 'holding'."""
        return self._mode

    @property
    def moving(self) -> bool:
        """True from the start of a move or trajectory until the axes have settled at its end."""
        return self._moving

    @property
    def plan(self) -> MovePlan | None:
        """The plan of the present move (None when idle or following a trajectory)."""
        return self._plan if self._mode != "idle" else None

    @property
    def path_move(self) -> PathMove | None:
        """The present move's time scaling state (None when none)."""
        return self._move if self._mode != "idle" else None

    @property
    def time_constant_s(self) -> float:
        """The estimated actuator time constant, s."""
        return self._tau

    @property
    def top_speeds_mm_s(self) -> tuple[tuple[float, float], ...]:
        """Per axis (up, down) estimated top speed, mm/s."""
        return tuple((s.speed_mm_s[0], s.speed_mm_s[1]) for s in self._speeds)

    def add_monitor(self, monitor: AxisMonitor) -> None:
        """Plug in a per-axis monitor (called every accepted sample while not idle)."""
        self._monitors.append(monitor)

    def note_overrun(self, count: int = 1) -> None:
        """Count compute-deadline misses measured by the caller (host time)."""
        self._overruns += count

    def _reset_error_stats(self) -> None:
        self._err_max = [0.0] * self._n
        self._err_sq = [0.0] * self._n
        self._err_n = 0

    def check_position(self, positions_mm: Sequence[float], what: str = "target") -> None:
        """Raise :class:`TargetOutOfRangeError` if a position is outside the allowed range."""
        lo, hi = self._config.position_min_mm, self._config.position_max_mm
        for i, p in enumerate(positions_mm):
            if not lo <= p <= hi:
                raise TargetOutOfRangeError(
                    f"axis {i}: {what} {p:.3f} mm is outside {lo:g}…{hi:g} mm"
                )

    def _check_targets(self, positions_mm: Sequence[float]) -> tuple[float, ...]:
        if len(positions_mm) != self._n:
            raise UsageError(f"expected {self._n} target positions, got {len(positions_mm)}")
        out = tuple(float(p) for p in positions_mm)
        if not all(math.isfinite(p) for p in out):
            raise UsageError("target positions must be finite")
        self.check_position(out)
        return out

    def _require_measurement(self) -> tuple[float, ...]:
        if self._measured is None or not all(math.isfinite(p) for p in self._measured):
            raise UsageError("no valid measurement yet: step() the loop before setting a target")
        return self._measured

    def _start_rate(self, path: SampledPath) -> float:
        """Progress rate the axes already have along ``path`` (re-targeting mid-move)."""
        slope = path.slope(0)
        num = den = 0.0
        for i, s in enumerate(slope):
            v = self._speeds[i].speed(s)
            c = 1.0 / (v * v)
            num += c * s * self._velocity[i]
            den += c * s * s
        return max(num / den, 0.0) if den > 0.0 else 0.0

    def _begin_move(self, path: SampledPath, now: float, *, replan: bool = False) -> MovePlan:
        was_idle = self._mode == "idle"
        if was_idle:
            for pid in self._pids:
                pid.reset()
        start_rate = 0.0 if was_idle else self._start_rate(path)
        move = PathMove(
            path,
            now,
            self._speeds,
            self._tau,
            self._config.nominal_speed_mm_s,
            start_rate=start_rate,
            brake_margin_mm=self._config.brake_margin_mm,
        )
        self._move = move
        self._end_trajectory()
        plan = move.plan()
        self._plan = plan
        self._targets = path.goal_mm
        self._rate = 1.0
        self._lag_mm = 0.0
        self._stuck_since = math.nan
        resting = self._mode != "moving"
        self._tau_probe = (
            (now, move.lead_axis, path.start_mm[move.lead_axis])
            if self._config.learn_time_constant and resting and not replan
            else None
        )
        self._mode = "moving"
        self._moving = True
        self._settle_count = 0
        if not replan:
            self._settle_err = None
            self._in_position = False
            self._reset_error_stats()
        return plan

    def set_target(self, positions_mm: Sequence[float], now: float) -> MovePlan:
        """Move to six actuator positions (mm) along the straight line, time-optimally.

        Starts from the measured positions (re-targets smoothly when already moving,
        keeping the speed the axes have). ``now`` is the current board time (the last
        sample's time is a good choice). Raises :class:`TargetOutOfRangeError`
        outside ``position_min_mm…position_max_mm``.
        """
        targets = self._check_targets(positions_mm)
        start = self._require_measurement()
        return self._begin_move(SampledPath.straight(start, targets), now)

    def move_along(
        self, path_mm: Sequence[Sequence[float]] | npt.ArrayLike, now: float
    ) -> MovePlan:
        """Move along a geometric path, positions (N, 6) mm sampled at even ``u`` ∈ [0, 1].

        Time-optimal like :meth:`set_target`. The path should start where the axes
        are; if it starts more than ``settle_tolerance_mm`` away, the difference is faded
        out along it (:meth:`SampledPath.from_start`, so no axis strays further from the
        given samples than it is from the first one now). Every given sample must be
        within the position range.
        """
        path = SampledPath(path_mm)
        if path.axes != self._n:
            raise UsageError(f"a path needs {self._n} axes, got {path.axes}")
        pts = path.points()
        for k, row in enumerate(pts):
            self.check_position([float(x) for x in row], f"path sample {k}")
        start = self._require_measurement()
        gap = max(abs(a - b) for a, b in zip(start, path.start_mm, strict=True))
        if gap > self._config.settle_tolerance_mm:
            path = SampledPath.from_start(start, pts)
        return self._begin_move(path, now)

    def follow(
        self,
        reference: Reference,
        start_time_s: float,
        *,
        max_start_error_mm: float = 1.0,
        settle_in_s: float = 1.0,
    ) -> None:
        """Follow a timed reference with ``t_s = 0`` at board time ``start_time_s``.

        Position + velocity feed-forward per axis; until ``start_time_s`` the axes hold
        its first point. Move there first (:meth:`set_target`): refused if any axis is
        farther than ``max_start_error_mm`` from it, or if its first or last point lies
        outside the position range (validate the whole of it beforehand, e.g. with
        :func:`cablectl.motion.trajectory.build_trajectory`). Tracking statistics start
        ``settle_in_s`` after its start. Done when its last point is reached and settled;
        a new move or :meth:`stop` cancels it.
        """
        start = self._require_measurement()
        p0, _ = reference.sample(0.0)
        if len(p0) != self._n:
            raise UsageError(f"a reference needs {self._n} axes, got {len(p0)}")
        self.check_position(p0, "trajectory start")
        self.check_position(reference.sample(reference.duration_s)[0], "trajectory end")
        far = max(abs(a - b) for a, b in zip(start, p0, strict=True))
        if far > max_start_error_mm:
            raise UsageError(
                f"the axes are {far:.3f} mm from the trajectory's first point (at most"
                f" {max_start_error_mm:g} mm): move there first"
            )
        if self._mode == "idle":
            for pid in self._pids:
                pid.reset()
        self._move = None
        self._plan = None
        self._end_trajectory()
        self._traj = _Trajectory(
            reference=reference,
            start_time_s=start_time_s,
            settle_in_s=settle_in_s,
            err_max=[0.0] * self._n,
            err_sq=[0.0] * self._n,
            last_error=(0.0,) * self._n,
        )
        self._targets = tuple(reference.sample(reference.duration_s)[0])
        self._rate = 1.0
        self._tau_probe = None
        self._mode = "moving"
        self._moving = True
        self._settle_count = 0
        self._settle_err = None
        self._in_position = False
        self._reset_error_stats()

    def _end_trajectory(self) -> None:
        """A new move replaces a running trajectory: it counts as cancelled."""
        tr = self._traj
        if tr is not None:
            if not tr.done:
                tr.cancelled = True
            self._last_traj = tr
            self._traj = None

    def trajectory_progress(self) -> TrajectoryProgress | None:
        """Progress of the present (or last) trajectory; None if none was followed."""
        tr = self._traj if self._traj is not None else self._last_traj
        if tr is None:
            return None
        n = tr.n
        return TrajectoryProgress(
            start_time_s=tr.start_time_s,
            duration_s=tr.reference.duration_s,
            elapsed_s=tr.elapsed_s,
            point_index=tr.reference.point_index(tr.elapsed_s),
            point_count=tr.reference.point_count,
            tracking_error_mm=tr.last_error,
            max_abs_error_mm=tuple(tr.err_max),
            rms_error_mm=tuple(math.sqrt(s / n) if n else 0.0 for s in tr.err_sq),
            done=tr.done,
            cancelled=tr.cancelled,
        )

    def stop(self, now: float) -> None:
        """Controlled stop: brake every axis together and hold where it ends.

        A move brakes at full reverse along its path; a trajectory is cancelled and
        the axes hold its present reference position. When idle, hold the measured
        positions.
        """
        if self._mode == "moving" and self._move is not None:
            self._move.stop(now)
            self._targets = self._move.goal_mm
            return
        if self._mode == "moving" and self._traj is not None:
            tr = self._traj
            if not tr.done:
                tr.cancelled = True
            t = max(now - tr.start_time_s, 0.0)
            hold = tuple(tr.reference.sample(t)[0])
            self._hold(hold)
            return
        if self._mode == "holding" and self._targets is not None:
            return
        start = self._require_measurement()
        self._begin_move(SampledPath.straight(start, start), now)

    def _hold(self, positions: tuple[float, ...]) -> None:
        self._move = None
        self._targets = positions
        self._mode = "holding"

    def disable(self) -> None:
        """Go idle: duties 0 from the next sample, no target, PIDs reset."""
        self._mode = "idle"
        self._move = None
        self._plan = None
        if self._traj is not None and not self._traj.done:
            self._traj.cancelled = True
        self._targets = None
        self._setpoints = None
        self._moving = False
        self._settle_count = 0
        self._settle_err = None
        self._in_position = False
        self._duties = (0,) * self._n
        self._raw_out = [0.0] * self._n
        for pid in self._pids:
            pid.reset()

    def restart_clock(self, measured_mm: Sequence[float] | None = None) -> None:
        """Forget the last sample's time: the next sample starts a new time base.

        For a new connection (a board that reset restarts its clock near 0): without this
        the loop would take the jump back as samples out of order and refuse them.
        ``measured_mm``: the positions as measured now (e.g. the last sample in a new
        calibration), so that a target set before the next sample starts from them;
        omitted, there is no measurement until the next sample.
        """
        self._last_time = None
        self._measured = None if measured_mm is None else tuple(float(p) for p in measured_mm)
        self._velocity = [0.0] * self._n

    def _observe_axes(self, now: float, measured: tuple[float, ...], gap: float) -> None:
        """Velocity estimate and top-speed learning from the previous command."""
        prev = self._measured
        vel = self._velocity
        alpha = gap / (0.02 + gap)
        for i in range(self._n):
            m = measured[i]
            if prev is not None and m - m == 0.0 and prev[i] - prev[i] == 0.0:
                vel[i] += alpha * ((m - prev[i]) / gap - vel[i])
            self._speeds[i].observe(now, m, self._raw_out[i], gap)

    def _learn_tau(self, now: float, measured: tuple[float, ...]) -> None:
        probe = self._tau_probe
        move = self._move
        if probe is None or move is None:
            return
        t0, lead, x0 = probe
        elapsed = now - t0
        if move.phase != "run" or move.lead_axis != lead or abs(self._raw_out[lead]) < 1000.0:
            if elapsed > 0.02:
                self._tau_probe = None
            return
        if elapsed < 0.5:
            return
        self._tau_probe = None
        slope = move.path.slope(0)[lead]
        speed = self._speeds[lead].speed(slope)
        lag = elapsed - abs(measured[lead] - x0) / speed
        if 0.0 < lag < 0.5:
            self._tau = min(max(0.5 * self._tau + 0.5 * lag, 0.005), 0.3)

    def _reference(
        self, now: float, gap: float, measured: tuple[float, ...]
    ) -> tuple[tuple[float, ...], tuple[float, ...]]:
        move = self._move
        if self._mode == "moving" and move is not None:
            self._learn_tau(now, measured)
            move.set_rate_limit(self._rate)
            sp, ff = move.step(now, gap, measured)
            if move.phase == "done":
                self._targets = move.goal_mm
                self._mode = "holding"
            elif move.phase == "run":
                # The lead runs at full duty: it is never held back by its own setpoint
                # (only the slow-down factor, through its feed-forward, can slow it).
                lead = move.lead_axis
                m, s, v = measured[lead], sp[lead], ff[lead]
                if m - m == 0.0 and ((v > 0.0 and s < m) or (v < 0.0 and s > m)):
                    sp = (*sp[:lead], m, *sp[lead + 1 :])
            return sp, ff
        tr = self._traj
        if self._mode == "moving" and tr is not None:
            ref = tr.reference
            t = now - tr.start_time_s
            tr.elapsed_s = max(t, 0.0)
            if t < 0.0:
                return tuple(ref.sample(0.0)[0]), (0.0,) * self._n
            pos, _ = ref.sample(t)
            if t >= ref.duration_s:
                self._mode = "holding"
                return tuple(pos), (0.0,) * self._n
            lead_cfg = self._config.velocity_lead_s
            lead_s = self._tau + 0.5 * gap if lead_cfg is None else lead_cfg
            _, vel = ref.sample(min(t + lead_s, ref.duration_s))
            nominal = self._config.nominal_speed_mm_s
            ff = tuple(
                est.feed_forward(v, nominal) for est, v in zip(self._speeds, vel, strict=True)
            )
            return tuple(pos), ff
        targets = self._targets if self._targets is not None else measured
        return targets, (0.0,) * self._n

    def step(
        self, now: float, positions_mm: Sequence[float], *, lost_samples: int = 0
    ) -> tuple[int, ...]:
        """Process one telemetry sample; return one duty per axis (‰) to send in MOTOR."""
        if len(positions_mm) != self._n:
            raise UsageError(f"expected {self._n} positions, got {len(positions_mm)}")
        last = self._last_time
        gap = self._period
        replan = False
        if last is not None:
            gap = now - last
            if not gap > 0.0:
                # Time did not advance (duplicate or reordered sample): keep the last command.
                self._refused += 1
                return self._duties
            missed = lost_samples
            period = self._period
            if gap > 1.5 * period:
                missed = max(missed, round(gap / period) - 1)
            self._missed += missed
            replan = gap > self._config.replan_gap_s and self._mode != "idle"
        elif not math.isfinite(now):
            self._refused += 1
            return self._duties
        else:
            self._missed += lost_samples
        measured = tuple(float(p) for p in positions_mm)
        if replan:
            self._velocity = [0.0] * self._n
            self._raw_out = [0.0] * self._n
        elif last is not None:
            self._observe_axes(now, measured, gap)
        self._last_time = now
        self._last_dt = gap
        self._samples += 1
        self._measured = measured
        if replan:
            self._replan_after_gap(now, measured)

        if self._mode == "idle":
            self._duties = (0,) * self._n
            self._raw_out = [0.0] * self._n
            return self._duties

        setpoints, vff = self._reference(now, gap, measured)
        move = self._move
        bang_axis = -1
        if (
            move is not None
            and self._mode == "moving"
            and (move.phase == "brake" or (move.phase == "run" and self._rate >= 1.0))
            and vff[move.lead_axis] != 0.0
        ):
            bang_axis = move.lead_axis
        self._setpoints = setpoints
        self._vff = vff
        targets = self._targets if self._targets is not None else setpoints
        duties = []
        raw_out = self._raw_out
        errors = []
        lag = 0.0
        in_position = True
        tol = self._config.settle_tolerance_mm
        err_max = self._err_max
        err_sq = self._err_sq
        settle = self._settle_err
        if settle is None:
            settle = self._settle_err = [math.inf] * self._n
        tau = self._config.settle_filter_s
        alpha = gap / (tau + gap) if gap < math.inf else 1.0
        # Parking: only once the move has arrived, never while a move or trajectory runs.
        parking = self._config.park_band_mm > 0.0  # off: no park filter in the hot path
        park = parking and self._mode == "holding" and not self._moving
        if not park and (any(self._parked) or any(self._park_blocked)):
            self._unpark_all()
        ptau = self._config.park_filter_s
        park_alpha = gap / (ptau + gap) if gap < math.inf else 1.0
        park_err = self._park_err
        for i in range(self._n):
            m = measured[i]
            if m - m != 0.0:  # NaN or inf: no drive on this axis
                self._invalid += 1
                duties.append(0)
                raw_out[i] = 0.0
                errors.append(math.nan)
                in_position = False
                continue
            sp = setpoints[i]
            if parking:
                pe = park_err[i] = park_err[i] + park_alpha * ((sp - m) - park_err[i])
                parked = park and self._park(i, pe)
                out = 0.0 if parked else self._pids[i].step(sp, m, now, vff[i])
            else:
                out = self._pids[i].step(sp, m, now, vff[i])
            if i == bang_axis:
                # The lead runs (and brakes) at full duty: bang-bang, not the PID's estimate.
                out = 1000.0 if vff[i] > 0.0 else -1000.0
            raw_out[i] = out
            d = round(out * self._signs[i])
            duties.append(1000 if d > 1000 else (-1000 if d < -1000 else d))
            e = sp - m
            errors.append(e)
            ae = e if e >= 0.0 else -e
            if ae > lag:
                lag = ae
            if ae > err_max[i]:
                err_max[i] = ae
            err_sq[i] += e * e
            te = targets[i] - m
            f = settle[i]
            f = te if f == math.inf else f + alpha * (te - f)
            settle[i] = f
            if f > tol or f < -tol:
                in_position = False
        self._err_n += 1
        self._in_position = in_position
        self._lag_mm = lag
        self._errors = tuple(errors)
        self._update_rate(now, gap)
        self._track_trajectory(now, errors)

        if self._mode == "holding" and self._moving:
            self._settle_count = self._settle_count + 1 if in_position else 0
            if self._settle_count >= self._config.settle_samples:
                self._moving = False
                tr = self._traj
                if tr is not None and not tr.cancelled:
                    tr.done = True
        self._duties = tuple(duties)
        if self._monitors:
            sample = self.last_step()
            for mon in self._monitors:
                mon.observe(sample)
        return self._duties

    def _park(self, i: int, filtered_error: float) -> bool:
        """Whether axis ``i`` is parked (duty 0) this sample, from its filtered error."""
        af = filtered_error if filtered_error >= 0.0 else -filtered_error
        if self._parked[i]:
            if af <= self._config.unpark_band_mm:
                return True
            # It drifted with no duty on: something back-drives it. Hold it with the PID
            # until the next move (parking again would only make a slow limit cycle).
            self._parked[i] = False
            self._park_blocked[i] = True
            pid = self._pids[i]
            pid.reset(integral=pid.integral)  # restart the derivative, keep the static load
            return False
        if not self._park_blocked[i] and af <= self._config.park_band_mm:
            self._parked[i] = True
            return True
        return False

    def _unpark_all(self) -> None:
        """A move or trajectory runs: every axis is driven, and may park again after it."""
        self._park_blocked = [False] * self._n
        for i, parked in enumerate(self._parked):
            if parked:
                self._parked[i] = False
                pid = self._pids[i]
                pid.reset(integral=pid.integral)

    def _update_rate(self, now: float, gap: float) -> None:
        """Slow-down factor from the worst tracking error; stall detection of the lead."""
        move = self._move
        if self._mode != "moving" or move is None or move.phase != "run":
            self._rate = 1.0
            self._stuck_since = math.nan
            return
        cfg = self._config
        lag = self._lag_mm
        slow = cfg.slowdown_error_mm
        target = 1.0 if lag <= slow else max(1.0 - (lag - slow) / (cfg.stall_error_mm - slow), 0.0)
        # Slewed: from 1 to 0 in no less than ten time constants.
        max_dr = gap / (10.0 * self._tau)
        dr = target - self._rate
        self._rate += max_dr if dr > max_dr else (-max_dr if dr < -max_dr else dr)
        lead = move.lead_axis
        v_lead = abs(self._velocity[lead])
        if abs(self._raw_out[lead]) >= 1000.0 and v_lead < STALLED_TIME_SCALE * (
            self._speeds[lead].speed(self._velocity[lead])
        ):
            if math.isnan(self._stuck_since):
                self._stuck_since = now
        else:
            self._stuck_since = math.nan

    def _track_trajectory(self, now: float, errors: list[float]) -> None:
        tr = self._traj
        if tr is None or tr.done or tr.cancelled or self._move is not None:
            return
        tr.last_error = tuple(errors)
        if tr.elapsed_s < tr.settle_in_s or now - tr.start_time_s > tr.reference.duration_s:
            return
        tr.n += 1
        for i, e in enumerate(errors):
            if e - e != 0.0:
                continue
            ae = abs(e)
            if ae > tr.err_max[i]:
                tr.err_max[i] = ae
            tr.err_sq[i] += e * e

    def _replan_after_gap(self, now: float, measured: tuple[float, ...]) -> None:
        self._replans += 1
        # Derivative and slew state are stale; the integral (the static load) is not.
        for pid in self._pids:
            pid.reset(integral=pid.integral)
        move = self._move
        if self._mode != "moving" or move is None or not all(math.isfinite(p) for p in measured):
            return
        path = move.path
        u = move.u
        goal_u = 1.0 if move.phase == "run" else None
        if goal_u is None:
            self._hold(move.goal_mm)
            return
        rest = path.points()
        k = path.segment_of(u) + 1
        ahead = rest[k:] if rest.shape[0] - k >= 2 else rest[-2:]
        self._begin_move(SampledPath.from_start(measured, ahead), now, replan=True)

    def last_step(self) -> StepSample:
        """The per-axis values of the last accepted step (for monitors and tests)."""
        move = self._move
        measured = self._measured if self._measured is not None else (math.nan,) * self._n
        return StepSample(
            time_s=self._last_time if self._last_time is not None else math.nan,
            dt_s=self._last_dt,
            setpoints_mm=self._setpoints if self._setpoints is not None else measured,
            velocity_ff_mm_s=self._vff,
            measured_mm=measured,
            velocities_mm_s=tuple(self._velocity),
            duties=self._duties,
            errors_mm=self._errors,
            lead_axis=move.lead_axis if move is not None else None,
            phase=move.phase if move is not None else None,
        )

    def status(self) -> ControlStatus:
        """A frozen snapshot of targets, measurements, errors, duties, flags and stats."""
        measured = self._measured
        setpoints = self._setpoints if self._mode != "idle" else None
        targets = self._targets if self._mode != "idle" else None
        errors = (
            tuple(s - m for s, m in zip(setpoints, measured, strict=True))
            if setpoints is not None and measured is not None
            else None
        )
        target_errors = (
            tuple(t - m for t, m in zip(targets, measured, strict=True))
            if targets is not None and measured is not None
            else None
        )
        n = self._err_n
        stats = LoopStats(
            samples=self._samples,
            missed_samples=self._missed,
            overruns=self._overruns,
            refused_samples=self._refused,
            invalid_positions=self._invalid,
            replans=self._replans,
            guarded_pid_steps=sum(p.guarded_steps for p in self._pids),
            max_abs_error_mm=tuple(self._err_max),
            rms_error_mm=tuple(math.sqrt(s / n) if n else 0.0 for s in self._err_sq),
        )
        in_position = self._in_position and targets is not None
        plan = self._plan if self._mode != "idle" else None
        move = self._move if self._mode != "idle" else None
        tr = self._traj if self._mode != "idle" else None
        now = self._last_time if self._last_time is not None else math.nan
        stuck = not math.isnan(self._stuck_since) and now - self._stuck_since >= 0.25
        if plan is not None:
            start_s: float | None = plan.start_time_s
            end_s: float | None = plan.end_time_s
        elif tr is not None:
            start_s = tr.start_time_s
            end_s = tr.start_time_s + tr.reference.duration_s
        else:
            start_s = end_s = None
        return ControlStatus(
            time_s=now,
            mode=self._mode,
            moving=self._moving,
            in_position=in_position,
            targets_mm=targets,
            setpoints_mm=setpoints,
            measured_mm=measured,
            errors_mm=errors,
            target_errors_mm=target_errors,
            duties=self._duties,
            time_scale=self._rate,
            stalled=self._mode == "moving"
            and move is not None
            and (self._rate <= STALLED_TIME_SCALE or stuck),
            move_start_s=start_s,
            move_end_s=end_s,
            stats=stats,
            phase=move.phase if move is not None else None,
            progress=move.u if move is not None else None,
            lead_axis=move.lead_axis if move is not None else None,
            trajectory=self.trajectory_progress() if tr is not None else None,
            top_speeds_mm_s=self.top_speeds_mm_s,
            time_constant_s=self._tau,
        )
