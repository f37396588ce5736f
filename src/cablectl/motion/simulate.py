"""Closed-loop runs of :class:`~cablectl.control.loop.ControlLoop` on a simulated robot.

Sans-I/O: board time is stepped, never read. Two plants share one small interface
(:class:`SimPlant`): the control core's model (:mod:`cablectl.control.plant`) and the
emulator's physics (:class:`cablectl.emulator.plant.Plant`: PWM quantisation, pull
load, SoftPot nonlinearity), the latter read through a calibration fitted to its
noise-free, unquantised track, as a bench-calibrated robot would be. Every figure
comes from the *true* actuator positions. Used by the tests, ``benchmarks/bench_motion.py`` and
``cablectl tune --simulate``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from cablectl.control.calibration import AxisCalibration, Calibration
from cablectl.control.loop import ControlLoop
from cablectl.control.plant import ActuatorBank, ActuatorParams, SensorParams, SoftPotBank

__all__ = [
    "ControlPlant",
    "EmulatedPlant",
    "MoveFigures",
    "SimPlant",
    "SimRun",
    "WiperTrack",
    "bench_calibration",
    "measure_move",
    "run_closed_loop",
]

FloatArray = npt.NDArray[np.float64]


class SimPlant(Protocol):
    """Six actuators with sensors, advanced in board time."""

    def apply(self, duties: Sequence[int]) -> None:
        """Set the six duties (‰) from now on."""
        ...

    def advance(self, dt_s: float) -> None:
        """Advance the physics by ``dt_s``."""
        ...

    def read_mm(self) -> tuple[float, ...]:
        """One telemetry reading, already calibrated to mm."""
        ...

    def true_mm(self) -> tuple[float, ...]:
        """The true actuator positions, mm."""
        ...


class ControlPlant:
    """The control core's actuator + SoftPot model (:mod:`cablectl.control.plant`)."""

    def __init__(
        self,
        params: Sequence[ActuatorParams] | None = None,
        start_mm: Sequence[float] | None = None,
        *,
        seed: int = 0,
        sensor: SensorParams | None = None,
    ) -> None:
        sized = params if params is not None else start_mm
        axes = 6 if sized is None else len(sized)
        prm = list(params) if params is not None else [ActuatorParams()] * axes
        self.bank = ActuatorBank(prm, start_mm)
        self.sensors = SoftPotBank([sensor or SensorParams()] * axes, np.random.default_rng(seed))
        self.calibration = Calibration.nominal(axes)
        self._duties = [0.0] * axes

    def apply(self, duties: Sequence[int]) -> None:
        """Set the duties."""
        self._duties = [float(d) for d in duties]

    def advance(self, dt_s: float) -> None:
        """Advance the actuators."""
        self.bank.advance(self._duties, dt_s)

    def read_mm(self) -> tuple[float, ...]:
        """A noisy quantised reading through the nominal calibration."""
        return self.calibration.raw_to_mm(self.sensors.read_raw(self.bank.positions_mm))

    def true_mm(self) -> tuple[float, ...]:
        """True positions."""
        return tuple(self.bank.positions_mm)


class EmulatedPlant:
    """The emulator's physics (:class:`cablectl.emulator.plant.Plant`), stepped directly."""

    def __init__(
        self,
        start_mm: Sequence[float] | None = None,
        *,
        seed: int = 0,
        oversample: int = 4,
        calibrated: bool = True,
    ) -> None:
        from cablectl.emulator.params import EmulatorParams
        from cablectl.emulator.plant import Plant

        params = EmulatorParams(seed=seed)
        self.plant = Plant(params)
        if start_mm is not None:
            self.plant.actuators.set_positions_mm(list(start_mm))
        self.oversample = oversample
        if calibrated:
            # As a bench calibration that averages many dithered readings would: fit each
            # axis to the track's noise-free, unquantised response.
            self.calibration = bench_calibration(self.plant.sensors)
        else:
            self.calibration = Calibration.nominal()

    def apply(self, duties: Sequence[int]) -> None:
        """Set the motor duties (as the firmware would, after its direction mapping)."""
        self.plant.apply([int(d) for d in duties])

    def advance(self, dt_s: float) -> None:
        """Advance the mechanics."""
        self.plant.step(dt_s)

    def read_mm(self) -> tuple[float, ...]:
        """A reading of the six SoftPots through the calibration."""
        return self.calibration.raw_to_mm(self.plant.read(self.oversample))

    def true_mm(self) -> tuple[float, ...]:
        """True rod positions."""
        return self.plant.actuators.positions_mm


