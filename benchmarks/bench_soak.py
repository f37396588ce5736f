"""Soak: random targets of every kind on many built robots, under load. Does every move end?

    .venv/bin/python benchmarks/bench_soak.py [--seeds 20] [--targets 20] [--loads 0,1,2]
                                              [--workers 3] [--clock realtime|fast] [--json F]

For each load level (that many CPU-bound processes spinning beside it on the machine), each
seed's built robot of the emulator (``cablectl emulator --seed N``: SoftPot offsets, gains and
nonlinearity, cable and hole errors) runs ``--targets`` random targets through the daemon's
socket API, on the real-time clock by default: cable lengths, arcs with straight segments
and with φ on and off the cable axes, tips, and timed trajectories. Even seeds run with the
daemon's default (uncalibrated) SoftPot map, odd seeds with a bench calibration of their
SoftPots (each track fitted noise-free, as ``EmulatedPlant`` does). After every command the
client waits up to the plan + 30 s; a move that neither arrives nor ends in a fault by then
is a **hang**. A fault (e.g. ``no_progress``) is reset and the run goes on.

Figures per load level: moves ended (arrived + faulted + cancelled, over those started), how
each ended, move time over planned time (p50, p99, max, on the board's clock), chatter events
(``get_status.motion.chatter``), and refused commands (targets the daemon found invalid).

Each (load, seed) runs in a worker process of its own (``--workers`` at a time), so the rigs
are as independent as the machine lets them be; the load processes run for the whole level.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import multiprocessing
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from cablectl.calibration.emulated import EmulatedRig, emulated_rig
from cablectl.calibration.procedures import model_poses
from cablectl.control.calibration import RAW_FULL_SCALE, AxisCalibration, Calibration
from cablectl.emulator import ClockMode, EmulatorParams
from cablectl.emulator.plant import Plant
from cablectl.errors import ApiError, CablectlError, LinkTimeoutError
from cablectl.kinematics import RobotGeometry, arcs_to_actuator_lengths, tip_transform

KINDS = ("lengths", "arcs", "arcs_straight", "arcs_on_axis", "tip", "trajectory")
ON_AXIS = (0.0, math.pi / 3, 2 * math.pi / 3, math.pi, -math.pi / 3, -2 * math.pi / 3)
WAIT_EXTRA_S = 30.0


def bench_calibration(seed: int) -> Calibration:
    """Each SoftPot track of the seed's built robot, fitted noise-free (a bench calibration)."""
    sensors = Plant(EmulatorParams(seed=seed)).sensors
    ref = np.linspace(0.0, 150.0, 301)
    return Calibration(
        axes=tuple(
            AxisCalibration.fit(
                [sensors.wiper_fraction(i, float(p)) * RAW_FULL_SCALE for p in ref],
                ref,
                segments=60,
            )
            for i in range(6)
        )
    )


def _shape(
    rng: np.random.Generator, geometry: RobotGeometry, kind: str
) -> list[tuple[float, float]]:
    """A random valid shape (per segment κ 1/m, φ rad) for ``kind``."""
    (k1, p1), (k2, p2) = model_poses(
        geometry, 1, seed=int(rng.integers(1 << 30)), bend_fraction=0.6, margin_mm=6.0
    )[0]
    shape = [(k1, p1), (k2, p2)]
    if kind == "arcs_straight":
        shape[int(rng.integers(2))] = (0.0, float(rng.uniform(-math.pi, math.pi)))
    elif kind == "arcs_on_axis":
        shape = [(k, float(ON_AXIS[int(rng.integers(len(ON_AXIS)))])) for k, _ in shape]
    return shape


def _arcs(geometry: RobotGeometry, shape: list[tuple[float, float]]) -> np.ndarray:
    rest = geometry.arrays.rest_length_m
    return np.array([[rest[0], *shape[0]], [rest[1], *shape[1]]])


async def _command(
    rig: EmulatedRig, kind: str, rng: np.random.Generator, geometry: RobotGeometry
) -> dict[str, Any]:
    """Send one random target of ``kind``; return the daemon's reply."""
    client = rig.client
    if kind == "trajectory":
        # Three shapes near each other, 3 s apart: a slow cubic through them.
        base = _shape(rng, geometry, "arcs")
        points = []
        for i in range(3):
            k = [
                (max(0.0, kp[0] + float(rng.uniform(-1.0, 1.0))) * (0.6 if i else 1.0), kp[1])
                for kp in base
            ]
            points.append({"t_s": 3.0 * i, "arcs": [list(kp) for kp in k]})
        return await client.follow_trajectory({"points": points, "interpolation": "cubic"})
    shape = _shape(rng, geometry, kind)
    if kind == "lengths":
        lengths = arcs_to_actuator_lengths(_arcs(geometry, shape), geometry) * 1e3
        return await client.set_cable_lengths([float(v) for v in lengths])
    if kind == "tip":
        tip = tip_transform(_arcs(geometry, shape), geometry)[:3, 3]
        return await client.set_tip([float(v) for v in tip])
    return await client.set_arcs(shape)


