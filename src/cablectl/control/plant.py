"""A small deterministic actuator + SoftPot model for closed-loop tests of the controller.

Not the emulator (that has a richer model); just enough physics to tune and test
:class:`~cablectl.control.loop.ControlLoop`:

* **Actuator** (per axis): the commanded speed is a function of duty with a
  static deadband — ``|d| ≤ deadband`` does not move; above it the speed rises
  linearly to ``max_speed_mm_s × speed_scale`` at full duty (``rescaled``) or
  jumps to ``max_speed_mm_s × d/1000`` (``rescaled=False``). The actual speed
  follows with a first-order lag ``time_constant_s`` (integrated exactly for a
  piecewise-constant duty). A load is modelled as ``disturbance_duty``, a duty
  offset (a load pushing the actuator is equivalent to duty). End stops at 0
  and ``stroke_mm`` stop the motion.
* **Sensor**: a SoftPot over ``active_length_mm`` read by a 10-bit ADC:
  ``oversample`` conversions, each with Gaussian noise ``noise_counts`` and
  rounded to a whole count, averaged and reported ×16 rounded to an integer raw
  unit (1/16 count), like the firmware; an optional sinusoidal nonlinearity of
  ``nonlinearity_mm`` amplitude.
* :class:`ClosedLoopSim` runs a loop against them at the board's sample rate with
  board time in µs, a command latency, and optional telemetry loss.

All randomness comes from a seeded ``numpy.random.Generator``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cablectl.control.calibration import (
    NOMINAL_ACTIVE_LENGTH_MM,
    NOMINAL_POSITION_AT_RAW_ZERO_MM,
    RAW_FULL_SCALE,
    Calibration,
)

__all__ = [
    "ActuatorBank",
    "ActuatorParams",
    "ClosedLoopSim",
    "SensorParams",
    "SimTrace",
    "SoftPotBank",
]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ActuatorParams:
    """Parameters of one modelled linear actuator."""

    max_speed_mm_s: float = 5.7
    time_constant_s: float = 0.05
    deadband_duty: float = 60.0
    speed_scale: float = 1.0
    rescaled: bool = True
    stroke_mm: float = 150.0

    def commanded_speed_mm_s(self, duty: float) -> float:
        """Steady-state speed at a constant duty (‰), mm/s."""
        mag = min(abs(duty), 1000.0)
        if mag <= self.deadband_duty:
            return 0.0
        if self.rescaled:
            frac = (mag - self.deadband_duty) / (1000.0 - self.deadband_duty)
        else:
            frac = mag / 1000.0
        return math.copysign(self.max_speed_mm_s * self.speed_scale * frac, duty)


@dataclass(frozen=True, slots=True)
class SensorParams:
    """Parameters of one modelled SoftPot + ADC channel."""

    noise_counts: float = 0.5
    oversample: int = 4
    nonlinearity_mm: float = 0.0
    nonlinearity_periods: float = 1.5
    active_length_mm: float = NOMINAL_ACTIVE_LENGTH_MM
    position_at_strip_start_mm: float = NOMINAL_POSITION_AT_RAW_ZERO_MM

    def strip_mm(self, position_mm: float) -> float:
        """Contact point along the strip for an actuator position (with the nonlinearity)."""
        s = position_mm - self.position_at_strip_start_mm
        if self.nonlinearity_mm:
            s += self.nonlinearity_mm * math.sin(
                2.0 * math.pi * self.nonlinearity_periods * s / self.active_length_mm
            )
        return s


class ActuatorBank:
    """Six (or any number of) actuators; state is position and velocity in mm, mm/s."""

    def __init__(
        self, params: Sequence[ActuatorParams], positions_mm: Sequence[float] | None = None
    ) -> None:
        self.params = tuple(params)
        n = len(self.params)
        self.positions_mm: list[float] = (
            [75.0] * n if positions_mm is None else [float(p) for p in positions_mm]
        )
        self.velocities_mm_s: list[float] = [0.0] * n
        self.disturbance_duty: list[float] = [0.0] * n

    def advance(self, duties: Sequence[float], dt: float) -> None:
        """Apply constant ``duties`` (‰) for ``dt`` seconds."""
        if dt <= 0.0:
            return
        for i, prm in enumerate(self.params):
            target = prm.commanded_speed_mm_s(duties[i] + self.disturbance_duty[i])
            v = self.velocities_mm_s[i]
            decay = math.exp(-dt / prm.time_constant_s)
            p = (
                self.positions_mm[i]
                + target * dt
                + (v - target) * prm.time_constant_s * (1.0 - decay)
            )
            v = target + (v - target) * decay
            if p <= 0.0:
                p, v = 0.0, max(v, 0.0) if target > 0.0 else 0.0
            elif p >= prm.stroke_mm:
                p, v = prm.stroke_mm, min(v, 0.0) if target < 0.0 else 0.0
            self.positions_mm[i] = p
            self.velocities_mm_s[i] = v


class SoftPotBank:
    """SoftPot sensors read through the board's oversampling ADC."""

    def __init__(self, params: Sequence[SensorParams], rng: np.random.Generator) -> None:
        self.params = tuple(params)
        self.rng = rng

    def read_raw(self, positions_mm: Sequence[float]) -> list[int]:
        """One telemetry reading per channel, raw units (0…16368)."""
        out = []
        counts_max = RAW_FULL_SCALE / 16
        for prm, p in zip(self.params, positions_mm, strict=True):
            counts = prm.strip_mm(p) / prm.active_length_mm * counts_max
            noisy = counts + prm.noise_counts * self.rng.standard_normal(prm.oversample)
            conv = np.clip(np.rint(noisy), 0.0, counts_max)
            out.append(round(16.0 * float(conv.mean())))
        return out


