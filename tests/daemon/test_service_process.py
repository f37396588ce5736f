"""``cablectl daemon`` as systemd runs it: a process, READY/WATCHDOG on $NOTIFY_SOCKET, SIGTERM."""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import socket
import sys
import tempfile

import pytest

from cablectl.client import CablectlClient
from cablectl.daemon.config import DaemonConfig
from cablectl.emulator import BoardParams, ClockMode, Emulator, EmulatorParams


def _exists(path: str) -> bool:
    return os.path.exists(path)


def test_print_config_round_trips() -> None:
    import subprocess

    out = subprocess.run(
        [sys.executable, "-m", "cablectl", "daemon", "--print-config", "--socket", "/tmp/x.sock"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    config = DaemonConfig.from_toml(out)
    assert config.api.socket == "/tmp/x.sock"
    assert config.board.watchdog_ms == 100


def test_bad_config_is_a_clear_error(tmp_path: object) -> None:
    import subprocess

    path = os.path.join(str(tmp_path), "bad.toml")
    with open(path, "w") as f:
        f.write("[board]\nsample_rate_hz = 5000\n")
    proc = subprocess.run(
        [sys.executable, "-m", "cablectl", "daemon", "--config", path],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 1
    assert "board.sample_rate_hz" in proc.stderr


async def test_sigterm_stops_the_motors_first_and_notifies_systemd() -> None:
    workdir = tempfile.mkdtemp(prefix="cbl-svc-", dir="/tmp")
    link = os.path.join(workdir, "board")
    api = os.path.join(workdir, "api.sock")
    notify_path = os.path.join(workdir, "notify")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(notify_path)
    notify.setblocking(False)
    params = EmulatorParams(seed=5, board=BoardParams(boot_delay_s=0.3))
    emulator = Emulator.pty(params, link=link, clock=ClockMode.REALTIME)
    await emulator.start()
    env = dict(os.environ, NOTIFY_SOCKET=notify_path, WATCHDOG_USEC="2000000")
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        *("-m", "cablectl", "daemon", "--port", link, "--socket", api),
        env=env,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.PIPE,
    )
    messages: list[str] = []
    loop = asyncio.get_running_loop()
    try:

        async def wait_for_message(prefix: str, timeout: float) -> None:
            async with asyncio.timeout(timeout):
                while not any(m.startswith(prefix) for m in messages):
                    data = await loop.sock_recv(notify, 4096)
                    messages.extend(data.decode().splitlines())

        await wait_for_message(
            "READY=1", 60
        )  # start-up: imports, the real-time process, the handshake
        await wait_for_message("WATCHDOG=1", 5)
        # READY means the socket listens; the board link follows.
        client = await CablectlClient.connect(api)
        async with asyncio.timeout(30.0):  # a deadline, not a count of polls: load slows it
            while True:
                status = await client.get_status()
                link_ready = status["link"]["state"] == "ready"
                if link_ready and (status["board"] or {}).get("board_time_us"):
                    break
                await asyncio.sleep(0.1)
        assert status["link"]["state"] == "ready"
        await client.set_arcs([(3.0, 0.5), (0.0, 0.0)])
        await asyncio.sleep(1.0)
        assert any(emulator.stats()["applied_duty"])  # moving
        proc.send_signal(signal.SIGTERM)
        code = await asyncio.wait_for(proc.wait(), 10)
        await client.close()
        assert code == 0
        # The daemon zeroed the duties before it let go (the board's watchdog alone would take
        # 100 ms, and the board would show WATCHDOG): the last command the board got was zero.
        stats = emulator.stats()
        assert stats["applied_duty"] == [0] * 6
        await wait_for_message("STOPPING=1", 2)
        assert not _exists(api)  # the socket file is removed
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        notify.close()
        await emulator.stop()
        shutil.rmtree(workdir, ignore_errors=True)


@pytest.mark.parametrize("sig", [signal.SIGINT])
async def test_sigint_also_exits_cleanly(sig: signal.Signals) -> None:
    workdir = tempfile.mkdtemp(prefix="cbl-svc-", dir="/tmp")
    api = os.path.join(workdir, "api.sock")
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        *("-m", "cablectl", "daemon", "--port", os.path.join(workdir, "none"), "--socket", api),
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )
    try:
        async with asyncio.timeout(30.0):  # start-up is slower on a busy machine
            while not _exists(api):  # noqa: ASYNC110
                await asyncio.sleep(0.05)
        client = await CablectlClient.connect(api)
        async with asyncio.timeout(30.0):  # the link's counters come a few times a second
            while True:
                status = await client.get_status()
                if status["link"]["last_error"]:
                    break
                await asyncio.sleep(0.05)
        await client.close()
        assert status["link"]["state"] != "ready"  # no board: the daemon serves anyway
        assert "cannot open" in (status["link"]["last_error"] or "")
        proc.send_signal(sig)
        assert await asyncio.wait_for(proc.wait(), 10) == 0
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        shutil.rmtree(workdir, ignore_errors=True)


def test_print_config_names_the_unset_settings_in_their_tables() -> None:
    """link.port, link.max_sample_age_ms, axes.calibration_file, model_file: the README says
    set them."""
    import subprocess

    out = subprocess.run(
        [sys.executable, "-m", "cablectl", "daemon", "--print-config"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    tables: dict[str, list[str]] = {}
    table = ""
    for line in out.splitlines():
        if line.startswith("[") and not line.startswith("[["):
            table = line.strip("[]")
        tables.setdefault(table, []).append(line)
    for table, name in (
        ("link", "port"),
        ("link", "max_sample_age_ms"),
        ("axes", "calibration_file"),
        ("", "model_file"),
    ):
        assert any(line.startswith(f"# {name} = ") for line in tables[table]), (table, name)
    assert DaemonConfig.from_toml(out) == DaemonConfig().synced()  # comments change nothing
