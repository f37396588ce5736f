"""A short soak in the quick tier: every kind of target on a few built robots, every move ends.

The deterministic (FAST lockstep) clock, so the figures do not depend on the machine's load;
``benchmarks/bench_soak.py`` runs the long soak on the real-time clock beside CPU-bound load.
Seeds 0, 3 and 9 are built robots on which ``set_arcs`` hung before the start offset was
faded into the path; odd seeds run with a bench calibration of their SoftPots.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from cablectl.emulator import ClockMode
from cablectl.soak import KINDS, soak_seed

THREE_SEGMENTS = Path(__file__).resolve().parents[2] / "examples" / "robots" / "cablectl-3seg.toml"


@pytest.mark.parametrize(
    "seed", [0, 3, pytest.param(9, marks=pytest.mark.slow), pytest.param(4, marks=pytest.mark.slow)]
)
async def test_every_target_of_every_kind_arrives(seed: int) -> None:
    result = await soak_seed(seed, len(KINDS), ClockMode.FAST, calibrated=seed % 2 == 1, rng_seed=7)
    moves = result["moves"]
    assert not result["refused"], result["refused"]  # every target is a valid shape
    assert [m["kind"] for m in moves] == list(KINDS)
    assert all(m["how"] == "arrived" for m in moves), moves
    for m in moves:  # on the board's clock, close to what the plan said at the start
        assert m["duration_s"] <= 1.25 * m["planned_s"] + 0.3, m
    # A fold or a fight chatters for ever (hundreds of events); a reversal at a brake can
    # burst once.
    assert result["chatter_events"] <= 3, result["chatter"]


@pytest.mark.slow
async def test_every_kind_arrives_on_the_three_segment_robot() -> None:
    result = await soak_seed(
        7, len(KINDS), ClockMode.FAST, calibrated=True, rng_seed=7, robot_file=str(THREE_SEGMENTS)
    )
    moves = result["moves"]
    assert not result["refused"], result["refused"]
    assert [m["kind"] for m in moves] == list(KINDS)
    assert all(m["how"] == "arrived" for m in moves), moves
    assert result["chatter_events"] <= 3, result["chatter"]