async def _soak_seed(
    seed: int, targets: int, clock: ClockMode, calibrated: bool, rng_seed: int
) -> dict[str, Any]:
    rng = np.random.default_rng([rng_seed, seed])
    geometry = RobotGeometry()
    moves: list[dict[str, Any]] = []
    refused: list[str] = []
    async with emulated_rig(EmulatorParams(seed=seed), clock=clock) as rig:
        if calibrated:
            path = os.path.join(rig.workdir, "softpots.toml")
            bench_calibration(seed).save(path)
            await rig.client.rpc.call("load_calibration", {"path": path})
        for n in range(targets):
            kind = KINDS[n % len(KINDS)] if n < len(KINDS) else KINDS[int(rng.integers(6))]
            try:
                reply = await _command(rig, kind, rng, geometry)
            except ApiError as exc:
                refused.append(f"{kind}: {exc}")
                continue
            except LinkTimeoutError as exc:  # no answer: the daemon itself is stuck
                moves.append(
                    {
                        "kind": kind,
                        "how": "no_answer",
                        "planned_s": None,
                        "duration_s": None,
                        "wall_s": None,
                        "error": str(exc),
                    }
                )
                continue
            planned = float(reply.get("duration_s") or 0.0)
            wall = time.monotonic()
            done = await rig.client.wait_until_arrived(planned + WAIT_EXTRA_S)
            status = done["status"]
            last = status.get("last_move") or {}
            fault = status.get("fault")
            if done["arrived"]:
                how = "arrived"
            elif fault is not None:
                how = f"fault:{fault['cause']}"
            elif last.get("cancelled"):
                how = "cancelled"
            elif not status["moving"]:
                how = "ended"  # idle without arrival: counted apart, never silently
            else:
                how = "hang"
            duration = last.get("duration_s")
            planned_s = last.get("planned_duration_s") or planned
            moves.append(
                {
                    "kind": kind,
                    "how": how,
                    "planned_s": planned_s,
                    "duration_s": duration,
                    "wall_s": time.monotonic() - wall,
                }
            )
            if how != "arrived":
                await rig.client.stop()
                await rig.client.reset()
        status = await rig.client.get_status()
        motion = status.get("motion") or {}
        chatter = (motion.get("chatter") or {}).get("events", [0] * 6)
    return {
        "seed": seed,
        "calibrated": calibrated,
        "moves": moves,
        "refused": refused,
        "chatter_events": int(sum(chatter)),
    }


def _worker(args: tuple[int, int, str, bool, int]) -> dict[str, Any]:
    seed, targets, clock, calibrated, rng_seed = args
    try:
        return asyncio.run(_soak_seed(seed, targets, ClockMode(clock), calibrated, rng_seed))
    except (CablectlError, OSError, RuntimeError, TimeoutError) as exc:
        return {"seed": seed, "calibrated": calibrated, "error": repr(exc), "moves": []}


def _spin() -> None:
    while True:
        pass


def _summary(level: int, results: list[dict[str, Any]], wall_s: float, load: float) -> str:
    moves = [m for r in results for m in r["moves"]]
    ended = [m for m in moves if m["how"] not in ("hang", "no_answer")]
    hows: dict[str, int] = {}
    for m in moves:
        hows[m["how"]] = hows.get(m["how"], 0) + 1
    ratios = np.array(
        [
            m["duration_s"] / m["planned_s"]
            for m in moves
            if m["how"] == "arrived" and m["duration_s"] and m["planned_s"]
        ]
    )
    errors = [r for r in results if "error" in r]
    refused = sum(len(r.get("refused", [])) for r in results)
    chatter = sum(r.get("chatter_events", 0) for r in results)
    lines = [
        f"load {level} CPU-bound process(es): {len(results)} seeds, {len(moves)} moves, "
        f"wall {wall_s:.0f} s, load average {load:.1f}",
        f"  moves ended: {len(ended)}/{len(moves)} "
        f"({100.0 * len(ended) / max(len(moves), 1):.1f} %), hangs {hows.get('hang', 0)}, "
        f"unanswered commands {hows.get('no_answer', 0)}",
        "  how they ended: " + ", ".join(f"{k} {v}" for k, v in sorted(hows.items())),
    ]
    if ratios.size:
        lines.append(
            f"  move time / planned (board clock, arrived): p50 {np.percentile(ratios, 50):.3f}"
            f"  p99 {np.percentile(ratios, 99):.3f}  max {ratios.max():.3f}"
        )
    lines.append(f"  chatter events {chatter}; refused targets {refused}")
    for r in errors:
        lines.append(f"  seed {r['seed']}: rig failed: {r['error']}")
    return "\n".join(lines)


def main() -> None:
    """Run the soak and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--targets", type=int, default=20)
    ap.add_argument("--loads", default="0,1,2", help="CPU-bound processes beside it, per level")
    ap.add_argument("--workers", type=int, default=3)
    ap.add_argument("--clock", choices=["realtime", "fast"], default="realtime")
    ap.add_argument("--rng-seed", type=int, default=1)
    ap.add_argument("--json", help="write every move's record here")
    args = ap.parse_args()
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    report: dict[str, Any] = {}
    ctx = multiprocessing.get_context("spawn")
    print(
        f"soak: {args.seeds} seeds x {args.targets} targets, clock {args.clock}, "
        f"{args.workers} rigs at a time, {os.cpu_count()} CPUs",
        flush=True,
    )
    failed = False
    for level in (int(v) for v in args.loads.split(",")):
        spinners = [ctx.Process(target=_spin, daemon=True) for _ in range(level)]
        for p in spinners:
            p.start()
        wall = time.monotonic()
        try:
            with ProcessPoolExecutor(args.workers, mp_context=ctx) as pool:
                jobs = [(s, args.targets, args.clock, s % 2 == 1, args.rng_seed) for s in seeds]
                results = list(pool.map(_worker, jobs))
            load = os.getloadavg()[0]
        finally:
            for p in spinners:
                p.terminate()
                p.join()
        print(_summary(level, results, time.monotonic() - wall, load), flush=True)
        report[str(level)] = results
        failed |= any(m["how"] in ("hang", "no_answer") for r in results for m in r["moves"])
        failed |= any("error" in r for r in results)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=1)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    tempfile.tempdir = "/tmp"  # AF_UNIX paths are short
    main()
