"""Daemon control-cycle benchmark: sample instant on the board → motor command out, over minutes.

The emulator runs in its own process on a pty (real time); the daemon's API side runs in
this process and its real-time process beside it, which opens the pty with pyserial-asyncio;
the robot moves continuously (alternating bends) so every cycle does real work. For each
telemetry rate it prints the sample-to-command age measured from the sample's instant on the
board clock (p50/p99/p99.9/max), late and stale cycles, the read-to-write time, missed
samples, overruns, board faults, sequence gaps and the CPU of each process.

    .venv/bin/python benchmarks/bench_daemon.py                 # 200 Hz and 500 Hz, 180 s each
    .venv/bin/python benchmarks/bench_daemon.py --duration-s 30 --rates 200
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from cablectl.daemon.app import Daemon
from cablectl.daemon.config import ApiConfig, BoardSettings, DaemonConfig, LinkConfig
from cablectl.daemon.stats import LatencyRecorder
from cablectl.errors import RpcError
from cablectl.service import configure_logging


def _proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks


def _self_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


async def run_rate(rate_hz: int, duration_s: float, workdir: str) -> dict[str, object]:
    link = os.path.join(workdir, f"board{rate_hz}")
    emulator = await asyncio.create_subprocess_exec(
        sys.executable,
        # the constant-curvature truth: what is timed is the daemon (the mechanical truth's
        # own cost is bench_truth.py's), and the figures stay those the README quotes
        *("-m", "cablectl", "emulator", "--link", link, "--seed", "1", "--truth", "cc"),
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    lag = LatencyRecorder(1 << 20)

    async def probe() -> None:
        """Event-loop lag: how late a 1 ms sleep wakes up (blocking work or descheduling)."""
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            await asyncio.sleep(0.001)
            lag.record(loop.time() - t0 - 0.001)

    try:
        assert emulator.stdout is not None
        json.loads(await emulator.stdout.readline())  # the emulator is up
        oversample = 4 if rate_hz <= 300 else 3  # protocol.md §1.6: ADC budget at 500 Hz
        config = DaemonConfig(
            link=LinkConfig(port=link),
            board=BoardSettings(sample_rate_hz=rate_hz, oversample=oversample),
            api=ApiConfig(socket=os.path.join(workdir, f"api{rate_hz}.sock")),
        )
        daemon = Daemon(config)
        served = asyncio.create_task(daemon.run())
        await daemon.wait_started()
        await daemon.wait_ready(15.0)
        controller = daemon.controller
        rt_pid = daemon.controller.rt.pid
        assert rt_pid is not None
        await asyncio.sleep(0.5)  # the first counters from the real-time process
        status0 = controller.status()
        cpu0, rt_cpu0 = _self_cpu_s(), _proc_cpu_s(rt_pid)
        emu_cpu0, wall0 = _proc_cpu_s(emulator.pid), time.monotonic()
        prober = asyncio.create_task(probe())
        shapes = [[(1.5, 0.0), (2.0, 1.0)], [(1.5, 3.1), (2.0, -2.0)], [(0.5, 1.5), (0.0, 0.0)]]
        i = 0
        while time.monotonic() - wall0 < duration_s:
            try:
                await controller.set_arcs(shapes[i % len(shapes)])
            except RpcError:  # the link went down (it is counted below): wait for it
                await daemon.wait_ready(30.0)
                continue
            i += 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(controller.idle.wait(), 30)
        wall = time.monotonic() - wall0
        cpu = _self_cpu_s() - cpu0
        rt_cpu = _proc_cpu_s(rt_pid) - rt_cpu0
        emu_cpu = _proc_cpu_s(emulator.pid) - emu_cpu0
        await asyncio.sleep(0.5)
        status = controller.status()
        errors = [e.message for e in controller.errors]
        prober.cancel()
        daemon.request_stop()
        await served
    finally:
        emulator.terminate()
        await emulator.wait()
    lags = lag.values() * 1e3
    t0, t1 = status0.timing, status.timing
    age = t1.command_age
    cyc = t1.cycle_latency
    assert age is not None
    assert cyc is not None
    l0, l1 = status0.link, status.link
    return {
        "rate_hz": rate_hz,
        "duration_s": round(wall, 1),
        "moves": i,
        "cycles": t1.cycles - t0.cycles,
        "late_cycles": t1.late_cycles - t0.late_cycles,
        "stale_samples": t1.stale_samples - t0.stale_samples,
        "host_stalls": t1.host_stalls - t0.host_stalls,
        "command_age_p50_us": age.p50_us,
        "command_age_p99_us": age.p99_us,
        "command_age_p999_us": age.p999_us,
        "command_age_max_us": age.max_us,
        "read_to_write_p50_us": cyc.p50_us,
        "read_to_write_p99_us": cyc.p99_us,
        "missed_samples": status.loop.missed_samples - status0.loop.missed_samples,
        "overruns": status.loop.overruns - status0.loop.overruns,
        "seq_gaps": l1.seq_gaps - l0.seq_gaps,
        "board_faults": l1.faults - l0.faults,
        "reconnects": l1.connects - l0.connects,
        "api_loop_lag_p99_ms": round(float(np.percentile(lags, 99)), 2),
        "api_loop_lag_max_ms": round(float(lags.max()), 2),
        "errors": errors[-5:],
        "realtime_cpu_percent": round(100 * rt_cpu / wall, 1),
        "api_cpu_percent": round(100 * cpu / wall, 1),
        "emulator_cpu_percent": round(100 * emu_cpu / wall, 1),
    }


async def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration-s", type=float, default=180.0)
    parser.add_argument("--rates", type=int, nargs="+", default=[200, 500])
    args = parser.parse_args()
    configure_logging(json=False, level="error")
    workdir = tempfile.mkdtemp(prefix="cbl-bench-", dir="/tmp")
    try:
        print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
        for rate in args.rates:
            result = await run_rate(rate, args.duration_s, workdir)
            print(json.dumps(result))
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    asyncio.run(main())
