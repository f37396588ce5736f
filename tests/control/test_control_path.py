"""The pure pieces of time-optimal motion: lag-model times, speed estimation, paths, monitors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cablectl.control.loop import ControlLoop, StepSample
from cablectl.control.path import (
    SampledPath,
    TopSpeedEstimator,
    bang_bang_time_s,
    stop_distance,
)
from cablectl.control.plant import ActuatorBank, ActuatorParams
from cablectl.errors import UsageError

P = 0.005


def test_bang_bang_time_matches_a_simulated_lag_actuator() -> None:
    tau, v = 0.05, 5.7
    for d in (0.5, 3.0, 40.0):
        t = bang_bang_time_s(d, v, tau)
        # Full duty, then full reverse, on the exact first-order model: switch where the
        # coast (stop_distance) ends at d, stop when the speed crosses zero.
        bank = ActuatorBank([ActuatorParams(deadband_duty=0.0, time_constant_s=tau)], [0.0])
        dt, now, duty = 1e-5, 0.0, 1000.0
        while True:
            vel = bank.velocities_mm_s[0]
            if duty > 0 and bank.positions_mm[0] + stop_distance(vel, v, tau) >= d:
                duty = -1000.0
            if duty < 0 and vel <= 0.0:
                break
            bank.advance([duty], dt)
            now += dt
        assert bank.positions_mm[0] == pytest.approx(d, abs=1e-3)
        assert now == pytest.approx(t, abs=1e-4)
    # Long moves: D/V plus 2 τ ln 2.
    assert bang_bang_time_s(100.0, v, tau) == pytest.approx(100.0 / v + 2 * tau * math.log(2))


def test_stop_distance_of_full_speed_is_v_tau_one_minus_ln2() -> None:
    assert stop_distance(5.7, 5.7, 0.05) == pytest.approx(5.7 * 0.05 * (1 - math.log(2)))
    assert stop_distance(0.0, 5.7, 0.05) == 0.0


def test_top_speed_is_learned_at_full_duty_only_and_a_stall_teaches_nothing() -> None:
    est = TopSpeedEstimator(5.7)
    rng = np.random.default_rng(1)
    t, x = 0.0, 10.0
    for _ in range(400):  # 2 s at full duty, 5.2 mm/s, noisy sensor
        est.observe(t, x + 0.05 * rng.standard_normal(), 1000.0, P)
        t += P
        x += 5.2 * P
    assert est.speed(1.0) == pytest.approx(5.2, rel=0.01)
    assert est.speed(-1.0) == 5.7  # the other direction was never measured
    for _ in range(400):  # part duty: nothing learned
        est.observe(t, x, 600.0, P)
        t += P
        x += 3.0 * P
    assert est.speed(1.0) == pytest.approx(5.2, rel=0.01)
    for _ in range(400):  # full duty against a jam
        est.observe(t, x, 1000.0, P)
        t += P
    assert est.speed(1.0) == pytest.approx(5.2, rel=0.01)


def test_sampled_path_interpolates_and_refuses_bad_shapes() -> None:
    path = SampledPath([[0.0, 0.0], [1.0, 2.0], [1.0, 4.0]])
    assert path.segments == 2
    assert path.at(0.25) == ((0.5, 1.0), (2.0, 4.0))
    assert path.at(0.75) == ((1.0, 3.0), (0.0, 4.0))
    assert path.at(2.0)[0] == (1.0, 4.0)
    assert path.length_mm() == (1.0, 4.0)
    repeated = SampledPath([[0.0, 0.0], [1.0, 2.0], [1.0, 2.0], [1.0, 4.0]])
    assert repeated.points().tolist() == [[0.0, 0.0], [1.0, 2.0], [1.0, 4.0]]
    assert SampledPath([[3.0, 3.0]] * 4).segments == 1  # a path that stays put
    with pytest.raises(UsageError):
        SampledPath([[0.0, 0.0]])
    with pytest.raises(UsageError):
        SampledPath([[0.0, math.nan], [1.0, 1.0]])


def test_a_path_with_a_pause_in_it_runs_to_its_end() -> None:
    loop = ControlLoop()
    loop.step(0.0, [50.0] * 6)
    loop.move_along([[50.0] * 6, [55.0] * 6, [55.0] * 6, [60.0] * 6], 0.0)
    pos = [50.0] * 6
    t = P
    while t < 4.0:  # 10 mm at 5.7 mm/s, then hold (an ideal actuator: no lag, no deadband)
        duties = loop.step(t, pos)
        pos = [p + 5.7 * P * d / 1000.0 for p, d in zip(pos, duties, strict=True)]
        t += P
    assert loop.mode == "holding"
    assert loop.status().targets_mm == (60.0,) * 6
    assert pos == pytest.approx([60.0] * 6, abs=0.1)


def test_move_along_refuses_samples_out_of_range_and_starts_at_the_present_position() -> None:
    loop = ControlLoop()
    loop.step(0.0, [50.0] * 6)
    with pytest.raises(UsageError, match="path sample 1"):
        loop.move_along([[50.0] * 6, [50.0] * 5 + [151.0]], 0.0)
    plan = loop.move_along([[60.0] * 6, [70.0] * 6], 0.0)
    move = loop.path_move
    assert move is not None
    assert move.path.segments >= 32  # a finer grid for the offset's fade, no piece in front
    assert plan.start_mm == (50.0,) * 6
    assert plan.goal_mm == (70.0,) * 6


class Recorder:
    def __init__(self) -> None:
        self.samples: list[StepSample] = []

    def observe(self, sample: StepSample) -> None:
        self.samples.append(sample)


def test_a_monitor_sees_every_axis_every_step() -> None:
    rec = Recorder()
    loop = ControlLoop(monitors=[rec])
    loop.step(0.0, [50.0] * 6)
    loop.set_target([60.0, 50.0, 50.0, 50.0, 50.0, 45.0], 0.0)
    pos = [50.0] * 6
    for k in range(1, 41):
        duties = loop.step(k * P, pos)
        pos = [p + 5.7 * P * d / 1000.0 for p, d in zip(pos, duties, strict=True)]
    assert len(rec.samples) == 40  # not while idle (the first sample)
    last = rec.samples[-1]
    assert last.lead_axis == 0
    assert last.phase == "run"
    assert last.duties[0] == 1000
    assert last.dt_s == pytest.approx(P)
    assert last.velocity_ff_mm_s[5] == pytest.approx(-0.5 * last.velocity_ff_mm_s[0])
    assert last.velocities_mm_s[0] > 4.0  # measured, filtered
    assert last.errors_mm[5] == pytest.approx(last.setpoints_mm[5] - last.measured_mm[5])


def test_a_path_moved_to_its_start_fades_the_offset_out_and_folds_no_axis_back() -> None:
    # A 3-axis path whose axes all rise (axis 0 the fastest: 30 mm); the axes are measured
    # a little off its start, axis 0 and 1 *above* it: a piece from there to P(0) would
    # drive them down and then up.
    points = np.linspace([10.0, 20.0, 30.0], [40.0, 35.0, 31.0], 65)
    start = [11.5, 21.0, 30.2]
    path = SampledPath.from_start(start, points)
    moved = path.points()
    assert path.segments == 64  # no piece in front: the same u grid
    assert moved[0] == pytest.approx(start)
    # Faded out by u_f = 2 × 1.5 mm / 30 mm per unit of u = 0.1 (on the grid: 7/64).
    k_f = 7
    assert moved[k_f:] == pytest.approx(points[k_f:])
    assert not np.allclose(moved[k_f - 1], points[k_f - 1])
    # The fastest axis keeps its direction (at least half its slope) on every piece.
    slopes = np.diff(moved, axis=0) * 64
    assert np.all(slopes[:, 0] >= 0.5 * 30.0 - 1e-9)
    # An axis the fade turns round moves slower than the fastest one while it does.
    assert np.all(np.abs(slopes[:, 1]) <= np.abs(slopes[:, 0]))
    # A coarse path (a straight line) gets a finer grid, its ends unchanged.
    line = SampledPath.from_start([50.5] * 3, [[50.0] * 3, [70.0] * 3])
    assert line.segments >= 32
    assert line.start_mm == pytest.approx((50.5,) * 3)
    assert line.goal_mm == pytest.approx((70.0,) * 3)
    with pytest.raises(UsageError):
        SampledPath.from_start(start, points[:1])
