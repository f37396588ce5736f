"""Real-time isolation: the same move quiet and under a local flood, timed on the board clock.

The daemon runs as systemd runs it (its own process, at nice -10 when permitted), against the
emulator (a separate process, real-time clock, on a pty). The same move is run twice: quiet,
then while two client processes connect/get_status/close in a loop, 40 subscribers take
telemetry at 100 Hz and one subscriber never reads its socket. Printed, per phase: the
move's duration on the board clock, the board's command-watchdog trips, late cycles and the
sample-to-command age (p99/max) from the daemon, ``ping`` round trips on an open connection
(p50/p99/max), and the CPU of each process. Then, quiet and under the same storm, the
emergency stop's latency: from the request (``urgent_call``, as ``cablectl estop`` sends it:
the real-time process's stop socket first), on a stop-socket connection held open, and from
``estop`` on an open API connection, to
the ESTOP frame's arrival at the board, taken from the emulator's own record of the frames it
receives (this script runs the emulator, with that record, as a process of its own; both
sides read CLOCK_MONOTONIC).

    .venv/bin/python benchmarks/bench_isolation.py [--flooders 2] [--subscribers 40] [--tries 60]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from cablectl.client import CablectlClient
from cablectl.daemon.stopsocket import stop_socket_path, urgent_call
from cablectl.emulator import BoardModel, BoardParams, Emulator, EmulatorParams
from cablectl.emulator.control import serve_control
from cablectl.protocol import Direction, EStop, FrameDecoder
from cablectl.rpc import RpcClient

CLK_TCK = os.sysconf("SC_CLK_TCK")
HERE = os.path.abspath(__file__)
BEND = [(1.6, 0.4), (0.0, 0.0)]
STRAIGHT = [(0.0, 0.0), (0.0, 0.0)]


def _cpu_s(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


# -- load roles (run as separate processes) -----------------------------------------------------


async def _flood(sock: str, seconds: float) -> None:
    end = time.monotonic() + seconds
    n = 0
    t0 = time.monotonic()
    try:
        while time.monotonic() < end:
            try:
                client = await RpcClient.connect_unix(sock, timeout=5.0)
                await client.call("get_status", timeout=10.0)
                await client.close()
                n += 1
            except Exception:
                await asyncio.sleep(0.01)
    finally:
        rate = n / (time.monotonic() - t0)
        print(json.dumps({"role": "flood", "connections_per_s": round(rate, 1)}), flush=True)


async def _subscribers(sock: str, count: int, rate_hz: float, seconds: float) -> None:
    got = [0]

    def on(_note: object) -> None:
        got[0] += 1

    clients = [await RpcClient.connect_unix(sock, on_notification=on) for _ in range(count)]
    for c in clients:
        await c.call("subscribe", {"rate_hz": rate_hz})
    t0 = time.monotonic()
    try:
        await asyncio.sleep(seconds)
    finally:
        rate = got[0] / (time.monotonic() - t0) / count
        print(json.dumps({"role": "subscribers", "per_subscriber_hz": round(rate, 1)}), flush=True)


#: A line of the board role's output: an ESTOP frame arrived, at this CLOCK_MONOTONIC time.
_ESTOP_RECORD = b"ESTOP-AT-BOARD "


class _RecordingBoard(BoardModel):
    """The model board, printing the host clock of every ESTOP frame it receives."""

    def __init__(self, params: EmulatorParams) -> None:
        super().__init__(params, 0.0, powered=False)
        self._decoder = FrameDecoder(Direction.HOST_TO_BOARD)

    def receive(self, data: bytes, now: float) -> bytes:
        """Record ESTOP frames (arrival on CLOCK_MONOTONIC), then hand the bytes on."""
        arrived = time.monotonic()
        for frame in self._decoder.feed(data):
            if isinstance(frame.message, EStop):
                sys.stdout.buffer.write(_ESTOP_RECORD + repr(arrived).encode() + b"\n")
                sys.stdout.flush()
        return super().receive(data, now)


async def _board(link: str, control: str) -> None:
    params = EmulatorParams(seed=7, board=BoardParams(boot_delay_s=0.3))
    emu = Emulator.pty(params, link=link, board=_RecordingBoard(params))
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await emu.start()
    server = await serve_control(control, emu)
    print(json.dumps({"link": link}), flush=True)
    try:
        await stop.wait()
    finally:
        await server.aclose()
        await emu.stop()


# -- the measurement ---------------------------------------------------------------------------


async def _board_record(stdout: asyncio.StreamReader, out: asyncio.Queue[float]) -> None:
    while line := await stdout.readline():
        if line.startswith(_ESTOP_RECORD):  # (the emulator's log lines go there too)
            out.put_nowait(float(line[len(_ESTOP_RECORD) :]))


def _percentiles_ms(samples_s: list[float]) -> dict[str, Any]:
    p = np.asarray(samples_s) * 1e3
    if not p.size:
        return {"count": 0}
    return {
        "count": int(p.size),
        "p50_ms": round(float(np.percentile(p, 50)), 2),
        "p99_ms": round(float(np.percentile(p, 99)), 2),
        "max_ms": round(float(p.max()), 2),
    }


async def _estop_latency(
    name: str, api: str, probe: RpcClient, frames: asyncio.Queue[float], tries: int
) -> dict[str, Any]:
    """ESTOP at the board after the request, each way, ``tries`` times (a third via the API)."""
    out: dict[str, Any] = {"phase": name}
    stalls0 = (await probe.call("get_status", timeout=30.0))["timing"]["host_stalls"]
    held = await RpcClient.connect_unix(stop_socket_path(api))
    for way in ("stop_socket", "stop_socket_open", "api"):
        latencies: list[float] = []
        to_write: list[float] = []
        vias: set[str] = set()
        for _ in range(tries if way != "api" else max(tries // 3, 5)):
            await asyncio.sleep(0.15)  # the previous ESTOP's re-sends are over (acked)
            while not frames.empty():
                frames.get_nowait()
            t0 = time.monotonic()
            if way == "stop_socket":  # as `cablectl estop`: connect, ask, close
                answer = await urgent_call(api, "estop")
            elif way == "stop_socket_open":  # on a connection held open
                answer = await held.call("estop", timeout=30.0)
                answer["via"] = "stop_socket"
            else:
                answer = await probe.call("estop", timeout=30.0)
                answer["via"] = "api"
            vias.add(str(answer.get("via")))
            try:
                at_board = await asyncio.wait_for(frames.get(), 30.0)
            except TimeoutError:
                continue
            latencies.append(at_board - t0)
            if "written_monotonic_s" in answer:
                to_write.append(float(answer["written_monotonic_s"]) - t0)
        out[f"estop_{way}"] = _percentiles_ms(latencies) | {"via": sorted(vias)}
        if to_write:  # the request to the frame written, in the real-time process
            out[f"estop_{way}_written"] = _percentiles_ms(to_write)
    await held.close()
    timing = (await probe.call("get_status", timeout=30.0))["timing"]
    # The real-time process not scheduled for > 50 ms meanwhile (the machine, not the daemon).
    out["realtime_host_stalls"] = timing["host_stalls"] - stalls0
    out["realtime_host_stall_max_ms"] = timing["host_stall_max_ms"]
    return out


async def _ping_probe(client: RpcClient, out: list[float], period_s: float = 0.02) -> None:
    while True:
        t0 = time.perf_counter()
        await client.call("ping", timeout=10.0)
        out.append(time.perf_counter() - t0)
        await asyncio.sleep(period_s)


async def _emulator_stats(control: str) -> dict[str, Any]:
    client = await RpcClient.connect_unix(control)
    try:
        result: dict[str, Any] = await client.call("get_stats")
        return result
    finally:
        await client.close()


async def _phase(
    name: str, robot: CablectlClient, probe: RpcClient, control: str, pids: dict[str, int]
) -> dict[str, Any]:
    await robot.set_arcs(STRAIGHT)
    await robot.wait_until_arrived(60)
    await asyncio.sleep(0.5)
    before = await robot.get_status()
    emu0 = await _emulator_stats(control)
    cpu0 = {k: _cpu_s(p) for k, p in pids.items()}
    pings: list[float] = []
    prober = asyncio.create_task(_ping_probe(probe, pings))
    wall0 = time.monotonic()
    await robot.set_arcs(BEND)
    done = await robot.wait_until_arrived(60)
    wall = time.monotonic() - wall0
    prober.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await prober
    cpu = {k: (_cpu_s(p) - cpu0[k]) / wall * 100 for k, p in pids.items()}
    emu1 = await _emulator_stats(control)
    after = done["status"]
    travel = max(
        abs(a["measured_mm"] - b["measured_mm"])
        for a, b in zip(after["axes"], before["axes"], strict=True)
    )
    t0, t1 = before["timing"], after["timing"]
    p = np.asarray(pings) * 1e3
    return {
        "load_average_1min": round(os.getloadavg()[0], 2),
        "phase": name,
        "arrived": done["arrived"],
        "largest_travel_mm": round(travel, 2),
        "move_duration_s": after["last_move"]["duration_s"],
        "watchdog_trips": emu1["sent"]["watchdog_trips"] - emu0["sent"]["watchdog_trips"],
        "late_cycles": t1["late_cycles"] - t0["late_cycles"],
        "cycles": t1["cycles"] - t0["cycles"],
        "stale_samples": t1["stale_samples"] - t0["stale_samples"],
        "command_age_p99_ms": round(t1["command_age"]["p99_us"] / 1e3, 3),
        "command_age_max_ms": round(t1["command_age"]["max_us"] / 1e3, 3),
        "ping_p50_ms": round(float(np.percentile(p, 50)), 2) if p.size else None,
        "ping_p99_ms": round(float(np.percentile(p, 99)), 2) if p.size else None,
        "ping_max_ms": round(float(p.max()), 2) if p.size else None,
        "pings": int(p.size),
        "cpu_percent": {k: round(v, 1) for k, v in cpu.items()},
    }


def _measuring_priority(args: argparse.Namespace, *, on: bool) -> None:
    """With ``--measure-nice``, the measuring clients (ping probe, estop requester) at it."""
    if args.measure_nice is None or os.geteuid() != 0:
        return
    os.setpriority(os.PRIO_PROCESS, 0, args.measure_nice if on else 0)


async def _wait_path(path: str, timeout: float) -> None:
    end = time.monotonic() + timeout
    while not await asyncio.to_thread(os.path.exists, path):
        if time.monotonic() > end:
            raise TimeoutError(f"{path} did not appear in {timeout} s")
        await asyncio.sleep(0.05)


async def _measure(args: argparse.Namespace) -> None:
    workdir = tempfile.mkdtemp(prefix="cbl-iso-", dir="/tmp")
    link = os.path.join(workdir, "board")
    control = os.path.join(workdir, "emu.sock")
    api = os.path.join(workdir, "api.sock")
    procs: list[asyncio.subprocess.Process] = []
    py = sys.executable
    try:
        # The emulator stands for the board, a processor of its own: as root it runs at the
        # daemon's priority, so that what is timed is the daemon, not the emulator's wait.
        nice = ["nice", "-n", str(args.nice)] if os.geteuid() == 0 else []
        emulator = await asyncio.create_subprocess_exec(
            *nice, py, HERE, "--role", "board", "--link", link, "--control", control,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL,
        )  # fmt: skip
        procs.append(emulator)
        assert emulator.stdout is not None
        await emulator.stdout.readline()
        frames: asyncio.Queue[float] = asyncio.Queue()
        recorder = asyncio.create_task(_board_record(emulator.stdout, frames))
        extra: list[str] = []
        if args.fifo is not None:  # realtime.sched_fifo_priority
            config = os.path.join(workdir, "daemon.toml")
            text = f"[realtime]\nsched_fifo_priority = {args.fifo}\n"
            await asyncio.to_thread(Path(config).write_text, text, encoding="utf-8")
            extra = ["--config", config]
        daemon = await asyncio.create_subprocess_exec(
            *nice, py, "-m", "cablectl", "daemon", "--port", link, "--socket", api, *extra,
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
        )  # fmt: skip
        procs.append(daemon)
        await _wait_path(api, 30)
        robot = await CablectlClient.connect(api)
        probe = await RpcClient.connect_unix(api)
        for _ in range(200):
            status = await robot.get_status()
            if status["link"]["state"] == "ready" and status["board"]:
                break
            await asyncio.sleep(0.1)
        pids = {
            "daemon_api": daemon.pid,
            "daemon_realtime": int(status["realtime"]["pid"]),
            "emulator": emulator.pid,
        }
        print(
            f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; "
            f"daemon nice {args.nice if nice else 0}; real-time process "
            f"nice {status['realtime']['nice']}, {status['realtime']['sched_policy']}",
            flush=True,
        )
        if args.viewers:
            # The Foxglove bridge and a recorder, attached for both phases (issue: seeing the
            # robot): the figures must not change with them.
            mcap = os.path.join(workdir, "bench.mcap")
            viewers = [
                await asyncio.create_subprocess_exec(
                    py,
                    "-m",
                    "cablectl",
                    *cmd,
                    stdout=asyncio.subprocess.DEVNULL,
                    stderr=asyncio.subprocess.DEVNULL,
                )
                for cmd in (
                    ("foxglove", "--socket", api, "--port", "18777"),
                    ("record", "--socket", api, "--out", mcap),
                )
            ]
            procs.extend(viewers)
            await asyncio.sleep(3.0)
            pids["bridge"], pids["recorder"] = viewers[0].pid, viewers[1].pid
        _measuring_priority(args, on=True)
        quiet = await _phase("quiet", robot, probe, control, pids)
        print(json.dumps(quiet), flush=True)
        quiet_estop = await _estop_latency("quiet", api, probe, frames, args.tries)
        print(json.dumps(quiet_estop), flush=True)
        await robot.reset()
        _measuring_priority(args, on=False)  # the storm's processes start at nice 0

        load_s = 60.0 + 0.6 * args.tries
        here = HERE
        loaders = [
            await asyncio.create_subprocess_exec(
                py,
                here,
                "--role",
                "flood",
                "--socket",
                api,
                "--seconds",
                str(load_s),
                stdout=asyncio.subprocess.PIPE,
            )
            for _ in range(args.flooders)
        ]
        loaders.append(
            await asyncio.create_subprocess_exec(
                py,
                here,
                "--role",
                "subscribers",
                "--socket",
                api,
                "--seconds",
                str(load_s),
                "--subscribers",
                str(args.subscribers),
                stdout=asyncio.subprocess.PIPE,
            )
        )
        procs.extend(loaders)
        # One subscriber that never reads: the server must not let it cost anyone anything.
        deaf = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        deaf.connect(api)
        deaf.sendall(b'{"jsonrpc":"2.0","method":"subscribe","params":{"rate_hz":100},"id":1}\n')
        await asyncio.sleep(3.0)
        for i, proc in enumerate(loaders[: args.flooders]):
            pids[f"flood_{i}"] = proc.pid
        pids["subscribers"] = loaders[-1].pid
        _measuring_priority(args, on=True)
        loaded = await _phase("flood", robot, probe, control, pids)
        print(json.dumps(loaded), flush=True)
        flood_estop = await _estop_latency("flood", api, probe, frames, args.tries)
        flood_estop["load_average_1min"] = round(os.getloadavg()[0], 2)
        print(json.dumps(flood_estop), flush=True)
        for proc in loaders:
            proc.send_signal(signal.SIGINT)
        for proc in loaders:
            assert proc.stdout is not None
            try:
                line = await asyncio.wait_for(proc.stdout.readline(), 30)
            except TimeoutError:
                line = b'{"role": "?", "note": "no summary within 30 s (machine loaded)"}'
            print(line.decode().strip(), flush=True)
        deaf.close()
        ratio = loaded["move_duration_s"] / quiet["move_duration_s"]
        print(
            json.dumps(
                {
                    "duration_ratio_flood_over_quiet": round(ratio, 4),
                    "watchdog_trips_under_flood": loaded["watchdog_trips"],
                    "ping_p99_ms_under_flood": loaded["ping_p99_ms"],
                    "ping_max_ms_under_flood": loaded["ping_max_ms"],
                    "estop_stop_socket_p99_ms_under_flood": flood_estop["estop_stop_socket"].get(
                        "p99_ms"
                    ),
                    "estop_api_p99_ms_under_flood": flood_estop["estop_api"].get("p99_ms"),
                    "late_cycles_under_flood": loaded["late_cycles"],
                }
            ),
            flush=True,
        )
        await robot.reset()
        await robot.close()
        await probe.close()
        recorder.cancel()
    finally:
        for proc in reversed(procs):
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
                try:
                    await asyncio.wait_for(proc.wait(), 10)
                except TimeoutError:
                    proc.kill()
        shutil.rmtree(workdir, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--role", choices=["measure", "flood", "subscribers", "board"], default="measure"
    )
    parser.add_argument("--link")
    parser.add_argument("--control")
    parser.add_argument("--tries", type=int, default=60, help="emergency stops timed per way")
    parser.add_argument("--socket")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--flooders", type=int, default=2)
    parser.add_argument("--subscribers", type=int, default=40)
    parser.add_argument("--nice", type=int, default=-10)
    parser.add_argument(
        "--fifo",
        type=int,
        default=None,
        metavar="PRIORITY",
        help="run the daemon's real-time process SCHED_FIFO at PRIORITY (needs root)",
    )
    parser.add_argument(
        "--measure-nice",
        type=int,
        default=None,
        help="as root: run the measuring clients at this niceness (e.g. -10), so that on a "
        "machine loaded by others the figures are the daemon's, not the measuring process's "
        "waits for a CPU (default: nice 0, as a person's `cablectl estop`)",
    )
    parser.add_argument(
        "--viewers", action="store_true", help="attach the Foxglove bridge and a recorder"
    )
    args = parser.parse_args()
    if args.role == "flood":
        with contextlib.suppress(KeyboardInterrupt):
            asyncio.run(_flood(args.socket, args.seconds))
    elif args.role == "board":
        asyncio.run(_board(args.link, args.control))
    elif args.role == "subscribers":
        with contextlib.suppress(KeyboardInterrupt):
            asyncio.run(_subscribers(args.socket, args.subscribers, 100.0, args.seconds))
    else:
        asyncio.run(_measure(args))


if __name__ == "__main__":
    main()
