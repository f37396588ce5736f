"""The daemon process: link task, API server, systemd notification, graceful shutdown.

:class:`Daemon` wires a :class:`~cablectl.daemon.link.BoardLink` (the one owner
of the port), the :class:`~cablectl.daemon.controller.Controller` and the
JSON-RPC server together. :meth:`Daemon.run` serves until :meth:`Daemon.request_stop`
(SIGTERM/SIGINT in :func:`run_daemon`); on the way out the motors are stopped
first, then the socket and the port are closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import signal
import sys
from typing import Any

import structlog

from cablectl.daemon.api import build_dispatcher
from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.controller import Controller
from cablectl.daemon.link import BoardLink, LinkTiming, Opener
from cablectl.errors import LinkTimeoutError
from cablectl.rpc import RpcServer, serve_unix
from cablectl.service import Notifier, watchdog_ping_interval
from cablectl.transport import ByteStream
from cablectl.transport.serial import SerialStream, find_board_port

_log = structlog.get_logger("cablectl.daemon")

#: How long shutdown waits for telemetry confirming all duties are zero, s.
SHUTDOWN_CONFIRM_S = 0.5
#: GIL switch interval while the daemon runs: a worker thread (the IK) holds the GIL for at
#: most this long before the control loop gets it back (CPython's default is 5 ms).
GIL_SWITCH_INTERVAL_S = 0.0005


def serial_opener(config: DaemonConfig) -> Opener:
    """Open the configured port, or look the board up by USB VID/PID on each attempt."""

    async def open_port() -> ByteStream:
        port = config.link.port or find_board_port()
        return await SerialStream.open(port, config.link.baudrate)

    return open_port


class Daemon:
    """One running daemon (also usable in-process, e.g. by tests and the demo)."""

    def __init__(self, config: DaemonConfig, *, opener: Opener | None = None) -> None:
        self.config = config.synced()
        self.controller = Controller(self.config)
        lc = self.config.link
        self.link = BoardLink(
            opener or serial_opener(self.config),
            self.controller,
            board_config=self.config.board_config(self.controller.calibration),
            timing=LinkTiming(
                handshake_timeout_s=lc.handshake_timeout_s,
                telemetry_timeout_s=lc.telemetry_timeout_s,
                backoff_min_s=lc.backoff_min_s,
                backoff_max_s=lc.backoff_max_s,
            ),
        )
        self.controller.link = self.link
        self.dispatcher, self.subscriptions = build_dispatcher(
            self.controller, max_subscribe_hz=self.config.api.max_subscribe_hz
        )
        self.notifier = Notifier()
        self.server: RpcServer | None = None
        self._stop = asyncio.Event()
        self._started = asyncio.Event()

    @property
    def socket_path(self) -> str:
        """Where the API listens."""
        return self.config.api.socket

    def request_stop(self) -> None:
        """Ask :meth:`run` to shut down gracefully."""
        self._stop.set()

    async def wait_started(self, timeout: float = 5.0) -> None:
        """Wait until the API socket is listening."""
        await asyncio.wait_for(self._started.wait(), timeout)

    async def wait_ready(self, timeout: float) -> None:
        """Wait until the board link is up and telemetry flows (targets can be accepted)."""
        try:
            await asyncio.wait_for(self.controller.sampling.wait(), timeout)
        except TimeoutError as exc:
            raise LinkTimeoutError(
                f"board not ready after {timeout} s (link {self.link.state.value}: "
                f"{self.link.last_error or 'no error'})"
            ) from exc

    async def run(self) -> None:
        """Serve until :meth:`request_stop`; always leaves the motors stopped."""
        api = self.config.api
        self.server = await serve_unix(
            api.socket, self.dispatcher, mode=api.socket_mode, max_line_bytes=api.max_line_bytes
        )
        link_task = asyncio.create_task(self.link.run(), name="cablectl-link")
        health_task = asyncio.create_task(self._health(), name="cablectl-health")
        self.notifier.ready(status="serving; connecting to the board")
        self._started.set()
        _log.info("daemon_started", socket=api.socket)
        try:
            await self._stop.wait()
        finally:
            self.notifier.stopping(status="stopping the motors")
            await self._stop_motors()
            health_task.cancel()
            link_task.cancel()
            await asyncio.gather(health_task, link_task, return_exceptions=True)
            await self.subscriptions.close()
            await self.server.aclose()
            _log.info("daemon_stopped")

    async def _stop_motors(self) -> None:
        """Zero every duty and wait (bounded) for the board to confirm it."""
        self.controller.shutdown()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + SHUTDOWN_CONFIRM_S
        while loop.time() < deadline and self.controller.link_ready:
            sample = self.controller.last_sample
            if sample is not None and not any(sample.telemetry.duty):
                return
            self.link.send_motor([0] * 6)
            await asyncio.sleep(0.01)

    async def _health(self) -> None:
        """Watchdog pings and a STATUS line for systemd, while the event loop is healthy."""
        interval = watchdog_ping_interval() or 1.0
        last_status = ""
        while True:
            self.notifier.watchdog()
            st = self.controller
            text = f"link {self.link.state.value}; " + (
                "ESTOP latched" if st.estopped else ("moving" if st.loop.moving else "idle")
            )
            if text != last_status:
                self.notifier.status(text)
                last_status = text
            await asyncio.sleep(min(interval, 1.0))


async def run_daemon(config: DaemonConfig, **kwargs: Any) -> None:
    """Run a daemon until SIGTERM or SIGINT."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    daemon = Daemon(config, **kwargs)
    # Everything built so far lives as long as the process: keep it out of the collector's
    # scans, so collections during operation stay short.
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
