"""Every move ends: arc-space moves from rest on built robots whose sensors read them bent.

Closed loop on the emulator's physics, stepped on simulated board time (pure, no daemon),
with the daemon's default (uncalibrated) SoftPot map: at rest the measured shape is off the
constant-curvature manifold by the SoftPots' mounting errors, so the path of ``set_arcs``
does not start where the axes are. These seeds and targets hung before the path absorbed
that offset (a piece from the measured positions to the path's start folded the lead axis
back on itself: progress chattered at the fold, duties ±1000 ‰, for ever).
"""

from __future__ import annotations

import numpy as np
import pytest

from cablectl.control.loop import ControlLoop
from cablectl.daemon.config import DaemonConfig
from cablectl.motion.paths import arc_space_path, arcs_from_kappa_phi, measured_curvatures
from cablectl.motion.simulate import EmulatedPlant, run_closed_loop

RATE_HZ = 200.0

# (built robot's seed, per-segment (kappa 1/m, phi rad)): each hung on the old path.
HUNG = [
    (0, [(3.0, 0.0), (0.0, 0.0)]),
    (3, [(3.0, 0.0), (0.0, 0.0)]),
    (9, [(3.0, 0.0), (0.0, 0.0)]),
    (1, [(0.0, 0.0), (3.0, 1.57)]),
    (2, [(2.0, -2.0), (3.0, 1.0)]),
    (4, [(3.0, -2.094), (0.0, 0.0)]),
    (6, [(0.0, 0.0), (5.0, 0.0)]),
]


@pytest.mark.parametrize(("seed", "kappa_phi"), HUNG)
def test_a_bend_from_rest_arrives_close_to_its_plan(
    seed: int, kappa_phi: list[tuple[float, float]]
) -> None:
    config = DaemonConfig()
    geometry, axis_map = config.geometry, config.axis_map()
    plant = EmulatedPlant(seed=seed, calibrated=False)
    plant.calibration = config.calibration()
    loop = ControlLoop(config.control)
    run_closed_loop(loop, plant, 0.5, start_time_s=0.0, rate_hz=RATE_HZ)
    now = 0.5 - 1.0 / RATE_HZ
    measured = loop.status().measured_mm
    assert measured is not None
    start = measured_curvatures(measured, geometry, axis_map)
    goal = arcs_from_kappa_phi(kappa_phi, geometry)
    path = arc_space_path(start, goal, geometry, axis_map)
    plan = loop.move_along(path, now)
    run = run_closed_loop(loop, plant, plan.duration + 3.0, start_time_s=0.5, rate_hz=RATE_HZ)
    moving = np.nonzero(run.moving)[0]
    assert moving.size > 0
    assert moving[-1] + 1 < run.moving.size, "the move never arrived"
    arrived_s = float(run.time_s[moving[-1] + 1] - now)
    assert arrived_s <= 1.15 * plan.duration + 0.1, (arrived_s, plan.duration)
    # Arrived where the path ends, as the sensors see it.
    final = np.asarray(loop.status().measured_mm)
    assert np.abs(final - path[-1]).max() <= config.control.settle_tolerance_mm + 0.1
