"""The six linear actuators: speed from duty, mechanical lag, load, backlash, end stops.

Pure code stepped with explicit time increments. Per channel the state is the
drive position (the nut on the lead screw), the rod position (what the SoftPot
and the cable see; it follows the drive within the backlash) and the speed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from cablectl.emulator.params import ActuatorParams
from cablectl.errors import UsageError
from cablectl.protocol import CHANNELS, DUTY_MAX

__all__ = ["ActuatorBank", "SlipFault"]


@dataclass(frozen=True, slots=True)
class SlipFault:
    """A slipping actuator: the rod keeps only part of the drive's motion, and may creep."""

    loss_fraction: float = 0.3
    """Fraction of the commanded motion lost (0 = no slip, 1 = rod never follows the drive)."""
    drift_mm_s: float = 0.0
    """Creep of the rod with the motor idle (signed; negative = cable tension pulls it back)."""

    def __post_init__(self) -> None:
        if not 0 <= self.loss_fraction <= 1:
            raise UsageError("slip loss_fraction must be in 0…1")


class ActuatorBank:
    """The actuators (six by default, one per channel) sharing :class:`ActuatorParams`."""

    __slots__ = (
        "_drive_mm",
        "_drive_u",
        "_params",
        "_rod_mm",
        "_speed_mm_s",
        "cable_tensions_n",
        "pull_signs",
        "slips",
        "stalled",
    )

    def __init__(self, params: ActuatorParams | None = None, channels: int = CHANNELS) -> None:
        self._params = params or ActuatorParams()
        start = self._params.start_mm
        self._rod_mm = [start] * channels
        self._drive_mm = [start] * channels  # drive centred in its backlash at start
        self._speed_mm_s = [0.0] * channels
        self._drive_u = [0.0] * channels
        self.stalled: set[int] = set()
        """Channels whose motor is blocked (stall fault): they do not move at any duty."""
        self.slips: dict[int, SlipFault] = {}
        """Channels with a slip fault."""
        self.cable_tensions_n: list[float] | None = None
        """Per channel the tension of its cable (set by a mechanical truth; None: unknown, the
        position-based ``pull_slowdown`` stands in for it)."""
        self.pull_signs: tuple[int, ...] = (1,) * channels
        """Per channel the direction of drive that pulls its cable in (+1: toward higher
        positions)."""

    @property
    def params(self) -> ActuatorParams:
        """The actuator figures."""
        return self._params

    @property
    def positions_mm(self) -> tuple[float, ...]:
        """True rod positions, 0 … stroke."""
        return tuple(self._rod_mm)

    @property
    def speeds_mm_s(self) -> tuple[float, ...]:
        """Current drive speeds (signed; positive = toward higher position)."""
        return tuple(self._speed_mm_s)

    def set_positions_mm(self, positions_mm: Sequence[float]) -> None:
        """Teleport the rods (and drives) to ``positions_mm`` at rest: for test setup."""
        if len(positions_mm) != len(self._rod_mm):
            raise UsageError(f"need {len(self._rod_mm)} positions")
        stroke = self._params.stroke_mm
        for i, p in enumerate(positions_mm):
            if not 0 <= p <= stroke:
                raise UsageError(f"position {p} mm of channel {i} is outside 0…{stroke} mm")
            self._rod_mm[i] = float(p)
            self._drive_mm[i] = float(p)
            self._speed_mm_s[i] = 0.0

    def set_drive(self, motor_duty: Sequence[int]) -> None:
        """Set the signed duty (‰) reaching each motor, after the firmware's PWM mapping."""
        levels = self._params.pwm_levels
        for i, duty in enumerate(motor_duty):
            magnitude = min(abs(int(duty)), DUTY_MAX)
            pwm = magnitude * levels // DUTY_MAX
            self._drive_u[i] = math.copysign(pwm / levels, duty) if pwm else 0.0

    def target_speed_mm_s(self, channel: int) -> float:
        """The steady speed the present drive would reach at the present position."""
        if channel in self.stalled:
            return 0.0
        return self._target(self._drive_u[channel], self._rod_mm[channel], channel)

    def _target(self, u: float, rod_mm: float, channel: int) -> float:
        p = self._params
        deadband = p.deadband_duty / DUTY_MAX
        magnitude = abs(u)
        if magnitude <= deadband:
            return 0.0
        speed = p.full_speed_mm_s * (magnitude - deadband) / (1.0 - deadband)
        tensions = self.cable_tensions_n
        if tensions is not None:
            sign = 1.0 if u > 0 else -1.0
            if sign == self.pull_signs[channel]:
                speed *= max(0.0, 1.0 - tensions[channel] / p.stall_force_n)
            return sign * speed
        if u > 0:  # pulling the cable against its tension
            load = 0.5 + 0.5 * rod_mm / p.stroke_mm
            return speed * (1.0 - p.pull_slowdown * load)
        return -speed

    def step(self, dt_s: float) -> None:
        """Advance every actuator by ``dt_s`` seconds at the present drive."""
        if dt_s <= 0:
            return
        p = self._params
        tau = p.time_constant_s
        blend = 1.0 - math.exp(-dt_s / tau) if tau > 0 else 1.0
        lag_s = tau * blend if tau > 0 else 0.0
        half_play = p.backlash_mm / 2
        stroke = p.stroke_mm
        deadband = p.deadband_duty / DUTY_MAX
        gain = p.full_speed_mm_s / (1.0 - deadband)
        pull_k = p.pull_slowdown
        rods, drives, speeds, drive_u = (
            self._rod_mm,
            self._drive_mm,
            self._speed_mm_s,
            self._drive_u,
        )
        stalled, slips = self.stalled, self.slips
        tensions, stall_n, pull = self.cable_tensions_n, p.stall_force_n, self.pull_signs
        for i in range(len(rods)):
            v0 = speeds[i]
            u = drive_u[i]
            slip = slips.get(i) if slips else None
            if v0 == 0.0 and u == 0.0 and slip is None:
                continue  # at rest and undriven
            rod = rods[i]
            if stalled and i in stalled:
                target = v0 = 0.0
            elif tensions is not None:  # the mechanical truth's cable tension slows a pull
                if u > deadband:
                    target = gain * (u - deadband)
                elif u < -deadband:
                    target = gain * (u + deadband)
                else:
                    target = 0.0
                if target * pull[i] > 0.0:
                    target *= max(0.0, 1.0 - tensions[i] / stall_n)
            elif u > deadband:  # pulling the cable against its tension: a little slower
                target = gain * (u - deadband) * (1.0 - pull_k * (0.5 + 0.5 * rod / stroke))
            elif u < -deadband:
                target = gain * (u + deadband)
            else:
                target = 0.0
            # exact integral of the first-order lag over dt at a constant target
            drive = drives[i] + target * dt_s + (v0 - target) * lag_s
            v1 = v0 + (target - v0) * blend
            if target == 0.0 and -1e-9 < v1 < 1e-9:
                v1 = 0.0
            new_rod = rod
            if drive - rod > half_play:
                new_rod = drive - half_play
            elif rod - drive > half_play:
                new_rod = drive + half_play
            if slip is not None:
                new_rod = (
                    rod + (new_rod - rod) * (1.0 - slip.loss_fraction) + slip.drift_mm_s * dt_s
                )
                # the drive/rod relation shifts by the slipped amount
                drive = min(max(drive, new_rod - half_play), new_rod + half_play)
            if new_rod < 0.0 or new_rod > stroke:
                new_rod = min(max(new_rod, 0.0), stroke)
                drive = min(max(drive, new_rod - half_play), new_rod + half_play)
                v1 = 0.0  # against the end stop
            rods[i] = new_rod
            drives[i] = drive
            speeds[i] = v1
