"""Parameters of the emulated hardware: actuators, SoftPots, board and clock.

Every figure the emulator uses lives here with its unit in its name, so tests
and the daemon can derive expectations from the same numbers instead of
copying magic constants.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field, replace
from typing import Any, Literal, get_args

from cablectl.emulator.mechanics import MechanicsParams
from cablectl.errors import ConfigError
from cablectl.kinematics import RobotGeometry
from cablectl.protocol import CHANNELS, MAX_CHANNELS
from cablectl.robot.description import RobotDescription

__all__ = [
    "ADC_COUNTS_MAX",
    "RAW_PER_COUNT",
    "TRUTHS",
    "ActuatorParams",
    "BoardParams",
    "BuildErrorParams",
    "EmulatorParams",
    "MechanicsParams",
    "RobotModel",
    "SensorParams",
    "TruthKind",
]

TruthKind = Literal["cc", "mech"]
TRUTHS: tuple[str, ...] = get_args(TruthKind)
"""What the emulated robot is: ``cc`` its constant-curvature model with the build errors,
``mech`` the mechanical robot (:mod:`cablectl.emulator.mechanics`: sections on ball joints,
elastic cables with slack, gravity, friction)."""

ADC_COUNTS_MAX = 1023  # the Uno's 10-bit ADC
RAW_PER_COUNT = 16  # raw units are 1/16 of an ADC count (protocol.md §1.4)


@dataclass(frozen=True, slots=True)
class ActuatorParams:
    """One linear actuator (all six share these figures)."""

    stroke_mm: float = 150.0
    """Hard end stops at 0 and ``stroke_mm``."""
    start_mm: float = 75.0
    """Position at power-on: mid-stroke, the straight rest shape (the daemon's default zero)."""
    full_speed_mm_s: float = 5.7
    """Unloaded speed at full duty (|duty| = 1000 ‰)."""
    deadband_duty: int = 60
    """|duty| in ‰ at or below which the motor does not turn (about 6 %)."""
    time_constant_s: float = 0.05
    """First-order mechanical time constant of the speed."""
    pull_slowdown: float = 0.04
    """Fractional speed loss when pulling against cable tension at full stroke.

    Pulling (moving toward higher positions, shortening the cable) is slower by
    ``pull_slowdown × (0.5 + 0.5 × position/stroke)``: 2 % at 0 mm, 4 % at 150 mm
    with the default. Releasing runs at the unloaded speed.
    """
    backlash_mm: float = 0.0
    """Total play between the drive and the rod (0 = none)."""
    pwm_levels: int = 255
    """The firmware maps |duty| ‰ to ``|duty| × pwm_levels // 1000`` (8-bit PWM)."""
    stall_force_n: float = 1500.0
    """Rated pull (the paper's actuators: 1500 N). With the mechanical truth a pulling
    actuator's speed falls with its cable's tension ``T`` by ``1 - T / stall_force_n`` (in
    place of ``pull_slowdown``): it stalls at this tension."""

    def __post_init__(self) -> None:
        if self.stroke_mm <= 0 or not 0 <= self.start_mm <= self.stroke_mm:
            raise ConfigError("actuator: need stroke_mm > 0 and 0 <= start_mm <= stroke_mm")
        if self.full_speed_mm_s <= 0 or self.time_constant_s < 0:
            raise ConfigError("actuator: need full_speed_mm_s > 0 and time_constant_s >= 0")
        if not 0 <= self.deadband_duty < 1000:
            raise ConfigError("actuator: deadband_duty must be in 0…999 ‰")
        if not 0 <= self.pull_slowdown < 1 or self.backlash_mm < 0:
            raise ConfigError("actuator: need 0 <= pull_slowdown < 1 and backlash_mm >= 0")
        if not self.stall_force_n > 0:
            raise ConfigError("actuator: stall_force_n must be > 0")


@dataclass(frozen=True, slots=True)
class SensorParams:
    """One SoftPot and its ADC channel.

    Nominal mapping between actuator position and raw reading::

        position_mm = raw / adc_max × active_length_mm − offset_mm
        raw         = (position_mm + offset_mm) / active_length_mm × adc_max

    with ``adc_max = 16368``: the 150 mm stroke sits inside the 200 mm active
    track, 25 mm from each end (raw 2046 at 0 mm, 8184 at 75 mm, 14322 at 150 mm).
    """

    active_length_mm: float = 200.0
    offset_mm: float = 25.0
    nonlinearity_mm: float = 1.5
    """Peak deviation of the track from linear (a seeded sine series vanishing at both ends)."""
    nonlinearity_terms: int = 3
    noise_counts: float = 0.5
    """Standard deviation of the noise of one 10-bit conversion, in ADC counts (LSB)."""

    def __post_init__(self) -> None:
        if self.active_length_mm <= 0:
            raise ConfigError("sensor: active_length_mm must be > 0")
        if self.nonlinearity_mm < 0 or self.noise_counts < 0 or self.nonlinearity_terms < 1:
            raise ConfigError("sensor: nonlinearity_mm, noise_counts >= 0; terms >= 1")

    def raw_from_position(self, position_mm: float) -> float:
        """The ideal (noise-free, linear) raw reading at ``position_mm``."""
        return (
            (position_mm + self.offset_mm) / self.active_length_mm * ADC_COUNTS_MAX * RAW_PER_COUNT
        )

    def position_from_raw(self, raw: float) -> float:
        """The nominal inverse mapping: position in mm for a raw reading."""
        return raw / (ADC_COUNTS_MAX * RAW_PER_COUNT) * self.active_length_mm - self.offset_mm


@dataclass(frozen=True, slots=True)
class BoardParams:
    """The emulated Uno: firmware identity, boot and clock behaviour."""

    build_id: int = 0x454D5531  # "EMU1"
    boot_delay_s: float = 1.0
    """Bootloader time between a reset and the sketch's first instruction."""
    clock_ppm: float = 0.0
    """Board clock error: positive = the board's µs tick runs fast against true time."""
    clock_start_us: int = 0
    """micros() at sketch start (set near 2**32 to exercise the wrap)."""
    reset_on_open: bool = True
    """Model the Uno's DTR auto-reset: opening the port reboots the board."""

    def __post_init__(self) -> None:
        if self.boot_delay_s < 0 or not 0 <= self.clock_start_us < 2**32:
            raise ConfigError("board: need boot_delay_s >= 0 and 0 <= clock_start_us < 2**32")
        if not 0 <= self.build_id < 2**32 or abs(self.clock_ppm) >= 1e5:
            raise ConfigError("board: build_id must fit u32 and |clock_ppm| < 1e5")


@dataclass(frozen=True, slots=True)
class BuildErrorParams:
    """How far a built robot is off its drawing: each error is drawn uniformly in ±spread.

    The draws are seeded by :attr:`EmulatorParams.seed`, so one seed is one built robot.
    """

    softpot_offset_mm: float = 2.0
    """Mounting offset of each SoftPot along its rod (it reads the rod this much further)."""
    softpot_gain_fraction: float = 0.03
    """Gain error of each SoftPot (track mm per rod mm is ``1 ± this``)."""
    cable_length_mm: float = 2.0
    """Per cable, its actuator-side length at the zero position minus the nominal (crimping)."""
    hole_radius_fraction: float = 0.03
    """Per cable hole (cables 1-3 in segment 1, cables 4-6 in segments 1 and 2): radius error."""
    hole_angle_deg: float = 2.0
    """Per cable hole: angle error."""

    def __post_init__(self) -> None:
        spreads = (
            self.softpot_offset_mm,
            self.softpot_gain_fraction,
            self.cable_length_mm,
            self.hole_radius_fraction,
            self.hole_angle_deg,
        )
        if not all(math.isfinite(v) and v >= 0 for v in spreads):
            raise ConfigError("build errors: every spread must be finite and >= 0")
        if (
            self.softpot_offset_mm > 10
            or self.softpot_gain_fraction > 0.2
            or self.cable_length_mm > 10
            or self.hole_radius_fraction > 0.2
            or self.hole_angle_deg > 10
        ):
            raise ConfigError("build errors: spreads beyond 10 mm / 20 % / 10 deg are not a robot")

    @classmethod
    def none(cls) -> BuildErrorParams:
        """The robot exactly as drawn."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class EmulatorParams:
    """Everything that defines one emulated robot.

    ``EmulatorParams(seed=n)`` is a built robot, seeded: SoftPots with mounting offset, gain
    error and nonlinearity, cables crimped a little long or short, holes off the drawing
    (:class:`BuildErrorParams`). :meth:`ideal` is the robot as drawn, with linear SoftPots.
    """

    seed: int = 0
    actuator: ActuatorParams = field(default_factory=ActuatorParams)
    sensor: SensorParams = field(default_factory=SensorParams)
    board: BoardParams = field(default_factory=BoardParams)
    build_errors: BuildErrorParams = field(default_factory=BuildErrorParams)
    geometry: RobotGeometry = field(default_factory=RobotGeometry)
    """The drawing the robot is built to (the build errors are applied to it)."""
    robot: RobotDescription | None = None
    """A robot description to build instead of ``geometry`` (any segments and cables, each
    on its actuator map's board and channel: :mod:`cablectl.emulator.group`); None: today's
    two-segment robot."""
    max_physics_step_s: float = 0.005
    """Longest physics integration step (the speed lag is integrated exactly within a step;
    the step bounds the error of the load model, end stops and backlash)."""
    truth: TruthKind = "cc"
    """``cc``: the robot is its constant-curvature model as built; ``mech``: the mechanical
    robot built from the description as built (needs the ``mujoco`` package)."""
    mechanics: MechanicsParams = field(default_factory=MechanicsParams)
    """The mechanical robot's figures (mount, stiffness, cables, loads); used by ``mech``."""

    def __post_init__(self) -> None:
        if not 0 < self.max_physics_step_s <= 0.01:
            raise ConfigError("max_physics_step_s must be in (0, 0.01] s")
        if self.truth not in TRUTHS:
            raise ConfigError(f"truth must be one of {', '.join(TRUTHS)}, got {self.truth!r}")
        if self.robot is not None:
            _check_emulated_actuators(self.robot, self.actuator.stroke_mm)

    @property
    def channels(self) -> int:
        """The plant's channel count: one per cable of ``robot``, else the Uno's six."""
        return CHANNELS if self.robot is None else self.robot.cable_count

    @classmethod
    def ideal(cls, seed: int = 0, **fields: Any) -> EmulatorParams:
        """The nominal robot: as drawn, SoftPots linear (noise stays); ``fields`` as usual."""
        sensor = fields.pop("sensor", SensorParams())
        return cls(
            seed=seed,
            sensor=replace(sensor, nonlinearity_mm=0.0),
            build_errors=BuildErrorParams.none(),
            **fields,
        )


@dataclass(frozen=True, slots=True)
class RobotModel:
    """One built robot: the true parameters the emulator's physics and truth use.

    This is what a calibration estimates; tests compare their fits against it, and the
    control socket's ``get_truth`` reports it under ``true_parameters``.
    """

    softpot_offset_mm: tuple[float, ...]
    """Per SoftPot: it reads the rod position plus this (before its gain and nonlinearity)."""
    softpot_gain: tuple[float, ...]
    """Per SoftPot: track millimetres per rod millimetre."""
    geometry: RobotGeometry
    """The geometry as built (hole radii and angles, cable length offsets)."""
    description: RobotDescription | None = None
    """The description as built, for a robot given by one (None: ``geometry`` is the robot)."""

    @classmethod
    def build(cls, params: EmulatorParams) -> RobotModel:
        """Draw the build errors of ``params.seed`` (the drawing itself if all spreads are 0)."""
        e = params.build_errors
        rng = random.Random(f"robot-build-{params.seed}")

        def spread(width: float, count: int) -> tuple[float, ...]:
            return tuple(rng.uniform(-width, width) for _ in range(count))

        n = params.channels
        offsets = spread(e.softpot_offset_mm, n)
        gains = tuple(1.0 + g for g in spread(e.softpot_gain_fraction, n))
        lengths_m = tuple(v * 1e-3 for v in spread(e.cable_length_mm, n))
        if params.robot is not None:
            built = _built_description(params.robot, rng, e, lengths_m)
            return cls(
                softpot_offset_mm=offsets,
                softpot_gain=gains,
                geometry=params.geometry,
                description=built,
            )
        geometry = params.geometry
        if e.hole_radius_fraction or e.hole_angle_deg:
            geometry = _built_holes(geometry, rng, e)
        if e.cable_length_mm:
            geometry = geometry.model_copy(update={"cable_length_offsets_m": lengths_m})
            geometry = RobotGeometry.model_validate(geometry.model_dump())
        return cls(softpot_offset_mm=offsets, softpot_gain=gains, geometry=geometry)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (for tests: no calibration may read it)."""
        if self.description is not None:
            d = self.description
            return {
                "softpot_offset_mm": list(self.softpot_offset_mm),
                "softpot_gain": list(self.softpot_gain),
                "cable_length_offsets_mm": [c.length_offset_m * 1e3 for c in d.cables],
                "robot_toml": d.to_toml_str(),
            }
        g = self.geometry
        return {
            "softpot_offset_mm": list(self.softpot_offset_mm),
            "softpot_gain": list(self.softpot_gain),
            "cable_length_offsets_mm": [v * 1e3 for v in g.cable_length_offsets_m],
            "geometry_toml": g.to_toml_str(),
        }


def _built_holes(geometry: RobotGeometry, rng: random.Random, e: BuildErrorParams) -> RobotGeometry:
    """``geometry`` with every cable hole's radius and angle drawn off the drawing."""

    def holes(radius: float, angles: tuple[float, ...]) -> tuple[list[float], list[float]]:
        radii = [radius * (1.0 + rng.uniform(-1, 1) * e.hole_radius_fraction) for _ in angles]
        built = [a + math.radians(rng.uniform(-1, 1) * e.hole_angle_deg) for a in angles]
        return radii, built

    data = geometry.model_dump()
    for key in ("segment1", "segment2"):
        seg = data[key]
        seg["hole_radii_m"], seg["hole_angles_rad"] = holes(
            seg["cable_radius_m"], seg["cable_angles_rad"]
        )
    if geometry.d2_in_1_m > 0:
        data["d2_in_1_hole_radii_m"], data["d2_in_1_hole_angles_rad"] = holes(
            geometry.d2_in_1_m, geometry.segment2.cable_angles_rad
        )
    return RobotGeometry.model_validate(data)


def _check_emulated_actuators(robot: RobotDescription, stroke_mm: float) -> None:
    """Every cable on a board channel that board has, and the emulator's stroke."""
    for b in range(robot.board_count):
        have = robot.board_spec(b).channel_count
        if robot.channels_used(b) > min(have, MAX_CHANNELS):
            raise ConfigError(
                f"board {b} has {have} channels; {robot.name!r} wires a cable to channel "
                f"{robot.channels_used(b) - 1} of it"
            )
    for c in robot.cables:
        a = c.actuator
        if a.min_mm != 0.0 or a.stroke_mm != stroke_mm:
            raise ConfigError(
                f"cable {c.name!r}: the emulator's actuators travel 0…{stroke_mm:g} mm, its "
                f"actuator map {a.min_mm:g}…{a.min_mm + a.stroke_mm:g} mm"
            )


def _built_description(
    robot: RobotDescription,
    rng: random.Random,
    e: BuildErrorParams,
    length_offsets_m: tuple[float, ...],
) -> RobotDescription:
    """``robot`` with its holes drawn off the drawing and its cables crimped long or short."""
    data = robot.model_dump()
    for cable, offset in zip(data["cables"], length_offsets_m, strict=True):
        if e.hole_radius_fraction or e.hole_angle_deg:
            for hole in cable["route"]:
                hole["radius_m"] *= 1.0 + rng.uniform(-1, 1) * e.hole_radius_fraction
                hole["angle_rad"] += math.radians(rng.uniform(-1, 1) * e.hole_angle_deg)
        if e.cable_length_mm:
            cable["length_offset_m"] = cable["length_offset_m"] + offset
    return RobotDescription.model_validate(data)
