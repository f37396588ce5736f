"""check-wiring's analysis of the pulses, on synthetic sensor movements."""

from __future__ import annotations

import numpy as np
import pytest

from cablectl.cli import main
from cablectl.cli.bringup import analyse_pulses, corrected_config, jog_lengths, jog_trajectory
from cablectl.daemon.config import DaemonConfig
from cablectl.errors import CablectlError
from cablectl.motion.trajectory import FollowTrajectoryParams, build_trajectory

SIGNS = [1] * 6


def _pulses(
    route: dict[int, int], signs: dict[int, int], travel: float = 0.8
) -> tuple[list[list[float]], list[list[float]]]:
    """Sensor movements when output i moves sensor route[i] by signs[i] * travel (and back)."""
    forth, back = [], []
    for i in range(6):
        row = [0.004 * (k - 2) for k in range(6)]  # a little noise everywhere
        row[route.get(i, i)] = signs.get(i, 1) * travel
        forth.append(row)
        back.append([-v * 1.1 for v in row])
    return forth, back


def test_correct_wiring() -> None:
    report = analyse_pulses(*_pulses({}, {}), SIGNS)
    assert report.ok
    assert report.channel_map == (1, 2, 3, 4, 5, 6)
    assert report.problems() == []


def test_swapped_outputs_are_named() -> None:
    report = analyse_pulses(*_pulses({1: 4, 4: 1}, {}), SIGNS)
    assert not report.ok
    assert report.channel_map == (1, 5, 3, 4, 2, 6)
    (problem,) = report.problems()
    assert "axes 2 and 5 are swapped" in problem
    assert report.corrected_duty_sign() is None  # no configuration fix


def test_reversed_motor_is_named_and_correctable() -> None:
    report = analyse_pulses(*_pulses({}, {2: -1}), SIGNS)
    assert not report.ok
    assert report.map_ok
    (problem,) = report.problems()
    assert problem.startswith("axis 3: a positive duty lowers")
    assert report.corrected_duty_sign() == (1, 1, -1, 1, 1, 1)
    fixed = corrected_config(DaemonConfig().model_dump(mode="json"), report)
    assert fixed is not None
    assert fixed.control.duty_sign == (1, 1, -1, 1, 1, 1)
    assert DaemonConfig.from_toml(fixed.to_toml()).control.duty_sign == (1, 1, -1, 1, 1, 1)
    # ... and once configured that way, the same movements match
    assert analyse_pulses(*_pulses({}, {2: -1}), [1, 1, -1, 1, 1, 1]).ok


def test_dead_and_one_way_channels() -> None:
    forth, back = _pulses({}, {})
    forth[5] = [0.2, -0.2, 0.15, 0.0, 0.1, 0.05]  # a dead output: only reading noise
    back[0] = [0.0] * 6  # moved forth but not back: an end stop?
    report = analyse_pulses(forth, back, SIGNS)
    problems = report.problems()
    assert any(p.startswith("axis 6: no sensor moved") for p in problems)
    assert any("not back" in p for p in problems if p.startswith("axis 1"))


def test_jog_lengths_hold_the_others() -> None:
    axes = [{"target_mm": None, "measured_mm": 200.0 + i} for i in range(6)]
    axes[2]["target_mm"] = 210.0
    assert jog_lengths({"axes": axes}, 2, 1.5) == [200.0, 202.5, 210.0, 203.0, 204.0, 205.0]
    axes[4]["measured_mm"] = None
    with pytest.raises(CablectlError, match="axis 5"):
        jog_lengths({"axes": axes}, 1, 1.0)


@pytest.mark.parametrize("mm", ["0", "2.5", "-3", "nan"])
def test_jog_refuses_big_steps_before_connecting(
    mm: str, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        code = main(["jog", "--axis", "1", f"--mm={mm}", "--socket", "/nonexistent/x.sock"])
    except SystemExit as exc:  # nan: refused by the argument parser
        code = int(exc.code or 0)
    assert code in (1, 2)
    assert "--mm" in capsys.readouterr().err


def test_jog_axis_range(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["jog", "--axis", "0", "--mm", "1"])
    assert "axis must be 1…C" in capsys.readouterr().err
    # the robot's own axis count (from the daemon's status) bounds the rest
    status = {"axes": [{"target_mm": 200.0}] * 6}
    with pytest.raises(CablectlError, match="axes 1…6; no axis 7"):
        jog_lengths(status, 7, 1.0)
    nine = {"axes": [{"target_mm": 200.0}] * 9}
    assert jog_lengths(nine, 9, 1.0)[8] == 201.0


@pytest.mark.parametrize("speed", [0.25, 1.0, 4.0])
def test_jog_trajectory_peaks_at_the_speed_and_starts_and_ends_at_rest(speed: float) -> None:
    start = [200.0, 200.5, 199.5, 420.0, 420.5, 419.5]  # a slight bend of both segments
    goal = list(start)
    goal[1] -= 1.8
    params = FollowTrajectoryParams.model_validate(jog_trajectory(start, goal, speed))
    traj = build_trajectory(params)
    t = np.linspace(0.0, traj.duration_s, 2001)
    rate = np.abs(np.array([traj.sample(float(tk))[1] for tk in t]))  # actuator mm/s
    assert traj.duration_s == pytest.approx(1.5 * 1.8 / speed)
    assert rate[:, 1].max() == pytest.approx(speed, rel=0.03)
    assert np.delete(rate, 1, axis=1).max() < 1e-9  # the other five held
    assert rate[0, 1] < 0.05 * speed
    assert rate[-1, 1] < 0.05 * speed
    moved = np.subtract(traj.sample(traj.duration_s)[0], traj.sample(0.0)[0])
    assert moved[1] == pytest.approx(
        1.8, abs=1e-3
    )  # a shorter cable: its actuator 1.8 mm further out


@pytest.mark.parametrize("speed", ["0", "-1", "5.5", "nan"])
def test_jog_speed_is_validated(speed: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["jog", "--axis", "1", "--mm", "1", f"--speed-mm-s={speed}"])
    assert "--speed-mm-s" in capsys.readouterr().err
