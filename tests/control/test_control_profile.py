from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cablectl.control.profile import MotionProfile, ProfileLimits, min_move_time_s
from cablectl.errors import UsageError

LIM = ProfileLimits(max_speed_mm_s=5.4, max_accel_mm_s2=50.0)
V, A = LIM.max_speed_mm_s, LIM.max_accel_mm_s2

positions = st.lists(st.floats(0.0, 150.0), min_size=6, max_size=6)
velocities = st.lists(st.floats(-V, V), min_size=6, max_size=6)


def sample_grid(prof: MotionProfile, n: int = 600) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = prof.start_time_s + np.linspace(0.0, prof.duration, n)
    rows = [prof.sample(float(x)) for x in t]
    p = np.array([r[0] for r in rows])
    v = np.array([r[1] for r in rows])
    return t, p, v


def check_limits(prof: MotionProfile) -> None:
    t, p, v = sample_grid(prof)
    assert np.max(np.abs(v)) <= V * (1 + 1e-9)
    if len(t) > 1 and prof.duration > 0:
        dt = t[1] - t[0]
        assert np.max(np.abs(np.diff(v, axis=0))) <= A * dt * (1 + 1e-6) + 1e-9
        # Position is the integral of velocity: no jumps anywhere.
        assert np.max(np.abs(np.diff(p, axis=0))) <= V * dt * (1 + 1e-6) + 1e-9


def test_long_move_is_a_trapezoid_at_the_limits() -> None:
    prof = MotionProfile.plan([25.0] + [75.0] * 5, [125.0] + [75.0] * 5, 3.0, LIM)
    # Independent formula: accelerate, cruise, decelerate.
    assert prof.duration == pytest.approx(100.0 / V + V / A)
    _, _, v = sample_grid(prof)
    assert np.max(v[:, 0]) == pytest.approx(V)
    assert np.all(v[:, 1:] == 0.0)


def test_short_move_is_a_triangle() -> None:
    prof = MotionProfile.plan([10.0] * 6, [10.2] + [10.0] * 5, 0.0, LIM)
    assert prof.duration == pytest.approx(2 * math.sqrt(0.2 / A))


@settings(max_examples=60, deadline=None)
@given(start=positions, goal=positions)
def test_from_rest_axes_start_and_arrive_together_along_a_line(
    start: list[float], goal: list[float]
) -> None:
    prof = MotionProfile.plan(start, goal, 100.0, LIM)
    check_limits(prof)
    dist = np.array(goal) - np.array(start)
    longest = float(np.max(np.abs(dist)))
    assert prof.duration == pytest.approx(min_move_time_s(longest, 0.0, V, A), abs=1e-12)
    end = prof.start_time_s + prof.duration
    p, v = prof.sample(end)
    assert p == tuple(goal)
    assert v == (0.0,) * 6
    if prof.duration < 1e-6:
        return  # shorter than the resolution of board time in seconds
    # Every moving axis is moving right after the start and right before the end.
    eps = min(1e-3, prof.duration / 10)
    _, v_start = prof.sample(prof.start_time_s + eps)
    _, v_end = prof.sample(end - eps)
    for d, vs, ve in zip(dist, v_start, v_end, strict=True):
        if abs(d) > 1e-6 * longest:
            assert vs * d > 0.0
            assert ve * d > 0.0
    # Proportional scaling: all axes cover the same fraction of their distance at every
    # instant (a straight line in actuator space).
    _, pos, _ = sample_grid(prof, 50)
    moving = np.abs(dist) > 1e-3
    frac = (pos[:, moving] - np.array(start)[moving]) / dist[moving]
    assert np.allclose(frac, frac[:, :1], atol=1e-9)


