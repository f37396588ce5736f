"""The stop socket: ``estop`` and ``stop`` served by the real-time process itself.

The API process serves everything else (protocol.md Part 2); its load (a connection storm,
many subscribers) must never delay the commands a person uses to stop the robot. So the
real-time process listens on a second, small Unix socket beside the API socket
(:func:`stop_socket_path`), speaking the same JSON-RPC 2.0 lines but only ``ping``, ``estop``
and ``stop``, with a handful of connections and short lines (protocol.md §2.1a). A command
taken there is executed by the loops' own event loop and reaches the board with the next
write. Clients (:func:`urgent_call`: ``cablectl estop``/``stop``, the Foxglove bridge, the
Python client) try it first and fall back to the API socket.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any, Literal

from cablectl import __version__
from cablectl.daemon.ipc import Command, EStop, Stop
from cablectl.errors import ApiError, LinkError
from cablectl.rpc import (
    SERVER_BUSY,
    ClientContext,
    Dispatcher,
    NoParams,
    RpcClient,
    RpcServer,
    serve_unix,
)

#: At most this many connections to the stop socket at once (one more is refused busy).
STOP_SOCKET_MAX_CLIENTS = 8
#: Longest request line the stop socket reads, bytes.
STOP_SOCKET_MAX_LINE_BYTES = 1024
#: How long a client waits to connect to the stop socket before it falls back, s.
STOP_CONNECT_TIMEOUT_S = 0.5
#: How long a client waits for the stop socket's answer before it falls back, s.
STOP_CALL_TIMEOUT_S = 1.0

StopMethod = Literal["estop", "stop"]


def stop_socket_path(api_socket: str) -> str:
    """The stop socket beside ``api_socket``: ``/run/cablectl/x.sock`` → ``…/x.stop.sock``."""
    root, ext = os.path.splitext(api_socket)
    return f"{root}.stop{ext or '.sock'}"


def build_stop_dispatcher(execute: Callable[[Command], dict[str, Any]]) -> Dispatcher:
    """The stop socket's methods; ``execute`` runs a command in the loops' driver."""
    rpc = Dispatcher(default_timeout_s=1.0)

    @rpc.method("ping")
    async def ping(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        """Liveness check of the real-time process."""
        return {"pong": True, "version": __version__, "stop_socket": True}

    @rpc.method("estop")
    async def estop(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        """Emergency stop, as the API's ``estop`` (and when it was written, host clock)."""
        result = _public(execute(EStop()))
        result["written_monotonic_s"] = time.monotonic()
        return result

    @rpc.method("stop")
    async def stop(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        """Controlled stop, as the API's ``stop``."""
        return _public(execute(Stop()))

    return rpc


def _public(result: dict[str, Any]) -> dict[str, Any]:
    """The API's answer shape: without the driver's internal command id."""
    return {k: v for k, v in result.items() if k != "command_id"}


async def serve_stop_socket(
    path: str, execute: Callable[[Command], dict[str, Any]], *, mode: int
) -> RpcServer:
    """Listen on ``path`` (``ConfigError`` if it cannot be bound)."""
    return await serve_unix(
        path,
        build_stop_dispatcher(execute),
        mode=mode,
        max_line_bytes=STOP_SOCKET_MAX_LINE_BYTES,
        max_queue=8,
        max_inflight=1,
        drain_timeout=1.0,
        close_timeout=1.0,
        eof_grace=5.0,
        max_clients=STOP_SOCKET_MAX_CLIENTS,
    )


async def urgent_call(
    api_socket: str, method: StopMethod, *, fallback: RpcClient | None = None
) -> dict[str, Any]:
    """``estop`` or ``stop`` through the stop socket, else through the API socket.

    ``fallback`` is an open API connection to use if the stop socket fails (else one is
    opened). A refusal from the stop socket (an error answer other than busy) is not retried
    elsewhere. The answer says which way it went: ``via`` is ``stop_socket`` or ``api``.
    """
    try:
        client = await RpcClient.connect_unix(
            stop_socket_path(api_socket), timeout=STOP_CONNECT_TIMEOUT_S
        )
    except LinkError:
        pass
    else:
        try:
            result: dict[str, Any] = await client.call(method, timeout=STOP_CALL_TIMEOUT_S)
            result["via"] = "stop_socket"
            return result
        except ApiError as exc:
            if exc.code != SERVER_BUSY:
                raise  # refused there: the API would refuse it too
        except LinkError:
            pass
        finally:
            await client.close()
    if fallback is not None:
        answer: dict[str, Any] = await fallback.call(method)
    else:
        api = await RpcClient.connect_unix(api_socket)
        try:
            answer = await api.call(method)
        finally:
            await api.close()
    answer["via"] = "api"
    return answer
