"""``cablectl kin`` on a robot description (three segments, nine cables)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cablectl.cli import main
from cablectl.kinematics.workspace import sample_valid_arcs, sample_workspace
from cablectl.robot import RobotDescription, checks
from cablectl.robot import kinematics as rk

THREE = str(Path(__file__).resolve().parents[2] / "examples/robots/cablectl-3seg.toml")


def test_inverse_then_forward_round_trip(capsys: pytest.CaptureFixture[str]) -> None:
    target = [0.05, -0.03, 0.58]
    assert main(["kin", "inverse", "--robot-file", THREE, "--tip-m", *map(str, target)]) == 0
    inverse = json.loads(capsys.readouterr().out)
    assert len(inverse["lengths_mm"]) == 9
    assert len(inverse["segments"]) == 3
    lengths = [repr(v) for v in inverse["lengths_mm"]]
    assert main(["kin", "forward", "--robot-file", THREE, "--lengths-mm", *lengths]) == 0
    forward = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(forward["tip_position_m"], target, atol=1e-5)
    assert forward["within_limits"] is True
    np.testing.assert_allclose(forward["positions_mm"], inverse["positions_mm"], atol=1e-6)


def test_forward_refuses_the_wrong_count(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["kin", "forward", "--robot-file", THREE, "--lengths-mm", "200", "200"]) == 1
    assert "one length per cable: 9, got 2" in capsys.readouterr().err


def test_workspace_of_the_three_segment_robot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    robot = RobotDescription.from_toml(THREE)
    out = tmp_path / "ws3.png"
    assert main(["workspace", "--robot-file", THREE, "--out", str(out), "--samples", "400"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(out) in capsys.readouterr().out
    # the sampled tips are tips of shapes the daemon's target check accepts
    arcs = sample_valid_arcs(300, robot, np.random.default_rng(1))
    assert arcs.shape == (300, 3, 3)
    assert checks.within_travel(arcs, robot).all()
    assert rk.within_bend_limits(arcs, robot).all()
    tips = sample_workspace(300, robot, np.random.default_rng(1))
    np.testing.assert_allclose(tips, rk.tip_transform(arcs)[:, :3, 3])
    assert tips[:, 2].max() <= sum(s.rest_length_m for s in robot.segments) + 1e-12
