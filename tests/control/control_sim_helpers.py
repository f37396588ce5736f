"""Closed-loop helpers for the control tests: run a move on the plant model and measure it.

Every figure is computed from the *true* plant positions (not from the loop's own view),
so the tests check the physics the controller produced.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cablectl.control.calibration import Calibration
from cablectl.control.loop import ControlConfig, ControlLoop
from cablectl.control.plant import (
    ActuatorBank,
    ActuatorParams,
    ClosedLoopSim,
    SensorParams,
    SimTrace,
    SoftPotBank,
)

RATE_HZ = 200.0
FULL_SPEED_MM_S = 5.7
TOLERANCE_MM = 0.2


@dataclass
class MoveResult:
    """What one closed-loop move did."""

    physical_min_s: float
    time_to_target_s: float
    overshoot_mm: float
    hold_deviation_mm: float
    final_error_mm: float
    settled_after_s: float | None
    trace: SimTrace
    loop: ControlLoop
    moving_flags: list[bool] = field(default_factory=list)

    @property
    def time_ratio(self) -> float:
        return self.time_to_target_s / self.physical_min_s


def make_sim(
    params: Sequence[ActuatorParams],
    start_mm: Sequence[float],
    *,
    seed: int,
    noise_counts: float = 0.5,
    sensor: SensorParams | None = None,
    calibration: Calibration | None = None,
    config: ControlConfig | None = None,
    drop_probability: float = 0.0,
    rate_hz: float = RATE_HZ,
) -> tuple[ClosedLoopSim, ControlLoop, ActuatorBank]:
    rng = np.random.default_rng(seed)
    bank = ActuatorBank(params, start_mm)
    sensors = SoftPotBank([sensor or SensorParams(noise_counts=noise_counts)] * 6, rng)
    loop = ControlLoop(config or ControlConfig(sample_rate_hz=rate_hz))
    sim = ClosedLoopSim(
        loop,
        bank,
        sensors,
        calibration=calibration or Calibration.nominal(),
        sample_rate_hz=rate_hz,
        drop_probability=drop_probability,
    )
    return sim, loop, bank


def measure_move(
    sim: ClosedLoopSim,
    loop: ControlLoop,
    start_mm: Sequence[float],
    goal_mm: Sequence[float],
    *,
    extra_s: float = 1.5,
) -> MoveResult:
    """Command ``goal_mm`` now and run until 10 % past the physical minimum + ``extra_s``."""
    start = np.asarray(start_mm, dtype=float)
    goal = np.asarray(goal_mm, dtype=float)
    distance = np.abs(goal - start)
    physical_min = float(distance.max()) / FULL_SPEED_MM_S
    t_command = loop.status().time_s
    loop.set_target(list(goal_mm), t_command)
    flags: list[bool] = []
    trace = sim.run(1.1 * physical_min + extra_s, on_sample=lambda _now: flags.append(loop.moving))
    flags.append(loop.moving)
    err = np.abs(trace.true_mm - goal)
    worst = err.max(axis=1)
    outside = np.nonzero(worst >= TOLERANCE_MM)[0]
    if outside.size == 0:
        t_in = 0.0
    elif outside[-1] + 1 < worst.size:
        t_in = float(trace.time_s[outside[-1] + 1] - t_command)
    else:
        t_in = float("inf")
    moved = distance > 0
    direction = np.sign(goal - start)
    beyond = (trace.true_mm - goal) * direction
    overshoot = float(max(beyond[:, moved].max(initial=0.0), 0.0)) if moved.any() else 0.0
    hold_dev = float(err[:, ~moved].max(initial=0.0))
    # flags[k] is the flag before sample k is processed, i.e. after sample k−1.
    settled = None
    for k in range(1, len(flags)):
        if not flags[k] and all(not f for f in flags[k:]):
            settled = float(trace.time_s[k - 1] - t_command)
            break
    return MoveResult(
        physical_min_s=physical_min,
        time_to_target_s=t_in,
        overshoot_mm=overshoot,
        hold_deviation_mm=hold_dev,
        final_error_mm=float(worst[-1]),
        settled_after_s=settled,
        trace=trace,
        loop=loop,
        moving_flags=flags,
    )


def run_move(
    params: Sequence[ActuatorParams],
    start_mm: Sequence[float],
    goal_mm: Sequence[float],
    *,
    seed: int = 0,
    extra_s: float = 1.5,
    **kw: object,
) -> MoveResult:
    sim, loop, _ = make_sim(params, start_mm, seed=seed, **kw)  # type: ignore[arg-type]
    sim.run(0.1)  # a few idle samples: the loop learns where it is
    return measure_move(sim, loop, start_mm, goal_mm, extra_s=extra_s)


def plant_variations(count: int, seed: int) -> list[list[ActuatorParams]]:
    """Seeded actuator sets like the emulator's: deadband 5–8 %, τ 30–80 ms, speed ±5 %."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        out.append(
            [
                ActuatorParams(
                    time_constant_s=float(rng.uniform(0.03, 0.08)),
                    deadband_duty=float(rng.uniform(50.0, 80.0)),
                    speed_scale=float(rng.uniform(0.95, 1.05)),
                    rescaled=bool(k % 2),
                )
                for _ in range(6)
            ]
        )
    return out
