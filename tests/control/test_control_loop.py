from __future__ import annotations

import dataclasses
import math
import tomllib

import pytest
from pydantic import BaseModel, ValidationError

from cablectl.control.axes import AxisGeometry, AxisMap
from cablectl.control.loop import ControlConfig, ControlLoop, TargetOutOfRangeError
from cablectl.control.path import bang_bang_time_s
from cablectl.control.pid import PidGains
from cablectl.control.profile import ProfileLimits
from cablectl.errors import UsageError

P = 0.005  # 200 Hz


def stepped(loop: ControlLoop, times: list[float], pos: float = 50.0) -> list[tuple[int, ...]]:
    return [loop.step(t, [pos] * 6) for t in times]


def test_idle_until_a_target_and_target_needs_a_measurement() -> None:
    loop = ControlLoop()
    with pytest.raises(UsageError, match="no valid measurement"):
        loop.set_target([50.0] * 6, 0.0)
    assert stepped(loop, [0.0, P]) == [(0,) * 6, (0,) * 6]
    st = loop.status()
    assert st.mode == "idle"
    assert not st.moving
    assert st.targets_mm is None


def test_target_validation() -> None:
    loop = ControlLoop()
    loop.step(0.0, [50.0] * 6)
    with pytest.raises(TargetOutOfRangeError, match="axis 2"):
        loop.set_target([50.0, 50.0, 150.5, 50.0, 50.0, 50.0], 0.0)
    with pytest.raises(UsageError):
        loop.set_target([50.0] * 5, 0.0)
    with pytest.raises(UsageError):
        loop.step(P, [50.0] * 7)
    narrow = ControlLoop(ControlConfig(position_min_mm=5.0, position_max_mm=145.0))
    narrow.step(0.0, [50.0] * 6)
    with pytest.raises(TargetOutOfRangeError):
        narrow.set_target([4.0] + [50.0] * 5, 0.0)


def test_axes_that_never_move_leave_the_lead_at_full_duty_and_stall_the_move() -> None:
    loop = ControlLoop(ControlConfig(slowdown_error_mm=math.inf, stall_error_mm=math.inf))
    loop.step(0.0, [50.0] * 6)
    plan = loop.set_target([60.0, 40.0, 50.0, 50.0, 50.0, 50.0], 0.0)
    assert plan.lead_axis == 0
    assert plan.duration == pytest.approx(bang_bang_time_s(10.0, 5.7, 0.05), rel=1e-6)
    assert loop.mode == "moving"
    assert loop.moving
    t = P
    while t < 1.0:
        duties = loop.step(t, [50.0] * 6)  # the axes never move
        assert all(isinstance(d, int) and -1000 <= d <= 1000 for d in duties)
        t += P
    assert duties[0] == 1000  # the lead, at full duty
    assert duties[1] == -1000  # the same travel the other way: its full share
    st = loop.status()
    assert st.mode == "moving"  # progress is measured: nothing moved, nothing progressed
    assert st.progress is not None
    # What is left is the observer's one-sample prediction, w·dt·(1 − α)/α with the lead's
    # full rate w = 5.7/10 per s and α = 0.2: about 0.11 mm of the lead's travel.
    assert st.progress < 0.57 * P * 4 + 1e-4
    assert st.stalled
    assert st.time_scale == 1.0
    assert st.targets_mm == (60.0, 40.0, 50.0, 50.0, 50.0, 50.0)
    assert st.setpoints_mm is not None
    assert st.setpoints_mm[1] == pytest.approx(50.0, abs=10.0 * (0.57 * P * 4 + 1e-4))
    assert st.duties == duties


def test_stuck_follower_slows_the_lead_then_stalls_the_move() -> None:
    loop = ControlLoop()  # slowdown from 0.5 mm of lag, stall at 2 mm
    loop.step(0.0, [50.0] * 6)
    loop.set_target([60.0, 55.0] + [50.0] * 4, 0.0)
    t = P
    scales = []
    pos = [50.0] * 6
    while t < 4.0:
        duties = loop.step(t, pos)
        pos[0] += 5.7 * P * duties[0] / 1000.0  # the lead moves as told; axis 1 is stuck
        scales.append(loop.status().time_scale)
        t += P
    st = loop.status()
    assert st.mode == "moving"
    assert st.stalled
    assert st.time_scale < 0.05
    assert min(scales[:10]) == 1.0  # full speed until the lag builds up
    # Axis 1 (half the lead's travel) is held back at most 2 mm from its slaved setpoint.
    assert st.errors_mm is not None
    assert 0.5 < st.errors_mm[1] <= 2.0 + 0.01
    assert pos[0] < 56.0  # the lead was held back too, far short of its goal (60)
    assert abs(duties[0]) < 100


