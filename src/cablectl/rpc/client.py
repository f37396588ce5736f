"""asyncio JSON-RPC client for the daemon's (or emulator's) local socket.

Every wait is bounded: connect, each call (write + answer), close. A call's future is
registered before its line is written and removed in ``finally``; when the connection is lost
every pending call fails with ``LinkError``. Server notifications are delivered through
:meth:`RpcClient.notifications` (a bounded buffer that drops the oldest when full) and/or an
``on_notification`` callback.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
from collections.abc import AsyncIterator, Callable
from types import TracebackType
from typing import Any, Final

import structlog

from cablectl.errors import (
    ApiError,
    CablectlError,
    LinkError,
    LinkTimeoutError,
    RemoteProtocolError,
)
from cablectl.rpc.codec import (
    ErrorResponse,
    Notification,
    SuccessResponse,
    encode_notification,
    encode_request,
    parse_server_message,
)

log = structlog.get_logger(__name__)

DEFAULT_CALL_TIMEOUT_S: Final = 5.0
#: Responses (status dumps, calibration tables) may be larger than requests.
DEFAULT_CLIENT_MAX_LINE_BYTES: Final = 4 * 1024 * 1024

NotificationCallback = Callable[[Notification], object]


class RpcClient:
    """A connection to a JSON-RPC server; create with :meth:`connect_unix`/:meth:`connect_tcp`."""

    def __init__(
        self,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        *,
        notification_buffer: int = 1024,
        on_notification: NotificationCallback | None = None,
        name: str = "",
    ) -> None:
        self.name = name
        self._reader = reader
        self._writer = writer
        self._ids = itertools.count(1)
        self._pending: dict[int, asyncio.Future[SuccessResponse | ErrorResponse]] = {}
        self._notifications: asyncio.Queue[Notification | None] = asyncio.Queue(
            maxsize=max(1, notification_buffer)
        )
        self._on_notification = on_notification
        self._closed = False
        self._close_error: CablectlError | None = None
        self._last_unmatched_error: ErrorResponse | None = None
        self.dropped_notifications = 0
        self._reader_task = asyncio.create_task(self._read_loop())

    @classmethod
    async def connect_unix(
        cls,
        path: str | os.PathLike[str],
        *,
        timeout: float = DEFAULT_CALL_TIMEOUT_S,  # noqa: ASYNC109 - the documented API
        max_line_bytes: int = DEFAULT_CLIENT_MAX_LINE_BYTES,
        notification_buffer: int = 1024,
        on_notification: NotificationCallback | None = None,
    ) -> RpcClient:
        """Connect to a Unix socket; raise ``LinkError`` (``LinkTimeoutError``) on failure."""
        path_str = os.fspath(path)
        try:
            reader, writer = await asyncio.wait_for(
                asyncio.open_unix_connection(path_str, limit=max_line_bytes), timeout
            )
        except TimeoutError as exc:
            raise LinkTimeoutError(f"connecting to {path_str} timed out after {timeout} s") from exc
        except OSError as exc:
            raise LinkError(
                f"cannot connect to {path_str}: {exc.strerror or exc} (is the server running?)"
            ) from exc
        return cls(
            reader,
            writer,
            notification_buffer=notification_buffer,
            on_notification=on_notification,
            name=path_str,
        )

    @classmethod
    async def connect_tcp(
        cls,
        host: str,
        port: int,
        *,
        timeout: float = DEFAULT_CALL_TIMEOUT_S,  # noqa: ASYNC109 - the documented API
        max_line_bytes: int = DEFAULT_CLIENT_MAX_LINE_BYTES,
        notification_buffer: int = 1024,
        on_notification: NotificationCallback | None = None,
    ) -> RpcClient:
        """Connect over TCP; raise ``LinkError`` (``LinkTimeoutError``) on failure."""
        try:
            reader, writer = await asyncio.wait_for(
                asyncio.open_connection(host, port, limit=max_line_bytes), timeout
            )
        except TimeoutError as exc:
            raise LinkTimeoutError(
                f"connecting to {host}:{port} timed out after {timeout} s"
            ) from exc
        except OSError as exc:
            raise LinkError(f"cannot connect to {host}:{port}: {exc.strerror or exc}") from exc
        return cls(
            reader,
            writer,
            notification_buffer=notification_buffer,
            on_notification=on_notification,
            name=f"{host}:{port}",
        )

    @property
    def closed(self) -> bool:
        """Whether the connection is closed (calls raise ``LinkError``)."""
        return self._closed

    @property
    def pending_calls(self) -> int:
        """Number of calls waiting for their response."""
        return len(self._pending)

    def _check_open(self) -> None:
        if self._closed:
            raise self._close_error or LinkError(f"connection to {self.name} is closed")

    async def _write(self, line: bytes) -> None:
        self._check_open()
        try:
            self._writer.write(line)
            await self._writer.drain()
        except (ConnectionError, OSError) as exc:
            raise LinkError(f"connection to {self.name} lost while writing: {exc}") from exc

    async def call(
        self,
        method: str,
        params: object = None,
        *,
        timeout: float = DEFAULT_CALL_TIMEOUT_S,  # noqa: ASYNC109 - the documented API
    ) -> Any:
        """Call ``method`` and return its result.

        Raises ``ApiError`` for an error response, ``LinkTimeoutError`` when no answer comes
        within ``timeout`` seconds, ``LinkError`` when the connection is lost, and
        ``LocalProtocolError`` when ``params`` cannot be encoded (e.g. NaN).
        """
        self._check_open()
        request_id = next(self._ids)
        line = encode_request(request_id, method, params)
        future: asyncio.Future[SuccessResponse | ErrorResponse] = (
            asyncio.get_running_loop().create_future()
        )
        self._pending[request_id] = future
        try:
            async with asyncio.timeout(timeout):
                await self._write(line)
                response = await future
        except TimeoutError as exc:
            raise LinkTimeoutError(
                f"no answer to {method!r} from {self.name} within {timeout} s"
            ) from exc
        finally:
            self._pending.pop(request_id, None)
        if isinstance(response, ErrorResponse):
            err = response.error
            raise ApiError(err.code, err.message, err.data)
        return response.result

    async def notify(
        self,
        method: str,
        params: object = None,
        *,
        timeout: float = DEFAULT_CALL_TIMEOUT_S,  # noqa: ASYNC109 - the documented API
    ) -> None:
        """Send a notification (no answer is ever sent back, not even an error)."""
        line = encode_notification(method, params)
        try:
            async with asyncio.timeout(timeout):
                await self._write(line)
        except TimeoutError as exc:
            raise LinkTimeoutError(f"sending {method!r} to {self.name} timed out") from exc

    async def notifications(self) -> AsyncIterator[Notification]:
        """Yield server notifications until the connection closes (one consumer at a time)."""
        while True:
            if self._closed and self._notifications.empty():
                return
            item = await self._notifications.get()
            if item is None:
                return
            yield item

    def _deliver(self, notification: Notification) -> None:
        if self._on_notification is not None:
            try:
                self._on_notification(notification)
            except Exception:
                log.exception("rpc notification callback failed", method=notification.method)
        if self._notifications.full():
            self._notifications.get_nowait()
            self.dropped_notifications += 1
        self._notifications.put_nowait(notification)

    async def _read_loop(self) -> None:
        error: CablectlError | None = None
        try:
            while True:
                try:
                    line = await self._reader.readuntil(b"\n")
                except asyncio.IncompleteReadError as exc:
                    if exc.partial.strip():
                        self._handle_line(exc.partial)
                    break
                except asyncio.LimitOverrunError as exc:
                    error = RemoteProtocolError(f"{self.name} sent a line over the client limit")
                    raise error from exc
                if line.strip():
                    self._handle_line(line)
        except RemoteProtocolError as exc:
            error = exc
            log.warning("rpc client closing: protocol error", peer=self.name, error=str(exc))
        except (ConnectionError, OSError) as exc:
            error = LinkError(f"connection to {self.name} lost: {exc}")
        finally:
            if error is None:
                reason = f"connection to {self.name} closed by the server"
                if self._last_unmatched_error is not None:
                    err = self._last_unmatched_error.error
                    reason += f" after error [{err.code}] {err.message}"
                error = LinkError(reason)
            self._shut(error)

    def _handle_line(self, line: bytes) -> None:
        message = parse_server_message(line)
        if isinstance(message, Notification):
            self._deliver(message)
            return
        future = self._pending.get(message.id) if isinstance(message.id, int) else None
        if future is None:
            if isinstance(message, ErrorResponse):
                self._last_unmatched_error = message
                log.warning(
                    "rpc error response without a matching call",
                    peer=self.name,
                    id=message.id,
                    code=message.error.code,
                    error=message.error.message,
                )
            else:
                log.debug("rpc late or unknown response dropped", peer=self.name, id=message.id)
            return
        if not future.done():
            future.set_result(message)

    def _shut(self, error: CablectlError) -> None:
        if self._closed:
            return
        self._closed = True
        self._close_error = error
        for future in self._pending.values():
            if not future.done():
                future.set_exception(error)
                future.exception()  # mark retrieved: a cancelled caller must not warn later
        if self._notifications.full():
            self._notifications.get_nowait()
        self._notifications.put_nowait(None)
        self._writer.close()

    async def close(self, wait_s: float = 1.0) -> None:
        """Close the connection; pending calls fail with ``LinkError``. Idempotent."""
        self._shut(LinkError(f"connection to {self.name} closed by the client"))
        self._reader_task.cancel()
        with contextlib.suppress(TimeoutError, asyncio.CancelledError, ConnectionError, OSError):
            await asyncio.wait_for(self._writer.wait_closed(), wait_s)
        with contextlib.suppress(TimeoutError, asyncio.CancelledError):
            await asyncio.wait_for(self._reader_task, wait_s)

    async def __aenter__(self) -> RpcClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()


def call_sync(
    path: str | os.PathLike[str],
    method: str,
    params: object = None,
    *,
    timeout: float = DEFAULT_CALL_TIMEOUT_S,
) -> Any:
    """Connect, call one method and close, from synchronous code (CLIs); raises like ``call``."""

    async def once() -> Any:
        client = await RpcClient.connect_unix(path, timeout=timeout)
        try:
            return await client.call(method, params, timeout=timeout)
        finally:
            await client.close()

    return asyncio.run(once())
