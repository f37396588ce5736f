"""The daemon's JSON-RPC methods (protocol.md Part 2): params models and handlers.

Every request is validated by a pydantic model (wrong types, NaN/Inf, wrong
counts are INVALID_PARAMS before any handler runs); the handlers delegate to the
:class:`~cablectl.daemon.controller.Controller`, whose checks answer with the
project's error codes. A failing request changes nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

from cablectl import __version__
from cablectl.daemon.controller import Controller
from cablectl.daemon.diagnostics import register_diagnostics
from cablectl.errors import KinematicsError, UnreachableError, UsageError
from cablectl.motion.trajectory import FollowTrajectoryParams
from cablectl.rpc import (
    OUT_OF_RANGE,
    REJECTED,
    UNREACHABLE,
    ClientContext,
    Dispatcher,
    NoParams,
    RpcError,
)
from cablectl.rpc.codec import encode_notification

_STRICT = ConfigDict(extra="forbid", frozen=True, strict=True)

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class SetCableLengthsParams(BaseModel):
    """``set_cable_lengths``: one actuator-side length per cable (C of them), cable 1 first."""

    model_config = _STRICT
    lengths_mm: list[FiniteFloat] = Field(min_length=1, max_length=64)


class SegmentArc(BaseModel):
    """Curvature and bending direction of one (inextensible) segment."""

    model_config = _STRICT
    kappa_per_m: FiniteFloat = Field(ge=0.0)
    phi_rad: FiniteFloat


class SetArcsParams(BaseModel):
    """``set_arcs``: every segment's arc parameters (N of them), segment 1 first."""

    model_config = _STRICT
    segments: list[SegmentArc] = Field(min_length=1, max_length=5)


class SetTipParams(BaseModel):
    """``set_tip``: a tip position in the base frame, optionally a pointing direction."""

    model_config = _STRICT
    position_m: list[FiniteFloat] = Field(min_length=3, max_length=3)
    direction: list[FiniteFloat] | None = Field(default=None, min_length=3, max_length=3)


class SubscribeParams(BaseModel):
    """``subscribe``: stream ``telemetry`` notifications at ``rate_hz``."""

    model_config = _STRICT
    rate_hz: FiniteFloat = Field(gt=0.0)


class WaitParams(BaseModel):
    """``wait_until_arrived``: block until the move has settled or ``timeout_s`` passes."""

    model_config = _STRICT
    timeout_s: FiniteFloat = Field(default=60.0, gt=0.0, le=600.0)


class LoadFileParams(BaseModel):
    """``load_calibration`` / ``load_geometry``: the file to check and put in force."""

    model_config = _STRICT
    path: str = Field(min_length=1, max_length=4096)


@dataclass(slots=True)
class _Subscriber:
    period_s: float
    next_due: float