def test_arrival_clears_the_moving_flag_after_settle_samples() -> None:
    cfg = ControlConfig(settle_samples=5, settle_filter_s=0.0)
    loop = ControlLoop(cfg)
    loop.step(0.0, [50.0] * 6)
    loop.set_target([50.05] * 6, 0.0)
    t = P
    flags = []
    for _ in range(30):
        loop.step(t, [50.05] * 6)  # "perfect" axes: measured = target
        flags.append((loop.mode, loop.moving))
        t += P
    first_hold = next(k for k, (mode, _) in enumerate(flags) if mode == "holding")
    after = [m for _, m in flags[first_hold:]]
    assert after[:4] == [True] * 4  # still settling
    assert not any(after[4:])
    assert all(m for _, m in flags[:first_hold])


def test_missed_samples_from_time_gaps_and_seq_gaps() -> None:
    loop = ControlLoop()
    stepped(loop, [0.0, P, 2 * P])
    loop.step(5 * P, [50.0] * 6)  # 2 missing
    assert loop.status().stats.missed_samples == 2
    loop.step(6 * P, [50.0] * 6, lost_samples=3)  # seq says 3 lost (e.g. time jitter)
    assert loop.status().stats.missed_samples == 5
    loop.step(9 * P, [50.0] * 6, lost_samples=2)  # both say 2: not counted twice
    assert loop.status().stats.missed_samples == 7
    loop.step(9 * P + 1.2 * P, [50.0] * 6)  # jitter below 1.5 periods is no loss
    assert loop.status().stats.missed_samples == 7
    assert loop.status().stats.samples == 7


def test_time_that_does_not_advance_is_refused() -> None:
    loop = ControlLoop()
    loop.step(0.0, [50.0] * 6)
    loop.set_target([60.0] * 6, 0.0)
    for k in range(1, 20):
        last = loop.step(k * P, [50.0] * 6)
    assert loop.step(19 * P, [10.0] * 6) == last
    assert loop.step(10 * P, [10.0] * 6) == last
    stats = loop.status().stats
    assert stats.refused_samples == 2
    assert stats.samples == 20
    fresh = ControlLoop()
    fresh.step(math.nan, [50.0] * 6)
    assert fresh.status().stats.refused_samples == 1


def test_restart_clock_takes_a_new_time_base() -> None:
    loop = ControlLoop()
    stepped(loop, [4000.0, 4000.0 + P])  # a board that ran for an hour ...
    loop.disable()
    loop.restart_clock()  # ... then reset: its clock starts again near 0
    loop.step(0.001, [50.0] * 6)
    loop.step(0.001 + P, [50.0] * 6)
    stats = loop.status().stats
    assert stats.refused_samples == 0
    assert stats.missed_samples == 0
    loop.set_target([55.0] * 6, 0.001 + P)  # and it controls again
    assert any(loop.step(0.001 + 2 * P, [50.0] * 6))


def test_overruns_are_counted() -> None:
    loop = ControlLoop()
    loop.note_overrun()
    loop.note_overrun(3)
    assert loop.status().stats.overruns == 4


def test_non_finite_position_stops_only_that_axis() -> None:
    loop = ControlLoop()
    loop.step(0.0, [50.0] * 6)
    loop.set_target([60.0] * 6, 0.0)
    duties: tuple[int, ...] = (0,) * 6
    for k in range(1, 100):
        duties = loop.step(k * P, [50.0, math.nan, 50.0, 50.0, math.inf, 50.0])
    assert duties[1] == 0
    assert duties[4] == 0
    assert duties[0] > 0
    assert loop.status().stats.invalid_positions == 2 * 99


def test_duty_sign_flips_the_output() -> None:
    cfg = ControlConfig(duty_sign=(1, -1, 1, 1, 1, 1))
    loop = ControlLoop(cfg)
    loop.step(0.0, [50.0] * 6)
    loop.set_target([55.0] * 6, 0.0)
    for k in range(1, 50):
        duties = loop.step(k * P, [50.0] * 6)
    assert duties[0] > 0
    assert duties[1] == -duties[0]


