"""The viewers' sans-I/O core on the three-segment, nine-cable robot."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from test_viz_scene import _decode

from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.viz.model import TelemetryBuilder, shape_from_arcs
from cablectl.viz.scene import scene_update

THREE = RobotDescription.from_toml(
    Path(__file__).resolve().parents[2] / "examples/robots/cablectl-3seg.toml"
)
ARCS = np.array([[0.2, 2.0, 0.3], [0.22, 3.0, -1.0], [0.18, 4.0, 2.5]])


def test_shape_has_every_disc_and_cable_through_its_holes() -> None:
    shape = shape_from_arcs(ARCS, THREE)
    assert shape.frames.shape == (1 + 7 + 7 + 6, 4, 4)
    assert len(shape.cables) == 9
    frames = rk.segment_frames(ARCS)  # base and every segment's tip, independently
    for c, cable in enumerate(THREE.cables):
        end = frames[cable.ends_on_segment]
        hole = cable.route[-1]
        x, y = hole.radius_m * math.cos(hole.angle_rad), hole.radius_m * math.sin(hole.angle_rad)
        expected = end[:3, :3] @ np.array([x, y, 0.0]) + end[:3, 3]
        np.testing.assert_allclose(shape.cables[c][-1], expected, atol=1e-12)
    np.testing.assert_allclose(shape.tip[:3, 3], frames[-1][:3, 3], atol=1e-12)
    assert list(np.bincount(shape.disc_segment)) == [8, 7, 6]


def test_telemetry_of_nine_cables_has_three_arcs_and_a_scene() -> None:
    lengths_mm = (rk.cable_lengths(ARCS, THREE) * 1e3).tolist()
    builder = TelemetryBuilder(THREE)
    view = builder.view({"measured_mm": lengths_mm, "target_mm": lengths_mm, "duty": [0] * 9})
    msg = view.message
    assert [a["segment"] for a in msg["axes"]] == [1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert len(msg["arcs"]) == 3
    np.testing.assert_allclose(
        [[a["s_m"], a["kappa_per_m"], a["phi_rad"]] for a in msg["arcs"]], ARCS, atol=1e-9
    )
    measured, target = builder.shapes(view)
    assert measured is not None
    assert target is not None
    update = _decode(scene_update(measured, target, THREE, 1, [100.0] * 9))
    assert [e.id for e in update.entities] == ["base_plate", "robot", "target"]
    robot = update.entities[1]
    assert len(robot.cylinders) == 21  # one per disc
    assert len(robot.lines) == 3 + 9  # a backbone per segment, a polyline per cable
