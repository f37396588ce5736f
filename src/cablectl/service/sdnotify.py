"""The systemd notify protocol (``sd_notify(3)``) and watchdog, with the stdlib only.

A message is newline-separated ``KEY=VALUE`` pairs in one datagram sent to the AF_UNIX socket
named by ``$NOTIFY_SOCKET`` (a leading ``@`` names an abstract-namespace socket). Everything
here is a no-op when ``$NOTIFY_SOCKET`` is unset (not started by systemd), and a failure to
send is logged and reported as ``False``, never raised: notification is best-effort and must
not take the daemon down.
"""

from __future__ import annotations

import asyncio
import os
import socket
from collections.abc import Callable, Mapping
from typing import Final

import structlog

from cablectl.errors import UsageError

log = structlog.get_logger(__name__)

NOTIFY_SOCKET_ENV: Final = "NOTIFY_SOCKET"


def _address(path: str) -> str | bytes:
    if path.startswith("@"):
        return b"\0" + path[1:].encode()
    return path


def format_message(fields: Mapping[str, object]) -> bytes:
    """Encode ``{"READY": 1, "STATUS": "ok"}`` as ``b"READY=1\\nSTATUS=ok\\n"``.

    ``True``/``False`` become ``1``/``0``; newlines inside values become spaces.
    """
    lines = []
    for key, value in fields.items():
        if not key or "=" in key or "\n" in key:
            raise UsageError(f"invalid sd_notify key {key!r}")
        text = str(int(value)) if isinstance(value, bool) else str(value).replace("\n", " ")
        lines.append(f"{key}={text}\n")
    return "".join(lines).encode("utf-8")


class Notifier:
    """Sends notifications to the service manager; disabled when there is no socket."""

    def __init__(self, socket_path: str | None = None) -> None:
        path = socket_path if socket_path is not None else os.environ.get(NOTIFY_SOCKET_ENV)
        self.socket_path = path or None
        self._sock: socket.socket | None = None

    @property
    def enabled(self) -> bool:
        """Whether a notify socket is configured."""
        return self.socket_path is not None

    def send(self, **fields: object) -> bool:
        """Send one message (e.g. ``send(READY=1, STATUS="serving")``); True if delivered."""
        if self.socket_path is None or not fields:
            return False
        message = format_message(fields)
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)  # never stall the event loop
            self._sock.sendto(message, _address(self.socket_path))
        except OSError as exc:
            log.warning("sd_notify failed", socket=self.socket_path, error=str(exc))
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """Tell systemd start-up is complete (``READY=1``), optionally with a status line."""
        if status is None:
            return self.send(READY=1, MAINPID=os.getpid())
        return self.send(READY=1, MAINPID=os.getpid(), STATUS=status)

    def status(self, text: str) -> bool:
        """Set the free-form status shown by ``systemctl status``."""
        return self.send(STATUS=text)

    def watchdog(self) -> bool:
        """Ping the watchdog (``WATCHDOG=1``)."""
        return self.send(WATCHDOG=1)

    def stopping(self, status: str | None = None) -> bool:
        """Tell systemd the service is shutting down (``STOPPING=1``)."""
        if status is None:
            return self.send(STOPPING=1)
        return self.send(STOPPING=1, STATUS=status)

    def extend_timeout(self, seconds: float) -> bool:
        """Ask for more time for the current start-up/shutdown step (``EXTEND_TIMEOUT_USEC``)."""
        return self.send(EXTEND_TIMEOUT_USEC=int(seconds * 1_000_000))

    async def run_watchdog(
        self,
        healthy: Callable[[], bool] | None = None,
        *,
        interval_s: float | None = None,
    ) -> None:
        """Ping the watchdog forever at half its timeout while ``healthy()`` holds.

        Run it as a task on the daemon's event loop: pings then prove the loop is alive. When
        ``healthy()`` returns False the pings stop, so systemd restarts the service after the
        watchdog timeout. Returns at once if no watchdog is configured.
        """
        period = interval_s if interval_s is not None else watchdog_ping_interval()
        if period is None or not self.enabled:
            return
        while True:
            if healthy is None or healthy():
                self.watchdog()
            await asyncio.sleep(period)

    def close(self) -> None:
        """Close the datagram socket (a later send reopens it)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def notify(**fields: object) -> bool:
    """Send one message to ``$NOTIFY_SOCKET`` (``notify(READY=1, STATUS="up")``); no-op if unset."""
    notifier = Notifier()
    try:
        return notifier.send(**fields)
    finally:
        notifier.close()


def watchdog_interval(env: Mapping[str, str] | None = None) -> float | None:
    """The watchdog timeout in seconds from ``$WATCHDOG_USEC``, or None if not for this process.

    Like ``sd_watchdog_enabled(3)``: None when unset, invalid, zero, or when ``$WATCHDOG_PID``
    names another process.
    """
    environ = os.environ if env is None else env
    usec_text = environ.get("WATCHDOG_USEC")
    if not usec_text:
        return None
    try:
        usec = int(usec_text)
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid_text = environ.get("WATCHDOG_PID")
    if pid_text:
        try:
            if int(pid_text) != os.getpid():
                return None
        except ValueError:
            return None
    return usec / 1_000_000


def watchdog_ping_interval(env: Mapping[str, str] | None = None) -> float | None:
    """Half the watchdog timeout: the usual period between ``WATCHDOG=1`` pings."""
    timeout = watchdog_interval(env)
    return None if timeout is None else timeout / 2
