"""BoardClock: sample ages from the board's stamps, with jitter, drift and backlogs."""

from __future__ import annotations

import numpy as np
import pytest

from cablectl.daemon.clock import BoardClock


def _feed(
    clock: BoardClock, seconds: float, *, rate: float, period_s: float = 0.005, seed: int = 1
) -> tuple[float, int]:
    """Frames every ``period_s`` of board time; the board clock runs at ``rate`` × host time.

    Delivery delay: 1 ms plus an exponential jitter (mean 0.5 ms). Returns the last host time
    and board stamp.
    """
    rng = np.random.default_rng(seed)
    host = 100.0
    board_us = 0
    for _ in range(int(seconds / period_s)):
        board_us += int(period_s * 1e6)
        sample_host = 100.0 + board_us * 1e-6 / rate
        host = sample_host + 0.001 + rng.exponential(0.0005)
        clock.observe(board_us, host)
    return host, board_us


@pytest.mark.parametrize("rate", [1.0, 1.005, 0.995, 1.0001])
def test_age_of_a_fresh_sample_is_its_delivery_excess_whatever_the_drift(rate: float) -> None:
    clock = BoardClock(window_s=1.0)
    _host, board_us = _feed(clock, 10.0, rate=rate)
    # a new sample taken now and delivered with the best-case delay: age near 0
    board_us += 5000
    sample_host = 100.0 + board_us * 1e-6 / rate
    age = clock.age_s(board_us, sample_host + 0.001)
    assert abs(age) < 0.0008, f"rate {rate}: age {age * 1e3:.2f} ms"


def test_a_resonator_off_by_half_a_percent_without_the_fit_would_drift() -> None:
    plain = BoardClock(window_s=1.0, fit_buckets=10_000)  # never fits: the plain minimum
    _host, board_us = _feed(plain, 10.0, rate=0.995)
    board_us += 5000
    sample_host = 100.0 + board_us * 1e-6 / 0.995
    assert plain.age_s(board_us, sample_host + 0.001) > 0.003  # what the fit corrects


def test_a_backlog_after_a_stall_is_recognised_as_old() -> None:
    clock = BoardClock(window_s=1.0)
    host, board_us = _feed(clock, 5.0, rate=1.0)
    # the host stalls 300 ms; 60 frames wait and arrive at once
    arrival = host + 0.3
    ages = []
    for _ in range(60):
        board_us += 5000
        clock.observe(board_us, arrival)
        ages.append(clock.age_s(board_us, arrival))
    assert ages[0] > 0.25  # the oldest of the backlog
    assert ages[-1] < 0.01  # the newest is fresh


@pytest.mark.parametrize("seed", range(8))
def test_the_rate_comes_with_a_standard_error_that_covers_its_error(seed: int) -> None:
    """Board clock 400 ppm fast; every other second slow (a host that is busy for a whole
    bucket lifts its minimum by up to 0.4 ms): the fitted rate is within 4 standard errors of the
    truth, and the standard error grows with the scatter."""
    rng = np.random.default_rng(seed)
    quiet, busy = BoardClock(), BoardClock()
    board_us = 0
    # host seconds 1, 3, 5, 7 busy: each covers at least one whole half-second bucket
    lifts = np.where(np.arange(8) % 2 == 1, rng.uniform(0.0001, 0.0004, 8), 0.0)
    for k in range(1600):  # 8 s at 200 Hz
        board_us += 5000
        sample_host = 100.0 + board_us * 1e-6 / 1.0004
        delay = 0.001 + rng.exponential(0.0005)
        quiet.observe(board_us, sample_host + delay)
        busy.observe(board_us, sample_host + delay + lifts[k // 200])
    for clock in (quiet, busy):
        assert clock.drift_ppm is not None
        assert clock.drift_stderr_ppm is not None
        assert abs(clock.drift_ppm - 400.0) <= 4.0 * clock.drift_stderr_ppm + 2.0
    assert quiet.drift_stderr_ppm is not None
    assert busy.drift_stderr_ppm is not None
    assert busy.drift_stderr_ppm > quiet.drift_stderr_ppm
