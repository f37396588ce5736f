"""The viewers' connection to the daemon: telemetry subscription, slow status poll, reconnects.

A plain client of the socket API (protocol.md Part 2): ``get_config`` once per connection for
the geometry, ``subscribe`` for ``telemetry`` notifications at the viewer's rate, and
``get_status`` at a low rate (≤ 2 Hz) for faults, arcs, errors and link counters. The daemon
does nothing for a viewer beyond what it does for any subscriber; a viewer that falls behind
only loses its own notifications (the daemon drops them at its bounded queue).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import structlog

from cablectl.client import CablectlClient
from cablectl.daemon.stopsocket import StopMethod, urgent_call
from cablectl.errors import ApiError, LinkError, UsageError
from cablectl.kinematics import RobotGeometry
from cablectl.robot.description import RobotDescription

__all__ = ["MAX_STATUS_HZ", "DaemonFeed", "FeedStats"]

log = structlog.get_logger(__name__)

#: Upper bound on the ``get_status`` poll rate: status is big, the daemon's time is precious.
MAX_STATUS_HZ = 2.0

SampleHandler = Callable[[Mapping[str, Any]], None]
StatusHandler = Callable[[Mapping[str, Any]], None]
ConnectHandler = Callable[[RobotDescription], None]


@dataclass
class FeedStats:
    """Counters of one feed."""

    connects: int = 0
    samples: int = 0
    status_polls: int = 0
    status_errors: int = 0


def _reraise_lost_cancel() -> None:
    """Raise ``CancelledError`` if this task was cancelled but the cancellation got lost.

    Python 3.11's ``asyncio.wait_for`` (used by the connect) returns the inner result or error
    instead of raising ``CancelledError`` when both happen at once; the task then still counts
    the request (``cancelling()``), and a retry loop would run on for ever.
    """
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError


class DaemonFeed:
    """Streams daemon samples and status to handlers until cancelled; reconnects if asked."""

    def __init__(
        self,
        socket_path: str,
        *,
        telemetry_hz: float = 100.0,
        status_hz: float = 1.0,
        reconnect: bool = True,
        connect_timeout_s: float = 5.0,
        backoff_max_s: float = 5.0,
    ) -> None:
        if not telemetry_hz > 0.0:
            raise UsageError("telemetry rate must be > 0 Hz")
        if not 0.0 < status_hz <= MAX_STATUS_HZ:
            raise UsageError(f"status poll rate must be in (0, {MAX_STATUS_HZ:g}] Hz")
        self.socket_path = socket_path
        self.telemetry_hz = telemetry_hz
        self.status_hz = status_hz
        self.reconnect = reconnect
        self.connect_timeout_s = connect_timeout_s
        self.backoff_max_s = backoff_max_s
        self.geometry: RobotGeometry | None = None
        #: The daemon's robot description (``get_robot``), from the latest connection.
        self.robot: RobotDescription | None = None
        self.status: Mapping[str, Any] | None = None
        self.status_monotonic_s: float | None = None
        self.stats = FeedStats()
        self.connected = asyncio.Event()
        self._client: CablectlClient | None = None

    def status_age_s(self, now_s: float) -> float | None:
        """Seconds since the latest status answer (monotonic clock), ``None`` before the first."""
        return None if self.status_monotonic_s is None else now_s - self.status_monotonic_s

    async def call(self, method: str, params: object = None, timeout_s: float = 10.0) -> Any:
        """Forward one API call to the daemon; ``LinkError`` while not connected.

        ``estop`` and ``stop`` go to the real-time process's stop socket first (even while
        the API connection is down), then to the API.
        """
        client = self._client
        if method == "estop" or method == "stop":
            urgent: StopMethod = "estop" if method == "estop" else "stop"
            fallback = client.rpc if client is not None else None
            try:
                return await asyncio.wait_for(
                    urgent_call(self.socket_path, urgent, fallback=fallback), timeout_s
                )
            except LinkError as exc:
                if client is not None:
                    raise
                raise LinkError(
                    f"not connected to the daemon at {self.socket_path} (nor to its stop"
                    f" socket): {exc}"
                ) from None
        if client is None:
            raise LinkError(f"not connected to the daemon at {self.socket_path}")
        return await client.rpc.call(method, params, timeout=timeout_s)

    async def run(
        self,
        on_sample: SampleHandler,
        on_status: StatusHandler | None = None,
        on_connect: ConnectHandler | None = None,
    ) -> None:
        """Connect, stream, and (if ``reconnect``) start again whenever the daemon goes away."""
        backoff = 0.2
        while True:
            try:
                client = await CablectlClient.connect(
                    self.socket_path, timeout=self.connect_timeout_s
                )
            except LinkError as exc:
                _reraise_lost_cancel()
                if not self.reconnect:
                    raise
                log.info("daemon not reachable; retrying", error=str(exc), retry_s=backoff)
                await asyncio.sleep(backoff)
                backoff = min(self.backoff_max_s, backoff * 2.0)
                continue
            backoff = 0.2
            try:
                await self._serve(client, on_sample, on_status, on_connect)
                reason = "the daemon closed the connection"
            except LinkError as exc:
                reason = str(exc)
            finally:
                self._client = None
                self.connected.clear()
                await client.close()
            _reraise_lost_cancel()
            if not self.reconnect:
                raise LinkError(reason)
            log.warning("daemon connection lost; reconnecting", reason=reason)
            await asyncio.sleep(backoff)

    async def _serve(
        self,
        client: CablectlClient,
        on_sample: SampleHandler,
        on_status: StatusHandler | None,
        on_connect: ConnectHandler | None,
    ) -> None:
        config = await client.rpc.call("get_config")
        self.geometry = RobotGeometry.model_validate(config["geometry"])
        self.robot = RobotDescription.model_validate(await client.rpc.call("get_robot"))
        self._client = client
        self.stats.connects += 1
        if on_connect is not None:
            on_connect(self.robot)
        poll = asyncio.create_task(self._poll(client, on_status))
        self.connected.set()
        try:
            try:
                stream = client.telemetry(self.telemetry_hz)
                async for sample in stream:
                    self.stats.samples += 1
                    on_sample(sample)
            except ApiError as exc:  # the subscription itself was refused (e.g. rate too high)
                raise UsageError(f"the daemon refused the telemetry subscription: {exc}") from exc
        finally:
            poll.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await poll

    async def _poll(self, client: CablectlClient, on_status: StatusHandler | None) -> None:
        period = 1.0 / self.status_hz
        while True:
            try:
                status = await client.get_status()
            except ApiError as exc:
                self.stats.status_errors += 1
                log.warning("get_status failed", error=str(exc))
            except LinkError:
                return  # the telemetry stream ends too; run() reconnects
            else:
                self.status = status
                self.status_monotonic_s = time.monotonic()
                self.stats.status_polls += 1
                if on_status is not None:
                    on_status(status)
            await asyncio.sleep(period)
