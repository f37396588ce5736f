"""Time-optimal coordinated moves, asserted on simulated board time (never wall clock).

Plants: the control core's model (5.7 mm/s, τ = 50 ms, deadband 6 %) and the
emulator's physics driven directly (PWM quantisation, 2–4 % slower when pulling,
SoftPot nonlinearity behind a fitted calibration).
"""

from __future__ import annotations

import numpy as np
import pytest

from cablectl.control.loop import ControlLoop
from cablectl.control.path import bang_bang_time_s
from cablectl.control.plant import ActuatorParams
from cablectl.emulator.params import ActuatorParams as EmuActuatorParams
from cablectl.kinematics import RobotGeometry
from cablectl.motion.paths import arc_space_path, arcs_from_kappa_phi, manifold_deviation_mm
from cablectl.motion.simulate import ControlPlant, EmulatedPlant, measure_move, run_closed_loop

RATED = 5.7
TAU = 0.05


def case(d: float, sign: int, variant: int) -> tuple[list[float], list[float], int]:
    rng = np.random.default_rng(1000 + variant)
    shares = np.concatenate([[1.0], rng.uniform(-1.0, 1.0, 5)])
    rng.shuffle(shares)
    lead = int(np.argmax(np.abs(shares)))
    shares = shares * sign * (1.0 if shares[lead] > 0 else -1.0)
    centre = rng.uniform(10.0 + d / 2, 140.0 - d / 2)
    return (
        [float(centre - s * d / 2) for s in shares],
        [float(centre + s * d / 2) for s in shares],
        lead,
    )


def settled_loop(plant: ControlPlant | EmulatedPlant) -> ControlLoop:
    loop = ControlLoop()
    run_closed_loop(loop, plant, 0.2, start_time_s=1.0)
    return loop


@pytest.mark.parametrize("d", [15.0, 30.0, 100.0])
@pytest.mark.parametrize("sign", [1, -1])
def test_moves_of_15_mm_and_more_take_at_most_1_05_times_the_physical_minimum(
    d: float, sign: int
) -> None:
    start, goal, _ = case(d, sign, variant=int(d))
    plant = ControlPlant(start_mm=start, seed=int(d))
    loop = settled_loop(plant)
    f, _ = measure_move(loop, plant, goal, now=1.195)
    assert f.arrived_s <= 1.05 * d / RATED
    assert f.overshoot_mm <= 0.1
    assert f.final_error_mm <= 0.1
    # ...and within 1.5 % (plus the four settle samples) of the lag model's floor.
    assert f.arrived_s <= 1.015 * bang_bang_time_s(d, RATED, TAU) + 4 * 0.005


@pytest.mark.parametrize("d", [1.0, 2.0, 5.0, 10.0])
def test_short_moves_reach_the_bang_bang_floor(d: float) -> None:
    start, goal, _ = case(d, 1, variant=3)
    plant = ControlPlant(start_mm=start, seed=5)
    loop = settled_loop(plant)
    f, _ = measure_move(loop, plant, goal, now=1.195)
    floor = bang_bang_time_s(d, RATED, TAU)
    assert floor > d / RATED  # the floor: never at full speed long enough
    assert f.arrived_s <= floor + 0.05
    assert f.overshoot_mm <= 0.1


@pytest.mark.parametrize("d", [20.0, 50.0])
@pytest.mark.parametrize("sign", [1, -1])
def test_emulator_moves_run_at_its_true_top_speed(d: float, sign: int) -> None:
    start, goal, lead = case(d, sign, variant=7)
    plant = EmulatedPlant(start, seed=int(d))
    loop = settled_loop(plant)
    f, run = measure_move(loop, plant, goal, now=1.195)
    emu = EmuActuatorParams()
    pulling = goal[lead] > start[lead]
    mid = 0.5 * (start[lead] + goal[lead])
    v_true = emu.full_speed_mm_s * (
        1.0 - emu.pull_slowdown * (0.5 + 0.5 * mid / emu.stroke_mm) if pulling else 1.0
    )
    assert f.arrived_s <= 1.03 * bang_bang_time_s(d, v_true, TAU) + 4 * 0.005
    # The top speed it used was measured, not assumed (pulling: slower than rated).
    learned = loop.top_speeds_mm_s[lead][0 if pulling else 1]
    assert learned == pytest.approx(v_true, rel=0.02)
    direction = np.sign(np.asarray(goal) - np.asarray(start))
    moved = np.abs(np.asarray(goal) - np.asarray(start)) > 0
    past_rest = ((run.true_mm - run.true_mm[-1]) * direction)[:, moved].max()
    assert past_rest <= 0.1


