"""Ground truth: the robot's real shape from the real actuator positions.

The true cable lengths come from the true rod positions. The shape comes from one of two
truths (:attr:`~cablectl.emulator.params.EmulatorParams.truth`):

* ``cc``: the project's own constant-curvature kinematics (:mod:`cablectl.kinematics`) with
  the geometry *as built* (:class:`~cablectl.emulator.params.RobotModel`);
* ``mech``: the mechanical robot (:mod:`cablectl.emulator.mechanics`), which also knows every
  cable's tension and whether it is slack.

Either way tests can measure the daemon's accuracy in task space against the robot it drives.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from cablectl.kinematics import (
    RobotGeometry,
    actuator_lengths_to_arcs,
    positions_to_lengths,
    tip_transform,
)
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.legacy import as_description

if TYPE_CHECKING:
    from cablectl.emulator.mechanics import MechanicalState
    from cablectl.emulator.params import RobotModel

__all__ = ["Truth", "compute_truth", "mechanical_truth"]

Matrix = tuple[tuple[float, ...], ...]

_DEFAULT_GEOMETRY = RobotGeometry()


@dataclass(frozen=True, slots=True)
class Truth:
    """The true state of the emulated robot at one instant."""

    positions_mm: tuple[float, ...]
    cable_lengths_mm: tuple[float, ...]
    arcs: tuple[tuple[float, float, float], ...]
    """(s [m], kappa [1/m], phi [rad]) of each segment, base first."""
    tip_transform: tuple[tuple[float, ...], ...]
    """4×4 homogeneous transform of the tip in the base frame, metres."""
    board_time_us: int | None
    time_s: float
    model: RobotModel | None = None
    """The built robot (reported as ``true_parameters``), for tests only."""
    source: str = "cc"
    """Which truth this is: ``cc`` or ``mech``."""
    mount: str | None = None
    """The mechanical robot's mount (``upright``, ``hanging``, ``horizontal``); None for cc."""
    section_frames: tuple[Matrix, ...] | None = None
    """Mechanical truth: every disc's 4×4 frame (base disc first, m); cc: computed on demand."""
    tensions_n: tuple[float, ...] | None = None
    """Mechanical truth: every cable's tension, N (None: the cc truth has none)."""
    slack: tuple[bool, ...] | None = None
    """Mechanical truth: whether each cable is slack."""
    path_lengths_mm: tuple[float, ...] | None = None
    """Mechanical truth: each cable's length through its holes (stretched), mm."""

    @property
    def tip_position_m(self) -> tuple[float, float, float]:
        """The tip's position in the base frame, metres."""
        t = self.tip_transform
        return (t[0][3], t[1][3], t[2][3])

    def frames(self) -> tuple[Matrix, ...]:
        """Every disc's 4×4 frame in the base frame (m), base disc first."""
        if self.section_frames is not None:
            return self.section_frames
        frames = rk.disc_frames(np.asarray(self.arcs), _description(self.model))
        return tuple(tuple(tuple(float(v) for v in row) for row in f) for f in frames)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (the control socket's ``get_truth`` result)."""
        tip = self.tip_position_m
        return {
            "truth": self.source,
            "mount": self.mount,
            "positions_mm": list(self.positions_mm),
            "cable_lengths_mm": list(self.cable_lengths_mm),
            "arcs": [list(a) for a in self.arcs],
            "tip_transform": [list(row) for row in self.tip_transform],
            "tip_position_m": list(tip),
            "tip_position_mm": [v * 1e3 for v in tip],
            "section_frames_m": [[list(row) for row in f] for f in self.frames()],
            "cable_tensions_n": None if self.tensions_n is None else list(self.tensions_n),
            "cable_slack": None if self.slack is None else list(self.slack),
            "cable_path_lengths_mm": (
                None if self.path_lengths_mm is None else list(self.path_lengths_mm)
            ),
            "board_time_us": self.board_time_us,
            "time_s": self.time_s,
            "true_parameters": None if self.model is None else self.model.as_dict(),
        }


def _description(model: RobotModel | None) -> RobotDescription:
    """The built robot as a description (the drawing without a model)."""
    if model is None:
        return as_description(_DEFAULT_GEOMETRY)
    return model.description or as_description(model.geometry)


def compute_truth(
    positions_mm: Sequence[float],
    *,
    geometry: RobotGeometry | None = None,
    model: RobotModel | None = None,
    board_time_us: int | None = None,
    time_s: float = 0.0,
) -> Truth:
    """The robot's true shape for actuator rod positions ``positions_mm``.

    ``model`` (the built robot) gives the geometry and the reported true parameters;
    otherwise ``geometry`` (default: the drawing).
    """
    if model is not None and model.description is not None:
        robot = model.description
        lengths_m = rk.positions_mm_to_lengths(positions_mm, robot)
        arcs = rk.lengths_to_arcs(lengths_m, robot)
        transform = rk.tip_transform(arcs)
    else:
        geom = model.geometry if model is not None else (geometry or _DEFAULT_GEOMETRY)
        positions_m = np.asarray(positions_mm, dtype=np.float64) / 1000.0
        lengths_m = positions_to_lengths(positions_m, geom)
        arcs = actuator_lengths_to_arcs(lengths_m, geom)
        transform = tip_transform(arcs, geom)
    return Truth(
        positions_mm=tuple(float(p) for p in positions_mm),
        cable_lengths_mm=tuple(float(v) * 1000.0 for v in lengths_m),
        arcs=tuple((float(r[0]), float(r[1]), float(r[2])) for r in arcs),
        tip_transform=tuple(tuple(float(v) for v in row) for row in transform),
        board_time_us=board_time_us,
        time_s=time_s,
        model=model,
    )


def mechanical_truth(
    positions_mm: Sequence[float],
    state: MechanicalState,
    *,
    description: RobotDescription,
    model: RobotModel | None,
    mount: str,
    board_time_us: int | None = None,
    time_s: float = 0.0,
) -> Truth:
    """The truth of the mechanical robot in ``state`` with its actuators at ``positions_mm``.

    ``cable_lengths_mm`` are the actuator-side lengths from the positions (as for ``cc``);
    the arcs are the constant-curvature arcs through each segment's true end frames.
    """
    lengths_m = rk.positions_mm_to_lengths(positions_mm, description)
    frames = state.section_frames
    return Truth(
        positions_mm=tuple(float(p) for p in positions_mm),
        cable_lengths_mm=tuple(float(v) * 1000.0 for v in lengths_m),
        arcs=tuple((float(r[0]), float(r[1]), float(r[2])) for r in state.arcs(description)),
        tip_transform=tuple(tuple(float(v) for v in row) for row in frames[-1]),
        board_time_us=board_time_us,
        time_s=time_s,
        model=model,
        source="mech",
        mount=mount,
        section_frames=tuple(tuple(tuple(float(v) for v in row) for row in f) for f in frames),
        tensions_n=tuple(float(t) for t in state.tensions_n),
        slack=tuple(bool(b) for b in state.slack),
        path_lengths_mm=tuple(float(v) * 1000.0 for v in state.path_lengths_m),
    )
