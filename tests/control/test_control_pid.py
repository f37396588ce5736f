from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from cablectl.control.pid import PidController, PidGains

DT = 0.005

# Gains with every extra switched off, so each test turns on only what it examines.
BARE = PidGains(
    kp=0.0,
    ki=0.0,
    kd=0.0,
    ff_gain=0.0,
    deadband_duty=0.0,
    slew_limit_per_s=math.inf,
    integral_limit=1000.0,
    integrate_in_motion=True,
    measurement_gain=1.0,
)


def bare(**kw: object) -> PidGains:
    return BARE.model_copy(update=kw)


def test_proportional_term_and_output_clamp() -> None:
    pid = PidController(bare(kp=2.0))
    assert pid.step(10.0, 4.0, 0.0) == pytest.approx(12.0)
    assert pid.step(10.0, 4.5, DT) == pytest.approx(11.0)
    assert pid.step(1000.0, 0.0, 2 * DT) == 1000.0
    assert pid.step(-1000.0, 0.0, 3 * DT) == -1000.0


def test_output_limit_below_full_scale() -> None:
    pid = PidController(bare(kp=100.0, output_limit=400.0))
    assert pid.step(10.0, 0.0, 0.0) == 400.0


def test_integral_accumulates_ki_times_error_over_time() -> None:
    pid = PidController(bare(ki=100.0))
    t = 0.0
    for _ in range(201):
        pid.step(1.5, 1.0, t)
        t += DT
    # 200 integration intervals of DT at e = 0.5 mm: I = ki * e * 1 s.
    assert pid.integral == pytest.approx(100.0 * 0.5 * 200 * DT)
    # The output now carries it.
    assert pid.step(1.5, 1.0, t) == pytest.approx(pid.integral - 100.0 * 0.5 * DT)


def test_integral_limit_clamps() -> None:
    pid = PidController(bare(ki=1000.0, integral_limit=50.0))
    for k in range(400):
        pid.step(1.0, 0.0, k * DT)
    assert pid.integral == pytest.approx(50.0)


def test_derivative_of_a_ramp_with_first_order_filter() -> None:
    tf = 0.02
    pid = PidController(bare(kd=10.0, derivative_filter_s=tf))
    rate = 2.0  # mm/s
    pid.step(0.0, 0.0, 0.0)
    out = pid.step(0.0, rate * DT, DT)
    # One backward-Euler step of the low-pass: rate·dt/(tf+dt).
    assert out == pytest.approx(-10.0 * rate * DT / (tf + DT))
    for k in range(2, 400):
        out = pid.step(0.0, rate * DT * k, DT * k)
    assert out == pytest.approx(-10.0 * rate, rel=1e-6)


def test_derivative_relative_to_profile_velocity() -> None:
    # Tracking a ramp exactly at the profile velocity: D contributes nothing.
    pid = PidController(bare(kd=10.0, derivative_filter_s=0.001))
    out = 0.0
    for k in range(100):
        out = pid.step(3.0 * DT * k, 3.0 * DT * k, DT * k, velocity_ff=3.0)
    assert out == pytest.approx(0.0, abs=1e-9)


def test_no_derivative_kick_on_setpoint_step() -> None:
    pid = PidController(bare(kp=1.0, kd=100.0, derivative_filter_s=0.001))
    for k in range(10):
        before = pid.step(0.0, 5.0, k * DT)
    after = pid.step(10.0, 5.0, 10 * DT)
    # Only P sees the step; a derivative on the error would add kd·10/dt = 2e5.
    assert after - before == pytest.approx(10.0)


def test_derivative_filter_attenuates_noise_but_passes_slow_rates() -> None:
    rng = np.random.default_rng(7)
    noise = 0.05 * rng.standard_normal(4000)

    def d_term_std(tf: float) -> float:
        pid = PidController(bare(kd=1.0, derivative_filter_s=tf))
        outs = [pid.step(0.0, 50.0 + n, k * DT) for k, n in enumerate(noise)]
        return float(np.std(outs[100:]))

    unfiltered = d_term_std(1e-6)
    filtered = d_term_std(0.05)
    # White noise σ/dt·√2 ≈ 14 mm/s unfiltered; the 50 ms filter cuts it by > 3×.
    assert unfiltered == pytest.approx(0.05 * math.sqrt(2) / DT, rel=0.1)
    assert filtered < 0.3 * unfiltered
    # A slow ramp still comes through at unit gain.
    pid = PidController(bare(kd=1.0, derivative_filter_s=0.05))
    out = 0.0
    for k in range(2000):
        out = pid.step(0.0, 0.5 * k * DT, k * DT)
    assert out == pytest.approx(-0.5, rel=1e-3)


