"""Constant-curvature kinematics of today's two-segment, six-cable robot, and its IK.

Pure numpy, no I/O, SI units (metres, radians, 1/metre), vectorised over leading batch
dimensions. Conventions: ``docs/kinematics.md``: one segment is described by its arc
parameters ``(s, kappa, phi)`` (:mod:`cablectl.kinematics.arc`, the per-segment maths); the
whole robot by ``arcs`` of shape ``(..., 2, 3)``. The whole-robot functions take the legacy
:class:`RobotGeometry` (the daemon's ``[geometry]`` table) and are a view of the one N-segment
kinematics of :mod:`cablectl.robot.kinematics` (:mod:`cablectl.kinematics.robot`); the
two-segment IK (:mod:`cablectl.kinematics.ik`, tip position and direction) solves on it.
Plotting helpers live in :mod:`cablectl.kinematics.plot` (imports matplotlib; not imported
here).
"""

from cablectl.kinematics.arc import arc_to_lengths, arc_transform, lengths_to_arc
from cablectl.kinematics.geometry import GeometryArrays, RobotGeometry, SegmentGeometry
from cablectl.kinematics.ik import IkBatchResult, IkResult, solve_ik, solve_ik_batch
from cablectl.kinematics.robot import (
    CONTINUOUS_DRAW_INTERVALS,
    DEFAULT_ARC_LENGTH_TOLERANCE_M,
    actuator_lengths_to_arcs,
    arcs_to_actuator_lengths,
    arcs_to_curvature_vectors,
    cable_paths,
    check_lengths,
    curvature_vectors_to_arcs,
    disc_frames,
    jacobian_arcs,
    jacobian_curvature_vectors,
    jacobian_lengths,
    lengths_to_positions,
    positions_to_lengths,
    rest_actuator_lengths,
    segment_transforms,
    tip_transform,
    within_limits,
)

__all__ = [
    "CONTINUOUS_DRAW_INTERVALS",
    "DEFAULT_ARC_LENGTH_TOLERANCE_M",
    "GeometryArrays",
    "IkBatchResult",
    "IkResult",
    "RobotGeometry",
    "SegmentGeometry",
    "actuator_lengths_to_arcs",
    "arc_to_lengths",
    "arc_transform",
    "arcs_to_actuator_lengths",
    "arcs_to_curvature_vectors",
    "cable_paths",
    "check_lengths",
    "curvature_vectors_to_arcs",
    "disc_frames",
    "jacobian_arcs",
    "jacobian_curvature_vectors",
    "jacobian_lengths",
    "lengths_to_arc",
    "lengths_to_positions",
    "positions_to_lengths",
    "rest_actuator_lengths",
    "segment_transforms",
    "solve_ik",
    "solve_ik_batch",
    "tip_transform",
    "within_limits",
]
