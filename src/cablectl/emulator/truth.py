"""Ground truth: the robot's real shape from the real actuator positions.

The true cable lengths come from the true rod positions; the tip pose from the
project's own kinematics (:mod:`cablectl.kinematics`) with the geometry *as built*
(:class:`~cablectl.emulator.params.RobotModel`), so tests can measure the daemon's
accuracy in task space against the robot it drives.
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

if TYPE_CHECKING:
    from cablectl.emulator.params import RobotModel

__all__ = ["Truth", "compute_truth"]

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

    @property
    def tip_position_m(self) -> tuple[float, float, float]:
        """The tip's position in the base frame, metres."""
        t = self.tip_transform
        return (t[0][3], t[1][3], t[2][3])

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (the control socket's ``get_truth`` result)."""
        return {
            "positions_mm": list(self.positions_mm),
            "cable_lengths_mm": list(self.cable_lengths_mm),
            "arcs": [list(a) for a in self.arcs],
            "tip_transform": [list(row) for row in self.tip_transform],
            "tip_position_m": list(self.tip_position_m),
            "board_time_us": self.board_time_us,
            "time_s": self.time_s,
            "true_parameters": None if self.model is None else self.model.as_dict(),
        }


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
