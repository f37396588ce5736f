"""Soak: random targets of every kind on many built robots, under load. Does every move end?

    .venv/bin/python benchmarks/bench_soak.py [--seeds 20] [--targets 20] [--loads 0,1,2]
                                              [--workers 3] [--clock realtime|fast] [--json F]
                                              [--robot-file examples/robots/ROBOT.toml]

``--robot-file``: that robot (any segments, cables and boards: each board a pty of its own,
the daemon a port per board) instead of today's two-segment robot; the figures then include
the boards' clock alignment as the daemon reported it at the end of each seed's run.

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
import contextlib
import ctypes
import json
import multiprocessing
import os
import signal
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from cablectl.emulator import ClockMode
from cablectl.errors import CablectlError
from cablectl.soak import soak_seed


def _worker(args: tuple[int, int, str, bool, int, str | None]) -> dict[str, Any]:
    seed, targets, clock, calibrated, rng_seed, robot_file = args
    try:
        return asyncio.run(
            soak_seed(seed, targets, ClockMode(clock), calibrated, rng_seed, robot_file=robot_file)
        )
    except (CablectlError, OSError, RuntimeError, TimeoutError) as exc:
        return {"seed": seed, "calibrated": calibrated, "error": repr(exc), "moves": []}


def _die_with_parent() -> None:
    """Pool initializer: a worker ends when the benchmark does (Linux PR_SET_PDEATHSIG).

    A killed benchmark would otherwise leave its workers running rigs, orphaned, loading the
    machine and writing into the same log.
    """
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _spin() -> None:
    _die_with_parent()
    while True:
        pass


def _summary(
    level: int, results: list[dict[str, Any]], wall_s: float, load: float, clock: str = "realtime"
) -> str:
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
    latched = [x for r in results for x in r.get("latched_between_moves", [])]
    lines.append(
        f"  chatter events {chatter}; refused targets {refused}; "
        f"faults latched between moves {len(latched)}"
    )
    for r in results if clock == "realtime" else []:  # emulated time is no host time on fast
        for b in r.get("boards", []):
            c = b["clock"]
            if b["board"] == 0 or c.get("offset_us") is None:
                continue
            skew = c.get("skew") or {}
            lines.append(
                f"  seed {r['seed']} board {b['board']}: offset {c['offset_us'] / 1e3:.3f} ms, "
                f"rate {c['rate_ppm'] or 0.0:+.1f} ppm vs board 0, fit RMS "
                f"{c['fit_residual_us'] or 0.0:.1f} us, skew p50 {skew.get('p50_us') or 0:.0f}"
                f" us, max {skew.get('max_us') or 0:.0f} us"
            )
    for m in (m for m in moves if m["how"] != "arrived"):
        lines.append(f"    {m['kind']:<14} {m['how']:<18} {m.get('why', '')[:150]}")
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
    ap.add_argument("--robot-file", help="soak this robot description (default: today's robot)")
    args = ap.parse_args()
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    report: dict[str, Any] = {}
    ctx = multiprocessing.get_context("spawn")
    print(
        f"soak: {args.seeds} seeds x {args.targets} targets, clock {args.clock}, "
        f"robot {args.robot_file or 'cablectl-2seg (built in)'}, "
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
            with ProcessPoolExecutor(
                args.workers, mp_context=ctx, initializer=_die_with_parent
            ) as pool:
                jobs = [
                    (s, args.targets, args.clock, s % 2 == 1, args.rng_seed, args.robot_file)
                    for s in seeds
                ]
                results = list(pool.map(_worker, jobs))
            load = os.getloadavg()[0]
        finally:
            for p in spinners:
                p.terminate()
                p.join()
        print(_summary(level, results, time.monotonic() - wall, load, args.clock), flush=True)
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
