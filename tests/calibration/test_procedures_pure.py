"""The plans of the procedures (pure parts): valid shapes only, full strokes, short tours."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from cablectl.calibration.hardstops import SHRINK, end_shape, overshoot_mm, shrunk
from cablectl.calibration.procedures import (
    CalibrationError,
    model_poses,
    shape_positions_mm,
    sweep_plan,
)
from cablectl.calibration.progress import Progress
from cablectl.calibration.references import CsvReference, ManualReference, parse_reference
from cablectl.control.calibration import Calibration
from cablectl.errors import ConfigError, UsageError
from cablectl.kinematics import RobotGeometry, within_limits
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription


def arcs_of(geometry: RobotGeometry, shape: tuple[tuple[float, float], ...]) -> np.ndarray:
    arcs = np.zeros((2, 3))
    arcs[:, 0] = geometry.arrays.rest_length_m
    arcs[:, 1:] = shape
    return arcs


def test_sweep_is_valid_shapes_covering_nearly_every_stroke() -> None:
    g = RobotGeometry()
    plan = sweep_plan(g, 30)
    assert len(plan) == 30 + 4  # 2 radial points on the way out, 2 on the way back
    positions = np.array([shape_positions_mm(g, [a, b])[0] for a, b in plan])
    for shape in plan:
        assert within_limits(arcs_of(g, shape), g)  # inextensible, bend and stroke limits
    assert positions.min() >= 6.5 - 1e-6
    assert positions.max() <= 150 - 6.5 + 1e-6
    span = positions.max(axis=0) - positions.min(axis=0)
    assert np.all(span > 130), span  # every rod through ~90 % of its stroke
    # neighbouring points are close: the coordinated moves between them stay near the cone
    steps = np.abs(np.diff(positions[2:-2], axis=0)).max(axis=1)
    assert steps.max() < 16
    # the radial points fill the middle of every stroke
    middle = np.abs(positions[[0, 1, -2, -1]] - 75).max(axis=1)
    assert middle.max() < 50


def test_model_poses_are_valid_spread_and_toured() -> None:
    g = RobotGeometry()
    poses = model_poses(g, 40, seed=2)
    assert poses == model_poses(g, 40, seed=2)
    assert poses != model_poses(g, 40, seed=3)
    positions = np.array([shape_positions_mm(g, [a, b])[0] for a, b in poses])
    assert positions.min() >= 3.0
    assert positions.max() <= 147.0
    for shape in poses:
        assert within_limits(arcs_of(g, shape), g)
    phis = [p[0][1] for p in poses]
    assert np.ptp(np.unwrap(sorted(phis))) > 5.0  # directions all round
    tour = np.abs(np.diff(positions, axis=0)).max(axis=1).sum()
    rng = np.random.default_rng(0)
    shuffled = positions[rng.permutation(len(positions))]
    assert tour < 0.6 * np.abs(np.diff(shuffled, axis=0)).max(axis=1).sum()


def test_model_poses_that_cannot_be_found_are_an_error_not_a_hang() -> None:
    # a margin wider than half the stroke: no shape at all keeps every rod inside it
    with pytest.raises(CalibrationError, match=r"only 0 of 5 random shapes"):
        model_poses(RobotGeometry(), 5, seed=0, margin_mm=80.0)


@pytest.mark.parametrize("axis", range(6))
@pytest.mark.parametrize("pull", [True, False])
def test_hardstop_shapes_push_one_rod_only(axis: int, pull: bool) -> None:
    g = RobotGeometry()
    shape = end_shape(g, axis, pull)
    assert within_limits(arcs_of(g, shape), g)
    p = shape_positions_mm(g, [shape[0], shape[1]])[0]
    assert p[axis] == pytest.approx(150.0 if pull else 0.0, abs=1e-6)
    others = np.delete(p, axis)
    assert others.min() >= 16 - 1e-9
    assert others.max() <= 150 - 16 + 1e-9
    # on the temporary map, a target at the end is 8 mm past the rod's true stop
    nominal_end = 75 + (p[axis] - 75) / SHRINK
    assert abs(nominal_end - p[axis]) > 8.0


THREE = RobotDescription.from_toml(
    Path(__file__).resolve().parents[2] / "examples" / "robots" / "cablectl-3seg.toml"
)


def _first_segments(n: int) -> RobotDescription:
    """``cablectl-3seg.toml`` cut to its first ``n`` segments (and the cables ending there)."""
    return RobotDescription(
        name=f"cablectl-{n}seg",
        segments=THREE.segments[:n],
        cables=tuple(c for c in THREE.cables if c.ends_on_segment <= n),
    )


@pytest.mark.parametrize("segments", [1, 2, 3])
def test_hardstop_shapes_of_any_robot_push_one_rod_to_each_end(segments: int) -> None:
    """On 1, 2 and 3 segments (3, 6, 9 cables, through up to three segments, 2 mm end-stop
    margins): each cable's end shapes are valid, put its actuator at the ends of its usable
    travel and keep every other one 16 mm inside its stroke, and a target there lies past
    the stop on the temporary map."""
    robot = _first_segments(segments)
    limits = rk.bend_limits_rad(robot)
    moved: set[int] = set()
    for axis, cable in enumerate(robot.cables):
        lo, hi = cable.actuator.usable_mm
        for high in (True, False):
            shape = end_shape(robot, axis, high)
            assert len(shape) == segments
            arcs = np.zeros((1, segments, 3))
            arcs[0, :, 0] = [s.rest_length_m for s in robot.segments]
            arcs[0, :, 1:] = shape
            assert rk.within_bend_limits(arcs, robot)[0]
            assert (rk.bend_angles(arcs)[0] <= 0.95 * limits + 1e-12).all()
            p = shape_positions_mm(robot, list(shape))[0]
            assert p[axis] == pytest.approx(hi if high else lo, abs=1e-6)
            assert lo - 1e-9 <= p[axis] <= hi + 1e-9  # never beyond: refused
            others = np.delete(p, axis)
            assert others.min() >= 16 - 1e-9
            assert others.max() <= 150 - 16 + 1e-9
            assert overshoot_mm(robot, axis, high) > 6.0
            moved.update(j for j, (k, _) in enumerate(shape) if k)
    assert moved == set(range(segments))  # every segment bent by some end shape


def test_hardstop_shapes_of_a_reversed_actuator_swap_the_ends() -> None:
    """With ``sign = -1`` a pull lowers the position: the high end is a release."""
    robot = _first_segments(2)
    data = robot.model_dump()
    data["cables"][4]["actuator"]["sign"] = -1
    flipped = RobotDescription.model_validate(data)
    for high in (True, False):
        p = shape_positions_mm(flipped, list(end_shape(flipped, 4, high)))[0]
        assert p[4] == pytest.approx(148.0 if high else 2.0, abs=1e-6)
        # the same bend as the other end of the unflipped cable
        same = end_shape(robot, 4, not high)
        np.testing.assert_allclose(end_shape(flipped, 4, high), same, atol=1e-9)


def test_shrunk_map() -> None:
    cal = shrunk(Calibration.nominal(), 75.0)
    raw = Calibration.nominal().mm_to_raw([0.0, 75.0, 150.0, 10.0, 20.0, 30.0])
    assert cal.raw_to_mm(raw)[:3] == pytest.approx([7.5, 75.0, 142.5])
    per_axis = shrunk(Calibration.nominal(3), [75.0, 0.0, 150.0])
    assert per_axis.raw_to_mm(Calibration.nominal(3).mm_to_raw([150.0, 100.0, 50.0])) == (
        pytest.approx((142.5, 90.0, 60.0))
    )


async def test_csv_reference(tmp_path: Path) -> None:
    path = tmp_path / "ref.csv"
    path.write_text("index,x_mm,y_mm,z_mm\n# a comment\n0,1,2,400\n2,3,4,410\n")
    ref = CsvReference(path)
    assert await ref.tip_position_m(0) == pytest.approx((0.001, 0.002, 0.4))
    assert await ref.tip_position_m(1) is None
    with pytest.raises(ConfigError, match="need 6"):
        await ref.rod_positions_mm(0)
    path.write_text("0,1,2,3\n1,2,x,4\n")
    with pytest.raises(ConfigError, match="not numbers"):
        CsvReference(path)


async def test_manual_reference_asks_until_it_gets_numbers() -> None:
    answers = iter(["1 2", "10, 20, 30.5, 40, 50, 60", "skip", "1 2 400"])
    said: list[str] = []
    ref = ManualReference(ask=lambda prompt: next(answers), say=said.append)
    assert await ref.rod_positions_mm(0) == (10, 20, 30.5, 40, 50, 60)
    assert said
    assert "need 6" in said[0]
    assert await ref.rod_positions_mm(1) is None
    tip = await ref.tip_position_m(2)
    assert tip is not None
    assert tip == pytest.approx((0.001, 0.002, 0.4))


async def test_unknown_reference() -> None:
    with pytest.raises(UsageError, match="unknown reference"):
        await parse_reference("gauge")
    assert await parse_reference("hardstops") is None


def test_progress_bar() -> None:
    stream = io.StringIO()
    bar = Progress("calibrate", 4, stream=stream, enabled=True)
    for i in range(1, 5):
        bar.update(i)
    bar.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 4
    assert lines[-1].startswith("calibrate [" + "#" * 30 + "] 4/4")
    quiet = io.StringIO()
    Progress("x", 3, stream=quiet).update(1)  # not a terminal: silent
    assert quiet.getvalue() == ""
