from __future__ import annotations

import math
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from cablectl.control.pid import PidGains
from cablectl.errors import UsageError
from cablectl.motion.tune import (
    RULES,
    RelayExperiment,
    TuneAxisParams,
    analyse_relay_trace,
    plot_step_responses,
    simulate_relay,
    simulate_step,
    step_figures,
)

K = 5.7 / 1000.0  # mm/s per ‰


def relay_on_delayed_integrator(
    h: float, d: float, delay_s: float, dt: float = 1e-4
) -> RelayExperiment:
    """x' = K·u(t − L): the relay limit cycle is a triangle with known amplitude and period."""
    exp = RelayExperiment(setpoint_mm=0.0, relay_duty_permille=d, hysteresis_mm=h, cycles=4)
    x = 0.3  # start above: the relay drives down first
    pipe: deque[int] = deque([0] * round(delay_s / dt))
    t = 0.0
    while not exp.done:
        pipe.append(exp.step(t, x))
        x += K * pipe.popleft() * dt
        t += dt
    return exp


@pytest.mark.parametrize(("h", "d", "delay"), [(0.0, 400.0, 0.02), (0.05, 300.0, 0.01)])
def test_relay_finds_the_triangle_of_a_delayed_integrator(h: float, d: float, delay: float) -> None:
    exp = relay_on_delayed_integrator(h, d, delay)
    res = exp.result()
    assert res.amplitude_mm == pytest.approx(h + K * d * delay, rel=0.01)
    assert res.period_s == pytest.approx(4 * delay + 4 * h / (K * d), rel=0.01)
    a = res.amplitude_mm
    assert res.ultimate_gain == pytest.approx(4 * d / (math.pi * math.sqrt(a * a - h * h)))
    # The same analysis from the recorded trace (the daemon's tune_axis reply).
    again = analyse_relay_trace(
        exp.times_s,
        exp.positions_mm,
        setpoint_mm=0.0,
        relay_duty_permille=d,
        hysteresis_mm=h,
        cycles=4,
    )
    assert again.period_s == pytest.approx(res.period_s)
    assert again.amplitude_mm == pytest.approx(res.amplitude_mm)


def test_rules_turn_ku_tu_into_pid_gains() -> None:
    exp = relay_on_delayed_integrator(0.05, 300.0, 0.01)
    res = exp.result()
    for rule, (kp_r, ti_r, td_r) in RULES.items():
        g = res.gains(rule)
        assert g.kp == pytest.approx(kp_r * res.ultimate_gain)
        assert g.ki == pytest.approx(g.kp / (ti_r * res.period_s))
        assert g.kd == pytest.approx(g.kp * td_r * res.period_s)
        assert g.deadband_duty == PidGains().deadband_duty  # the rest is kept
    gains: Any = res.as_dict()["gains"]
    assert gains["tyreus_luyben"]["kp"] == pytest.approx(res.ultimate_gain / 2.2)


def test_no_oscillation_is_an_error_not_a_guess() -> None:
    exp = RelayExperiment(setpoint_mm=0.0, relay_duty_permille=400.0, max_duration_s=1.0)
    t = 0.0
    while not exp.done:
        exp.step(t, 5.0)  # a stuck axis: never crosses the setpoint
        t += 0.005
    with pytest.raises(UsageError, match="no steady relay oscillation"):
        exp.result()
    with pytest.raises(UsageError):
        RelayExperiment(setpoint_mm=0.0, relay_duty_permille=0.0)


def test_step_figures_of_a_first_order_response() -> None:
    tau = 0.1
    t = np.arange(0.0, 2.0, 0.001)
    x = 10.0 + 2.0 * (1.0 - np.exp(-t / tau))
    f = step_figures(t, x, 10.0, 12.0, band_mm=0.02)
    assert f.rise_time_s == pytest.approx(tau * math.log(9.0), abs=0.002)
    assert f.overshoot_mm == 0.0
    assert f.settling_time_s == pytest.approx(tau * math.log(2.0 / 0.02), abs=0.002)
    overshooting = 12.0 - 2.0 * np.exp(-t / tau) * np.cos(20 * t)  # underdamped
    g = step_figures(t, overshooting, 10.0, 12.0)
    assert g.overshoot_mm > 0.0
    assert g.overshoot_percent == pytest.approx(100 * g.overshoot_mm / 2.0)


def test_simulated_tune_proposes_gains_close_to_the_shipped_defaults(tmp_path: Path) -> None:
    res, relay = simulate_relay(0, relay_duty_permille=400.0, hysteresis_mm=0.1, seed=1)
    assert 0.15 < res.amplitude_mm < 0.3
    assert 0.2 < res.period_s < 0.5
    proposed = res.gains("tyreus_luyben")
    default = PidGains()
    # The shipped kp and ki are within a factor 1.5 of Tyreus–Luyben's on the model plant.
    assert 1 / 1.5 < proposed.kp / default.kp < 1.5
    assert 1 / 1.5 < proposed.ki / default.ki < 1.5
    f_default, t_default = simulate_step(default, step_mm=0.5, seed=1)
    f_prop, t_prop = simulate_step(proposed, step_mm=0.5, seed=1)
    for f in (f_default, f_prop):
        assert f.overshoot_mm < 0.15
        assert f.settling_time_s < 0.6
        assert f.final_error_mm < 0.05
    # Ziegler–Nichols, for comparison, overshoots more.
    f_zn, _ = simulate_step(res.gains("ziegler_nichols"), step_mm=0.5, seed=1)
    assert f_zn.overshoot_mm > f_prop.overshoot_mm
    png = tmp_path / "tune.png"
    plot_step_responses(
        str(png), [("default", t_default, f_default), ("proposed", t_prop, f_prop)], relay
    )
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "bad",
    [
        {"axis": 16},  # a board has at most 16 channels
        {"axis": 1, "board": 16},
        {"axis": 1, "board": -1},
        {"axis": "1"},
        {"axis": True},
        {"axis": 1, "relay_duty_permille": 0},
        {"axis": 1, "hysteresis_mm": math.nan},
        {"axis": 1, "cycles": 0},
        {"axis": 1, "extra": 1},
    ],
)
def test_tune_axis_params_are_strict(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        TuneAxisParams.model_validate(bad)


def test_tune_axis_params_build_the_experiment_and_round_trip() -> None:
    p = TuneAxisParams.model_validate({"axis": 2, "relay_duty_permille": 300, "cycles": 4})
    assert TuneAxisParams.model_validate_json(p.model_dump_json()) == p
    exp = p.experiment(75.0)
    assert (exp.setpoint_mm, exp.relay_duty_permille, exp.cycles) == (75.0, 300.0, 4)
    assert exp.hysteresis_mm == 0.1


def test_relay_starts_from_rest_at_its_setpoint() -> None:
    # The daemon runs it around the axis's present position: it must kick itself off.
    exp = RelayExperiment(setpoint_mm=0.0, relay_duty_permille=400.0, hysteresis_mm=0.05)
    x, pipe, t = 0.0, [0] * 10, 0.0
    while not exp.done:
        pipe.append(exp.step(t, x))
        x += K * pipe.pop(0) * 1e-3
        t += 1e-3
    res = exp.result()
    assert res.period_s == pytest.approx(4 * 0.01 + 4 * 0.05 / (K * 400.0), rel=0.02)
