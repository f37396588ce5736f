"""The emulator measures how its board keeps real time (worst lag, factor); loud when behind."""

from __future__ import annotations

import structlog

from cablectl.emulator.runner import REALTIME_LAG_BOUND_S, REALTIME_WINDOW_S, RealtimeMeter


def test_factor_per_window_and_a_warning_when_behind() -> None:
    meter = RealtimeMeter(10.0, 0.0)
    meter.observe(10.0 + REALTIME_WINDOW_S / 2, 0.5, 1.0)  # window not complete: nothing yet
    assert meter.windows == 0
    with structlog.testing.capture_logs() as logs:
        meter.observe(10.0 + REALTIME_WINDOW_S, REALTIME_WINDOW_S, 1.0)  # kept up
        meter.observe(10.0 + 2 * REALTIME_WINDOW_S, 1.5 * REALTIME_WINDOW_S, 1.0)  # half speed
    assert meter.windows == 2
    assert meter.behind_windows == 1
    assert meter.factor_last == 0.5
    assert meter.factor_min == 0.5
    assert [e["event"] for e in logs] == ["board_behind_real_time"]
    assert logs[0]["log_level"] == "warning"
    assert logs[0]["factor"] == 0.5
    assert meter.as_dict()["factor_min"] == 0.5


def test_paced_clock_counts_the_speed() -> None:
    meter = RealtimeMeter(0.0, 0.0)
    meter.observe(REALTIME_WINDOW_S, 2 * REALTIME_WINDOW_S, 2.0)  # 2x pace, kept up
    assert meter.factor_last == 1.0
    assert meter.behind_windows == 0


def test_a_window_with_a_lag_beyond_the_bound_is_behind_whatever_its_factor() -> None:
    """A paced board's factor hides a lag it made up again within the window: the worst lag is
    measured and judged against REALTIME_LAG_BOUND_S."""
    meter = RealtimeMeter(0.0, 0.0)
    with structlog.testing.capture_logs() as logs:
        meter.observe(0.5, 0.5, 1.0, REALTIME_LAG_BOUND_S / 2)
        meter.observe(REALTIME_WINDOW_S, REALTIME_WINDOW_S, 1.0, 0.0)  # kept time: within
        meter.observe(1.5 * REALTIME_WINDOW_S, 1.5 * REALTIME_WINDOW_S, 1.0, 0.0)
        meter.observe(1.6 * REALTIME_WINDOW_S, 1.6 * REALTIME_WINDOW_S, 1.0, 0.005)  # 5 ms
        meter.observe(2 * REALTIME_WINDOW_S, 2 * REALTIME_WINDOW_S, 1.0, 0.0)  # caught up
    assert meter.windows == 2
    assert meter.factor_min == 1.0
    assert meter.behind_windows == 1
    assert [e["event"] for e in logs] == ["board_behind_real_time"]
    assert logs[0]["worst_lag_ms"] == 5.0
    figures = meter.as_dict()
    assert figures["recent_lag_ms"] == [REALTIME_LAG_BOUND_S / 2 * 1e3, 5.0]
    assert figures["lag_max_ms"] == 5.0
    assert figures["lag_bound_ms"] == REALTIME_LAG_BOUND_S * 1e3
