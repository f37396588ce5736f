"""The mechanical truth's CPU cost beside the board (cablectl.emulator.mechanics).

The plant of the two-segment robot with ``truth="mech"`` is stepped in 1 ms ticks of board
time (as the emulator does) through a coordinated move (segment 1 bent toward cable 1 and
back, segment 2 toward cable 5: pulling and paying out at 60 % duty) and a hold at rest,
with a truth step every 1/50 s or 1/200 s of board time. Printed per rate: the truth steps
that ran, µs per truth step (median, p99, mean; wall clock of ``MechanicalModel.track``),
and the share of one core per second of board time while moving and while holding.

Run: ``.venv/bin/python benchmarks/bench_truth.py [--seconds S] [--mount horizontal]``
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

from numpy.typing import ArrayLike

from cablectl.emulator import EmulatorParams
from cablectl.emulator.mechanics import MechanicalModel, MechanicsParams
from cablectl.emulator.plant import Plant

TICK_S = 0.001


def run(rate_hz: float, seconds: float, mount: str) -> dict[str, Any]:
    mechanics = MechanicsParams(mount=mount, truth_period_s=1.0 / rate_hz)  # type: ignore[arg-type]
    plant = Plant(EmulatorParams.ideal(seed=1, truth="mech", mechanics=mechanics))
    mech = plant.mechanics
    assert isinstance(mech, MechanicalModel)
    durations: list[float] = []
    original = mech.track

    def timed(positions_mm: ArrayLike, dt_s: float) -> None:
        start = time.perf_counter()
        original(positions_mm, dt_s)
        durations.append(time.perf_counter() - start)

    mech.track = timed  # type: ignore[method-assign]

    def drive(duty: list[int], board_s: float) -> None:
        plant.apply(duty)
        for _ in range(round(board_s / TICK_S)):
            plant.step(TICK_S)

    half = seconds / 2
    drive([600, -600, -600, -600, 600, -600], half)
    drive([-600, 600, 600, 600, -600, 600], half)
    moving = list(durations)
    durations.clear()
    drive([0] * 6, seconds)
    holding = list(durations)
    return {
        "rate_hz": rate_hz,
        "steps_moving": len(moving),
        "us_p50": statistics.median(moving) * 1e6,
        "us_p99": sorted(moving)[int(0.99 * (len(moving) - 1))] * 1e6,
        "us_mean": statistics.fmean(moving) * 1e6,
        "core_moving": sum(moving) / seconds,
        "steps_holding": len(holding),
        "core_holding": sum(holding) / seconds,
        "tensions_n": [round(t, 1) for t in mech.tensions_n()],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="board time per phase")
    parser.add_argument("--mount", default="upright", choices=("upright", "hanging", "horizontal"))
    args = parser.parse_args()
    print(f"mechanical truth, two-segment robot, mount {args.mount}, {args.seconds:g} s per phase")
    print("rate    steps  µs/step p50   p99    mean   core moving  steps held  core holding")
    for rate in (50.0, 200.0):
        r = run(rate, args.seconds, args.mount)
        print(
            f"{r['rate_hz']:>4.0f} Hz {r['steps_moving']:>6} {r['us_p50']:>9.0f} "
            f"{r['us_p99']:>6.0f} {r['us_mean']:>6.0f} {100 * r['core_moving']:>10.1f} % "
            f"{r['steps_holding']:>10} {100 * r['core_holding']:>11.2f} %"
        )


if __name__ == "__main__":
    main()
