"""A small Python client of the daemon's socket API (the CLI uses it too).

Example::

    async with await CablectlClient.connect() as robot:
        await robot.set_cable_lengths([195, 205, 200, 420, 420, 420])
        await robot.wait_until_arrived()
        print((await robot.get_status())["axes"])
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import AsyncIterator, Mapping, Sequence
from types import TracebackType
from typing import Any, Self

from cablectl.daemon.stopsocket import StopMethod, urgent_call
from cablectl.errors import CablectlError, LinkTimeoutError, UsageError
from cablectl.rpc import RpcClient

#: Environment variable naming the daemon's socket (overrides the default path).
SOCKET_ENV = "CABLECTL_SOCKET"
#: Where the daemons' sockets live (``RuntimeDirectory=cablectl`` of the systemd units).
SOCKET_DIR = "/run/cablectl"
DEFAULT_SOCKET = f"{SOCKET_DIR}/cablectl.sock"
#: A robot (systemd instance) name: what ``cablectl@NAME.service`` accepts, no path parts.
_ROBOT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def default_socket() -> str:
    """``$CABLECTL_SOCKET`` or the packaged default path."""
    return os.environ.get(SOCKET_ENV) or DEFAULT_SOCKET


def robot_socket(name: str) -> str:
    """The socket of the daemon instance ``cablectl@NAME``: ``/run/cablectl/NAME.sock``."""
    if not _ROBOT_NAME.fullmatch(name) or ".." in name:
        raise UsageError(
            f"robot name {name!r} is not valid: use letters, digits, '_', '-', '.' "
            "(the instance name of cablectl@NAME.service)"
        )
    return f"{SOCKET_DIR}/{name}.sock"


def resolve_socket(socket_path: str | None = None, robot: str | None = None) -> str:
    """Which socket a client uses, first match wins.

    1. ``socket_path`` (``--socket PATH``);
    2. ``robot`` (``--robot NAME``): ``/run/cablectl/NAME.sock``;
    3. ``$CABLECTL_SOCKET``;
    4. ``/run/cablectl/cablectl.sock`` (the single-robot ``cablectl.service``).
    """
    if socket_path and robot:
        raise UsageError("give either a socket path or a robot name, not both")
    if socket_path:
        return socket_path
    if robot:
        return robot_socket(robot)
    return default_socket()


class CablectlClient:
    """Typed wrappers of the daemon's JSON-RPC methods (protocol.md Part 2)."""

    def __init__(self, rpc: RpcClient, socket_path: str | None = None) -> None:
        self.rpc = rpc
        self.socket_path = socket_path
        """The API socket connected to (its stop socket is beside it); None: API only."""

    @classmethod
    async def connect(
        cls, socket_path: str | None = None, timeout: float = 5.0, *, robot: str | None = None
    ) -> Self:
        """Connect to the daemon (:func:`resolve_socket`); ``LinkError`` if it is not running."""
        path = resolve_socket(socket_path, robot)
        return cls(await RpcClient.connect_unix(path, timeout=timeout), path)

    async def close(self) -> None:
        """Close the connection."""
        await self.rpc.close()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.close()

    async def get_status(self) -> dict[str, Any]:
        """Link, board, axes, errors and loop statistics."""
        result: dict[str, Any] = await self.rpc.call("get_status")
        return result

    async def set_cable_lengths(self, lengths_mm: Sequence[float]) -> dict[str, Any]:
        """Move to one actuator-side cable length per cable (six on today's robot), mm."""
        result: dict[str, Any] = await self.rpc.call(
            "set_cable_lengths", {"lengths_mm": [float(v) for v in lengths_mm]}
        )
        return result

    async def set_arcs(self, segments: Sequence[tuple[float, float]]) -> dict[str, Any]:
        """Bend every segment to ``[(kappa_per_m, phi_rad), …]``, one pair per segment."""
        params = {"segments": [{"kappa_per_m": k, "phi_rad": p} for k, p in segments]}
        result: dict[str, Any] = await self.rpc.call("set_arcs", params)
        return result

    async def set_tip(
        self, position_m: Sequence[float], direction: Sequence[float] | None = None
    ) -> dict[str, Any]:
        """Move the tip to ``position_m`` (base frame, m) through the inverse kinematics."""
        params: dict[str, Any] = {"position_m": [float(v) for v in position_m]}
        if direction is not None:
            params["direction"] = [float(v) for v in direction]
        result: dict[str, Any] = await self.rpc.call("set_tip", params)
        return result

    async def follow_trajectory(
        self, params: Mapping[str, Any], *, timeout_s: float = 90.0
    ) -> dict[str, Any]:
        """Run a trajectory (``follow_trajectory`` params, see :mod:`cablectl.motion.trajectory`).

        The daemon first moves to the first point, then runs ``t_s = 0`` at the returned
        ``start_board_time_us``; ``{"start_board_time_us", "duration_s", "points"}``. The
        answer comes once the lead-in has arrived (a full stroke takes 26 s, and the daemon
        gives the lead-in its plan + 30 s), so the wait is longer than a plain call's. If no
        answer comes within ``timeout_s`` the trajectory is stopped (``stop``) before the
        :class:`~cablectl.errors.LinkTimeoutError` is raised: nothing moves after an error.
        """
        try:
            result: dict[str, Any] = await self.rpc.call(
                "follow_trajectory", dict(params), timeout=timeout_s
            )
        except LinkTimeoutError:
            with contextlib.suppress(CablectlError):
                await self.rpc.call("stop", {})
            raise
        return result

    async def tune_axis(
        self,
        axis: int,
        *,
        relay_duty_permille: float = 400.0,
        hysteresis_mm: float = 0.1,
        cycles: int = 6,
        timeout_s: float = 60.0,
        board: int = 0,
    ) -> dict[str, Any]:
        """Relay experiment on the axis wired to ``board``'s channel ``axis``; the recorded
        trace ``{"time_s", "position_mm", …}`` and the axis's ``cable``, ``board``, ``channel``."""
        params: dict[str, Any] = {
            "axis": axis,
            "relay_duty_permille": relay_duty_permille,
            "hysteresis_mm": hysteresis_mm,
            "cycles": cycles,
        }
        if board:  # left out for board 0: what a daemon of one board takes
            params["board"] = board
        result: dict[str, Any] = await self.rpc.call("tune_axis", params, timeout=timeout_s)
        return result

    async def wait_until_arrived(self, timeout_s: float = 60.0) -> dict[str, Any]:
        """Wait for the move to settle; ``{"arrived": bool, "status": {...}}``."""
        result: dict[str, Any] = await self.rpc.call(
            "wait_until_arrived", {"timeout_s": timeout_s}, timeout=timeout_s + 5.0
        )
        return result

    async def stop(self) -> dict[str, Any]:
        """Controlled stop: through the real-time process's stop socket first, else the API."""
        return await self._urgent("stop")

    async def estop(self) -> dict[str, Any]:
        """Emergency stop (latched until :meth:`reset`): the stop socket first, else the API."""
        return await self._urgent("estop")

    async def _urgent(self, method: StopMethod) -> dict[str, Any]:
        if self.socket_path is None:
            result: dict[str, Any] = await self.rpc.call(method)
            return result
        return await urgent_call(self.socket_path, method, fallback=self.rpc)

    async def reset(self) -> dict[str, Any]:
        """Release the emergency stop and latched faults."""
        result: dict[str, Any] = await self.rpc.call("reset")
        return result

    async def get_config(self) -> dict[str, Any]:
        """The daemon's configuration in force (JSON form of ``DaemonConfig``)."""
        result: dict[str, Any] = await self.rpc.call("get_config")
        return result

    async def pulse_axis(
        self,
        channel: int,
        duty_permille: int,
        duration_s: float,
        settle_s: float = 0.3,
        *,
        board: int = 0,
    ) -> dict[str, Any]:
        """Diagnostic: raw duty on ``board``'s ``channel`` for ``duration_s``, then zero."""
        params: dict[str, Any] = {
            "channel": channel,
            "duty_permille": duty_permille,
            "duration_s": duration_s,
            "settle_s": settle_s,
        }
        if board:  # left out for board 0: what a daemon of one board takes
            params["board"] = board
        result: dict[str, Any] = await self.rpc.call(
            "pulse_axis", params, timeout=duration_s + settle_s + 40.0
        )
        return result

    async def telemetry(self, rate_hz: float) -> AsyncIterator[dict[str, Any]]:
        """Subscribe and yield ``telemetry`` notifications until the connection closes."""
        await self.rpc.call("subscribe", {"rate_hz": rate_hz})
        async for note in self.rpc.notifications():
            if note.method == "telemetry" and isinstance(note.params, dict):
                yield note.params
