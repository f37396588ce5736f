"""The move supervisor (every move ends) and the chatter detector, on scripted samples."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from cablectl.control.monitor import ChatterDetector, MonitorConfig, MoveSupervisor

P = 0.005
TOL = 0.1


def run(
    sup: MoveSupervisor,
    distance_at: Callable[[float], list[float]],
    *,
    end_s: float,
    until_s: float,
    axes: int = 6,
    noise_mm: float = 0.0,
    seed: int = 0,
) -> tuple[float | None, str | None, int | None]:
    """Feed distances ``distance_at(t) -> list`` until a fault; return (time, message, axis)."""
    rng = np.random.default_rng(seed)
    target = [50.0] * axes
    t = 0.0
    while t <= until_s:
        dist = distance_at(t)
        pos = [g - d + noise_mm * rng.standard_normal() for g, d in zip(target, dist, strict=True)]
        found = sup.step(
            t,
            moving=True,
            move_start_s=0.0,
            move_end_s=end_s,
            positions_mm=pos,
            targets_mm=target,
            tolerance_mm=TOL,
        )
        if found is not None:
            assert found.cause == "no_progress"
            assert found.severity == "fault"
            return t, found.message, found.axis
        t += P
    return None, None, None


def test_a_move_stuck_short_of_its_target_faults_one_window_after_the_grace() -> None:
    sup = MoveSupervisor()
    # Gets to 3 mm short of axis 2's target by 1 s (the plan's end), then nothing more.
    t, msg, axis = run(
        sup,
        lambda t: [0.0, 0.0, max(3.0, 10.0 - 7.0 * t), 0.0, 0.0, 0.0],
        end_s=1.0,
        until_s=8.0,
        noise_mm=0.05,
    )
    assert t is not None
    cfg = MonitorConfig()
    # The filtered distance still shrinks for a few filter times after the plan's end; one
    # window after it stops, the fault.
    earliest = 1.0 + max(cfg.no_progress_grace_s, cfg.no_progress_window_s)
    assert earliest <= t <= earliest + 0.5
    assert axis == 2
    assert msg is not None
    assert "axes 2:" in msg


def test_a_late_move_that_still_gets_closer_is_left_alone() -> None:
    sup = MoveSupervisor()
    # Plan 1 s; a loaded actuator creeps in at 0.2 mm/s until 8 s, then it is there.
    t, _, _ = run(sup, lambda t: [max(0.0, 1.6 - 0.2 * t)] + [0.0] * 5, end_s=1.0, until_s=7.9)
    assert t is None


@pytest.mark.parametrize(("plan_s", "limit_s"), [(1.0, 20.0), (60.0, 30.0)])
def test_a_move_that_creeps_on_past_its_deadline_faults_there(
    plan_s: float, limit_s: float
) -> None:
    """Seen in the soak at load 20: host stalls tripped the board's watchdog again and again,
    each time the axes crept on a little (progress, by the window's measure) and the move ran
    on 30 s past its plan. The deadline ends it: the plan + 20 s, or + half the plan."""
    sup = MoveSupervisor()
    cfg = MonitorConfig()
    assert limit_s == max(cfg.no_progress_deadline_s, cfg.no_progress_deadline_fraction * plan_s)
    # 0.1 mm closer every second: more than no_progress_mm per window, never arriving.
    t, msg, axis = run(
        sup,
        lambda t: [0.0, 0.0, 0.0, max(0.5, 30.0 - 0.1 * t), 0.0, 0.0],
        end_s=plan_s,
        until_s=plan_s + limit_s + 5.0,
    )
    assert t is not None
    assert plan_s + limit_s <= t <= plan_s + limit_s + 2 * P
    assert axis == 3
    assert msg is not None
    assert f"has not arrived by its limit of {limit_s:g} s" in msg


@pytest.mark.parametrize("seed", range(8))
def test_sensor_noise_is_not_progress(seed: int) -> None:
    # Chattering in place: ±0.3 mm sample to sample (and SoftPot noise) around 2 mm short.
    sup = MoveSupervisor()
    t, msg, _ = run(
        sup,
        lambda t: [2.0 + 0.3 * (-1) ** round(t / P)] + [0.0] * 5,
        end_s=0.5,
        until_s=8.0,
        noise_mm=0.05,
        seed=seed,
    )
    assert t is not None
    cfg = MonitorConfig()
    # Noise may pass for progress once in a while (a late fault, never a missed one).
    assert t <= 0.5 + 2 * max(cfg.no_progress_grace_s, cfg.no_progress_window_s)
    assert msg is not None
    assert "axes 0:" in msg


def test_every_axis_in_tolerance_but_never_settling_names_the_worst() -> None:
    sup = MoveSupervisor()
    t, _, axis = run(sup, lambda t: [0.0, 0.0, 0.0, 0.09, 0.0, 0.0], end_s=0.2, until_s=5.0)
    assert t is not None
    assert axis == 3


def test_a_new_move_starts_the_watch_afresh_and_idle_watches_nothing() -> None:
    sup = MoveSupervisor()
    target = [50.0] * 6
    pos = [45.0] * 6

    def step(t: float, moving: bool, start: float | None, end: float | None) -> bool:
        found = sup.step(
            t,
            moving=moving,
            move_start_s=start,
            move_end_s=end,
            positions_mm=pos,
            targets_mm=target,
            tolerance_mm=TOL,
        )
        return found is not None

    faults = [k * P for k in range(800) if step(k * P, True, 0.0, 0.0)]
    assert faults  # 4 s without progress past a plan that ended at 0
    assert faults[0] >= 3.0
    # A new move at 1.5 s, planned to end at 3 s: nothing is judged before then.
    assert not any(step(k * P, True, 4.0, 5.5) for k in range(800, 1100))
    # Not moving: never a fault.
    assert not any(step(k * P, False, None, None) for k in range(1100, 1700))


def test_chatter_is_a_burst_of_sign_flips_past_the_deadband() -> None:
    det = ChatterDetector()
    cfg = det.config
    # Axis 0 flips every sample (a fold in the path), axis 1 reverses once a second (a
    # trajectory going back and forth), axis 2 dithers inside the deadband.
    for k in range(400):
        t = k * P
        d0 = 1000 if k % 2 else -700
        d1 = 600 if int(t) % 2 else -600
        d2 = 50 if k % 2 else -50
        det.step(t, [d0, d1, d2, 0, 0, 0])
    assert det.sign_flips[0] == 399
    assert det.events[0] == 399 // cfg.chatter_flips
    assert det.sign_flips[1] == 1
    assert det.events[1] == 0
    assert det.sign_flips[2] == 0
    summary = det.summary()
    assert summary["last_event_axis"] == 0
    assert isinstance(summary["last_event_board_time_us"], int)


def test_a_flip_through_zero_duty_still_counts() -> None:
    det = ChatterDetector()
    seq = [500, 0, -500, 0, 500, 0, -500, 0, 500]
    hits = [det.step(k * P, [d, 0, 0, 0, 0, 0]) for k, d in enumerate(seq)]
    assert det.sign_flips[0] == 4
    assert [0] in hits