class Subscriptions:
    """Telemetry streams of every subscriber, served by one broadcaster task.

    At each tick the snapshot is built and encoded once, and the same line is queued for
    every subscriber due; a subscriber whose queue is full loses that notification (counted)
    and one that reads nothing is disconnected by the server, so a slow or hostile client
    delays nobody.
    """

    def __init__(self, controller: Controller, max_rate_hz: float) -> None:
        self._controller = controller
        self._max_rate_hz = max_rate_hz
        self._subs: dict[ClientContext, _Subscriber] = {}
        self._watched: set[ClientContext] = set()
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._line: tuple[int, bytes] | None = None
        self.sent = 0
        self.encoded = 0

    def __len__(self) -> int:
        return len(self._subs)

    def start(self, ctx: ClientContext, rate_hz: float) -> float:
        """(Re)start the stream of one client; return the rate granted."""
        if rate_hz > self._max_rate_hz:
            raise RpcError(
                OUT_OF_RANGE,
                f"rate_hz {rate_hz:g} is above the limit {self._max_rate_hz:g}",
                {"max_rate_hz": self._max_rate_hz},
            )
        if ctx not in self._watched:  # end the stream when the client leaves (register once)
            self._watched.add(ctx)
            ctx.on_disconnect(self._on_disconnect)
        period = 1.0 / rate_hz
        # Due instants on a grid of the period: subscribers at one rate are served together,
        # from one encoding of the snapshot.
        self._subs[ctx] = _Subscriber(period, math.ceil(time.monotonic() / period) * period)
        if self._task is None or self._task.done():
            self._task = asyncio.create_task(self._run(), name="cablectl-subscriptions")
        self._wake.set()
        return rate_hz

    def stop(self, ctx: ClientContext) -> bool:
        """End the stream of one client; return whether it had one."""
        return self._subs.pop(ctx, None) is not None

    async def _on_disconnect(self, ctx: ClientContext) -> None:
        self._watched.discard(ctx)
        self.stop(ctx)

    async def close(self) -> None:
        """End every stream."""
        self._subs.clear()
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    def _encoded(self) -> bytes:
        """The telemetry line of the state in force: built and encoded once per state."""
        state = self._controller.state
        seq = state.seq if state is not None else -1
        cached = self._line
        if cached is not None and cached[0] == seq:
            return cached[1]
        snap = self._controller.snapshot()
        line = encode_notification("telemetry", snap.model_dump(mode="json"))
        self.encoded += 1
        self._line = (seq, line)
        return line

    async def _run(self) -> None:
        while True:
            if not self._subs:
                self._wake.clear()
                await self._wake.wait()
                continue
            now = time.monotonic()
            line: bytes | None = None
            next_due = math.inf
            for ctx, sub in list(self._subs.items()):
                if ctx.closed:
                    self._subs.pop(ctx, None)
                    continue
                if now >= sub.next_due:
                    if line is None:
                        line = self._encoded()
                    ctx.send_notification_line(line)
                    self.sent += 1
                    sub.next_due += sub.period_s
                    if sub.next_due < now:  # fell behind (a busy loop): skip, do not burst
                        sub.next_due = (math.floor(now / sub.period_s) + 1) * sub.period_s
                next_due = min(next_due, sub.next_due)
            self._wake.clear()
            delay = next_due - time.monotonic()
            if delay > 0 and math.isfinite(delay):
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._wake.wait(), delay)


#: A cached ``get_status`` answer is rebuilt at least this often (its error ages move on), s.
STATUS_CACHE_MAX_AGE_S = 0.1


