"""``cablectl foxglove``: a Foxglove WebSocket server fed by the daemon's socket API.

The bridge is a separate process and an ordinary API client (see :mod:`cablectl.viz.feed`):
the real-time daemon does nothing for it beyond one telemetry subscription and a status poll
every second. It serves the channels of :mod:`cablectl.viz.channels` and the services
``set_cable_lengths``, ``set_arcs``, ``set_tip``, ``stop``, ``estop`` and ``reset``, whose
JSON requests are the API's params, forwarded unchanged; the daemon's answer is the service
response and its errors come back as service call failures with the daemon's message.

The Foxglove WebSocket protocol has no authentication: the server binds to loopback by
default and warns when bound elsewhere.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import foxglove
import structlog
from foxglove import MessageSchema, Schema, Service, ServiceRequest, ServiceSchema
from foxglove.websocket import Capability, WebSocketServer

from cablectl.errors import CablectlError, UsageError
from cablectl.kinematics import RobotGeometry
from cablectl.robot.description import RobotDescription
from cablectl.rpc.client import RpcClient
from cablectl.viz.channels import VizChannels
from cablectl.viz.feed import DaemonFeed
from cablectl.viz.recorder import McapSink
from cablectl.viz.schemas import SERVICE_REQUEST_SCHEMAS

__all__ = ["SERVICES", "Bridge", "is_loopback"]

log = structlog.get_logger(__name__)

#: The services the bridge offers (each forwards to the daemon method of the same name).
SERVICES = tuple(SERVICE_REQUEST_SCHEMAS)
_SERVICE_TIMEOUT_S = 15.0
_RESPONSE_SCHEMA = {"title": "cablectl.ApiResult", "type": "object"}


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only the local machine (``localhost``, 127.0.0.0/8, ``::1``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_request(payload: bytes) -> dict[str, Any]:
    """The JSON object of a service request (an empty payload is ``{}``)."""
    if not payload.strip():
        return {}
    try:
        value = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UsageError(f"the request is not JSON: {exc}") from None
    if not isinstance(value, dict):
        raise UsageError("the request must be a JSON object (the API method's params)")
    return value


class Bridge:
    """The bridge: a daemon feed in, a Foxglove WebSocket server out."""

    def __init__(
        self,
        socket_path: str,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        telemetry_hz: float = 100.0,
        scene_hz: float = 20.0,
        status_hz: float = 1.0,
        record: str | Path | None = None,
        overwrite: bool = False,
        truth_socket: str | None = None,
    ) -> None:
        self.host = host
        self.truth_socket = truth_socket
        """An emulator's control socket: its ``get_truth`` shape is drawn beside the measured."""
        self.requested_port = port
        self.feed = DaemonFeed(socket_path, telemetry_hz=telemetry_hz, status_hz=status_hz)
        self.context = foxglove.Context()
        self.channels = VizChannels(self.context, RobotGeometry(), scene_hz=scene_hz)
        self.server: WebSocketServer | None = None
        self.scene_hz = scene_hz
        # The same context can feed an MCAP file: one daemon subscription for both viewers.
        self.recording: McapSink | None = (
            None if record is None else McapSink(record, self.context, overwrite=overwrite)
        )
        self.started = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def port(self) -> int:
        """The port the server listens on (useful with ``port=0``)."""
        if self.server is None:
            raise UsageError("the bridge is not running")
        return self.server.port

    def _services(self) -> list[Service]:
        services = []
        for name, schema in SERVICE_REQUEST_SCHEMAS.items():
            request = MessageSchema(
                encoding="json",
                schema=Schema(
                    name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
                ),
            )
            response = MessageSchema(
                encoding="json",
                schema=Schema(
                    name=_RESPONSE_SCHEMA["title"],
                    encoding="jsonschema",
                    data=json.dumps(_RESPONSE_SCHEMA).encode(),
                ),
            )
            services.append(
                Service(
                    name,
                    schema=ServiceSchema(f"cablectl/{name}", request=request, response=response),
                    handler=self._handle,
                )
            )
        return services

    def _handle(self, request: ServiceRequest) -> bytes:
        """Service handler; the SDK calls it on one of its own threads, never the event loop."""
        params = parse_request(request.payload)
        loop = self._loop
        if loop is None or loop.is_closed():
            raise UsageError("the bridge is shutting down")
        method = request.service_name
        log.info("service call", service=method, client=request.client_id)
        future = asyncio.run_coroutine_threadsafe(
            self.feed.call(method, params, timeout_s=_SERVICE_TIMEOUT_S), loop
        )
        try:
            result = future.result(timeout=_SERVICE_TIMEOUT_S + 1.0)
        finally:
            future.cancel()  # no-op once done; stops the call if we gave up waiting
        return json.dumps(result).encode()

    def _on_sample(self, sample: Mapping[str, Any]) -> None:
        now = time.monotonic()
        self.channels.publish_sample(
            sample, time.time_ns(), now, self.feed.status, self.feed.status_age_s(now)
        )

    def _on_connect(self, geometry: RobotDescription) -> None:
        self.channels.set_geometry(geometry)
        if self.recording is not None:
            self.recording.write_metadata_once(
                geometry,
                {
                    "socket": self.feed.socket_path,
                    "telemetry_hz": f"{self.feed.telemetry_hz:g}",
                    "scene_hz": f"{self.scene_hz:g}",
                },
                self.feed.geometry,
            )

    def _on_status(self, status: Mapping[str, Any]) -> None:
        self.channels.publish_status(status, time.time_ns())

    def start_server(self) -> WebSocketServer:
        """Start the WebSocket server (also done by :meth:`run`)."""
        if not is_loopback(self.host):
            log.warning(
                "the Foxglove bridge is bound to a non-loopback address; the protocol has no "
                "authentication: anyone who can reach it can move and stop the robot",
                host=self.host,
            )
        try:
            self.server = foxglove.start_server(
                name="cablectl",
                host=self.host,
                port=self.requested_port,
                capabilities=[Capability.Services],
                supported_encodings=["json"],
                services=self._services(),
                context=self.context,
            )
        except RuntimeError as exc:
            raise UsageError(f"cannot serve on {self.host}:{self.requested_port}: {exc}") from exc
        return self.server

    async def run(self) -> None:
        """Serve until cancelled; the daemon may come and go meanwhile."""
        self._loop = asyncio.get_running_loop()
        if self.server is None:
            self.start_server()
        log.info("foxglove bridge listening", host=self.host, port=self.port)
        flusher = (
            None
            if self.recording is None
            else asyncio.create_task(self.recording.flush_periodically())
        )
        truth = None if self.truth_socket is None else asyncio.create_task(self._poll_truth())
        self.started.set()
        try:
            await self.feed.run(self._on_sample, self._on_status, on_connect=self._on_connect)
        finally:
            self._loop = None
            for task in (flusher, truth):
                if task is not None:
                    task.cancel()
                    await asyncio.gather(task, return_exceptions=True)
            self.close()

    async def _poll_truth(self) -> None:
        """Ask the emulator for its truth at the scene rate; reconnect when it goes away."""
        assert self.truth_socket is not None
        period = 1.0 / self.scene_hz
        while True:
            try:
                rpc = await RpcClient.connect_unix(self.truth_socket)
            except OSError:
                self.channels.set_truth(None)
                await asyncio.sleep(1.0)
                continue
            try:
                while True:
                    truth = await rpc.call("get_truth", timeout=2.0)
                    self.channels.set_truth(truth if isinstance(truth, Mapping) else None)
                    await asyncio.sleep(period)
            except (CablectlError, OSError) as exc:
                log.warning("emulator truth lost", socket=self.truth_socket, error=str(exc))
                self.channels.set_truth(None)
                await asyncio.sleep(1.0)
            finally:
                await rpc.close()

    def close(self) -> None:
        """Stop the WebSocket server and close the recording, if any (idempotent)."""
        server, self.server = self.server, None
        if server is not None:
            server.stop()
        if self.recording is not None:
            self.recording.close()
