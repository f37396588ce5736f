"""The daemon: API process in front, real-time process behind, systemd glue, shutdown.

:class:`Daemon` is the API process: the JSON-RPC server, the target checks and the IK
(:class:`~cablectl.daemon.controller.Controller`), the subscriptions, and the supervision of
the real-time process (:mod:`cablectl.daemon.rtproc`) that owns the board link and runs the
six loops. Its long-lived tasks run in one :class:`asyncio.TaskGroup`: if the real-time
process dies unexpectedly or a task fails, the group ends, the watchdog pings stop, the
motors are stopped (the real-time process zeroes them on its way out; the board's own
watchdog covers a crash) and :func:`run_daemon` raises, so the process exits non-zero and
systemd restarts it. SIGTERM/SIGINT stop it gracefully.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import os
import signal
import sys
import time
from typing import Any

import structlog

from cablectl.daemon.api import build_dispatcher
from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.controller import Controller
from cablectl.errors import CablectlError, LinkTimeoutError
from cablectl.rpc import RpcServer, serve_unix
from cablectl.service import Notifier, watchdog_ping_interval

_log = structlog.get_logger("cablectl.daemon")

#: GIL switch interval of the API process: the IK worker thread holds the GIL for at most
#: this long before the event loop gets it back (CPython's default is 5 ms).
GIL_SWITCH_INTERVAL_S = 0.0005
#: Without a report from the real-time process for this long, it is hung: stop pinging the
#: systemd watchdog (so systemd restarts the service), s.
REALTIME_SILENCE_S = 2.0


class RealtimeProcessDiedError(CablectlError):
    """The real-time process exited while it was supposed to run."""


class Daemon:
    """One running daemon (also usable in-process, e.g. by tests and the demo)."""

    def __init__(self, config: DaemonConfig, *, lower_own_priority: bool = False) -> None:
        self.config = config.synced().require_ports()
        self.controller = Controller(self.config)
        self.dispatcher, self.subscriptions = build_dispatcher(
            self.controller, max_subscribe_hz=self.config.api.max_subscribe_hz
        )
        self.notifier = Notifier()
        self.server: RpcServer | None = None
        self._lower_own_priority = lower_own_priority
        self._stop = asyncio.Event()
        self._started = asyncio.Event()

    @property
    def socket_path(self) -> str:
        """Where the API listens."""
        return self.config.api.socket

    def request_stop(self) -> None:
        """Ask :meth:`run` to shut down gracefully."""
        self._stop.set()

    async def wait_started(self, timeout: float = 30.0) -> None:
        """Wait until the API socket is listening and the real-time process runs."""
        await asyncio.wait_for(self._started.wait(), timeout)

    async def wait_ready(self, timeout: float) -> None:
        """Wait until the board link is up and telemetry flows (targets can be accepted)."""
        try:
            await asyncio.wait_for(self.controller.sampling.wait(), timeout)
        except TimeoutError as exc:
            slow = self.controller.rt.slow
            error = (slow.link.get("last_error") if slow else None) or "no error"
            state = self.controller.state
            raise LinkTimeoutError(
                f"board not ready after {timeout} s (link "
                f"{state.link_state if state else 'starting'}: {error})"
            ) from exc

    async def run(self) -> None:
        """Serve until :meth:`request_stop`; always leaves the motors stopped."""
        api = self.config.api
        rt = self.controller.rt
        await rt.start()
        if self._lower_own_priority and self.config.realtime.api_nice_offset:
            # Only now: the real-time process, already started, keeps the higher priority.
            with contextlib.suppress(OSError):
                os.nice(self.config.realtime.api_nice_offset)
        try:
            self.server = await serve_unix(
                api.socket, self.dispatcher, mode=api.socket_mode, max_line_bytes=api.max_line_bytes
            )
        except BaseException:
            await rt.stop()
            raise
        self.notifier.ready(status="serving; connecting to the board")
        self._started.set()
        _log.info("daemon_started", socket=api.socket, realtime_pid=rt.pid)
        try:
            async with asyncio.TaskGroup() as tg:
                supervisor = tg.create_task(self._supervise(), name="cablectl-supervise")
                health = tg.create_task(self._health(), name="cablectl-health")
                await self._stop.wait()
                supervisor.cancel()
                health.cancel()
        finally:
            self.notifier.stopping(status="stopping the motors")
            code = await rt.stop()
            await self.subscriptions.close()
            await self.server.aclose()
            _log.info("daemon_stopped", realtime_exit=code)

    async def _supervise(self) -> None:
        rt = self.controller.rt
        code = await rt.wait_exit()
        if not rt.stopping:
            _log.error("realtime_process_died", exit_status=code)
            raise RealtimeProcessDiedError(f"the real-time process exited with status {code}")

    async def _health(self) -> None:
        """Watchdog pings and a STATUS line for systemd, while both processes are healthy."""
        interval = watchdog_ping_interval() or 1.0
        last_status = ""
        rt = self.controller.rt
        while True:
            if rt.alive and time.monotonic() - rt.last_report_s < REALTIME_SILENCE_S:
                self.notifier.watchdog()
            state = self.controller.state
            text = f"link {state.link_state if state else 'starting'}; " + (
                "ESTOP latched"
                if state and state.estopped
                else ("moving" if state and state.moving else "idle")
            )
            if text != last_status:
                self.notifier.status(text)
                last_status = text
            await asyncio.sleep(min(interval, 1.0))


async def run_daemon(config: DaemonConfig, **kwargs: Any) -> None:
    """Run a daemon until SIGTERM or SIGINT; raise if it had to stop for a failure."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    kwargs.setdefault("lower_own_priority", True)
    daemon = Daemon(config, **kwargs)
    gc.collect()
    gc.freeze()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, daemon.request_stop)
    try:
        await daemon.run()
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(sig)
