"""``cablectl demo``, the README's first command: every move arrives and the calibration helps.

Slow tier: each runs the whole demo (emulator, daemon, both calibrations) on the fast
lockstep clock, judged on the emulator's truth, never on wall time.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from cablectl.demo import run_demo, run_robot_file_demo

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "robots"

pytestmark = pytest.mark.slow


async def test_the_default_demo_on_the_mechanical_robot_calibrates_its_tip_targets() -> None:
    """The default: the mechanical truth, the full calibration accepted by its own check, and
    every tip target after it closer than before and within 2 mm (the correction's held-out
    figure over the workspace is under 1 mm RMS; the shapes asked for as arcs are the model's
    and keep the sag, so they are only required to arrive)."""
    lines: list[str] = []
    results = await run_demo(out=lines.append, progress=False)
    text = "\n".join(lines)
    assert "mechanical truth" in text
    assert "calibrated the model (full" in text, text
    assert all(r.arrived for r in results), [(r.step.name, r.why) for r in results]
    # the uncalibrated pass's lines: "   <step>   tip error   6.91 mm"
    before = {
        m[1]: float(m[2])
        for line in lines
        if (m := re.fullmatch(r"   (\S.*?)\s+tip error\s+([0-9.]+) mm", line))
    }
    tips = [r for r in results if r.step.method == "set_tip"]
    assert len(tips) >= 4
    for r in tips:
        assert r.tip_error_mm < 2.0, (r.step.name, r.tip_error_mm)
        assert r.tip_error_mm < before[r.step.name], (r.step.name, before[r.step.name])


async def test_the_robot_file_demo_on_two_unos_arrives_and_calibrates() -> None:
    """``cablectl demo --robot-file examples/robots/cablectl-3seg-2uno.toml --truth cc``: the
    three-segment robot on two boards, the constant-curvature model fitted, every move
    arrived and every tip within 1 mm of the model's after calibration (before: several)."""
    lines: list[str] = []
    results = await run_robot_file_demo(
        str(EXAMPLES / "cablectl-3seg-2uno.toml"), truth="cc", out=lines.append, progress=False
    )
    text = "\n".join(lines)
    assert lines[0].count(" channels on /dev/") == 2, lines[0]  # a pty per board
    assert "calibrated the model:" in text, text
    assert all(r.arrived for r in results), [(r.step.name, r.why) for r in results]
    assert max(r.tip_error_mm for r in results) < 1.0, [r.tip_error_mm for r in results]
