"""The mechanical truth itself: shape, sag, tension and slack, cables pulling against each other."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cablectl.emulator import EmulatorParams
from cablectl.emulator.mechanics import (
    MechanicalModel,
    MechanicsParams,
    gravity_vector,
    section_mass_kg,
)
from cablectl.emulator.plant import Plant
from cablectl.errors import ConfigError
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription

ROBOTS = Path(__file__).resolve().parents[2] / "examples" / "robots"
TWO = RobotDescription.from_toml(ROBOTS / "cablectl-2seg.toml")
WEIGHTLESS = MechanicsParams(gravity_m_s2=0.0, joint_friction_nm=0.0)


def _mech_arcs(robot: RobotDescription, bends: np.ndarray) -> np.ndarray:
    """CC arcs the section chain takes exactly: per segment (bend angle, phi), equal joints.

    With a ball joint half-way between two discs of spacing h, a joint angle t puts the discs
    h cos(t/2) apart along the chord, so the n-section arc has s = n h cos(t/2) / sinc(t/2).
    """
    out = np.empty((robot.segment_count, 3))
    for j, (seg, (bend, phi)) in enumerate(zip(robot.segments, bends, strict=True)):
        n = seg.sections or 10
        h = seg.rest_length_m / n
        t = bend / n
        s = n * h * math.cos(t / 2) / (math.sin(t / 2) / (t / 2)) if t else n * h
        out[j] = (s, bend / s, phi)
    return out


def _random_bends(rng: np.random.Generator, robot: RobotDescription, count: int) -> np.ndarray:
    limits = np.array([s.max_bend_rad for s in robot.segments])
    bend = 0.8 * limits * np.sqrt(rng.uniform(0.05, 1.0, (count, robot.segment_count)))
    phi = rng.uniform(-math.pi, math.pi, (count, robot.segment_count))
    return np.stack([bend, phi], axis=-1)


def test_weightless_equal_joints_take_the_constant_curvature_shape() -> None:
    # the shape the chain settles in, whatever the commanded lengths: the CC shape of its own
    # cable lengths (equal joint angles in every segment)
    rng = np.random.default_rng(22)
    mech = MechanicalModel(TWO, WEIGHTLESS)
    for bends in _random_bends(rng, TWO, 6):
        arcs = _mech_arcs(TWO, bends)
        positions = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, TWO), TWO)
        mech.settle(positions)
        state = mech.state()
        own = rk.tip_transform(rk.lengths_to_arcs(state.path_lengths_m, TWO))
        assert np.linalg.norm(state.tip_transform[:3, 3] - own[:3, 3]) < 0.5e-3
        # and equal joint angles: every disc of a segment turned by the same step
        frames = state.section_frames
        start = 0
        for end in state.segment_ends:
            steps = [
                math.acos(
                    np.clip(
                        (np.trace(frames[i][:3, :3].T @ frames[i + 1][:3, :3]) - 1) / 2, -1.0, 1.0
                    )
                )
                for i in range(start, end)
            ]
            assert max(steps) - min(steps) < 2e-3
            start = end


@pytest.mark.slow
def test_weightless_consistent_lengths_reach_the_kinematics_tip() -> None:
    # stiff cables (the cables' stretch out of the way): the lengths of a CC shape the chain
    # can take put the tip where the kinematics says, within 0.5 mm
    rng = np.random.default_rng(7)
    stiff = replace(WEIGHTLESS, cable_modulus_pa=193e9 * 100)
    mech = MechanicalModel(TWO, stiff)
    worst = 0.0
    for bends in _random_bends(rng, TWO, 6):
        arcs = _mech_arcs(TWO, bends)
        positions = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, TWO), TWO)
        mech.settle(positions)
        tip = mech.state().tip_transform[:3, 3]
        worst = max(worst, float(np.linalg.norm(tip - rk.tip_transform(arcs)[:3, 3])))
    assert worst < 0.5e-3


def test_three_segments_and_the_mocap_robot_stand_straight_upright() -> None:
    for name in ("cablectl-3seg.toml", "ftdcr-v4.toml"):
        robot = RobotDescription.from_toml(ROBOTS / name)
        mech = MechanicalModel(robot, MechanicsParams(joint_friction_nm=0.0))
        state = mech.state()
        total = sum(s.rest_length_m for s in robot.segments)
        # the mocap robot's holes are not symmetric: its preload bends it a few µm
        assert state.tip_transform[:3, 3] == pytest.approx([0.0, 0.0, total], abs=0.1e-3)
        assert not state.slack.any()
        preload = mech.params.cable_preload_n
        symmetric = name == "cablectl-3seg.toml"
        assert state.tensions_n == pytest.approx(preload, rel=1e-3 if symmetric else 0.25)


def test_the_horizontal_robot_sags_as_its_joint_stiffness_says() -> None:
    # every cable paid out so far that it stays slack: only the joints hold the weight
    params = MechanicsParams(mount="horizontal", joint_friction_nm=0.0)
    routed = rk.routed_model(TWO)
    slack = routed.zero_mm - routed.sign * 20.0
    mech = MechanicalModel(TWO, params, slack)
    state = mech.state()
    assert state.slack.all()
    assert not state.tensions_n.any()
    # hand calculation, small angles: joint i carries the gravity moment of every section
    # beyond it, m g (z_b - z_i), and turns by that over its stiffness; the tip drops by the
    # sum of those turns times the joint's distance to the tip
    masses = section_mass_kg(TWO, params)
    k = 2000.0 * np.array([s.diameter_m for s in TWO.segments]) ** 2
    z_body, z_joint, mass, stiffness = [], [], [], []
    z = 0.0
    for j, seg in enumerate(TWO.segments):
        n = seg.sections or 0
        h = seg.rest_length_m / n
        for _ in range(n):
            z_joint.append(z + h / 2)
            z += h
            z_body.append(z)
            mass.append(masses[j])
            stiffness.append(k[j])
    zb, zj, m = np.array(z_body), np.array(z_joint), np.array(mass)
    g = 9.81
    torque = np.array([np.sum(m[i:] * g * (zb[i:] - zj[i])) for i in range(len(zj))])
    sag = np.sum(torque / np.array(stiffness) * (z - zj))
    assert 0.01 < sag < 0.1  # centimetres: a visible sag
    tip = state.tip_transform[:3, 3]
    assert gravity_vector("horizontal", 1.0)[0] < 0  # gravity along the base's -x
    assert -tip[0] == pytest.approx(sag, rel=0.05)
    # a 50 g tip payload adds m g (z_tip - z_i) to every joint's moment
    loaded = MechanicalModel(TWO, replace(params, tip_mass_kg=0.05), slack)
    extra = np.sum(0.05 * g * (z - zj) ** 2 / np.array(stiffness))
    drop = state.tip_transform[0, 3] - loaded.state().tip_transform[0, 3]
    assert drop == pytest.approx(extra, rel=0.1)
    # hanging, the weight pulls the chain straight: no bend at all
    hanging = MechanicalModel(TWO, replace(params, mount="hanging"), slack).state()
    assert hanging.tip_transform[:3, 3] == pytest.approx([0.0, 0.0, z], abs=1e-6)
    # the paper's tubes: polypropylene 0.20 m of Ø0.14 m, PVC 0.22 m of Ø0.08 m, 3.5/2 mm walls
    assert masses[0] * 7 == pytest.approx(0.58, abs=0.01)
    assert masses[1] * 7 == pytest.approx(0.24, abs=0.01)


def test_taut_cables_pull_and_slack_ones_do_not() -> None:
    mech = MechanicalModel(TWO, MechanicsParams())
    arcs = np.array([[0.2, 3.0, math.radians(90)], [0.22, 0.0, 0.0]])
    positions = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, TWO), TWO)
    positions[1] -= 8.0  # cable 2 paid out 8 mm more: slack
    mech.settle(positions)
    state = mech.state()
    assert state.slack[1]
    assert state.tensions_n[1] == 0.0
    stretch = state.path_lengths_m - state.free_lengths_m
    assert stretch[1] < -1e-3
    taut = ~state.slack
    assert taut[0]  # cable 1 (at 90°) bends segment 1 towards it
    assert np.all(state.tensions_n[taut] > 0.0)
    assert state.tensions_n[taut] == pytest.approx(mech.cable_stiffness[taut] * stretch[taut])
    # cable 1 pulls the segment over: its tension holds the joints' spring moment
    assert state.tensions_n[0] > 30.0
    tip = state.tip_transform[:3, 3]
    assert tip[1] > 0.05  # bent towards +y (cable 1's side)


def test_two_cables_driven_against_each_other_stall_and_stretch() -> None:
    params = EmulatorParams.ideal(seed=3, truth="mech")
    plant = Plant(params)
    start = plant.actuators.positions_mm
    plant.apply([1000, 1000, 0, 0, 0, 0])  # pull cables 1 and 2 in, cable 3 held
    for _ in range(1200):
        plant.step(0.005)
    moved = np.array(plant.actuators.positions_mm) - np.array(start)
    free_travel = params.actuator.full_speed_mm_s * 6.0
    # the pulled cables take up the bend and their own stretch (a few mm), then stall
    assert 0.0 < moved[0] < 0.5 * free_travel
    assert 0.0 < moved[1] < 0.5 * free_travel
    assert max(abs(v) for v in plant.actuators.speeds_mm_s[:2]) < 0.05 * 5.7  # stalled
    assert plant.mechanics is not None
    state = plant.mechanics.state()
    stall = params.actuator.stall_force_n
    assert state.tensions_n[0] > 0.9 * stall
    assert state.tensions_n[1] > 0.9 * stall
    # the held cable takes the bend the other two force on it by stretching
    assert state.path_lengths_m[2] - state.free_lengths_m[2] > 1e-3
    # one cable pulled while the other two pay out moves freely
    plant2 = Plant(params)
    plant2.apply([1000, -1000, -1000, 0, 0, 0])
    for _ in range(1200):
        plant2.step(0.005)
    assert plant2.actuators.positions_mm[0] - start[0] > 0.9 * free_travel


def test_joint_friction_leaves_a_hysteresis_that_vanishes_without_it() -> None:
    arcs = np.array([[0.2, 2.0, 0.0], [0.22, 2.0, 0.0]])
    target = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, TWO), TWO)
    straight = rk.routed_model(TWO).zero_mm
    beyond = straight + 2.0 * (target - straight)

    def approach(friction: float) -> float:
        params = MechanicsParams(mount="horizontal", joint_friction_nm=friction)
        from_below = MechanicalModel(TWO, params, straight)
        from_below.settle(target)
        from_above = MechanicalModel(TWO, params, straight)
        from_above.settle(beyond)
        from_above.settle(target)
        a = from_below.state().tip_transform[:3, 3]
        b = from_above.state().tip_transform[:3, 3]
        return float(np.linalg.norm(a - b))

    assert approach(0.0) < 0.005e-3
    assert approach(0.02) > 0.02e-3


def test_mechanics_params_are_checked() -> None:
    with pytest.raises(ConfigError):
        MechanicsParams(mount="sideways")  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        MechanicsParams(truth_period_s=0.05)
    with pytest.raises(ConfigError):
        MechanicsParams(joint_friction_nm=-1.0)
    with pytest.raises(ConfigError):
        MechanicalModel(TWO, MechanicsParams(joint_stiffness_nm_per_rad=(1.0,)))
    with pytest.raises(ConfigError):
        EmulatorParams(truth="fem")  # type: ignore[arg-type]


def test_a_step_mujoco_finds_unstable_is_settled_again(monkeypatch: pytest.MonkeyPatch) -> None:
    import cablectl.emulator.mechanics as mechanics

    stiff = replace(WEIGHTLESS, cable_modulus_pa=193e9 * 100)
    arcs = _mech_arcs(TWO, np.array([[0.5, 0.5], [0.4, 2.0]]))
    target = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, TWO), TWO)
    calm = MechanicalModel(TWO, stiff)
    calm.settle(target)
    assert calm.instabilities == 0
    # no ramp: the whole move in one step of 100x stiff cables, which MuJoCo cannot integrate
    monkeypatch.setattr(mechanics, "_RAMP_MM", 1e3)
    monkeypatch.setattr(mechanics, "_RAMP_N", 1e12)
    jumpy = MechanicalModel(TWO, stiff)
    jumpy.settle(target)
    assert jumpy.instabilities >= 1
    assert np.allclose(jumpy.state().tip_transform, calm.state().tip_transform, atol=1e-5)


def test_the_command_line_chooses_the_truth_and_the_mount() -> None:
    import argparse

    from cablectl.cli import demo, emulator

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    emulator.register(sub)
    demo.register(sub)
    args = parser.parse_args(
        ["emulator", "--truth", "mech", "--mount", "horizontal", "--tip-mass-kg", "0.1"]
    )
    params = emulator.params_from_args(args)
    assert params.truth == "mech"
    assert params.mechanics.mount == "horizontal"
    assert params.mechanics.tip_mass_kg == 0.1
    assert emulator.params_from_args(parser.parse_args(["emulator"])).truth == "mech"
    assert emulator.params_from_args(parser.parse_args(["emulator", "--ideal"])).truth == "cc"
    assert emulator.truth_from_args(parser.parse_args(["demo"])) == "mech"
    assert emulator.truth_from_args(parser.parse_args(["demo", "--truth", "cc"])) == "cc"
    shown = parser.parse_args(["demo", "--truth", "mech", "--mount", "hanging"])
    assert emulator.mechanics_from_args(shown).mount == "hanging"
    with pytest.raises(SystemExit):
        parser.parse_args(["emulator", "--mount", "sideways"])


def test_every_instability_is_recovered_and_the_robot_keeps_its_weight() -> None:
    horizontal = MechanicsParams(mount="horizontal")
    arcs = _mech_arcs(TWO, np.array([[0.5, 0.5], [0.4, 2.0]]))
    target = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, TWO), TWO)
    calm = MechanicalModel(TWO, horizontal)
    calm.settle(target)
    loads = calm.data.xfrc_applied.copy()
    assert np.any(loads[:, :3] != 0.0)  # gravity, as applied forces
    kicked = MechanicalModel(TWO, horizontal)
    kicked.settle(target)
    for times in (1, 2, 3):
        # a force no step can integrate: MuJoCo resets the robot and zeroes the loads
        kicked.data.xfrc_applied[-1, :3] = 1e15
        kicked.step()
        assert kicked.instabilities == times
        np.testing.assert_array_equal(kicked.data.xfrc_applied, loads)
    np.testing.assert_allclose(
        kicked.state().tip_transform[:3, 3], calm.state().tip_transform[:3, 3], atol=2e-4
    )
