"""sd_notify against a real AF_UNIX datagram socket, as systemd would listen."""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from cablectl.errors import UsageError
from cablectl.service.sdnotify import (
    Notifier,
    format_message,
    notify,
    watchdog_interval,
    watchdog_ping_interval,
)


class FakeManager:
    """The receiving end of $NOTIFY_SOCKET."""

    def __init__(self, address: str | bytes) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(2.0)

    def receive(self) -> dict[str, str]:
        data = self.sock.recv(4096)
        assert data.endswith(b"\n")
        return dict(line.split("=", 1) for line in data.decode().splitlines())

    def pending(self) -> int:
        self.sock.setblocking(False)
        count = 0
        try:
            while True:
                self.sock.recv(4096)
                count += 1
        except BlockingIOError:
            return count
        finally:
            self.sock.settimeout(2.0)


@pytest.fixture
def manager(monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeManager]:
    directory = Path(tempfile.mkdtemp(prefix="sdn", dir="/tmp"))
    path = str(directory / "notify")
    fake = FakeManager(path)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    try:
        yield fake
    finally:
        fake.sock.close()
        shutil.rmtree(directory, ignore_errors=True)


def test_ready_status_watchdog_stopping(manager: FakeManager) -> None:
    n = Notifier()
    assert n.enabled
    assert n.ready("serving on /run/cablectl/cablectl.sock")
    assert manager.receive() == {
        "READY": "1",
        "MAINPID": str(os.getpid()),
        "STATUS": "serving on /run/cablectl/cablectl.sock",
    }
    assert n.status("link down\nretrying")
    assert manager.receive() == {"STATUS": "link down retrying"}
    assert n.watchdog()
    assert manager.receive() == {"WATCHDOG": "1"}
    assert n.extend_timeout(2.5)
    assert manager.receive() == {"EXTEND_TIMEOUT_USEC": "2500000"}
    assert n.stopping("stopping motors")
    assert manager.receive() == {"STOPPING": "1", "STATUS": "stopping motors"}
    n.close()


def test_module_level_notify(manager: FakeManager) -> None:
    assert notify(READY=True, STATUS="up")
    assert manager.receive() == {"READY": "1", "STATUS": "up"}


def test_abstract_namespace_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    name = f"cablectl-test-{uuid.uuid4().hex}"
    fake = FakeManager(b"\0" + name.encode())
    try:
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        assert notify(WATCHDOG=1)
        assert fake.receive() == {"WATCHDOG": "1"}
    finally:
        fake.sock.close()


def test_noop_without_notify_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled
    assert n.ready() is False
    assert notify(READY=1) is False


def test_missing_socket_is_reported_not_raised(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", "/tmp/cablectl-no-such-dir/notify")
    assert Notifier().ready() is False


def test_format_message() -> None:
    assert format_message({"READY": 1, "STATUS": "a=b"}) == b"READY=1\nSTATUS=a=b\n"
    assert format_message({"X": False}) == b"X=0\n"
    with pytest.raises(UsageError):
        format_message({"A=B": 1})


@pytest.mark.parametrize(
    ("env", "timeout_s"),
    [
        ({}, None),
        ({"WATCHDOG_USEC": "5000000"}, 5.0),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "self"}, 5.0),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"}, None),  # for another process
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "-3"}, None),
        ({"WATCHDOG_USEC": "five"}, None),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "x"}, None),
    ],
)
def test_watchdog_interval(env: dict[str, str], timeout_s: float | None) -> None:
    env = {k: (str(os.getpid()) if v == "self" else v) for k, v in env.items()}
    assert watchdog_interval(env) == timeout_s
    expected_ping = None if timeout_s is None else timeout_s / 2
    assert watchdog_ping_interval(env) == expected_ping


async def test_run_watchdog_pings_while_healthy(
    manager: FakeManager, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "40000")  # 40 ms timeout -> 20 ms pings
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    n = Notifier()
    healthy = True
    task = asyncio.create_task(n.run_watchdog(lambda: healthy))
    await asyncio.sleep(0.15)
    healthy = False
    await asyncio.sleep(0.03)
    pings = manager.pending()
    assert pings >= 2
    await asyncio.sleep(0.1)
    assert manager.pending() == 0  # unhealthy: no more pings, systemd will restart us
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    n.close()


async def test_run_watchdog_returns_without_watchdog(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    monkeypatch.setenv("NOTIFY_SOCKET", "/tmp/cablectl-unused")
    await asyncio.wait_for(Notifier().run_watchdog(), 1.0)