def test_a_slower_actuator_is_measured_and_sets_the_pace() -> None:
    params = [ActuatorParams(speed_scale=0.9)] * 6
    start, goal, lead = case(50.0, 1, variant=2)
    plant = ControlPlant(params, start, seed=9)
    loop = settled_loop(plant)
    f, _ = measure_move(loop, plant, goal, now=1.195)
    assert loop.top_speeds_mm_s[lead][0] == pytest.approx(0.9 * RATED, rel=0.01)
    assert f.arrived_s <= 1.02 * bang_bang_time_s(50.0, 0.9 * RATED, TAU) + 4 * 0.005
    assert f.overshoot_mm <= 0.1


def test_followers_arrive_with_the_lead() -> None:
    start, goal, _ = case(40.0, 1, variant=5)
    plant = ControlPlant(start_mm=start, seed=2)
    loop = settled_loop(plant)
    _, run = measure_move(loop, plant, goal, now=1.195)
    s, g = np.asarray(start), np.asarray(goal)
    moving = np.abs(g - s) > 5.0
    frac = (run.true_mm[:, moving] - s[moving]) / (g - s)[moving]
    # At every instant each axis has done the same fraction of its travel (within 0.5 mm of
    # the lead's 40 mm, and within 2 % for the shortest moving axis).
    spread = (frac.max(axis=1) - frac.min(axis=1))[frac[:, 0] > 0.02]
    assert spread.max() < 0.02


def test_path_moves_keep_every_commanded_shape_constant_curvature() -> None:
    geom = RobotGeometry()
    a0 = arcs_from_kappa_phi([(0.0, 0.0), (0.0, 0.0)], geom)
    a1 = arcs_from_kappa_phi([(3.0, 0.8), (2.0, -1.5)], geom)
    path = arc_space_path(a0, a1, geom, samples=65)
    plant = ControlPlant(start_mm=path[0].tolist(), seed=3)
    loop = settled_loop(plant)
    plan = loop.move_along(path, 1.195)
    setpoints: list[tuple[float, ...]] = []

    def record(_now: float) -> None:
        move = loop.path_move
        if move is not None and loop.mode == "moving":
            setpoints.append(move.path.at(move.u)[0])  # the shape the move is at

    travel = np.abs(np.diff(path, axis=0)).sum(axis=0).max()
    run = run_closed_loop(loop, plant, travel / RATED + 1.5, start_time_s=1.2, on_sample=record)
    # Between the 65 samples the path is linear: within 1 µm of the manifold.
    assert manifold_deviation_mm(np.array(setpoints), geom).max() < 1e-3
    # The true shapes stay within the tracking error of it.
    assert manifold_deviation_mm(run.true_mm, geom).max() < 0.15
    assert not loop.moving
    assert np.abs(run.true_mm[-1] - path[-1]).max() < 0.1
    arrived = run.time_s[np.nonzero(run.moving)[0][-1] + 1] - 1.195
    assert arrived <= 1.05 * travel / RATED
    assert plan.lead_axis == int(np.argmax(np.abs(path[-1] - path[0])))


def test_parking_zeroes_an_arrived_axis_and_a_load_that_back_drives_it_unparks_it() -> None:
    from cablectl.control.loop import ControlConfig

    plant = ControlPlant(start_mm=[60.0] * 6, seed=4)
    loop = ControlLoop(ControlConfig(park_band_mm=0.015, unpark_band_mm=0.05))
    run_closed_loop(loop, plant, 0.2, start_time_s=1.0)
    loop.set_target([70.0] * 6, 1.195)
    run = run_closed_loop(loop, plant, 6.0, start_time_s=1.2)
    assert not loop.moving
    # Axes that reached the band are parked: duty 0 for the last second, and still there.
    parked = [i for i in range(6) if np.all(run.duty[-200:, i] == 0.0)]
    assert len(parked) >= 2, run.duty[-5:]
    assert np.abs(run.true_mm[-1, parked] - 70.0).max() < 0.03
    # A load back-drives a parked axis (as duty): past the unpark band the PID holds it again.
    axis = parked[0]
    load = [0.0] * 6
    load[axis] = 150.0
    plant.bank.disturbance_duty = load
    held = run_closed_loop(loop, plant, 3.0, start_time_s=7.2)
    assert np.any(held.duty[:, axis] != 0.0)
    assert abs(held.true_mm[-1, axis] - 70.0) < 0.1
    others = [i for i in parked if i != axis]
    assert np.all(held.duty[:, others] == 0.0)  # the other parked axes stay parked
