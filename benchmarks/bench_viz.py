"""CPU cost of the Foxglove bridge and of a recorder, and the daemon's figures with them attached.

Everything runs as its own process, as in production: the emulator on a pty (real time), the
daemon, ``cablectl foxglove`` (with a WebSocket client in this process subscribed to every
channel, so the bridge builds and sends every message) and ``cablectl record`` (telemetry
100 Hz, scene 20 Hz, the defaults). The robot moves through the demo's sequence over and over.
Two phases of equal length: first the daemon alone, then with the bridge and the recorder
attached. For each phase it prints every process's CPU seconds per wall second (from
/proc/PID/stat) and the daemon's control-cycle latency (telemetry in → MOTOR out, p50/p99/
p99.9 over the last 8192 cycles, i.e. the whole phase at 200 Hz when it lasts ≥ 41 s), missed
samples and overruns.

    .venv/bin/python benchmarks/bench_viz.py                    # 2 × 45 s
    .venv/bin/python benchmarks/bench_viz.py --phase-s 20 --keep-recording /tmp/demo.mcap
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from typing import Any

import websockets
from websockets.typing import Subprotocol

from cablectl.client import CablectlClient


def _arcs(k1: float, p1: float, k2: float, p2: float) -> dict[str, Any]:
    return {"segments": [{"kappa_per_m": k1, "phi_rad": p1}, {"kappa_per_m": k2, "phi_rad": p2}]}


MOVES: list[tuple[str, dict[str, Any]]] = [
    ("set_arcs", _arcs(2.0, 0.0, 0.0, 0.0)),
    ("set_arcs", _arcs(0.0, 0.0, 3.0, math.pi / 2)),
    ("set_arcs", _arcs(1.5, math.pi, 3.0, 0.0)),
    ("set_tip", {"position_m": [0.03, -0.02, 0.41]}),
    ("set_cable_lengths", {"lengths_mm": [200, 200, 200, 420, 420, 420]}),
]


def _proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cablectl(*args: str, stdout: int | None = subprocess.DEVNULL) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "cablectl", *args], stdout=stdout, stderr=subprocess.DEVNULL
    )


async def _wait_ready(socket: str, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            async with await CablectlClient.connect(socket, timeout=1.0) as c:
                status = await c.get_status()
                if status["link"]["state"] == "ready" and status["axes"][0]["measured_mm"]:
                    return
        except Exception:
            if time.monotonic() > deadline:
                raise
        await asyncio.sleep(0.2)


async def _wait_port(port: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            _, writer = await asyncio.open_connection("127.0.0.1", port)
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
        else:
            writer.close()
            return


async def _drive(socket: str, stop: asyncio.Event) -> int:
    moves = 0
    async with await CablectlClient.connect(socket) as c:
        while not stop.is_set():
            method, params = MOVES[moves % len(MOVES)]
            await c.rpc.call(method, params)
            moves += 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 0.1)
            if not stop.is_set():
                await c.wait_until_arrived(60.0)
    return moves


async def _ws_sink(port: int, stop: asyncio.Event, counts: dict[str, int]) -> None:
    async with websockets.connect(
        f"ws://127.0.0.1:{port}",
        subprotocols=[Subprotocol("foxglove.sdk.v1")],
        max_size=None,
    ) as ws:
        topics: dict[int, str] = {}
        subscribed = False
        while not stop.is_set():
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise" and not subscribed:
                    subs = [{"id": c["id"], "channelId": c["id"]} for c in msg["channels"]]
                    topics = {c["id"]: c["topic"] for c in msg["channels"]}
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    subscribed = True
            elif frame[0] == 1:
                topic = topics.get(int.from_bytes(frame[1:5], "little"), "?")
                counts[topic] = counts.get(topic, 0) + 1


async def _phase(
    socket: str, seconds: float, pids: dict[str, int], sink: tuple[int, dict[str, int]] | None
) -> dict[str, Any]:
    async with await CablectlClient.connect(socket) as c:
        before = await c.get_status()
    stop = asyncio.Event()
    cpu0 = {name: _proc_cpu_s(pid) for name, pid in pids.items()}
    t0 = time.monotonic()
    tasks: list[asyncio.Task[Any]] = [asyncio.create_task(_drive(socket, stop))]
    if sink is not None:
        tasks.append(asyncio.create_task(_ws_sink(sink[0], stop, sink[1])))
    await asyncio.sleep(seconds)
    wall = time.monotonic() - t0
    cpu = {name: (_proc_cpu_s(pid) - cpu0[name]) / wall for name, pid in pids.items()}
    async with await CablectlClient.connect(socket) as c:
        after = await c.get_status()
    stop.set()
    moves = await tasks[0]
    for t in tasks[1:]:
        await t
    loop0, loop1 = before["loop"], after["loop"]
    return {
        "wall_s": wall,
        "cpu": cpu,
        "moves": moves,
        "latency": after["timing"].get("command_age") or {},
        "late_cycles": after["timing"]["late_cycles"] - before["timing"]["late_cycles"],
        "cycles": after["timing"]["cycles"] - before["timing"]["cycles"],
        "missed": loop1["missed_samples"] - loop0["missed_samples"],
        "overruns": loop1["overruns"] - loop0["overruns"],
        "samples": loop1["samples"] - loop0["samples"],
        "subscribers": after.get("subscribers"),
    }


def _print_phase(name: str, r: dict[str, Any]) -> None:
    lat = r["latency"]
    print(f"== {name}: {r['wall_s']:.1f} s, {r['moves']} moves, {r['samples']} control samples")
    for proc, value in r["cpu"].items():
        print(f"   cpu {proc:<9} {value:6.3f} s/s  ({100 * value:5.1f} % of one core)")
    if lat.get("p50_us") is not None:
        print(
            f"   sample-to-command age p50 {lat['p50_us']:.0f} µs, p99 {lat['p99_us']:.0f} µs, "
            f"p99.9 {lat['p999_us']:.0f} µs (window {min(8192, lat['count'])} cycles); "
            f"late cycles {r['late_cycles']} of {r['cycles']}; "
            f"missed {r['missed']}, overruns {r['overruns']}, subscribers {r['subscribers']}"
        )


async def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--phase-s", type=float, default=45.0, help="length of each phase, s")
    parser.add_argument("--port", type=int, default=18765, help="bridge port")
    parser.add_argument("--keep-recording", metavar="FILE.mcap", help="copy the recording here")
    parser.add_argument(
        "--combined",
        action="store_true",
        help="one process: cablectl foxglove --record (instead of a bridge and a recorder)",
    )
    parser.add_argument(
        "--telemetry-hz", type=float, default=100.0, help="viewers' subscription rate (default 100)"
    )
    args = parser.parse_args()
    workdir = tempfile.mkdtemp(prefix="cbvb-", dir="/tmp")
    link, socket = os.path.join(workdir, "board"), os.path.join(workdir, "api.sock")
    out = os.path.join(workdir, "bench.mcap")
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        # the constant-curvature truth, as before the mechanical one became the default
        procs["emulator"] = _cablectl("emulator", "--link", link, "--seed", "3", "--truth", "cc")
        await asyncio.sleep(1.0)
        procs["daemon"] = _cablectl("daemon", "--port", link, "--socket", socket)
        await _wait_ready(socket)
        async with await CablectlClient.connect(socket) as c:
            rt_pid = int((await c.get_status())["realtime"]["pid"])
        pids = {n: p.pid for n, p in procs.items()}
        pids["daemon_rt"] = rt_pid
        print(f"load average before: {os.getloadavg()[0]:.2f} (2-core VM shared with others)")
        alone = await _phase(socket, args.phase_s, pids, None)
        _print_phase("daemon alone", alone)

        rate = ("--telemetry-hz", f"{args.telemetry_hz:g}")
        bridge = ("foxglove", "--socket", socket, "--port", str(args.port), *rate)
        if args.combined:
            procs["bridge+rec"] = _cablectl(*bridge, "--record", out)
        else:
            procs["bridge"] = _cablectl(*bridge)
            procs["recorder"] = _cablectl("record", "--socket", socket, "--out", out, *rate)
        await _wait_port(args.port)
        await asyncio.sleep(1.0)  # the recorder connects too
        counts: dict[str, int] = {}
        pids = {n: p.pid for n, p in procs.items()}
        pids["daemon_rt"] = rt_pid
        attached = await _phase(socket, args.phase_s, pids, (args.port, counts))
        what = "bridge --record" if args.combined else "bridge + recorder"
        _print_phase(f"with {what} (1 Foxglove client)", attached)
        rates = {t: round(n / attached["wall_s"], 1) for t, n in sorted(counts.items())}
        print(f"   bridge → client messages/s: {rates}")
        writer = procs["bridge+rec" if args.combined else "recorder"]
        writer.send_signal(signal.SIGINT)
        writer.wait(10)
        size_mb = os.stat(out).st_size / 1e6
        print(f"   recording {size_mb:.2f} MB")
        if args.keep_recording:
            shutil.copyfile(out, args.keep_recording)
            print(f"   kept {args.keep_recording}")
        print(f"load average after: {os.getloadavg()[0]:.2f}")
    finally:
        for p in reversed(list(procs.values())):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(10)
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    asyncio.run(main())