class StatusCache:
    """``get_status`` built once per change of its inputs, not once per request.

    A connection storm of ``get_status`` calls (protocol.md §2.1) then costs one status per new
    state of the real-time process (at most its rate), not one per call: cheap enough that the
    clients already connected stay served.
    """

    def __init__(
        self, controller: Controller, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self._controller = controller
        self._clock = clock
        self._inputs: tuple[object, ...] | None = None
        self._built_s = -math.inf
        self._result: dict[str, Any] = {}
        self.builds = 0
        """How many times the status was actually built."""

    def get(self, subscribers: int) -> dict[str, Any]:
        """The status now (the cached one while nothing it depends on changed)."""
        inputs = self._controller.status_inputs(subscribers)
        now = self._clock()
        cached = self._inputs
        if (
            cached is None
            or now - self._built_s > STATUS_CACHE_MAX_AGE_S
            or len(cached) != len(inputs)
            or any(a is not b and a != b for a, b in zip(cached, inputs, strict=True))
        ):
            self._result = self._controller.status(subscribers=subscribers).model_dump(mode="json")
            self._inputs, self._built_s = inputs, now
            self.builds += 1
        return self._result


def build_dispatcher(
    controller: Controller, *, max_subscribe_hz: float
) -> tuple[Dispatcher, Subscriptions]:
    """Register every API method on a new dispatcher; return it and its subscriptions."""
    rpc = Dispatcher(default_timeout_s=10.0)
    # A caller's mistake is never an internal error: map the domain errors to their codes.
    rpc.map_exception(UnreachableError, UNREACHABLE)
    rpc.map_exception(KinematicsError, OUT_OF_RANGE)
    rpc.map_exception(UsageError, REJECTED)
    subs = Subscriptions(controller, max_subscribe_hz)

    @rpc.method("ping")
    async def ping(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        """Liveness check."""
        return {"pong": True, "version": __version__}

    status_cache = StatusCache(controller)

    @rpc.method("get_status")
    async def get_status(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        """Link, board, axes, errors and loop statistics."""
        await controller.caught_up()
        return status_cache.get(len(subs))

    @rpc.method("get_config")
    async def get_config(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        """The configuration in force."""
        return controller.config.model_dump(mode="json")

    @rpc.method("get_robot")
    async def get_robot(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        """The robot description in force (segments, cables, actuator maps), SI units."""
        return controller.robot.model_dump(mode="json")

    @rpc.method("set_cable_lengths")
    async def set_cable_lengths(
        params: SetCableLengthsParams, ctx: ClientContext
    ) -> dict[str, Any]:
        """Move to six actuator-side cable lengths (mm)."""
        return await controller.set_cable_lengths(params.lengths_mm)

    @rpc.method("set_arcs")
    async def set_arcs(params: SetArcsParams, ctx: ClientContext) -> dict[str, Any]:
        """Bend every segment to the given curvatures and directions."""
        return await controller.set_arcs([(s.kappa_per_m, s.phi_rad) for s in params.segments])

    @rpc.method("set_tip", timeout_s=5.0)
    async def set_tip(params: SetTipParams, ctx: ClientContext) -> dict[str, Any]:
        """Move the tip to a position through the inverse kinematics."""
        if params.direction is not None and math.hypot(*params.direction) < 1e-9:
            raise RpcError(OUT_OF_RANGE, "direction must be a non-zero vector")
        return await controller.set_tip(params.position_m, params.direction)

    @rpc.method("follow_trajectory", timeout_s=None)
    async def follow_trajectory(
        params: FollowTrajectoryParams, ctx: ClientContext
    ) -> dict[str, Any]:
        """Check a whole trajectory, go to its first point, run it on the board's clock."""
        return await controller.follow_trajectory(params)

    @rpc.method("stop")
    async def stop(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        """Controlled stop; hold position."""
        return await controller.stop()

    @rpc.method("estop")
    async def estop(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        """Emergency stop, latched until reset."""
        return await controller.estop()

    @rpc.method("reset")
    async def reset(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        """Release the emergency stop and latched board faults."""
        return await controller.reset()

    @rpc.method("load_calibration")
    async def load_calibration(params: LoadFileParams, ctx: ClientContext) -> dict[str, Any]:
        """Check a SoftPot calibration file and use it at once (refused: the old one stays)."""
        return await controller.load_calibration(params.path)

    @rpc.method("load_geometry")
    async def load_geometry(params: LoadFileParams, ctx: ClientContext) -> dict[str, Any]:
        """Check a geometry file and use it at once (refused: the old one stays)."""
        return await controller.load_geometry(params.path)

    @rpc.method("subscribe")
    async def subscribe(params: SubscribeParams, ctx: ClientContext) -> dict[str, Any]:
        """Start a ``telemetry`` notification stream to this client."""
        return {"subscribed": True, "rate_hz": subs.start(ctx, params.rate_hz)}

    @rpc.method("unsubscribe")
    async def unsubscribe(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        """End this client's stream."""
        return {"subscribed": False, "was_subscribed": subs.stop(ctx)}

    @rpc.method("wait_until_arrived", timeout_s=None)
    async def wait_until_arrived(params: WaitParams, ctx: ClientContext) -> dict[str, Any]:
        """Return once no move is in progress; ``arrived`` says whether it reached its target.

        ``arrived`` is false after ``timeout_s``, and for a move that was cancelled (link lost,
        emergency stop) rather than completed.
        """
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(controller.idle.wait(), params.timeout_s)
        await controller.caught_up()  # the events of the move's end (a fault) are in it too
        status = controller.status(subscribers=len(subs)).model_dump(mode="json")
        return {"arrived": controller.move_arrived(), "status": status}

    register_diagnostics(rpc, controller)
    return rpc, subs
