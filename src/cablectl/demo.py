"""``cablectl demo``: the emulator and the daemon together, driven over the socket API.

The emulator serves a pty (exactly what the daemon opens on the robot); the daemon
opens it with pyserial-asyncio, and a client moves the robot through a scripted
sequence: bend each segment, an S-shape, a tip target, back to straight. After every
move the demo prints target vs reached per axis (the daemon's measurement and the
emulator's ground truth) and the tip error against the truth.
"""

from __future__ import annotations

import asyncio
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cablectl.client import CablectlClient
from cablectl.daemon.app import Daemon
from cablectl.daemon.config import ApiConfig, DaemonConfig, LinkConfig
from cablectl.emulator import ClockMode, Emulator, EmulatorParams
from cablectl.kinematics import actuator_lengths_to_arcs, tip_transform


@dataclass(frozen=True, slots=True)
class Step:
    """One move of the demo sequence."""

    name: str
    method: str
    params: dict[str, Any]


STEPS: tuple[Step, ...] = (
    Step("bend segment 1", "set_arcs", {"segments": [(2.0, 0.0), (0.0, 0.0)]}),
    Step("bend segment 2", "set_arcs", {"segments": [(0.0, 0.0), (3.0, math.pi / 2)]}),
    Step("S-shape", "set_arcs", {"segments": [(1.5, math.pi), (3.0, 0.0)]}),
    Step("tip target", "set_tip", {"position_m": [0.03, -0.02, 0.41]}),
    Step("straight", "set_cable_lengths", {"lengths_mm": [200, 200, 200, 420, 420, 420]}),
)


@dataclass(frozen=True, slots=True)
class StepResult:
    """What one move achieved."""

    step: Step
    arrived: bool
    duration_s: float
    target_mm: tuple[float, ...]
    measured_mm: tuple[float, ...]
    true_mm: tuple[float, ...]
    target_tip_m: tuple[float, ...]
    true_tip_m: tuple[float, ...]

    @property
    def tip_error_mm(self) -> float:
        """Distance between the tip the target implies and the true tip, mm."""
        return 1e3 * math.dist(self.target_tip_m, self.true_tip_m)

    @property
    def max_axis_error_mm(self) -> float:
        """Largest |measured − target| over the six cables, mm."""
        return max(abs(m - t) for m, t in zip(self.measured_mm, self.target_mm, strict=True))


async def _move(client: CablectlClient, step: Step) -> dict[str, Any]:
    if step.method == "set_arcs":
        return await client.set_arcs(step.params["segments"])
    if step.method == "set_tip":
        return await client.set_tip(step.params["position_m"])
    return await client.set_cable_lengths(step.params["lengths_mm"])


def format_result(result: StepResult) -> str:
    """The per-axis table of one step."""
    lines = [
        f"== {result.step.name}: {'arrived' if result.arrived else 'NOT ARRIVED'} "
        f"in {result.duration_s:.2f} s",
        "cable  target_mm  measured_mm  true_mm  meas-target  true-target",
    ]
    for i in range(6):
        t, m, r = result.target_mm[i], result.measured_mm[i], result.true_mm[i]
        lines.append(f"{i + 1:>5} {t:10.3f} {m:12.3f} {r:8.3f} {m - t:+12.3f} {r - t:+12.3f}")
    tgt = ", ".join(f"{v * 1e3:.1f}" for v in result.target_tip_m)
    true = ", ".join(f"{v * 1e3:.1f}" for v in result.true_tip_m)
    lines.append(f"tip target ({tgt}) mm, true ({true}) mm: error {result.tip_error_mm:.2f} mm")
    return "\n".join(lines)


async def run_demo(
    *, seed: int = 7, steps: tuple[Step, ...] = STEPS, out: Callable[[str], None] = print
) -> list[StepResult]:
    """Run the whole demo; return the results of every step."""
    workdir = tempfile.mkdtemp(prefix="cablectl-demo-", dir="/tmp")
    link_path = os.path.join(workdir, "board")
    socket_path = os.path.join(workdir, "api.sock")
    results: list[StepResult] = []
    emulator = Emulator.pty(EmulatorParams(seed=seed), link=link_path, clock=ClockMode.REALTIME)
    async with emulator:
        out(f"emulator: board on {emulator.host} (stable name {link_path})")
        config = DaemonConfig(link=LinkConfig(port=link_path), api=ApiConfig(socket=socket_path))
        daemon = Daemon(config)
        served = asyncio.create_task(daemon.run(), name="demo-daemon")
        try:
            await daemon.wait_started()
            await daemon.wait_ready(15.0)
            out(f"daemon: link ready, API on {socket_path}")
            geometry = config.geometry
            async with await CablectlClient.connect(socket_path) as client:
                for step in steps:
                    loop = asyncio.get_running_loop()
                    started = loop.time()
                    reply = await _move(client, step)
                    done = await client.wait_until_arrived(90.0)
                    duration = loop.time() - started
                    status = done["status"]
                    truth = emulator.truth()
                    target = tuple(float(v) for v in reply["lengths_mm"])
                    arcs = actuator_lengths_to_arcs(np.asarray(target) * 1e-3, geometry)
                    target_tip = tuple(float(v) for v in tip_transform(arcs, geometry)[:3, 3])
                    result = StepResult(
                        step=step,
                        arrived=bool(done["arrived"]),
                        duration_s=duration,
                        target_mm=target,
                        measured_mm=tuple(float(a["measured_mm"]) for a in status["axes"]),
                        true_mm=tuple(truth.cable_lengths_mm),
                        target_tip_m=target_tip,
                        true_tip_m=tuple(truth.tip_position_m),
                    )
                    results.append(result)
                    out(format_result(result))
        finally:
            daemon.request_stop()
            await served
    worst = max(r.max_axis_error_mm for r in results)
    tip = max(r.tip_error_mm for r in results)
    out(
        f"summary: {len(results)} moves, all arrived: {all(r.arrived for r in results)}; "
        f"worst cable error (measured) {worst:.3f} mm; worst tip error (truth) {tip:.2f} mm"
    )
    out(
        "note: the daemon runs on the nominal (uncalibrated) SoftPot mapping here, so the true "
        "cable lengths carry the sensors' nonlinearity (up to ±1.5 mm each in the emulator) and "
        "the tip error is dominated by it; a fitted calibration (axes.calibration_file, see "
        "cablectl.control.calibration) takes it out."
    )
    return results
