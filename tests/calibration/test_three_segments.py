"""Calibration of the three-segment, nine-cable robot: plans, the model fit, end to end.

The quick tier checks the sweep and the model poses are valid shapes of the robot file and
that the fit of its 45 parameters recovers a seeded built robot from synthetic data; the slow
tier runs ``calibrate sensors`` and ``calibrate model`` through the daemon on the emulator's
built robot (seed 7) and moves the tip with the result, on one board and (from the command
line) on two Unos, and ``--reference hardstops`` on a robot file of two boards.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from cablectl.calibration.emulated import EmulatedRig, emulated_rig, tip_errors_mm
from cablectl.calibration.hardstops import hardstops_to_file
from cablectl.calibration.model_fit import (
    fit_description,
    parameter_count,
    predict_description_tips_m,
)
from cablectl.calibration.procedures import (
    Robot,
    default_poses,
    model_poses,
    shape_positions_mm,
    sweep_plan,
)
from cablectl.calibration.references import CsvReference, EmulatorReference, ManualReference
from cablectl.calibration.run import model_to_file, sensors_to_file
from cablectl.cli import main
from cablectl.control.calibration import RAW_FULL_SCALE, Calibration
from cablectl.control.monitor import MonitorConfig
from cablectl.daemon.config import SafetyConfig
from cablectl.emulator import EmulatorParams
from cablectl.emulator.params import RobotModel
from cablectl.errors import ApiError, ConfigError
from cablectl.robot import RobotDescription
from cablectl.robot import kinematics as rk

ROBOT_FILE = Path(__file__).resolve().parents[2] / "examples" / "robots" / "cablectl-3seg.toml"
ROBOT = RobotDescription.from_toml(ROBOT_FILE)


def _arcs(shapes: list[tuple[tuple[float, float], ...]]) -> np.ndarray:
    arcs = np.zeros((len(shapes), ROBOT.segment_count, 3))
    arcs[:, :, 0] = rk.routed_model(ROBOT).rest_length_m
    arcs[:, :, 1:] = np.asarray(shapes)
    return arcs


def test_the_sweep_moves_every_rod_over_its_stroke_through_valid_shapes() -> None:
    plan = sweep_plan(ROBOT, 22)
    assert len(plan) == 26
    assert all(len(shape) == 3 for shape in plan)
    assert rk.within_bend_limits(_arcs(plan), ROBOT).all()
    positions = shape_positions_mm(ROBOT, [pair for shape in plan for pair in shape])
    assert positions.shape == (26, 9)
    assert positions.min() >= 6.5 - 1e-6
    assert positions.max() <= 150.0 - 6.5 + 1e-6
    # the sensor fit needs every SoftPot read over most of its track
    spans = positions.max(axis=0) - positions.min(axis=0)
    assert spans.min() > 0.75 * (150.0 - 2 * 6.5), spans


def test_the_model_poses_are_valid_shapes_inside_the_travel() -> None:
    count = default_poses(ROBOT)
    assert parameter_count(ROBOT) == 9 + 2 * (3 * 1 + 3 * 2 + 3 * 3)
    assert 3 * (count - count // 4) >= 2 * parameter_count(ROBOT)
    poses = model_poses(ROBOT, count, seed=3)
    assert len(poses) == count
    arcs = _arcs(poses)
    assert rk.within_bend_limits(arcs, ROBOT).all()
    bends = rk.bend_angles(arcs) / rk.bend_limits_rad(ROBOT)
    assert bends.max() <= 0.7 + 1e-12
    positions = shape_positions_mm(ROBOT, [pair for shape in poses for pair in shape])
    assert positions.min() >= 3.0
    assert positions.max() <= 147.0


async def test_references_read_one_rod_per_cable(tmp_path: Path) -> None:
    path = tmp_path / "rods.csv"
    path.write_text("index,rods...\n0," + ",".join(str(10 * i) for i in range(1, 10)) + "\n")
    ref = CsvReference(path)
    assert await ref.rod_positions_mm(0, 9) == tuple(float(10 * i) for i in range(1, 10))
    with pytest.raises(ConfigError, match="need 6"):
        await ref.rod_positions_mm(0)
    prompts: list[str] = []
    answers = iter(["1 2 3 4 5 6", " ".join(["7"] * 9)])

    def ask(prompt: str) -> str:
        prompts.append(prompt)
        return next(answers)

    manual = ManualReference(ask=ask, say=lambda _: None)
    assert await manual.rod_positions_mm(3, 9) == (7.0,) * 9
    assert "rods 1-9" in prompts[0]


def _synthetic(seed: int) -> tuple[RobotDescription, np.ndarray, np.ndarray]:
    """The seeded built robot, and what the instruments see at the poses of a model run."""
    true = RobotModel.build(EmulatorParams(seed=seed, robot=ROBOT)).description
    assert true is not None
    rng = np.random.default_rng(seed)
    poses = model_poses(true, default_poses(ROBOT), seed=seed)
    positions = shape_positions_mm(true, [pair for shape in poses for pair in shape])
    tips = predict_description_tips_m(true, positions)
    # calibrated SoftPots (~0.01 mm) and a marker (0.1 mm, 4 frames)
    return (
        true,
        positions + rng.normal(0, 0.01, positions.shape),
        tips + rng.normal(0, 0.05e-3, tips.shape),
    )


def _check_recovered(fitted: RobotDescription, true: RobotDescription) -> None:
    offsets = [(f.length_offset_m - t.length_offset_m) * 1e3 for f, t in zip(
        fitted.cables, true.cables, strict=True)]  # fmt: skip
    assert max(map(abs, offsets)) < 0.2, offsets
    for f, t in zip(fitted.cables, true.cables, strict=True):
        for hf, ht in zip(f.route, t.route, strict=True):
            assert abs(hf.radius_m / ht.radius_m - 1) < 0.01, (f.name, hf, ht)
            assert abs(math.degrees(hf.angle_rad - ht.angle_rad)) < 0.5, (f.name, hf, ht)


@pytest.mark.parametrize("seed", [7, *(pytest.param(s, marks=pytest.mark.slow) for s in (8, 9))])
def test_the_fit_recovers_the_seeded_three_segment_robot(seed: int) -> None:
    true, positions, tips = _synthetic(seed)
    fit = fit_description(ROBOT, positions, tips)
    # the noise floor: the true robot's own held-out error on these noisy measurements (the
    # SoftPot noise, through 0.6 m of robot, moves the tip more than on today's robot)
    held = np.arange(positions.shape[0]) % 4 == 3
    floor = np.linalg.norm(predict_description_tips_m(true, positions[held]) - tips[held], axis=1)
    floor_mm = float(np.sqrt(np.mean(floor**2))) * 1e3
    print(
        f"3-seg synthetic seed {seed}: held-out tip RMS {fit.rms_before_mm:.2f} → "
        f"{fit.rms_after_mm:.3f} mm ({fit.holdout_after_mm.size} poses; the true robot "
        f"{floor_mm:.3f} mm)"
    )
    assert fit.rms_before_mm > 2.0  # the drawing is millimetres off
    assert floor_mm < 0.2
    assert fit.rms_after_mm < 1.5 * floor_mm
    _check_recovered(fit.description, true)


def test_the_drawing_is_its_own_fit() -> None:
    poses = model_poses(ROBOT, 60, seed=1)
    positions = shape_positions_mm(ROBOT, [pair for shape in poses for pair in shape])
    fit = fit_description(ROBOT, positions, predict_description_tips_m(ROBOT, positions))
    assert fit.rms_after_mm < 1e-6
    assert np.max(np.abs(fit.parameters)) < 1e-6


@pytest.mark.slow
@pytest.mark.timeout(1200)  # nine axes, 20 + 48 points: minutes of wall time on a busy machine
async def test_calibrate_the_three_segment_robot_through_the_daemon(tmp_path: Path) -> None:
    params = EmulatorParams(seed=7, robot=ROBOT)
    goals = ([0.05, -0.02, 0.56], [-0.08, 0.06, 0.52])
    async with emulated_rig(params, robot_file=str(ROBOT_FILE)) as rig:
        robot = Robot(rig.client)
        before = await tip_errors_mm(rig, goals)
        ref = await EmulatorReference.connect(rig.control_socket, seed=3)
        try:
            await sensors_to_file(rig.client, ref, tmp_path / "s.toml", points=16)
            _, measured = await robot.samples(20)
            rods = np.abs(measured - np.array(rig.emulator.truth().positions_mm))
            assert measured.shape == (9,)
            assert rods.max() < 0.1, rods
            # 36 fitted poses (108 residuals) for 45 parameters, 12 held out
            model = await model_to_file(rig.client, ref, tmp_path / "m.toml", poses=48, seed=3)
        finally:
            await ref.close()
        f = model.fit
        poses = f.holdout_after_mm.size + f.fit_residuals_mm.size
        print(
            f"3-seg built robot (seed 7) through the daemon: held-out tip RMS "
            f"{f.rms_before_mm:.2f} → {f.rms_after_mm:.3f} mm (max {f.max_after_mm:.3f} mm, "
            f"{f.holdout_after_mm.size} held out of {poses} poses)"
        )
        assert f.rms_before_mm > 2.0
        assert f.rms_after_mm < 0.3
        # the fitted description is in force and is a robot file itself
        in_force = RobotDescription.model_validate(await rig.client.rpc.call("get_robot"))
        assert any(c.length_offset_m for c in in_force.cables)
        written = (tmp_path / "m.toml").read_text()
        assert "[calibration]" in written
        errors = await tip_errors_mm(rig, goals)
        print(
            "3-seg set_tip, tip from the goal on the truth before → after calibration: "
            + ", ".join(f"{b:.2f} → {a:.3f} mm" for b, a in zip(before, errors, strict=True))
        )
        # 0.6 m of robot over rods known to ~0.03 mm: a tip within 1 mm, and far better
        assert max(errors) < 1.0, errors
        assert max(errors) < 0.2 * min(before), (before, errors)
        # a description of another robot is refused, the fitted one stays in force
        other = tmp_path / "other.toml"
        other.write_text((ROBOT_FILE.parent / "cablectl-2seg.toml").read_text())
        with pytest.raises(ApiError, match="not a calibration"):
            await rig.client.rpc.call("load_geometry", {"path": str(other)})
        assert await rig.client.rpc.call("get_robot") == in_force.model_dump(mode="json")


TWO_UNOS = ROBOT_FILE.parent / "cablectl-3seg-2uno.toml"


@pytest.mark.slow
@pytest.mark.timeout(1200)
async def test_calibrate_the_robot_on_two_unos_from_the_command_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``cablectl calibrate sensors`` and ``model`` on the same robot wired to two Unos (cables
    7-9 on board 1): every rod, board 1's too, read within 0.1 mm of the truth after the
    SoftPots, and the tip lands within a millimetre after both."""
    robot = RobotDescription.from_toml(TWO_UNOS)
    params = EmulatorParams(seed=7, robot=robot)
    goals = ([0.05, -0.02, 0.56], [-0.08, 0.06, 0.52])
    async with emulated_rig(params, robot_file=str(TWO_UNOS)) as rig:
        assert len(rig.emulator.boards) == 2
        before = await tip_errors_mm(rig, goals)
        common = [
            "--socket",
            rig.daemon.socket_path,
            "--reference",
            f"emulator:{rig.control_socket}",
        ]
        common += ["--seed", "3", "--no-progress"]
        argv = [
            "calibrate",
            "sensors",
            *common,
            "--out",
            str(tmp_path / "s.toml"),
            "--points",
            "16",
        ]
        code = await asyncio.to_thread(main, argv)
        out, err = capsys.readouterr()
        assert code == 0, out + err
        print(out.strip())
        _, measured = await Robot(rig.client).samples(20)
        rods = np.abs(measured - np.array(rig.emulator.truth().positions_mm))
        assert measured.shape == (9,)
        assert rods.max() < 0.1, rods
        argv = ["calibrate", "model", *common, "--out", str(tmp_path / "m.toml"), "--poses", "48"]
        code = await asyncio.to_thread(main, argv)
        out, err = capsys.readouterr()
        assert code == 0, out + err
        print(out.strip())
        in_force = RobotDescription.model_validate(await rig.client.rpc.call("get_robot"))
        assert any(c.length_offset_m for c in in_force.cables)
        assert [c.actuator for c in in_force.cables] == [c.actuator for c in robot.cables]
        errors = await tip_errors_mm(rig, goals)
        print(
            "two Unos set_tip, tip from the goal on the truth before → after calibration: "
            + ", ".join(f"{b:.2f} → {a:.3f} mm" for b, a in zip(before, errors, strict=True))
        )
        assert max(errors) < 1.0, errors
        assert max(errors) < 0.2 * min(before), (before, errors)


