"""Foxglove messages for the robot: the transform trees and the 3-D scene (like the paper's RViz).

``foxglove.FrameTransforms``: ``base`` → ``disc_0`` → … → ``disc_14`` → ``tip`` from the
measured lengths (each disc relative to the one below it, a kinematic chain as RViz shows it),
and the same chain under ``target/`` for the target shape. ``foxglove.SceneUpdate``: the discs
(thin cylinders), the backbone through their centres, the six cables through their holes
coloured by duty, the tip, and the target shape as a translucent ghost; with an emulator's
truth (``cablectl foxglove --truth-socket``) also the robot's *true* shape, entity ``truth``,
drawn in white beside the measured one; all entities are given in the ``base`` frame so the
scene does not depend on when transforms arrive.
"""

from __future__ import annotations

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from cablectl.robot.description import RobotDescription
from cablectl.robot.legacy import Robot, as_description
from cablectl.viz.model import FloatArray, Shape, duty_rgba, relative_transforms
from cablectl.viz.model import rotation_to_quaternion as _quat

__all__ = ["BASE_FRAME", "frame_names", "frame_transforms", "scene_update", "timestamp"]

BASE_FRAME = "base"
TARGET_PREFIX = "target/"
_DISC_THICKNESS_M = 0.003
_SEGMENT_RGBA = (
    (0.16, 0.38, 0.62, 0.9),
    (0.85, 0.45, 0.10, 0.9),
    (0.20, 0.60, 0.30, 0.9),
    (0.55, 0.30, 0.65, 0.9),
    (0.70, 0.20, 0.25, 0.9),
)
_GHOST_ALPHA = 0.22
_TRUTH_RGBA = (0.95, 0.95, 0.95, 0.55)


