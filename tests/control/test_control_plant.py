from __future__ import annotations

import math

import numpy as np
import pytest

from cablectl.control.plant import ActuatorBank, ActuatorParams, SensorParams, SoftPotBank


def run(bank: ActuatorBank, duty: float, seconds: float, dt: float = 0.005) -> None:
    for _ in range(round(seconds / dt)):
        bank.advance([duty], dt)


def test_full_duty_reaches_rated_speed_with_first_order_lag() -> None:
    prm = ActuatorParams(time_constant_s=0.05)
    bank = ActuatorBank([prm], [10.0])
    run(bank, 1000.0, 0.05)
    assert bank.velocities_mm_s[0] == pytest.approx(5.7 * (1 - math.exp(-1)), rel=1e-9)
    run(bank, 1000.0, 1.0)
    assert bank.velocities_mm_s[0] == pytest.approx(5.7, rel=1e-6)
    # Exact integration: position = v·t − v·τ·(1 − e^(−t/τ)) from rest.
    t = 1.05
    assert bank.positions_mm[0] == pytest.approx(
        10.0 + 5.7 * (t - 0.05 * (1 - math.exp(-t / 0.05)))
    )


def test_deadband_and_its_two_shapes() -> None:
    assert ActuatorParams(deadband_duty=60.0).commanded_speed_mm_s(60.0) == 0.0
    assert ActuatorParams(deadband_duty=60.0).commanded_speed_mm_s(-59.0) == 0.0
    rescaled = ActuatorParams(deadband_duty=60.0, rescaled=True)
    jump = ActuatorParams(deadband_duty=60.0, rescaled=False)
    assert rescaled.commanded_speed_mm_s(530.0) == pytest.approx(5.7 * 470 / 940)
    assert jump.commanded_speed_mm_s(-500.0) == pytest.approx(-5.7 * 0.5)
    assert ActuatorParams(speed_scale=0.9).commanded_speed_mm_s(1000.0) == pytest.approx(5.13)


def test_end_stops_and_disturbance() -> None:
    bank = ActuatorBank([ActuatorParams()], [149.0])
    run(bank, 1000.0, 2.0)
    assert bank.positions_mm[0] == 150.0
    bank = ActuatorBank([ActuatorParams()], [1.0])
    bank.disturbance_duty = [-1000.0]
    run(bank, 0.0, 2.0)
    assert bank.positions_mm[0] == 0.0


def test_sensor_mapping_and_quantisation() -> None:
    rng = np.random.default_rng(0)
    quiet = SoftPotBank([SensorParams(noise_counts=0.0)], rng)
    # 75 mm is 100 mm along the 200 mm strip: 511.5 counts → rint → 512 (×16).
    assert quiet.read_raw([75.0]) == [512 * 16]
    noisy = SoftPotBank([SensorParams(noise_counts=0.5, oversample=4)], rng)
    readings = np.array([noisy.read_raw([75.0])[0] for _ in range(2000)])
    assert np.all(readings % 4 == 0)  # mean of 4 whole counts × 16
    assert readings.mean() / 16 == pytest.approx(511.5, abs=0.05)  # noise dithers the ADC


def test_nonlinearity_shifts_the_reading() -> None:
    sp = SensorParams(nonlinearity_mm=1.5)
    shifts = [sp.strip_mm(p) - (p + 25.0) for p in np.linspace(0, 150, 301)]
    assert max(shifts) == pytest.approx(1.5, abs=0.01)
    assert min(shifts) == pytest.approx(-1.5, abs=0.01)