def bench_calibration(sensors: WiperTrack, channels: int = 6) -> Calibration:
    """Each SoftPot track (``channels`` of them) fitted to its noise-free response (0…150 mm).

    What a bench calibration that averages many dithered readings would give.
    """
    from cablectl.emulator.params import ADC_COUNTS_MAX, RAW_PER_COUNT

    ref = np.linspace(0.0, 150.0, 301)
    full = ADC_COUNTS_MAX * RAW_PER_COUNT
    return Calibration(
        axes=tuple(
            AxisCalibration.fit(
                [sensors.wiper_fraction(i, float(p)) * full for p in ref], ref, segments=60
            )
            for i in range(channels)
        )
    )


class WiperTrack(Protocol):
    """Sensors whose noise-free wiper fraction at a position is known."""

    def wiper_fraction(self, channel: int, position_mm: float) -> float:
        """Wiper voltage as a fraction of the supply at ``position_mm``."""
        ...


@dataclass(slots=True)
class SimRun:
    """Per-sample record: board time, true and measured positions, duties."""

    time_s: FloatArray
    true_mm: FloatArray
    measured_mm: FloatArray
    duty: FloatArray
    moving: npt.NDArray[np.bool_]


def run_closed_loop(
    loop: ControlLoop,
    plant: SimPlant,
    duration_s: float,
    *,
    start_time_s: float,
    rate_hz: float = 200.0,
    latency_s: float = 0.002,
    on_sample: Callable[[float], None] | None = None,
) -> SimRun:
    """Telemetry every period; the loop's duties reach the motors ``latency_s`` later.

    ``on_sample(now)`` runs before each sample is given to the loop (to command moves).
    """
    period = 1.0 / rate_hz
    steps = round(duration_s * rate_hz)
    times = np.empty(steps)
    true = np.empty((steps, 6))
    meas = np.empty((steps, 6))
    duty = np.empty((steps, 6))
    moving = np.empty(steps, dtype=bool)
    latency = min(latency_s, period)
    for k in range(steps):
        now = start_time_s + k * period
        if on_sample is not None:
            on_sample(now)
        measured = plant.read_mm()
        times[k] = now
        true[k] = plant.true_mm()
        meas[k] = measured
        out = loop.step(now, measured)
        plant.advance(latency)
        plant.apply(out)
        plant.advance(period - latency)
        duty[k] = out
        moving[k] = loop.moving
    return SimRun(times, true, meas, duty, moving)


@dataclass(frozen=True, slots=True)
class MoveFigures:
    """One point-to-point move measured on the true positions."""

    travel_mm: float
    physical_min_s: float
    """Largest travel / rated speed."""
    in_tolerance_s: float
    """From the command until every axis is within ``tolerance_mm`` of its goal for good."""
    arrived_s: float
    """From the command until the loop reports the move arrived (``moving`` false)."""
    overshoot_mm: float
    """Largest excursion of a moving axis beyond its goal."""
    final_error_mm: float

    @property
    def ratio(self) -> float:
        """``arrived_s`` / ``physical_min_s``."""
        return self.arrived_s / self.physical_min_s


def measure_move(
    loop: ControlLoop,
    plant: SimPlant,
    goal_mm: Sequence[float],
    *,
    now: float,
    rated_speed_mm_s: float = 5.7,
    tolerance_mm: float = 0.1,
    extra_s: float = 1.5,
    rate_hz: float = 200.0,
) -> tuple[MoveFigures, SimRun]:
    """Command ``goal_mm`` at ``now`` (the loop's last sample time) and measure the move."""
    start = np.asarray(plant.true_mm())
    goal = np.asarray(goal_mm, dtype=float)
    travel = float(np.abs(goal - start).max())
    t_min = travel / rated_speed_mm_s
    loop.set_target(list(goal_mm), now)
    run = run_closed_loop(
        loop, plant, 1.2 * t_min + extra_s, start_time_s=now + 1.0 / rate_hz, rate_hz=rate_hz
    )
    err = np.abs(run.true_mm - goal).max(axis=1)
    outside = np.nonzero(err > tolerance_mm)[0]
    if outside.size == 0:
        t_in = 0.0
    elif outside[-1] + 1 < err.size:
        t_in = float(run.time_s[outside[-1] + 1] - now)
    else:
        t_in = math.inf
    still = np.nonzero(run.moving)[0]
    if still.size == 0:
        t_arr = float(run.time_s[0] - now)
    elif still[-1] + 1 < run.moving.size:
        t_arr = float(run.time_s[still[-1] + 1] - now)
    else:
        t_arr = math.inf
    direction = np.sign(goal - start)
    moved = np.abs(goal - start) > 1e-9
    beyond = (run.true_mm - goal) * direction
    over = float(max(beyond[:, moved].max(initial=0.0), 0.0)) if moved.any() else 0.0
    figures = MoveFigures(
        travel_mm=travel,
        physical_min_s=t_min,
        in_tolerance_s=t_in,
        arrived_s=t_arr,
        overshoot_mm=over,
        final_error_mm=float(err[-1]),
    )
    return figures, run