def test_stop_when_idle_holds_the_measured_position() -> None:
    loop = ControlLoop()
    loop.step(0.0, [42.0] * 6)
    loop.stop(0.0)
    assert loop.mode == "moving"
    loop.step(P, [42.0] * 6)
    st = loop.status()
    assert st.mode == "holding"
    assert st.targets_mm == (42.0,) * 6


def test_stop_mid_move_brakes_every_axis_along_the_path() -> None:
    loop = ControlLoop()
    loop.step(0.0, [20.0] * 6)
    start = [20.0] * 6
    goal = [120.0, 70.0, 20.0, 20.0, 20.0, 45.0]
    loop.set_target(goal, 0.0)
    t = P
    pos = list(start)
    while t < 5.0:
        loop.step(t, pos)
        sp = loop.status().setpoints_mm
        assert sp is not None
        pos = list(sp)  # axes that follow the setpoint exactly
        t += P
    loop.stop(t)
    move = loop.path_move
    assert move is not None
    assert move.phase == "brake"
    st_goal = move.goal_mm
    # It ends on the path: each axis's stop is its share of the lead's.
    travel = [g - s for g, s in zip(goal, start, strict=True)]
    stop = [a - b for a, b in zip(st_goal, pos, strict=True)]
    assert stop[0] > 0.0
    for i in range(6):
        assert stop[i] == pytest.approx(stop[0] * travel[i] / travel[0], abs=1e-6)
    # At most the bang-bang stop of the lag model from full speed (and one sample ahead).
    assert stop[0] <= 5.7 * 0.05 * (1 - math.log(2)) + 5.7 * P
    while loop.mode == "moving":
        loop.step(t, pos)
        t += P
    assert loop.status().targets_mm == pytest.approx(st_goal)


def test_disable_goes_idle() -> None:
    loop = ControlLoop()
    loop.step(0.0, [50.0] * 6)
    loop.set_target([60.0] * 6, 0.0)
    loop.step(P, [50.0] * 6)
    loop.disable()
    assert loop.step(2 * P, [50.0] * 6) == (0,) * 6
    assert loop.status().mode == "idle"
    assert not loop.moving


def test_status_is_a_frozen_snapshot() -> None:
    loop = ControlLoop()
    loop.step(0.0, [50.0] * 6)
    st = loop.status()
    with pytest.raises(dataclasses.FrozenInstanceError):
        st.mode = "moving"  # type: ignore[misc]
    assert st.time_s == 0.0
    assert st.measured_mm == (50.0,) * 6
    assert st.time_scale == 1.0


def test_axis_gain_overrides_merge_with_the_default() -> None:
    cfg = ControlConfig(
        gains=PidGains(kp=500.0, ki=100.0),
        axis_gains={2: PidGains(kp=900.0)},  # only kp given
    )
    assert cfg.gains_for(0) == cfg.gains
    g2 = cfg.gains_for(2)
    assert g2.kp == 900.0
    assert g2.ki == 100.0  # from `gains`, not from PidGains' own default
    with pytest.raises(ValidationError):
        ControlConfig(axis_gains={6: PidGains()})
    with pytest.raises(ValidationError):
        ControlConfig(duty_sign=(1, 1, 1, 1, 1, 0))
    with pytest.raises(ValidationError):
        ControlConfig(slowdown_error_mm=3.0, stall_error_mm=2.0)


def test_config_loads_from_the_daemon_toml_section() -> None:
    text = """
    [control]
    sample_rate_hz = 500
    settle_tolerance_mm = 0.08

    [control.gains]
    kp = 800.0
    anti_windup = "back_calculation"

    [control.axis_gains.3]
    ki = 2000.0

    [control.profile]
    max_speed_mm_s = 5.0
    """
    cfg = ControlConfig.model_validate(tomllib.loads(text)["control"])
    assert cfg.sample_rate_hz == 500
    assert cfg.gains.kp == 800.0
    assert cfg.gains_for(3).ki == 2000.0
    assert cfg.gains_for(3).kp == 800.0
    assert cfg.profile.max_speed_mm_s == 5.0
    assert cfg.profile.max_accel_mm_s2 == ProfileLimits().max_accel_mm_s2
    with pytest.raises(ValidationError):
        ControlConfig.model_validate({"gain": {}})


@pytest.mark.parametrize(
    "model",
    [ControlConfig, PidGains, ProfileLimits, AxisGeometry, AxisMap],
    ids=lambda m: m.__name__,
)
def test_every_config_field_is_documented(model: type[BaseModel]) -> None:
    for name, info in model.model_fields.items():
        assert info.description, f"{model.__name__}.{name} has no description"
