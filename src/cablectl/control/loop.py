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
**moving**: following a :class:`~cablectl.control.profile.MotionProfile` toward
the target. **holding**: the profile has ended; the PIDs hold the target.

Each PID gets the profile position as setpoint and, as velocity feed-forward,
the profile velocity ``velocity_lead_s`` ahead (the actuators lag by about their
time constant). The profile runs on its own clock: it advances at ``time_scale``
× board time, 1 normally, falling linearly to 0 while the worst tracking error
grows from ``slowdown_error_mm`` to ``stall_error_mm`` (slew-limited so the
extra acceleration stays within the limit). An actuator that cannot keep up —
load, a soft limit, a jam — thus holds the others back and the six stay
coordinated; at ``time_scale`` ≤ 5 % the status reports the move ``stalled``.

Arrival: the ``moving`` flag is true from :meth:`ControlLoop.set_target` until,
after the profile has ended, every axis's low-pass-filtered (``settle_filter_s``)
|target − measured| has stayed below ``settle_tolerance_mm`` for
``settle_samples`` consecutive samples; it then stays false (holding) until the
next target, even if a disturbance later pushes an axis away.

Timing: a board-time gap larger than 1.5 nominal periods counts the missing
samples (``round(gap/period) − 1``, or ``lost_samples`` if larger). A gap longer
than ``replan_gap_s`` (the board's watchdog will have stopped the motors) resets
the PIDs and re-plans the move from the measured positions. A sample whose time
does not advance is refused (duties of the previous sample, counted). The caller
reports compute-deadline misses with :meth:`ControlLoop.note_overrun`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from cablectl.control.pid import PidController, PidGains
from cablectl.control.profile import MotionProfile, ProfileLimits
from cablectl.errors import UsageError

__all__ = [
    "AXIS_COUNT",
    "ControlConfig",
    "ControlLoop",
    "ControlStatus",
    "LoopMode",
    "LoopStats",
    "TargetOutOfRangeError",
]

AXIS_COUNT = 6
LoopMode = Literal["idle", "moving", "holding"]
STALLED_TIME_SCALE = 0.05
"""A move whose profile clock runs at or below this fraction of real time is 'stalled'."""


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
        default_factory=ProfileLimits, description="Speed and acceleration limits of moves."
    )
    settle_tolerance_mm: float = Field(
        default=0.1,
        gt=0.0,
        description="An axis is in position when |target − measured| is below this, mm.",
    )
    settle_samples: int = Field(
        default=10,
        ge=1,
        description=(
            "Consecutive in-position samples (all axes) after the profile ends that count as"
            " arrived."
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
        min_length=AXIS_COUNT,
        max_length=AXIS_COUNT,
        description=(
            "Per channel +1 if positive duty raises the calibrated position, -1 if it lowers it."
        ),
    )
    velocity_lead_s: float = Field(
        default=0.08,
        ge=0.0,
        le=0.5,
        description=(
            "The velocity feed-forward is the profile velocity this far ahead, s (about the"
            " actuators' time constant), so the lagging actuator ramps in time and does not"
            " overshoot at the end of a move."
        ),
    )
    settle_filter_s: float = Field(
        default=0.025,
        ge=0.0,
        description=(
            "Time constant of the low-pass on |target − measured| used by the settle test, s,"
            " so sensor noise alone does not keep an axis 'moving' (0: unfiltered)."
        ),
    )
    slowdown_error_mm: float = Field(
        default=0.5,
        gt=0.0,
        description=(
            "When any axis trails its setpoint by more than this (mm), the whole profile is"
            " slowed down, so an actuator that cannot keep up (load, low supply) keeps the"
            " six axes coordinated instead of falling behind and winding up (inf: never)."
        ),
    )
    stall_error_mm: float = Field(
        default=2.0,
        gt=0.0,
        description=(
            "Tracking error (mm) at which the profile clock stops altogether; between"
            " slowdown_error_mm and this the profile speed falls linearly."
        ),
    )
    replan_gap_s: float = Field(
        default=0.1,
        gt=0.0,
        description=(
            "A gap in board time longer than this (s) resets the PIDs and re-plans the move"
            " from the measured positions (the board's watchdog has stopped the motors)."
        ),
    )

    @field_validator("duty_sign")
    @classmethod
    def _check_signs(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if any(s not in (1, -1) for s in v):
            raise ValueError("duty_sign entries must be +1 or -1")
        return v

    @field_validator("axis_gains")
    @classmethod
    def _check_axis_keys(cls, v: dict[int, PidGains]) -> dict[int, PidGains]:
        bad = [k for k in v if not 0 <= k < AXIS_COUNT]
        if bad:
            raise ValueError(f"axis_gains keys must be channels 0-{AXIS_COUNT - 1}, got {bad}")
        return v

    @model_validator(mode="after")
    def _check_range(self) -> ControlConfig:
        if not self.position_min_mm < self.position_max_mm:
            raise ValueError("position_min_mm must be below position_max_mm")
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
class ControlStatus:
    """A snapshot of the loop after its last sample.

    ``targets_mm``: the goal; ``setpoints_mm``: where the profile is now;
    ``errors_mm`` = setpoint − measured (what the PIDs see); ``target_errors_mm``
    = target − measured; ``in_position``: every filtered target error within the
    settle tolerance; ``time_scale``: speed of the profile clock (1 = as planned);
    ``move_end_s``: expected arrival in board time at the current scale 1.
    All ``None`` while idle.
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


class ControlLoop:
    """Six PIDs following a coordinated motion profile (see the module doc)."""

    def __init__(self, config: ControlConfig | None = None) -> None:
        self._config = config if config is not None else ControlConfig()
        cfg = self._config
        self._pids = [PidController(cfg.gains_for(i)) for i in range(AXIS_COUNT)]
        self._signs = tuple(float(s) for s in cfg.duty_sign)
        self._period = 1.0 / cfg.sample_rate_hz
        self._lead = cfg.velocity_lead_s
        self._mode: LoopMode = "idle"
        self._profile: MotionProfile | None = None
        self._targets: tuple[float, ...] | None = None
        self._setpoints: tuple[float, ...] | None = None
        self._measured: tuple[float, ...] | None = None
        self._duties: tuple[int, ...] = (0,) * AXIS_COUNT
        self._last_time: float | None = None
        # Profile clock: advances at `_rate` (≤ 1) times board time; slowed by tracking lag.
        self._ptime = 0.0
        self._clock_ref = 0.0
        self._rate = 1.0
        self._lag_mm = 0.0
        self._moving = False
        self._settle_count = 0
        self._settle_err: list[float] | None = None
        self._in_position = False
        self._samples = 0
        self._missed = 0
        self._overruns = 0
        self._refused = 0
        self._invalid = 0
        self._replans = 0
        self._err_max = [0.0] * AXIS_COUNT
        self._err_sq = [0.0] * AXIS_COUNT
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
        """True from :meth:`set_target` until the axes have settled at the target."""
        return self._moving

    @property
    def profile(self) -> MotionProfile | None:
        """The motion profile being followed (None when idle)."""
        return self._profile

    def reconfigure(self, config: ControlConfig) -> None:
        """Adopt a new configuration: gains change bumplessly, limits apply from the next move."""
        self._config = config
        for i, pid in enumerate(self._pids):
            pid.set_gains(config.gains_for(i))
        self._signs = tuple(float(s) for s in config.duty_sign)
        self._period = 1.0 / config.sample_rate_hz
        self._lead = config.velocity_lead_s

    def note_overrun(self, count: int = 1) -> None:
        """Count compute-deadline misses measured by the caller (host time)."""
        self._overruns += count

    def _reset_error_stats(self) -> None:
        self._err_max = [0.0] * AXIS_COUNT
        self._err_sq = [0.0] * AXIS_COUNT
        self._err_n = 0

    def _check_targets(self, positions_mm: Sequence[float]) -> tuple[float, ...]:
        if len(positions_mm) != AXIS_COUNT:
            raise UsageError(f"expected {AXIS_COUNT} target positions, got {len(positions_mm)}")
        lo, hi = self._config.position_min_mm, self._config.position_max_mm
        out = tuple(float(p) for p in positions_mm)
        for i, p in enumerate(out):
            if not lo <= p <= hi:
                raise TargetOutOfRangeError(
                    f"axis {i}: target {p:.3f} mm is outside {lo:g}…{hi:g} mm"
                )
        return out

    def _profile_time(self, now: float) -> float:
        dt = now - self._clock_ref
        return self._ptime + self._rate * dt if dt > 0.0 else self._ptime

    def _start_state(self, now: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Where a new profile starts: the current profile's state, or the measurement."""
        if self._profile is not None and self._mode != "idle":
            p, v = self._profile.sample(self._profile_time(now))
            r = self._rate
            return p, tuple(r * x for x in v)
        if self._measured is None or not all(math.isfinite(p) for p in self._measured):
            raise UsageError("no valid measurement yet: step() the loop before setting a target")
        return self._measured, (0.0,) * AXIS_COUNT

    def _begin(self, profile: MotionProfile, targets: tuple[float, ...]) -> None:
        if self._mode == "idle":
            for pid in self._pids:
                pid.reset()
        self._ptime = self._clock_ref = profile.start_time_s
        self._rate = 1.0
        self._lag_mm = 0.0
        self._profile = profile
        self._targets = targets
        self._mode = "moving"
        self._moving = True
        self._settle_count = 0
        self._settle_err = None
        self._in_position = False
        self._reset_error_stats()

    def set_target(self, positions_mm: Sequence[float], now: float) -> MotionProfile:
        """Move to six actuator positions (mm); re-targets smoothly when already moving.

        ``now`` is the current board time (the last sample's time is a good choice).
        Raises :class:`TargetOutOfRangeError` outside ``position_min_mm…position_max_mm``.
        """
        targets = self._check_targets(positions_mm)
        start, velocity = self._start_state(now)
        profile = MotionProfile.plan(start, targets, now, self._config.profile, velocity)
        self._begin(profile, targets)
        return profile

    def stop(self, now: float) -> None:
        """Controlled stop: decelerate every axis together at the limit and hold where it ends.

        When idle, hold the measured positions.
        """
        start, velocity = self._start_state(now)
        amax = self._config.profile.max_accel_mm_s2
        vpeak = max(abs(v) for v in velocity)
        t_stop = vpeak / amax
        goal = tuple(p + 0.5 * v * t_stop for p, v in zip(start, velocity, strict=True))
        profile = MotionProfile.plan(
            start, goal, now, self._config.profile, velocity, min_duration_s=t_stop
        )
        self._begin(profile, goal)

    def disable(self) -> None:
        """Go idle: duties 0 from the next sample, no target, PIDs reset."""
        self._mode = "idle"
        self._profile = None
        self._targets = None
        self._setpoints = None
        self._moving = False
        self._settle_count = 0
        self._settle_err = None
        self._in_position = False
        self._duties = (0,) * AXIS_COUNT
        for pid in self._pids:
            pid.reset()

    def restart_clock(self) -> None:
        """Forget the last sample's time: the next sample starts a new time base.

        For a new connection (a board that reset restarts its clock near 0): without this
        the loop would take the jump back as samples out of order and refuse them.
        """
        self._last_time = None
        self._measured = None

    def step(
        self, now: float, positions_mm: Sequence[float], *, lost_samples: int = 0
    ) -> tuple[int, ...]:
        """Process one telemetry sample; return the six duties (‰) to send in MOTOR."""
        if len(positions_mm) != AXIS_COUNT:
            raise UsageError(f"expected {AXIS_COUNT} positions, got {len(positions_mm)}")
        last = self._last_time
        gap = self._period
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
            if gap > self._config.replan_gap_s and self._mode != "idle":
                self._replan_after_gap(now, positions_mm)
        elif not math.isfinite(now):
            self._refused += 1
            return self._duties
        else:
            self._missed += lost_samples
        self._last_time = now
        self._samples += 1
        measured = tuple(positions_mm)
        self._measured = measured

        profile = self._profile
        if self._mode == "idle" or profile is None:
            self._duties = (0,) * AXIS_COUNT
            return self._duties

        ptime = self._ptime
        rate = self._rate
        if not profile.done(ptime):
            cfg = self._config
            lag = self._lag_mm
            slow = cfg.slowdown_error_mm
            if lag <= slow:
                target_rate = 1.0
            else:
                target_rate = 1.0 - (lag - slow) / (cfg.stall_error_mm - slow)
                target_rate = target_rate if target_rate > 0.0 else 0.0
            # Rate slewed so that v·dr/dt stays within the acceleration limit.
            max_dr = gap * cfg.profile.max_accel_mm_s2 / cfg.profile.max_speed_mm_s
            dr = target_rate - rate
            rate += max_dr if dr > max_dr else (-max_dr if dr < -max_dr else dr)
            self._rate = rate
        dt_clock = now - self._clock_ref
        if dt_clock > 0.0:
            ptime += rate * dt_clock
        self._ptime = ptime
        self._clock_ref = now
        done = profile.done(ptime)
        setpoints, velocities = profile.sample(ptime)
        self._setpoints = setpoints
        if not done:
            if self._lead > 0.0:
                velocities = profile.sample(ptime + self._lead * rate)[1]
            if rate != 1.0:
                velocities = tuple(rate * v for v in velocities)
        lag = 0.0
        targets = self._targets if self._targets is not None else setpoints
        duties = []
        in_position = True
        tol = self._config.settle_tolerance_mm
        err_max = self._err_max
        err_sq = self._err_sq
        settle = self._settle_err
        if settle is None:
            settle = self._settle_err = [math.inf] * AXIS_COUNT
        tau = self._config.settle_filter_s
        alpha = gap / (tau + gap) if gap < math.inf else 1.0
        for i in range(AXIS_COUNT):
            m = measured[i]
            if m - m != 0.0:  # NaN or inf: no drive on this axis
                self._invalid += 1
                duties.append(0)
                in_position = False
                continue
            sp = setpoints[i]
            u = self._pids[i].step(sp, m, now, velocities[i]) * self._signs[i]
            d = round(u)
            duties.append(1000 if d > 1000 else (-1000 if d < -1000 else d))
            e = sp - m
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

        if done:
            if self._mode == "moving":
                self._mode = "holding"
            if self._moving:
                self._settle_count = self._settle_count + 1 if in_position else 0
                if self._settle_count >= self._config.settle_samples:
                    self._moving = False
        self._duties = tuple(duties)
        return self._duties

    def _replan_after_gap(self, now: float, positions_mm: Sequence[float]) -> None:
        self._replans += 1
        # Derivative and slew state are stale; the integral (the static load) is not.
        for pid in self._pids:
            pid.reset(integral=pid.integral)
        if (
            self._mode != "moving"
            or self._targets is None
            or not all(math.isfinite(p) for p in positions_mm)
        ):
            return
        start = tuple(float(p) for p in positions_mm)
        profile = MotionProfile.plan(start, self._targets, now, self._config.profile)
        self._profile = profile
        self._ptime = self._clock_ref = now
        self._rate = 1.0
        self._lag_mm = 0.0
        self._mode = "moving"
        self._settle_count = 0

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
        profile = self._profile if self._mode != "idle" else None
        return ControlStatus(
            time_s=self._last_time if self._last_time is not None else math.nan,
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
            stalled=self._mode == "moving" and self._rate <= STALLED_TIME_SCALE,
            move_start_s=profile.start_time_s if profile is not None else None,
            move_end_s=(
                self._clock_ref + max(profile.end_time_s - self._ptime, 0.0)
                if profile is not None
                else None
            ),
            stats=stats,
        )
