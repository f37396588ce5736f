"""The one robot and hardware description, and the N-segment kinematics built on it.

:mod:`cablectl.robot.description` defines the robot (segments, routed cables, actuator maps;
TOML in ``examples/robots/``); :mod:`cablectl.robot.kinematics` its constant-curvature
kinematics; :mod:`cablectl.robot.ik` the tip-position IK with redundancy resolution;
:mod:`cablectl.robot.legacy` converts today's two-segment ``RobotGeometry``.
"""

from cablectl.robot.description import (
    MAX_SEGMENTS,
    ActuatorMap,
    CableHole,
    CableMechanics,
    CableSpec,
    Mechanics,
    RobotDescription,
    SegmentSpec,
)
from cablectl.robot.legacy import description_from_geometry

__all__ = [
    "MAX_SEGMENTS",
    "ActuatorMap",
    "CableHole",
    "CableMechanics",
    "CableSpec",
    "Mechanics",
    "RobotDescription",
    "SegmentSpec",
    "description_from_geometry",
]
