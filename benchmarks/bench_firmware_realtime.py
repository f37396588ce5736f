"""The daemon against the compiled firmware in simavr, in real time: move time and real-time factor.

The emulator runs the sketch in simavr in its own process (``cablectl emulator --firmware``, real
time, a control socket, the constant-curvature truth: the physical minimum below is that robot's
load model; on the mechanical truth the cables' tension slows the actuators further); the daemon
runs in this process and its real-time process beside it, on the emulator's pty. Optionally
``--burn N`` CPU-bound processes (``python3 -c "while True: pass"``) run beside them. For each move
it prints the move's time on the board's clock (from the command to the settled arrival,
``get_status.last_move``) over the physical minimum of the true travel (the slowest axis at its
true top speed: the tests' definition, tests/daemon/test_e2e_pty.py), and at the end how the
emulator's board kept real time (``get_stats.realtime``: its worst lag behind the wall clock, per
second and in all, and board time over wall time per second).

    .venv/bin/python benchmarks/bench_firmware_realtime.py --burn 1 --moves 4

simavr's pacing thread runs at SCHED_FIFO where allowed (``CABLECTL_SIMAVR_PRIORITY=none`` or
``nice`` for less); ``--daemon-fifo P`` gives the daemon's real-time process SCHED_FIFO too
(``realtime.sched_fifo_priority``; not the default). Each move prints what a slow one would
come from: stale, missed and backlogged samples, late cycles, host stalls and re-plans, and the
board's worst lag behind the wall clock during it.

With ``--alone S`` no daemon is attached: the emulator runs the sketch alone for S seconds of
wall time (the board samples at 200 Hz from boot on) and only its real-time figures are printed.
Every figure comes with the load average: other work on the machine moves them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from cablectl.daemon.app import Daemon
from cablectl.daemon.config import ApiConfig, DaemonConfig, LinkConfig, RealtimeConfig
from cablectl.emulator import EmulatorParams
from cablectl.rpc import RpcClient
from cablectl.service import configure_logging

ROOT = Path(__file__).resolve().parents[1]
SHAPES = ([(4.5, 0.0), (0.0, 0.0)], [(0.0, 0.0), (0.0, 0.0)], [(4.0, 2.0), (6.0, -1.0)])


def min_time_s(params: EmulatorParams, start: list[float], goal: list[float]) -> float:
    """True distance over true top speed of each axis (the emulator's load model), worst axis."""
    p = params.actuator
    worst = 0.0
    for a, b in zip(start, goal, strict=True):
        speed = p.full_speed_mm_s
        if b > a:  # pulling the cable in: slower under tension
            speed *= 1.0 - p.pull_slowdown * (0.5 + 0.5 * max(a, b) / p.stroke_mm)
        worst = max(worst, abs(b - a) / speed)
    return worst


def print_realtime(stats: dict[str, Any]) -> None:
    """The emulator's real-time meter of its board, and simavr's own pacing figures."""
    rt = stats["realtime"]
    print(
        f"  the board's worst lag behind the wall clock: {rt['lag_max_ms']:.2f} ms "
        f"(bound {rt['lag_bound_ms']:.1f} ms); {rt['behind_windows']} of {rt['windows']} s "
        f"behind, {rt['slipped_s']:.3f} s slipped in all"
    )
    print(f"  worst lag per second, ms (oldest first): {rt['recent_lag_ms']}")
    print(
        f"  real-time factor (board time / wall time per second): last {rt['factor_last']:.4f}, "
        f"minimum {rt['factor_min']:.4f}"
    )
    print(f"  per second (oldest first): {rt['recent']}")
    print(f"  simavr pacing: {stats.get('simavr_pacing', 'lockstep')}")
    if "simavr_realtime" in stats:
        print(f"  simavr's pacing thread: {stats['simavr_realtime']}")
    print(f"  load average: {os.getloadavg()}")


async def run(
    elf: Path, moves: int, burn: int, seed: int, alone_s: float | None, daemon_fifo: int | None
) -> None:
    workdir = tempfile.mkdtemp(prefix="cbl-", dir="/tmp")
    link, control = os.path.join(workdir, "board"), os.path.join(workdir, "ctl")
    emulator = await asyncio.create_subprocess_exec(
        sys.executable,
        *("-m", "cablectl", "emulator", "--firmware", str(elf)),
        *("--link", link, "--control", control, "--seed", str(seed), "--truth", "cc"),
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    params = EmulatorParams(seed=seed)
    try:
        assert emulator.stdout is not None
        json.loads(await emulator.stdout.readline())  # the emulator is up
        ctl = await RpcClient.connect_unix(control)
        if alone_s is not None:
            print(f"the firmware in simavr alone (no host), real time, {burn} CPU-bound beside:")
            print(f"  load average at start: {os.getloadavg()}")
            await asyncio.sleep(alone_s)
            print_realtime(await ctl.call("get_stats"))
            await ctl.close()
            return
        config = DaemonConfig(
            link=LinkConfig(port=link),
            api=ApiConfig(socket=os.path.join(workdir, "api.sock")),
            realtime=RealtimeConfig(sched_fifo_priority=daemon_fifo),
        )
        daemon = Daemon(config)
        served = asyncio.create_task(daemon.run())
        await daemon.wait_started()
        await daemon.wait_ready(30.0)
        controller = daemon.controller
        print(
            f"daemon against the firmware in simavr, real time, {burn} CPU-bound beside "
            f"(daemon's real-time process: SCHED_FIFO {daemon_fifo}; simavr's pacing thread: "
            f"{os.environ.get('CABLECTL_SIMAVR_PRIORITY', 'fifo')}):"
        )
        print(f"  load average at start: {os.getloadavg()}")
        for i in range(moves):
            start = (await ctl.call("get_truth"))["positions_mm"]
            before = controller.status()
            lag0 = len((await ctl.call("get_stats"))["realtime"]["recent_lag_ms"])
            t_cmd = time.time()
            await controller.set_arcs(SHAPES[i % len(SHAPES)])
            await asyncio.wait_for(controller.idle.wait(), 60)
            await asyncio.sleep(0.3)
            goal = (await ctl.call("get_truth"))["positions_mm"]
            after = controller.status()
            move = after.last_move
            minimum = min_time_s(params, start, goal)
            took = move.duration_s if move is not None and move.duration_s else float("nan")
            planned = move.planned_duration_s if move is not None else None
            lags = (await ctl.call("get_stats"))["realtime"]["recent_lag_ms"][lag0:]
            t0, t1 = before.timing, after.timing
            print(
                f"  move {SHAPES[i % len(SHAPES)]}: {took:.3f} s on the board clock vs minimum "
                f"{minimum:.3f} s ({took / minimum:.3f}x; plan {planned or float('nan'):.3f} s)"
            )
            if move is None or move.arrived_board_time_us is None:
                # say why a move has no arrival time: which move, cancelled or not, the fault
                new = [f"{e.source}: {e.message}" for e in after.errors if e.time_unix_s > t_cmd]
                print(
                    f"    NOT ARRIVED: move {move.move_id if move else None} "
                    f"(before {before.last_move.move_id if before.last_move else None}), "
                    f"cancelled {move.cancelled if move else None}, mode {after.mode}, "
                    f"fault {after.fault}, "
                    f"new errors {new or 'none'}"
                )
            # what a slow move would come from: samples the loop did not act on, host gaps
            # that made it re-plan, the board falling behind the wall clock
            print(
                f"    stale {t1.stale_samples - t0.stale_samples}, "
                f"missed {after.loop.missed_samples - before.loop.missed_samples}, "
                f"backlog {t1.backlog_samples - t0.backlog_samples}, "
                f"late cycles {t1.late_cycles - t0.late_cycles}, "
                f"host stalls {t1.host_stalls - t0.host_stalls} (max {t1.host_stall_max_ms:.0f} ms "
                f"so far), replans {after.loop.replans - before.loop.replans}, frames lost "
                f"{after.link.frames_lost - before.link.frames_lost}; board's worst lag "
                f"{max(lags, default=0.0):.2f} ms; load {os.getloadavg()[0]:.1f}"
            )
        print_realtime(await ctl.call("get_stats"))
        await ctl.close()
        daemon.request_stop()
        await served
    finally:
        emulator.terminate()
        await emulator.wait()
        shutil.rmtree(workdir, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--moves", type=int, default=3)
    parser.add_argument("--burn", type=int, default=1, help="CPU-bound processes beside")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument(
        "--alone", type=float, default=None, metavar="S", help="no daemon: the emulator alone, S s"
    )
    parser.add_argument(
        "--daemon-fifo",
        type=int,
        default=None,
        metavar="P",
        help="the daemon's realtime.sched_fifo_priority (default: none, as shipped)",
    )
    args = parser.parse_args()
    configure_logging(level="error")
    build = Path(tempfile.mkdtemp(prefix="cablectl-bench-fwrt-"))
    subprocess.run(
        ["make", "-C", str(ROOT / "firmware"), f"BUILD={build}", "-j2", "all"],
        check=True,
        capture_output=True,
    )
    spin = [sys.executable, "-c", "while True: pass"]
    burners = [subprocess.Popen(spin) for _ in range(args.burn)]
    try:
        asyncio.run(
            run(
                build / "cablectl.elf",
                *(args.moves, args.burn, args.seed, args.alone, args.daemon_fifo),
            )
        )
    finally:
        for b in burners:
            b.terminate()
            b.wait()
        shutil.rmtree(build, ignore_errors=True)


if __name__ == "__main__":
    main()
