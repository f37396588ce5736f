"""One PID position controller per actuator, in ‰ of full duty.

Units: the error is in mm (setpoint − measurement), the output in ‰ of full
duty (−1000…+1000), time in seconds of *board* time passed in by the caller.
So ``kp`` is ‰/mm, ``ki`` is ‰/(mm·s), ``kd`` is ‰·s/mm and ``ff_gain`` is
‰ per mm/s.

The control law, evaluated once per sample with ``dt = now − previous now``::

    e      = setpoint − measurement
    rate   = low-pass(Δmeasurement / dt, derivative_filter_s)   # mm/s, first order
    P      = kp · e
    D      = kd · (velocity_ff − rate)   # the setpoint never enters: no kick on steps
    FF     = ff_gain · velocity_ff
    DB     = ± deadband_duty, in the sign of P+I+D+FF, when |e| > deadband_error_mm
             or the profile is moving (|velocity_ff| ≥ 0.2 mm/s)
    v      = P + I + D + FF + DB
    u      = slew-limit(clamp(v, ±output_limit))
    I     += (ki · e + (u − v) / Tt) · dt     # back-calculation, or
    I     += ki · e · dt  unless saturated and e pushes further  # conditional
    I      = clamp(I, ±integral_limit)
    (I is updated only at standstill, velocity_ff = 0, unless integrate_in_motion)

The derivative acts on the measured rate, relative to the profile's own velocity
``velocity_ff`` (zero for a plain setpoint): a step of the setpoint changes only
``P``, and while a profile moves at a steady speed ``D`` does not brake against
it. The integrator stores ``I`` in ‰ (it accumulates ``ki · e``), so a change of
``ki`` never makes the output jump; :meth:`PidController.set_gains` additionally
moves the change of the other terms into ``I`` (bumpless transfer).

Why the integrator rests while the profile moves (default): with velocity
feed-forward the tracking error during a move is the actuator's lag, not a
steady load; integrating it winds ``I`` up — worst when an actuator runs at its
speed limit — and the move then overshoots its target. ``I`` keeps the value it
had at standstill (the static load) and resumes as the profile arrives.

The defaults are tuned (``tests/control/test_control_closed_loop.py``) for the
prototype's actuators: 5.7 mm/s at full duty, a static deadband of 5–8 % duty,
time constant 30–80 ms, ±5 % speed spread, at 200–500 Hz.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["AntiWindup", "PidController", "PidGains"]

AntiWindup = Literal["back_calculation", "conditional"]

_CRAWL_MM_S = 0.2  # profile speeds below this get the deadband offset only as at standstill
#: The time step the observer's ``measurement_gain`` is stated for, s (one sample at 200 Hz).
OBSERVER_STEP_S = 0.005


class PidGains(BaseModel):
    """Gains and limits of one axis's position PID (error in mm, output in ‰ of full duty)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kp: float = Field(default=1000.0, ge=0.0, description="Proportional gain, ‰ per mm of error.")
    ki: float = Field(
        default=1500.0, ge=0.0, description="Integral gain, ‰ per (mm·s) of accumulated error."
    )
    kd: float = Field(
        default=15.0,
        ge=0.0,
        description=(
            "Derivative gain, ‰ per mm/s, acting on (profile velocity − measured rate), never on"
            " the setpoint itself."
        ),
    )
    derivative_filter_s: float = Field(
        default=0.02,
        gt=0.0,
        description="Time constant of the first-order low-pass on the measured rate, s.",
    )
    output_limit: float = Field(
        default=1000.0, gt=0.0, le=1000.0, description="Largest |output|, ‰ of full duty."
    )
    slew_limit_per_s: float = Field(
        default=200000.0,
        gt=0.0,
        description=(
            "Largest rate of change of the output, ‰ per second (inf: no limit). The default"
            " lets a follower reverse from full duty within 10 ms, as the lead axis does when"
            " a time-optimal move brakes."
        ),
    )
    integral_limit: float = Field(
        default=700.0, ge=0.0, description="Largest |integral term|, ‰ of full duty."
    )
    anti_windup: AntiWindup = Field(
        default="conditional",
        description=(
            "'back_calculation': the integrator is driven back by (saturated − unsaturated"
            " output)/tracking_time_s; 'conditional': it stops integrating while the output is"
            " saturated and the error pushes further into saturation."
        ),
    )
    tracking_time_s: float | None = Field(
        default=None,
        gt=0.0,
        description=(
            "Back-calculation tracking time constant, s. Omitted: √(kd/ki), or kp/ki when"
            " kd = 0 (as control_toolbox)."
        ),
    )
    integrate_in_motion: bool = Field(
        default=False,
        description=(
            "Also integrate while the profile moves (velocity_ff ≠ 0). Off: the integrator"
            " keeps its value during moves and acts at standstill, so tracking lag (or an"
            " actuator running at its speed limit) cannot wind it up before the target."
        ),
    )
    deadband_duty: float = Field(
        default=40.0,
        ge=0.0,
        le=1000.0,
        description=(
            "Duty offset, ‰, added in the direction of the demanded motion to overcome the"
            " actuator's static deadband (keep it at or below the smallest real deadband)."
        ),
    )
    deadband_error_mm: float = Field(
        default=0.08,
        ge=0.0,
        description=(
            "The deadband offset is applied only while |error| exceeds this, mm (or while the"
            " profile moves), so it does not chatter on sensor noise at rest."
        ),
    )
    measurement_gain: float = Field(
        default=0.3,
        gt=0.0,
        le=1.0,
        description=(
            "Gain of the α–β observer that filters the measurement the P and D terms see (1:"
            " the raw reading), per 5 ms of board time. Below 1 the position is predicted"
            " with the filtered rate and corrected by this fraction of the innovation: sensor"
            " noise shrinks, a steady motion is tracked without lag. A longer gap between"
            " samples (a lossy link, another rate) compounds it, so that the observer's time"
            " constants are the same in seconds whatever gets through."
        ),
    )
    ff_gain: float = Field(
        default=1000.0 / 5.7,
        ge=0.0,
        description="Velocity feed-forward, ‰ per mm/s of profile velocity (1000/5.7 inverts"
        " a 5.7 mm/s actuator).",
    )

    def effective_tracking_time_s(self) -> float:
        """Return the back-calculation time constant actually used, s (inf without ki)."""
        if self.tracking_time_s is not None:
            return self.tracking_time_s
        if self.ki <= 0.0:
            return math.inf
        if self.kd > 0.0:
            return math.sqrt(self.kd / self.ki)
        if self.kp > 0.0:
            return self.kp / self.ki
        return math.inf