def test_measurement_observer_cuts_noise_and_tracks_a_ramp_without_lag() -> None:
    rng = np.random.default_rng(11)
    noise = 0.05 * rng.standard_normal(4000)

    def p_term_std(gain: float) -> float:
        pid = PidController(bare(kp=1.0, measurement_gain=gain))
        outs = [pid.step(50.0, 50.0 + n, k * DT) for k, n in enumerate(noise)]
        return float(np.std(outs[100:]))

    raw = p_term_std(1.0)
    assert raw == pytest.approx(0.05, rel=0.1)
    # α = 0.3 with β = α²/(2 − α): the position the P term sees is ~0.45 σ.
    assert p_term_std(0.3) < 0.5 * raw
    # A steady motion (5 mm/s, the actuator's speed) is tracked with no lag at all: the P
    # term sees the true error, and the D term the true rate.
    pid = PidController(bare(kp=1.0, kd=1.0, measurement_gain=0.3))
    out = 0.0
    for k in range(400):
        t = k * DT
        out = pid.step(5.0 * t + 0.2, 5.0 * t, t, velocity_ff=5.0)
    assert out == pytest.approx(0.2, abs=1e-3)


@pytest.mark.parametrize("gap_s", [0.002, 0.035, 0.1])
def test_measurement_observer_follows_in_the_same_time_whatever_the_sample_gaps(
    gap_s: float,
) -> None:
    """A lossy link lets one sample in seven through (35 ms gaps); 500 Hz gives 2 ms ones.

    The observer's gains are per 5 ms of board time, compounded over each gap: the rate it
    sees (here the D term, kd = 1) reaches a new speed in the same time. With per-sample
    gains, 35 ms gaps made it 7x slower (0.84 mm/s of 2 after 0.35 s): the lossy-link moves
    overshot and limit-cycled at the target.
    """

    def rate_after(dt: float, t_end: float) -> float:
        pid = PidController(bare(kd=1.0, measurement_gain=0.3))
        out, t = 0.0, 0.0
        while t <= t_end + 1e-9:
            out = pid.step(0.0, 2.0 * t, t)  # the axis starts to move at 2 mm/s
            t += dt
        return -out  # kd · (0 − rate)

    dense = rate_after(0.005, 0.35)
    assert dense == pytest.approx(2.0, rel=0.05)
    assert rate_after(gap_s, 0.35) == pytest.approx(dense, rel=0.08)


def test_feed_forward_is_gain_times_velocity() -> None:
    pid = PidController(bare(ff_gain=175.0))
    assert pid.step(10.0, 10.0, 0.0, velocity_ff=2.0) == pytest.approx(350.0)


def test_deadband_offset_in_direction_of_demand_above_threshold() -> None:
    g = bare(kp=100.0, deadband_duty=60.0, deadband_error_mm=0.1)
    pid = PidController(g)
    assert pid.step(0.05, 0.0, 0.0) == pytest.approx(5.0)  # below threshold: none
    pid = PidController(g)
    assert pid.step(0.5, 0.0, 0.0) == pytest.approx(50.0 + 60.0)
    pid = PidController(g)
    assert pid.step(-0.5, 0.0, 0.0) == pytest.approx(-50.0 - 60.0)
    # While the profile moves it applies even at zero error, in the demand's direction.
    pid = PidController(g.model_copy(update={"ff_gain": 100.0}))
    assert pid.step(0.0, 0.0, 0.0, velocity_ff=-1.0) == pytest.approx(-100.0 - 60.0)


def test_slew_limit_bounds_output_rate() -> None:
    pid = PidController(bare(kp=1000.0, slew_limit_per_s=2000.0))
    pid.step(0.0, 0.0, 0.0)
    outs = [pid.step(1.0, 0.0, k * DT) for k in range(1, 200)]
    steps = np.diff([0.0, *outs])
    assert np.max(np.abs(steps)) <= 2000.0 * DT + 1e-9
    assert outs[0] == pytest.approx(10.0)
    assert outs[-1] == pytest.approx(1000.0)


def test_dt_not_positive_and_nan_are_guarded() -> None:
    g = bare(kp=10.0, ki=50.0, kd=1.0)
    pid = PidController(g)
    twin = PidController(g)
    for k in range(5):
        pid.step(1.0, 0.2 * k, k * DT)
        twin.step(1.0, 0.2 * k, k * DT)
    held = pid.output
    assert pid.step(1.0, 0.0, 4 * DT) == held  # dt = 0
    assert pid.step(1.0, 0.0, 3 * DT) == held  # dt < 0
    assert pid.step(math.nan, 0.0, 5 * DT) == held
    assert pid.step(1.0, math.inf, 5 * DT) == held
    assert pid.step(1.0, 0.0, math.nan) == held
    assert pid.step(1.0, 0.0, 5 * DT, velocity_ff=math.nan) == held
    assert pid.guarded_steps == 6
    # The refused steps left no trace: the next good step matches the twin's.
    assert pid.step(1.0, 1.0, 5 * DT) == twin.step(1.0, 1.0, 5 * DT)


