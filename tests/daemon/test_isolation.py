"""The real-time process against stalls, deaths and API abuse (issue: real-time isolation)."""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import socket
import sys
import tempfile

import pytest
from daemon_rig import Rig

from cablectl.client import CablectlClient
from cablectl.emulator import BoardParams, ClockMode, Emulator, EmulatorParams
from cablectl.errors import ApiError, LinkError
from cablectl.rpc import ErrorCode, Notification, RpcClient
from cablectl.rpc.client import NotificationCallback


@pytest.mark.slow
async def test_a_300_ms_host_stall_mid_move_gets_one_motor_and_the_move_completes(
    rig: Rig,
) -> None:
    status = await rig.client.get_status()
    rt_pid = status["realtime"]["pid"]
    assert rt_pid
    assert rt_pid != os.getpid()
    connects = status["link"]["connects"]
    reply = await rig.client.set_arcs([(2.0, 0.5), (0.0, 0.0)])
    assert reply["duration_s"] > 2.0
    await asyncio.sleep(1.0)
    board = rig.emulator.board
    motor_log = getattr(board.firmware, "motor_log", None)  # the model board logs MOTORs
    os.kill(rt_pid, signal.SIGSTOP)
    stopped_at_us = board.firmware.now_us if motor_log is not None else 0  # type: ignore[union-attr]
    try:
        await asyncio.sleep(0.3)
    finally:
        os.kill(rt_pid, signal.SIGCONT)
    await asyncio.sleep(0.3)
    if motor_log is not None:
        after = [t for t in motor_log if t > stopped_at_us + 150_000]
        assert after, "the daemon never commanded again after the stall"
        first = after[0]
        burst = [t for t in after if t < first + 20_000]
        # Before: one MOTOR per stale buffered sample (~60 within 20 ms). Now: one for the
        # backlog, then one per fresh sample (5 ms apart at 200 Hz), and the host's repeats of
        # its last command (every 7.5 ms of *host* time without a write). A board slower than
        # real time (simavr while the machine catches up after the stall: CI saw 7 frames
        # 0.8-4.7 ms apart) sees those repeats closer together on its own clock, so the bound
        # leaves room for them and still fails on one MOTOR per buffered sample.
        assert len(burst) <= 15, f"{len(burst)} MOTOR frames within 20 ms of the resume"
    done = await rig.client.wait_until_arrived(30)
    status = done["status"]
    timing = status["timing"]
    assert done["arrived"] is True, (status["errors"][-3:], timing)
    assert status["link"]["connects"] == connects  # no link drop
    assert timing["host_stalls"] >= 1, timing
    assert timing["host_stall_max_ms"] >= 250, timing
    # ~60 samples waited in the buffer; none of them but the newest was acted on
    assert timing["backlog_samples"] + timing["stale_samples"] >= 20, timing


async def test_subscribers_share_one_encoding_per_tick(fast_rig: Rig) -> None:
    rig = fast_rig
    got = [0] * 20

    def counter(i: int) -> NotificationCallback:
        def on(_note: Notification) -> None:
            got[i] += 1

        return on

    clients = [
        await RpcClient.connect_unix(rig.daemon.socket_path, on_notification=counter(i))
        for i in range(20)
    ]
    try:
        for c in clients:
            await c.call("subscribe", {"rate_hz": 50})
        subs = rig.daemon.subscriptions
        sent0, encoded0 = subs.sent, subs.encoded
        got0 = list(got)
        # 30 notifications each (0.6 s at 50 Hz on a quiet machine; a busy one slows the
        # emulated clock and thins the fan-out: wait for the count, not for a time)
        async with asyncio.timeout(30.0):
            while min(g - g0 for g, g0 in zip(got, got0, strict=True)) < 30:  # noqa: ASYNC110
                await asyncio.sleep(0.05)
        sent, encoded = subs.sent - sent0, subs.encoded - encoded0
        assert sent >= 20 * 30
        assert encoded <= sent / 10  # one encoding serves every subscriber due at a tick
    finally:
        for c in clients:
            await c.close()


async def test_params_are_strict_and_domain_errors_are_not_internal(fast_rig: Rig) -> None:
    client = fast_rig.client.rpc
    for bad in (["200"] * 6, [True] * 6):
        with pytest.raises(ApiError) as info:
            await client.call("set_cable_lengths", {"lengths_mm": bad})
        assert info.value.code == ErrorCode.INVALID_PARAMS
        assert "lengths_mm" in info.value.message
    with pytest.raises(ApiError) as info:
        await client.call("subscribe", {"rate_hz": "10"})
    assert info.value.code == ErrorCode.INVALID_PARAMS
    await fast_rig.emulator.inject_fault("sensor_open", channel=2)
    for _ in range(200):
        status = await fast_rig.client.get_status()
        if status["axes"][2]["fault"] == "sensor_rail":
            break
        await asyncio.sleep(0.01)
    # stop with a latched sensor fault: answered (nothing to hold), never an internal error
    result = await client.call("stop")
    assert result["stopping"] is False
    with pytest.raises(ApiError) as info:
        await fast_rig.client.set_arcs([(1.0, 0.0), (0.0, 0.0)])
    assert info.value.code == ErrorCode.REJECTED


async def test_death_of_the_realtime_process_stops_the_daemon_nonzero() -> None:
    workdir = tempfile.mkdtemp(prefix="cbl-iso-", dir="/tmp")
    link = os.path.join(workdir, "board")
    api = os.path.join(workdir, "api.sock")
    notify_path = os.path.join(workdir, "notify")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(notify_path)
    notify.setblocking(False)
    emulator = Emulator.pty(
        EmulatorParams(seed=3, board=BoardParams(boot_delay_s=0.3)),
        link=link,
        clock=ClockMode.REALTIME,
    )
    await emulator.start()
    env = dict(os.environ, NOTIFY_SOCKET=notify_path, WATCHDOG_USEC="1000000")
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        *("-m", "cablectl", "daemon", "--port", link, "--socket", api),
        env=env,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.PIPE,
    )
    loop = asyncio.get_running_loop()
    try:
        # The socket's file appears at bind(), a moment before listen(): a busy machine can
        # deschedule the daemon in between, so connect until it answers, not until it exists.
        deadline = loop.time() + 15.0
        while True:
            try:
                client = await CablectlClient.connect(api)
                break
            except LinkError:
                if loop.time() > deadline:
                    raise
                await asyncio.sleep(0.05)
        for _ in range(100):
            status = await client.get_status()
            if status["link"]["state"] == "ready" and status["board"]:
                break
            await asyncio.sleep(0.1)
        await client.set_arcs([(3.0, 0.5), (0.0, 0.0)])
        await asyncio.sleep(0.5)
        assert any(emulator.stats()["applied_duty"])
        os.kill(status["realtime"]["pid"], signal.SIGKILL)
        code = await asyncio.wait_for(proc.wait(), 10)
        await client.close()
        assert code != 0  # so that systemd restarts the service
        assert b"realtime_process_died" in await proc.stderr.read()  # type: ignore[union-attr]
        await asyncio.sleep(0.3)  # the board's watchdog (100 ms) stopped the motors
        assert not any(emulator.stats()["applied_duty"])
        # No watchdog ping after the death: drain what came, none may follow.
        while True:
            try:
                notify.recv(4096)
            except BlockingIOError:
                break
        await asyncio.sleep(1.5)
        with pytest.raises(BlockingIOError):
            notify.recv(4096)
        del loop
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        notify.close()
        await emulator.stop()
        shutil.rmtree(workdir, ignore_errors=True)