def timestamp(time_ns: int) -> Timestamp:
    """A Foxglove timestamp for a time in nanoseconds since the epoch."""
    return Timestamp(time_ns // 1_000_000_000, time_ns % 1_000_000_000)


def frame_names(discs: int, prefix: str = "") -> list[str]:
    """Child frame names of one tree: ``disc_0`` … ``disc_{D-1}``, ``tip``."""
    return [f"{prefix}disc_{i}" for i in range(discs)] + [f"{prefix}tip"]


def _pose(t: FloatArray) -> Pose:
    x, y, z, w = _quat(t[:3, :3])
    p = t[:3, 3]
    return Pose(
        position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=Quaternion(x=x, y=y, z=z, w=w),
    )


def _chain(shape: Shape, prefix: str, stamp: Timestamp) -> list[FrameTransform]:
    rel = relative_transforms(shape.frames)
    *discs, tip = frame_names(rel.shape[0], prefix)
    out = []
    parent = BASE_FRAME
    for name, t in zip(discs, rel, strict=True):
        x, y, z, w = _quat(t[:3, :3])
        out.append(
            FrameTransform(
                timestamp=stamp,
                parent_frame_id=parent,
                child_frame_id=name,
                translation=Vector3(x=float(t[0, 3]), y=float(t[1, 3]), z=float(t[2, 3])),
                rotation=Quaternion(x=x, y=y, z=z, w=w),
            )
        )
        parent = name
    # The tip frame is the last disc's (named, so panels can follow "tip" whatever the count).
    out.append(
        FrameTransform(
            timestamp=stamp,
            parent_frame_id=parent,
            child_frame_id=tip,
            translation=Vector3(),
            rotation=Quaternion(w=1.0),
        )
    )
    return out


def frame_transforms(measured: Shape | None, target: Shape | None, time_ns: int) -> FrameTransforms:
    """Both transform trees (measured under ``base``, target under ``base`` with ``target/``)."""
    stamp = timestamp(time_ns)
    transforms: list[FrameTransform] = []
    if measured is not None:
        transforms += _chain(measured, "", stamp)
    if target is not None:
        transforms += _chain(target, TARGET_PREFIX, stamp)
    return FrameTransforms(transforms=transforms)


def _colour(rgba: tuple[float, float, float, float], alpha: float | None = None) -> Color:
    r, g, b, a = rgba
    return Color(r=r, g=g, b=b, a=a if alpha is None else alpha)


def _points(p: FloatArray) -> list[Point3]:
    return [Point3(x=float(v[0]), y=float(v[1]), z=float(v[2])) for v in p]


def _robot_entity(
    shape: Shape,
    entity_id: str,
    stamp: Timestamp,
    duty_permille: list[float | None] | None,
    ghost: bool,
    rgba: tuple[float, float, float, float] | None = None,
) -> SceneEntity:
    alpha = _GHOST_ALPHA if ghost else None
    cylinders = []
    for frame, radius, seg in zip(
        shape.frames, shape.disc_radius_m, shape.disc_segment, strict=True
    ):
        d = 2.0 * float(radius)
        cylinders.append(
            CylinderPrimitive(
                pose=_pose(frame),
                size=Vector3(x=d, y=d, z=_DISC_THICKNESS_M),
                bottom_scale=1.0,
                top_scale=1.0,
                color=_colour(rgba or _SEGMENT_RGBA[int(seg) % len(_SEGMENT_RGBA)], alpha),
            )
        )
    centres = shape.frames[:, :3, 3]
    ends = [int(np.flatnonzero(shape.disc_segment == j)[-1]) for j in range(shape.segment_count)]
    spans = [(0 if j == 0 else ends[j - 1], ends[j] + 1) for j in range(shape.segment_count)]
    lines = [
        LinePrimitive(
            type=LinePrimitiveLineType.LineStrip,
            pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
            thickness=0.004,
            points=_points(centres[lo:hi]),
            color=_colour(rgba or _SEGMENT_RGBA[seg % len(_SEGMENT_RGBA)], alpha),
        )
        for seg, (lo, hi) in enumerate(spans)
    ]
    for i, cable in enumerate(shape.cables):
        cable_rgba = rgba or duty_rgba(None if ghost or duty_permille is None else duty_permille[i])
        lines.append(
            LinePrimitive(
                type=LinePrimitiveLineType.LineStrip,
                pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
                thickness=0.0015 if ghost else 0.0025,
                points=_points(cable),
                color=_colour(cable_rgba, alpha),
            )
        )
    tip = shape.tip[:3, 3]
    spheres = [
        SpherePrimitive(
            pose=Pose(
                position=Vector3(x=float(tip[0]), y=float(tip[1]), z=float(tip[2])),
                orientation=Quaternion(w=1.0),
            ),
            size=Vector3(x=0.012, y=0.012, z=0.012),
            color=_colour((0.1, 0.6, 0.2, 0.5 if ghost else 1.0)),
        )
    ]
    return SceneEntity(
        timestamp=stamp,
        frame_id=BASE_FRAME,
        id=entity_id,
        cylinders=cylinders,
        lines=lines,
        spheres=spheres,
    )


def _base_entity(robot: RobotDescription, stamp: Timestamp) -> SceneEntity:
    side = 4.0 * max(c.route[0].radius_m for c in robot.cables)
    return SceneEntity(
        timestamp=stamp,
        frame_id=BASE_FRAME,
        id="base_plate",
        cubes=[
            CubePrimitive(
                pose=Pose(position=Vector3(z=-0.006), orientation=Quaternion(w=1.0)),
                size=Vector3(x=side, y=side, z=0.01),
                color=Color(r=0.35, g=0.35, b=0.38, a=1.0),
            )
        ],
    )


def scene_update(
    measured: Shape | None,
    target: Shape | None,
    geometry: Robot,
    time_ns: int,
    duty_permille: list[float | None] | None = None,
    truth: Shape | None = None,
) -> SceneUpdate:
    """The robot (``robot``), its target ghost (``target``), its true shape (``truth``: an
    emulator's, white) and the base plate."""
    stamp = timestamp(time_ns)
    entities = [_base_entity(as_description(geometry), stamp)]
    if measured is not None:
        entities.append(_robot_entity(measured, "robot", stamp, duty_permille, False))
    if target is not None:
        entities.append(_robot_entity(target, "target", stamp, None, True))
    if truth is not None:
        entities.append(_robot_entity(truth, "truth", stamp, None, False, _TRUTH_RGBA))
    return SceneUpdate(entities=entities)
