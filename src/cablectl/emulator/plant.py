"""The plant: the actuators with their SoftPots (one per channel), as the board's pins see them.

With the mechanical truth (``EmulatorParams.truth = "mech"``) the plant also runs the
mechanical robot (:class:`~cablectl.emulator.mechanics.MechanicalModel`) beside the actuators:
every ``mechanics.truth_period_s`` of board time it settles the robot to the actuator
positions and hands the cable tensions back to the actuators (a pull slows down with its
cable's tension and stalls at the actuator's rated force).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from cablectl.emulator.actuators import ActuatorBank
from cablectl.emulator.mechanics import MechanicalModel
from cablectl.emulator.params import EmulatorParams, RobotModel
from cablectl.emulator.sensors import SoftPotBank
from cablectl.emulator.truth import Truth, compute_truth, mechanical_truth
from cablectl.robot.description import RobotDescription
from cablectl.robot.legacy import as_description

__all__ = ["Plant"]


class Plant:
    """Actuators + sensors; the firmware drives it through :meth:`apply` and :meth:`read`.

    ``model`` is the built robot (:class:`RobotModel`: SoftPot mounting and gain, geometry
    as built) that the sensors and the truth use.
    """

    __slots__ = (
        "_max_step_s",
        "_mech_pending_s",
        "_mech_period_s",
        "actuators",
        "channels",
        "description",
        "mechanics",
        "model",
        "motor_from_pin",
        "params",
        "reversed_wiring_mask",
        "sensors",
        "truth_steps",
    )

    def __init__(self, params: EmulatorParams | None = None) -> None:
        params = params or EmulatorParams()
        self.params = params
        self.model = RobotModel.build(params)
        self.description: RobotDescription = self.model.description or as_description(
            self.model.geometry
        )
        """The robot as built, as a description."""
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
        self.mechanics: MechanicalModel | None = None
        """The mechanical robot (``truth = "mech"``), else None."""
        self._mech_period_s = params.mechanics.truth_period_s
        self._mech_pending_s = 0.0
        self.truth_steps = 0
        """Truth steps that ran the mechanics (a settled robot at unchanged positions is
        skipped)."""
        if params.truth == "mech":
            self.mechanics = MechanicalModel(
                self.description, params.mechanics, self.actuators.positions_mm
            )
            self.actuators.pull_signs = tuple(c.actuator.sign for c in self.description.cables)
            self.actuators.cable_tensions_n = [float(t) for t in self.mechanics.state().tensions_n]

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
        mech = self.mechanics
        for _ in range(steps):
            self.actuators.step(h)
            if mech is not None:
                self._mech_pending_s += h
                if self._mech_pending_s >= self._mech_period_s - 1e-12:
                    self._truth_step(mech)

    def _truth_step(self, mech: MechanicalModel) -> None:
        """Settle the mechanics to the present positions over the pending board time."""
        pending, self._mech_pending_s = self._mech_pending_s, 0.0
        positions = self.actuators.positions_mm
        if (
            not mech.moving
            and max(abs(a - b) for a, b in zip(positions, mech.positions_mm, strict=True)) < 1e-9
        ):
            return  # at rest, nothing changed
        mech.track(positions, pending)
        self.truth_steps += 1
        self.actuators.cable_tensions_n = [float(t) for t in mech.tensions_n()]

    def set_positions_mm(self, positions_mm: Sequence[float]) -> None:
        """Teleport the rods (test set-up); the mechanical robot settles there at once."""
        self.actuators.set_positions_mm(positions_mm)
        mech = self.mechanics
        if mech is not None:
            mech.settle(self.actuators.positions_mm)
            self._mech_pending_s = 0.0
            self.actuators.cable_tensions_n = [float(t) for t in mech.tensions_n()]

    def truth(self, *, board_time_us: int | None, time_s: float) -> Truth:
        """The true state now (the mechanics as of its last truth step, at most one period)."""
        positions = self.actuators.positions_mm
        mech = self.mechanics
        if mech is None:
            return compute_truth(
                positions, model=self.model, board_time_us=board_time_us, time_s=time_s
            )
        return mechanical_truth(
            positions,
            mech.state(),
            description=self.description,
            model=self.model,
            mount=self.params.mechanics.mount,
            board_time_us=board_time_us,
            time_s=time_s,
        )