def test_reset_forgets_state() -> None:
    pid = PidController(bare(kp=1.0, ki=100.0))
    for k in range(50):
        pid.step(1.0, 0.0, k * DT)
    pid.reset()
    assert pid.integral == 0.0
    assert pid.output == 0.0
    assert pid.step(0.0, 0.0, 100.0) == 0.0


def _windup_run(gains: PidGains, distance: float = 20.0, seconds: float = 10.0) -> float:
    """Saturating setpoint step on an ideal integrator (5.7 mm/s at 1000 ‰); return overshoot."""
    pid = PidController(gains)
    pos = peak = 0.0
    for k in range(round(seconds / DT)):
        pos += 0.0057 * pid.step(distance, pos, k * DT) * DT
        peak = max(peak, pos)
    return peak - distance


@pytest.mark.parametrize("mode", ["back_calculation", "conditional"])
def test_anti_windup_bounds_integral_and_recovers_without_overshoot(mode: str) -> None:
    g = bare(kp=100.0, ki=1000.0, integral_limit=1e5, anti_windup=mode, tracking_time_s=0.1)
    # Held at 2 mm error for 10 s: unchecked, the integral would reach 1000·2·10 = 20000 ‰.
    pid = PidController(g)
    for k in range(2000):
        pid.step(2.0, 0.0, k * DT)
    assert pid.output == 1000.0
    if mode == "back_calculation":
        # Equilibrium of ki·e + (u − v)/Tt = 0: v = u + ki·e·Tt, I = v − P.
        assert pid.integral == pytest.approx(1000.0 + 1000.0 * 2.0 * 0.1 - 200.0, rel=1e-3)
    else:
        # Integrates only until the output saturates: I ≈ limit − P.
        assert pid.integral == pytest.approx(1000.0 - 200.0, abs=1000.0 * 2.0 * DT)
    # Closed loop on an ideal integrator: a 20 mm step saturates the output for ~3.5 s.
    # Without anti-windup (tracking time 1e9 s) the wound-up integral overshoots by mm.
    fast = g.model_copy(update={"kp": 1000.0})
    no_aw = fast.model_copy(update={"anti_windup": "back_calculation", "tracking_time_s": 1e9})
    assert _windup_run(no_aw) > 5.0
    assert _windup_run(fast) < 0.3


def test_effective_tracking_time_rules() -> None:
    assert PidGains(kp=1.0, ki=4.0, kd=1.0).effective_tracking_time_s() == pytest.approx(0.5)
    assert PidGains(kp=2.0, ki=4.0, kd=0.0).effective_tracking_time_s() == pytest.approx(0.5)
    assert PidGains(ki=4.0, tracking_time_s=0.3).effective_tracking_time_s() == 0.3
    assert PidGains(ki=0.0).effective_tracking_time_s() == math.inf


def test_bumpless_gain_change() -> None:
    g1 = bare(kp=200.0, ki=300.0, kd=5.0)
    g2 = bare(kp=600.0, ki=1000.0, kd=20.0)
    results = {}
    for bumpless in (True, False):
        pid = PidController(g1)
        for k in range(100):
            pid.step(10.0, 9.8, k * DT)  # steady 0.2 mm error
        before = pid.step(10.0, 9.8, 100 * DT)
        pid.set_gains(g2, bumpless=bumpless)
        results[bumpless] = pid.step(10.0, 9.8, 101 * DT) - before
    # Bumpless: only the new integral increment ki·e·dt (1 ‰) separates the outputs.
    assert abs(results[True]) < 1.5
    # Without it, the P change (400 ‰/mm · 0.2 mm) shows as a jump.
    assert results[False] == pytest.approx(80.0, abs=3.0)


def test_ki_change_alone_never_jumps() -> None:
    pid = PidController(bare(ki=300.0))
    for k in range(100):
        pid.step(1.0, 0.5, k * DT)
    before = pid.step(1.0, 0.5, 100 * DT)
    pid.set_gains(bare(ki=3000.0), bumpless=False)
    # The integral is stored in ‰: a new ki only changes its future slope.
    assert pid.step(1.0, 0.5, 101 * DT) - before == pytest.approx(300.0 * 0.5 * DT)


def test_integrator_holds_while_profile_moves_unless_asked() -> None:
    g = bare(ki=100.0, integrate_in_motion=False)
    pid = PidController(g)
    for k in range(100):
        pid.step(1.0, 0.0, k * DT, velocity_ff=1.0)
    assert pid.integral == 0.0
    pid = PidController(g.model_copy(update={"integrate_in_motion": True}))
    for k in range(100):
        pid.step(1.0, 0.0, k * DT, velocity_ff=1.0)
    assert pid.integral > 0.0


def test_gains_validation() -> None:
    with pytest.raises(ValidationError):
        PidGains(kp=-1.0)
    with pytest.raises(ValidationError):
        PidGains(output_limit=1500.0)
    with pytest.raises(ValidationError):
        PidGains(anti_windup="clamp")
    with pytest.raises(ValidationError):
        PidGains(kq=1.0)  # type: ignore[call-arg]