@settings(max_examples=80, deadline=None)
@given(start=positions, goal=positions, v0=velocities)
def test_retarget_from_moving_state_respects_limits_and_arrives(
    start: list[float], goal: list[float], v0: list[float]
) -> None:
    prof = MotionProfile.plan(start, goal, 5.0, LIM, v0)
    check_limits(prof)
    p, v = prof.sample(5.0)
    assert p == pytest.approx(start, abs=1e-12)
    assert v == pytest.approx(v0, abs=1e-12)
    p, v = prof.sample(5.0 + prof.duration)
    assert p == tuple(goal)
    assert v == (0.0,) * 6
    # Just before the end every axis is within the distance it can still cover.
    p, v = prof.sample(5.0 + prof.duration - 1e-4)
    assert np.max(np.abs(np.array(p) - goal)) <= V * 1e-4 * (1 + 1e-6) + 1e-9
    # Duration is that of the slowest axis's time-optimal move.
    slowest = max(min_move_time_s(g - s, w, V, A) for s, g, w in zip(start, goal, v0, strict=True))
    assert prof.duration == pytest.approx(slowest, abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(start=positions, goal1=positions, goal2=positions, frac=st.floats(0.01, 0.99))
def test_retarget_mid_move_is_continuous(
    start: list[float], goal1: list[float], goal2: list[float], frac: float
) -> None:
    first = MotionProfile.plan(start, goal1, 0.0, LIM)
    tm = frac * first.duration
    p, v = first.sample(tm)
    second = MotionProfile.plan(p, goal2, tm, LIM, v)
    p2, v2 = second.sample(tm)
    assert p2 == pytest.approx(p, abs=1e-12)
    assert v2 == pytest.approx(v, abs=1e-12)
    # A step later both position and velocity moved by no more than the limits allow.
    dt = 0.005
    p3, v3 = second.sample(tm + dt)
    assert np.all(np.abs(np.subtract(p3, p)) <= V * dt * (1 + 1e-9))
    assert np.all(np.abs(np.subtract(v3, v)) <= A * dt * (1 + 1e-9))
    check_limits(second)


@pytest.mark.parametrize(
    ("distance", "v0", "expected"),
    [
        # Already cruising toward a far goal: cruise, then one ramp down.
        (100.0, V, 100.0 / V + V / (2 * A)),
        # Moving away at full speed: stop (0.108 s, 0.2916 mm back), then a full move.
        (100.0, -V, V / A + (100.0 + V * V / (2 * A)) / V + V / A),
        # Too fast to stop before a near goal: overshoot, stop, come back.
        (0.1, V, V / A + 2 * math.sqrt((V * V / (2 * A) - 0.1) / A)),
        # From rest, short: triangle; long: trapezoid. Sign of the distance is irrelevant.
        (-0.2, 0.0, 2 * math.sqrt(0.2 / A)),
        (-100.0, 0.0, 100.0 / V + V / A),
    ],
)
def test_min_move_time_hand_computed(distance: float, v0: float, expected: float) -> None:
    assert min_move_time_s(distance, v0, V, A) == pytest.approx(expected)
    prof = MotionProfile.plan([50.0], [50.0 + distance], 0.0, LIM, [v0])
    assert prof.duration == pytest.approx(expected)
    check_limits(prof)


def test_zero_length_move_and_hold() -> None:
    prof = MotionProfile.plan([10.0] * 6, [10.0] * 6, 2.0, LIM)
    assert prof.duration == 0.0
    assert prof.done(2.0)
    assert prof.sample(2.0) == ((10.0,) * 6, (0.0,) * 6)
    held = MotionProfile.hold([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 7.0)
    assert held.done(7.0)
    assert held.sample(100.0)[0] == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)


def test_axes_with_zero_distance_stay_exactly_put() -> None:
    prof = MotionProfile.plan(
        [10.0, 20.0, 30.0, 40.0, 50.0, 60.0], [90.0, 20.0] + [30.0] * 4, 0, LIM
    )
    _, p, v = sample_grid(prof)
    assert np.all(p[:, 1] == 20.0)
    assert np.all(v[:, 1] == 0.0)
    assert not prof.done(prof.duration / 2)
    assert prof.done(prof.duration)


def test_min_duration_stretches_the_move() -> None:
    prof = MotionProfile.plan([0.0] * 6, [10.0] * 6, 0.0, LIM, min_duration_s=10.0)
    assert prof.duration == 10.0
    check_limits(prof)
    assert prof.sample(10.0)[0] == (10.0,) * 6


def test_coordinated_stop_profile_decelerates_together() -> None:
    v0 = [5.0, -2.5, 1.0, 0.0, 4.0, -5.0]
    t_stop = 5.0 / A
    goal = [50.0 + 0.5 * v * t_stop for v in v0]
    prof = MotionProfile.plan([50.0] * 6, goal, 0.0, LIM, v0, min_duration_s=t_stop)
    assert prof.duration == pytest.approx(t_stop)
    check_limits(prof)
    # Every axis decelerates uniformly to rest: half-way its speed is half the start speed.
    _, v = prof.sample(t_stop / 2)
    assert v == pytest.approx([x / 2 for x in v0], abs=1e-9)


def test_bad_inputs() -> None:
    with pytest.raises(UsageError):
        MotionProfile.plan([0.0] * 6, [0.0] * 5, 0.0)
    with pytest.raises(UsageError):
        MotionProfile.plan([0.0] * 6, [math.nan] * 6, 0.0)
    with pytest.raises(UsageError):
        MotionProfile.plan([0.0] * 6, [1.0] * 6, 0.0, start_velocity_mm_s=[0.0])