class PidController:
    """A discrete PID with filtered derivative on the measurement, anti-windup and slew limit.

    Pure code: ``now`` is the board time of the sample in seconds. The first
    step after construction or :meth:`reset` only initialises the derivative
    and time base (no integration, no derivative, no slew limit). A step with
    ``dt ≤ 0`` or any non-finite input changes nothing, returns the previous
    output and is counted in :attr:`guarded_steps`.
    """

    __slots__ = (
        "_aw_back_calc",
        "_d_alpha_tf",
        "_db_duty",
        "_db_err",
        "_ff",
        "_gains",
        "_guarded",
        "_ilim",
        "_imotion",
        "_integral",
        "_kd",
        "_keep_pos",
        "_keep_rate",
        "_ki",
        "_kp",
        "_last_error",
        "_last_meas",
        "_last_now",
        "_last_vff",
        "_mgain",
        "_olim",
        "_output",
        "_rate",
        "_slew",
        "_tt",
    )

    def __init__(self, gains: PidGains | None = None) -> None:
        self._gains = gains if gains is not None else PidGains()
        self._guarded = 0
        self._load_gains(self._gains)
        self.reset()

    def _load_gains(self, g: PidGains) -> None:
        # Copied into plain floats: attribute reads on a pydantic model are slower.
        self._kp = g.kp
        self._ki = g.ki
        self._kd = g.kd
        self._d_alpha_tf = g.derivative_filter_s
        self._olim = g.output_limit
        self._slew = g.slew_limit_per_s
        self._ilim = g.integral_limit
        self._imotion = g.integrate_in_motion
        self._aw_back_calc = g.anti_windup == "back_calculation"
        self._tt = g.effective_tracking_time_s()
        self._db_duty = g.deadband_duty
        self._db_err = g.deadband_error_mm
        self._ff = g.ff_gain
        self._mgain = g.measurement_gain
        # What the α–β observer keeps of its prediction per OBSERVER_STEP_S: 1 − α, and 1 − β
        # with the steady-state α–β relation β = α²/(2 − α).
        self._keep_pos = 1.0 - g.measurement_gain
        self._keep_rate = 1.0 - g.measurement_gain**2 / (2.0 - g.measurement_gain)

    @property
    def gains(self) -> PidGains:
        """The gains in use."""
        return self._gains

    @property
    def output(self) -> float:
        """The last output, ‰."""
        return self._output

    @property
    def integral(self) -> float:
        """The integral term, ‰."""
        return self._integral

    @property
    def last_error(self) -> float:
        """The error of the last accepted step, mm."""
        return self._last_error

    @property
    def guarded_steps(self) -> int:
        """Number of steps refused because dt ≤ 0 or an input was not finite."""
        return self._guarded

    def reset(self, integral: float = 0.0) -> None:
        """Forget all state (output 0); optionally preload the integral term, ‰."""
        self._integral = max(-self._ilim, min(self._ilim, integral))
        self._output = 0.0
        self._rate = 0.0
        self._last_meas = math.nan
        self._last_now = math.nan
        self._last_error = 0.0
        self._last_vff = 0.0

    def _terms_without_integral(self, error: float, vff: float) -> float:
        demand = self._kp * error + self._kd * (vff - self._rate) + self._ff * vff
        # An axis the profile moves only crawling (a follower that barely travels) is treated
        # as standing: flipping the offset's sign with every zero crossing of the demand
        # would only buzz the motor.
        if self._db_duty > 0.0 and (abs(vff) >= _CRAWL_MM_S or abs(error) > self._db_err):
            total = demand + self._integral
            if total > 0.0:
                demand += self._db_duty
            elif total < 0.0:
                demand -= self._db_duty
        return demand

    def set_gains(self, gains: PidGains, *, bumpless: bool = True) -> None:
        """Use new gains from the next step on.

        With ``bumpless`` the integral term absorbs the change of the other terms
        at the last error, so the output does not jump (within the integral limit).
        """
        before = self._terms_without_integral(self._last_error, self._last_vff)
        self._gains = gains
        self._load_gains(gains)
        if bumpless and not math.isnan(self._last_now):
            after = self._terms_without_integral(self._last_error, self._last_vff)
            self._integral += before - after
        self._integral = max(-self._ilim, min(self._ilim, self._integral))

    def step(
        self, setpoint: float, measurement: float, now: float, velocity_ff: float = 0.0
    ) -> float:
        """Advance one sample and return the output, ‰ (setpoint and measurement in mm)."""
        if not (
            math.isfinite(setpoint)
            and math.isfinite(measurement)
            and math.isfinite(now)
            and math.isfinite(velocity_ff)
        ):
            self._guarded += 1
            return self._output
        error = setpoint - measurement
        last_now = self._last_now
        first = math.isnan(last_now)
        if first:
            dt = 0.0
        else:
            dt = now - last_now
            if not dt > 0.0:
                self._guarded += 1
                return self._output
            if self._mgain < 1.0:
                # Gains per OBSERVER_STEP_S compounded over dt: with per-sample gains, a link
                # that lets one sample in seven through made the rate 7x slower to follow
                # (0.7 s): the axes overshot and limit-cycled by ±1.7 mm at the target.
                steps = dt * (1.0 / OBSERVER_STEP_S)
                alpha = 1.0 - self._keep_pos**steps
                beta = 1.0 - self._keep_rate**steps
                predicted = self._last_meas + self._rate * dt
                innovation = measurement - predicted
                measurement = predicted + alpha * innovation
                error = setpoint - measurement
                self._rate += beta * innovation / dt
            else:
                raw_rate = (measurement - self._last_meas) / dt
                self._rate += (dt / (self._d_alpha_tf + dt)) * (raw_rate - self._rate)
        self._last_now = now
        self._last_meas = measurement
        self._last_error = error
        self._last_vff = velocity_ff

        integral = self._integral
        v = self._terms_without_integral(error, velocity_ff) + integral
        olim = self._olim
        u = olim if v > olim else (-olim if v < -olim else v)
        if not first:
            max_step = self._slew * dt
            prev = self._output
            if u > prev + max_step:
                u = prev + max_step
            elif u < prev - max_step:
                u = prev - max_step
            ki = self._ki
            if ki > 0.0 and (velocity_ff == 0.0 or self._imotion):
                if self._aw_back_calc:
                    k = dt / self._tt
                    integral += ki * error * dt + (u - v) * (k if k < 1.0 else 1.0)
                elif u == v or (error > 0.0) != (v > u):
                    integral += ki * error * dt
                ilim = self._ilim
                self._integral = (
                    ilim if integral > ilim else (-ilim if integral < -ilim else integral)
                )
        self._output = u
        return u