class Loop(Protocol):
    """What :class:`ClosedLoopSim` needs of a controller."""

    def step(
        self, now: float, positions_mm: Sequence[float], *, lost_samples: int = 0
    ) -> tuple[int, ...]:
        """One control cycle."""
        ...


@dataclass(slots=True)
class SimTrace:
    """Per-sample record of a simulation (numpy arrays, one row per telemetry sample)."""

    time_s: FloatArray
    true_mm: FloatArray
    measured_mm: FloatArray
    duty: FloatArray


@dataclass(slots=True)
class ClosedLoopSim:
    """Run a loop against the model: telemetry every period, MOTOR applied after a latency."""

    loop: Loop
    actuators: ActuatorBank
    sensors: SoftPotBank
    calibration: Calibration = field(default_factory=Calibration.nominal)
    sample_rate_hz: float = 200.0
    latency_s: float = 0.002
    drop_probability: float = 0.0
    board_time_us: int = 1_000_000
    duties: list[float] = field(default_factory=lambda: [0.0] * 6)
    _pending_lost: int = 0

    def run(self, duration_s: float, on_sample: Callable[[float], None] | None = None) -> SimTrace:
        """Simulate ``duration_s`` of board time; ``on_sample(now)`` runs before each step."""
        period_us = round(1e6 / self.sample_rate_hz)
        latency = min(self.latency_s, period_us * 1e-6)
        steps = round(duration_s * 1e6 / period_us)
        n = len(self.actuators.params)
        times = np.empty(steps)
        true = np.empty((steps, n))
        meas = np.empty((steps, n))
        duty = np.empty((steps, n))
        for k in range(steps):
            now = self.board_time_us * 1e-6
            if on_sample is not None:
                on_sample(now)
            raw = self.sensors.read_raw(self.actuators.positions_mm)
            positions = self.calibration.raw_to_mm(raw)
            times[k] = now
            true[k] = self.actuators.positions_mm
            meas[k] = positions
            dropped = self.drop_probability > 0.0 and (
                self.sensors.rng.random() < self.drop_probability
            )
            if dropped:
                self._pending_lost += 1
                self.actuators.advance(self.duties, period_us * 1e-6)
            else:
                new = self.loop.step(now, positions, lost_samples=self._pending_lost)
                self._pending_lost = 0
                self.actuators.advance(self.duties, latency)
                self.duties = [float(d) for d in new]
                self.actuators.advance(self.duties, period_us * 1e-6 - latency)
            duty[k] = self.duties
            self.board_time_us += period_us
        return SimTrace(time_s=times, true_mm=true, measured_mm=meas, duty=duty)