def _map_error_mm(rig: EmulatedRig, calibration: Calibration) -> np.ndarray:
    """Per axis, max |calibrated − true| over the stroke (noise-free SoftPot readings)."""
    sensors = rig.emulator.board.plant.sensors
    p = np.linspace(0.0, 150.0, 151)
    return np.array(
        [
            np.max(
                np.abs(
                    axis.raw_to_mm_array(
                        [sensors.wiper_fraction(ch, v) * RAW_FULL_SCALE for v in p]
                    )
                    - p
                )
            )
            for ch, axis in enumerate(calibration.axes)
        ]
    )


def _one_segment_on_two_boards() -> RobotDescription:
    """``cablectl-3seg.toml``'s first segment, its cables 1 and 2 on board 0, cable 3 on
    board 1 (model boards of the channels they use)."""
    data = ROBOT.model_dump()
    data["name"] = "one-segment-two-boards"
    data["segments"] = data["segments"][:1]
    data["cables"] = [c for c in data["cables"] if c["ends_on_segment"] == 1]
    data["cables"][2]["actuator"].update(board=1, channel=0)
    return RobotDescription.model_validate(data)


@pytest.mark.slow
@pytest.mark.timeout(900)
async def test_hardstops_on_a_robot_file_of_two_boards(tmp_path: Path) -> None:
    """``--reference hardstops`` on a robot description over the daemon, a cable on each of
    two boards (the end shapes of 1, 2 and 3 segments: test_procedures_pure.py): every rod
    driven into both its stops, no fault, the two-point lines better than the nominal map
    (the track's nonlinearity stays: within 2.5 mm)."""
    robot = _one_segment_on_two_boards()
    path = tmp_path / "robot.toml"
    robot.save_toml(path)
    params = EmulatorParams(seed=7, robot=robot)
    # the rods rest on their stops for the reading: a stall only after 3 s of it
    safety = SafetyConfig(monitor=MonitorConfig(stall_window_s=3.0))
    async with emulated_rig(
        params, robot_file=str(path), soft_limit_margin_mm=-8.0, safety=safety
    ) as rig:
        assert len(rig.emulator.boards) == 2
        run = await hardstops_to_file(rig.client, tmp_path / "hs.toml")
        nominal = _map_error_mm(rig, Calibration.nominal(3))
        fitted = _map_error_mm(rig, run.calibration)
        status = await rig.client.get_status()
    print(
        f"hardstops, one segment on two boards: {run.board_s:.0f} s robot, {run.wall_s:.0f} s "
        f"wall; map error per axis nominal {np.round(nominal, 2).tolist()} → "
        f"{np.round(fitted, 2).tolist()} mm"
    )
    assert len(run.raw_low) == len(run.raw_high) == 3
    assert status["fault"] is None
    assert fitted.max() < 2.5
    assert fitted.mean() < 0.6 * nominal.mean(), (nominal, fitted)
