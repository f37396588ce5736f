"""Today's two-segment, six-cable :class:`RobotGeometry` as a :class:`RobotDescription`."""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TypeAlias

from cablectl.kinematics.geometry import RobotGeometry
from cablectl.robot.description import (
    ActuatorMap,
    CableHole,
    CableSpec,
    RobotDescription,
    SegmentSpec,
)

__all__ = ["Robot", "as_description", "description_from_geometry"]

Robot: TypeAlias = RobotDescription | RobotGeometry
"""A robot as the code outside ``robot/`` may take it: a description, or today's geometry."""

_MATERIALS = (("polypropylene", 0.14), ("PVC", 0.08))


def _hole(x: float, y: float) -> CableHole:
    return CableHole(radius_m=math.hypot(x, y), angle_rad=math.atan2(y, x))


def description_from_geometry(
    geometry: RobotGeometry | None = None,
    *,
    end_stop_margin_mm: float | None = None,
    name: str = "cablectl-2seg",
) -> RobotDescription:
    """The description with the same segments, holes, offsets and actuator travel.

    Cables 1-3 end on segment 1, cables 4-6 on segment 2 and pass segment 1 at the
    ``d2_in_1`` holes; actuator ``i`` is channel ``i - 1`` of board 0 with sign +1, zero at
    ``zero_position_m`` and stroke ``stroke_m``. The end-stop margin defaults to the
    geometry's ``slack_margin_m`` (the IK's), the daemon's 2 mm being a separate setting today.
    Material and diameter are the paper's prototype figures (metadata only).
    """
    g = geometry or RobotGeometry()
    segments = tuple(
        SegmentSpec(
            rest_length_m=s.rest_length_m,
            sections=s.sections,
            max_bend_rad=s.max_bend_rad,
            material=material,
            diameter_m=diameter,
        )
        for s, (material, diameter) in zip(g.segments, _MATERIALS, strict=True)
    )
    margin = g.slack_margin_m * 1e3 if end_stop_margin_mm is None else end_stop_margin_mm
    holes1 = list(zip(*(v.tolist() for v in g.segment1.hole_xy_m()), strict=True))
    holes2 = list(zip(*(v.tolist() for v in g.segment2.hole_xy_m()), strict=True))
    if g.d2_in_1_m > 0.0:
        holes21 = [
            _hole(x, y) for x, y in zip(*(v.tolist() for v in g.hole_xy_21_m()), strict=True)
        ]
    else:
        holes21 = [CableHole(radius_m=0.0, angle_rad=a) for a in g.segment2.cable_angles_rad]
    cables = []
    for i in range(6):
        actuator = ActuatorMap(
            board=0,
            channel=i,
            sign=1,
            zero_mm=g.zero_position_m * 1e3,
            min_mm=0.0,
            stroke_mm=g.stroke_m * 1e3,
            end_stop_margin_mm=margin,
        )
        if i < 3:
            route: tuple[CableHole, ...] = (_hole(*holes1[i]),)
            ends = 1
        else:
            route = (holes21[i - 3], _hole(*holes2[i - 3]))
            ends = 2
        cables.append(
            CableSpec(
                name=f"cable{i + 1}",
                ends_on_segment=ends,
                route=route,
                length_offset_m=g.cable_length_offsets_m[i],
                actuator=actuator,
            )
        )
    return RobotDescription(name=name, segments=segments, cables=tuple(cables))


@lru_cache(maxsize=32)
def _from_geometry(geometry: RobotGeometry) -> RobotDescription:
    return description_from_geometry(geometry)


def as_description(robot: Robot) -> RobotDescription:
    """``robot`` as a description (a geometry converted once, cached)."""
    return robot if isinstance(robot, RobotDescription) else _from_geometry(robot)
