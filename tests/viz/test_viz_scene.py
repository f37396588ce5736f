"""The Foxglove messages, decoded with protobuf from their own schemas: the geometry is right."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from cablectl.kinematics import RobotGeometry, arcs_to_actuator_lengths
from cablectl.viz.model import TelemetryBuilder
from cablectl.viz.scene import frame_transforms, scene_update

GEOMETRY = RobotGeometry()


def _decode(message: Any) -> Any:
    schema = type(message).get_schema()
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    return cls.FromString(message.encode())


def _matrix(translation: Any, rotation: Any) -> np.ndarray:
    x, y, z, w = rotation.x, rotation.y, rotation.z, rotation.w
    t = np.eye(4)
    t[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    t[:3, 3] = [translation.x, translation.y, translation.z]
    return t


def _shapes(measured_arcs: list[list[float]], target_arcs: list[list[float]]) -> Any:
    mm = [
        (arcs_to_actuator_lengths(np.array(a), GEOMETRY) * 1e3).tolist()
        for a in (measured_arcs, target_arcs)
    ]
    builder = TelemetryBuilder(GEOMETRY)
    view = builder.view({"measured_mm": mm[0], "target_mm": mm[1], "duty": [900, -900, 0, 0, 0, 0]})
    return builder.shapes(view)


def test_transform_chains_compose_to_the_disc_frames_and_tip() -> None:
    measured, target = _shapes(
        [[0.2, 3.0, 0.3], [0.22, 4.0, 2.0]], [[0.2, 1.0, -1.0], [0.22, 0.5, 0.0]]
    )
    msg = _decode(frame_transforms(measured, target, 1_700_000_000_123_456_789))
    by_child = {t.child_frame_id: t for t in msg.transforms}
    assert len(msg.transforms) == 2 * 16
    assert by_child["disc_0"].timestamp.seconds == 1_700_000_000
    assert by_child["disc_0"].timestamp.nanos == 123_456_789
    for prefix, shape in (("", measured), ("target/", target)):
        pose = np.eye(4)
        frame = f"{prefix}tip"
        chain = []
        while frame != "base":
            t = by_child[frame]
            chain.append(_matrix(t.translation, t.rotation))
            frame = t.parent_frame_id
        for t in reversed(chain):
            pose = pose @ t
        np.testing.assert_allclose(pose, shape.tip, atol=1e-12)
        assert len(chain) == 16  # 15 discs and the tip
        disc7 = np.eye(4)
        frame = f"{prefix}disc_7"
        parts = []
        while frame != "base":
            t = by_child[frame]
            parts.append(_matrix(t.translation, t.rotation))
            frame = t.parent_frame_id
        for t in reversed(parts):
            disc7 = disc7 @ t
        np.testing.assert_allclose(disc7, shape.frames[7], atol=1e-12)


def test_scene_has_discs_backbone_cables_and_the_ghost() -> None:
    measured, target = _shapes(
        [[0.2, 3.0, 0.3], [0.22, 4.0, 2.0]], [[0.2, 1.0, -1.0], [0.22, 0.5, 0.0]]
    )
    msg = _decode(scene_update(measured, target, GEOMETRY, 5, [900, -900, 0, 0, 0, 0]))
    entities = {e.id: e for e in msg.entities}
    assert set(entities) == {"base_plate", "robot", "target"}
    robot, ghost = entities["robot"], entities["target"]
    assert robot.frame_id == "base"
    assert len(robot.cylinders) == 15
    assert len(robot.lines) == 2 + 6  # backbone of each segment, six cables
    for cyl, frame in zip(robot.cylinders, measured.frames, strict=True):
        np.testing.assert_allclose(
            _matrix(cyl.pose.position, cyl.pose.orientation), frame, atol=1e-12
        )
    cable_1 = robot.lines[2]
    points = np.array([[p.x, p.y, p.z] for p in cable_1.points])
    np.testing.assert_allclose(points, measured.cables[0], atol=1e-12)
    assert cable_1.color.r > 0.8 > cable_1.color.b  # pulling hard: red
    assert robot.lines[3].color.b > 0.8 > robot.lines[3].color.r  # paying out: blue
    assert all(c.color.a < 0.5 for c in ghost.cylinders)  # the target is a ghost
    assert all(c.color.a > 0.5 for c in robot.cylinders)
    assert robot.spheres[0].pose.position.z == pytest.approx(measured.tip[2, 3])


def test_unknown_shapes_are_left_out() -> None:
    msg = _decode(scene_update(None, None, GEOMETRY, 0))
    assert [e.id for e in msg.entities] == ["base_plate"]
    assert len(_decode(frame_transforms(None, None, 0)).transforms) == 0


def test_the_true_shape_of_an_emulator_is_drawn_beside_the_measured_one() -> None:
    from cablectl.emulator import BoardModel, EmulatorParams
    from cablectl.viz.model import shape_from_arcs, shape_from_truth

    board = BoardModel(EmulatorParams(seed=4), 0.0)
    board.set_positions_mm([80.0, 72.0, 73.0, 78.0, 74.0, 73.0], 0.1)
    truth = board.truth().as_dict()
    shape = shape_from_truth(truth, GEOMETRY)
    assert shape is not None
    # the cc truth's frames are the kinematics' discs of its arcs (the geometry as built)
    assert np.allclose(shape.frames, np.array(truth["section_frames_m"]))
    assert np.allclose(shape.tip[:3, 3], truth["tip_position_m"])
    drawn = shape_from_arcs(np.array(truth["arcs"]), GEOMETRY)
    assert np.allclose(shape.frames, drawn.frames)
    assert shape_from_truth({"arcs": truth["arcs"]}, GEOMETRY) is None
    assert shape_from_truth({**truth, "section_frames_m": [[[0.0]]]}, GEOMETRY) is None
    measured, target = _shapes([[0.2, 3.0, 0.3], [0.22, 4.0, 2.0]], [[0.2, 1.0, 0.0], [0.22, 0, 0]])
    msg = _decode(scene_update(measured, target, GEOMETRY, 1, None, shape))
    by_id = {e.id: e for e in msg.entities}
    assert set(by_id) == {"base_plate", "robot", "target", "truth"}
    true_tip = by_id["truth"].spheres[0].pose.position
    assert [true_tip.x, true_tip.y, true_tip.z] == pytest.approx(truth["tip_position_m"])
    assert len(by_id["truth"].cylinders) == 15
    assert "truth" not in {
        e.id for e in _decode(scene_update(measured, None, GEOMETRY, 1)).entities
    }
