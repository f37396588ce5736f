"""The plant: the actuators with their SoftPots (one per channel), as the board's pins see them."""

from __future__ import annotations

import math
from collections.abc import Sequence

from cablectl.emulator.actuators import ActuatorBank
from cablectl.emulator.params import EmulatorParams, RobotModel
from cablectl.emulator.sensors import SoftPotBank

__all__ = ["Plant"]


class Plant:
    """Actuators + sensors; the firmware drives it through :meth:`apply` and :meth:`read`.

    ``model`` is the built robot (:class:`RobotModel`: SoftPot mounting and gain, geometry
    as built) that the sensors and the truth use.
    """

    __slots__ = (
        "_max_step_s",
        "actuators",
        "channels",
        "model",
        "motor_from_pin",
        "reversed_wiring_mask",
        "sensors",
    )

    def __init__(self, params: EmulatorParams | None = None) -> None:
        params = params or EmulatorParams()
        self.model = RobotModel.build(params)
        self.channels = params.channels
        self.actuators = ActuatorBank(params.actuator, self.channels)
        self.sensors = SoftPotBank(
            params.sensor,
            seed=params.seed,
            mount_offsets_mm=self.model.softpot_offset_mm,
            gains=self.model.softpot_gain,
            channels=self.channels,
        )
        self.reversed_wiring_mask = 0
        """Bit i: channel i's motor is wired reversed (positive drive lowers its reading)."""
        self.motor_from_pin: list[int] = list(range(self.channels))
        """Entry i: the output (pin) channel whose drive reaches motor i (identity: as wired)."""
        self._max_step_s = params.max_physics_step_s

    def apply(self, motor_duty: Sequence[int]) -> None:
        """Set the duty on the motor pins (after the firmware's direction mapping)."""
        routed = [motor_duty[pin] for pin in self.motor_from_pin]
        wired = [-d if self.reversed_wiring_mask >> i & 1 else d for i, d in enumerate(routed)]
        self.actuators.set_drive(wired)

    def read(self, oversample: int) -> tuple[int, ...]:
        """Sample the six SoftPots now, in raw units."""
        return self.sensors.read(self.actuators.positions_mm, oversample)

    def step(self, dt_s: float) -> None:
        """Advance the mechanics by ``dt_s`` in sub-steps of at most the physics step."""
        if dt_s <= 0:
            return
        steps = max(1, math.ceil(dt_s / self._max_step_s - 1e-9))
        h = dt_s / steps
        for _ in range(steps):
            self.actuators.step(h)
