"""asyncio JSON-RPC server on a Unix socket (or a loopback TCP port).

Per connection: a reader loop that parses lines and runs each request in its own task (so a
long ``move`` never delays a ``stop`` on the same connection; responses may come out of
order, matched by ``id``), and a writer task draining the client's bounded outgoing queue.

Decisions:

- A line longer than ``max_line_bytes`` (excluding ``\\n``) is answered with
  ``LINE_TOO_LONG`` (``id: null``) and the connection is then closed.
- At most ``max_inflight`` requests run per connection. A connection that pipelines more is
  not read from until one finishes (nor while its outgoing queue holds ``max_queue`` lines):
  every request is answered, in due course, and the socket's buffers push back on the client.
- At most ``max_clients`` connections at once, and at most ``max_clients_per_peer`` from one
  peer process (``SO_PEERCRED`` pid; Unix sockets); one more is answered ``SERVER_BUSY`` and
  closed.
- Fair accepting: at most ``accept_batch`` new connections are accepted per pass of the event
  loop (the rest wait in the kernel's listen queue), so that a connection storm cannot keep
  the loop from reading the connections already open.
- Notifications to a full queue are dropped and counted; a client whose socket accepts no
  data for ``drain_timeout`` seconds, or that lets its responses pile up, is disconnected.
- When a client half-closes (EOF), its in-flight requests get up to ``eof_grace`` seconds to
  answer before the connection closes. Handlers are not cancelled when a client leaves.
- :meth:`RpcServer.close` stops accepting, stops reading, gives in-flight handlers
  ``close_timeout`` seconds (then cancels them), flushes and closes every client and removes
  the socket file.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import os
import socket
import stat
import struct
from dataclasses import dataclass
from types import TracebackType
from typing import Final

import structlog

from cablectl.errors import ConfigError, UsageError
from cablectl.rpc.codec import (
    LINE_TOO_LONG,
    SERVER_BUSY,
    Batch,
    ErrorResponse,
    Notification,
    Request,
    encode_batch,
    encode_message,
    encode_notification,
    error_response,
    parse_line,
)
from cablectl.rpc.context import ClientContext, PeerCredentials, ServerStats
from cablectl.rpc.dispatcher import Dispatcher

log = structlog.get_logger(__name__)

DEFAULT_MAX_LINE_BYTES: Final = 65536
#: Longest path a Linux AF_UNIX socket address can hold (108 bytes including the NUL).
UNIX_PATH_MAX: Final = 107


#: Connections the kernel queues for the server before refusing (see ``accept_batch``).
LISTEN_BACKLOG = 128


@dataclass(frozen=True, slots=True)
class ServerConfig:
    """Limits and timeouts of a server (seconds, bytes, counts)."""

    max_line_bytes: int = DEFAULT_MAX_LINE_BYTES
    max_queue: int = 256
    max_inflight: int = 16
    max_clients: int = 256
    max_clients_per_peer: int = 64
    accept_batch: int = 8
    drain_timeout: float = 5.0
    close_timeout: float = 5.0
    eof_grace: float = 30.0

    def __post_init__(self) -> None:
        for name in (
            "max_line_bytes",
            "max_queue",
            "max_inflight",
            "max_clients",
            "max_clients_per_peer",
            "accept_batch",
        ):
            if getattr(self, name) < 1:
                raise UsageError(f"{name} must be >= 1")
        for name in ("drain_timeout", "close_timeout", "eof_grace"):
            if not getattr(self, name) > 0:
                raise UsageError(f"{name} must be > 0")


def _peer_credentials(writer: asyncio.StreamWriter) -> PeerCredentials | None:
    sock = writer.get_extra_info("socket")
    if sock is None or sock.family != socket.AF_UNIX or not hasattr(socket, "SO_PEERCRED"):
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    except OSError:
        return None
    pid, uid, gid = struct.unpack("3i", raw)
    return PeerCredentials(pid=pid, uid=uid, gid=gid)


class RpcServer:
    """A running server; use as ``async with`` or call :meth:`close` + :meth:`wait_closed`."""

    def __init__(
        self, dispatcher: Dispatcher, config: ServerConfig, *, unix_path: str | None = None
    ) -> None:
        self.dispatcher = dispatcher
        self.config = config
        self.stats = ServerStats()
        self.unix_path = unix_path
        self._unix_inode: int | None = None
        self._listener: asyncio.Server | None = None
        self._clients: set[ClientContext] = set()
        self._per_peer: dict[int, int] = {}
        self._streams: dict[ClientContext, tuple[asyncio.StreamReader, asyncio.StreamWriter]] = {}
        self._connection_tasks: set[asyncio.Task[None]] = set()
        self._closing = False
        self._close_task: asyncio.Task[None] | None = None
        self._closed = asyncio.Event()

    @property
    def clients(self) -> frozenset[ClientContext]:
        """The currently connected clients."""
        return frozenset(self._clients)

    @property
    def tcp_port(self) -> int | None:
        """The bound TCP port (e.g. after ``serve_tcp(..., port=0)``), None for a Unix socket."""
        if self._listener is None:
            return None
        for sock in self._listener.sockets:
            if sock.family in (socket.AF_INET, socket.AF_INET6):
                port: int = sock.getsockname()[1]
                return port
        return None

    def notify_all(self, method: str, params: object = None) -> int:
        """Queue one notification for every client (encoded once); return how many took it."""
        line = encode_notification(method, params)
        return sum(ctx.send_notification_line(line) for ctx in list(self._clients))

    async def _start(self, sock: socket.socket) -> None:
        if sock.family == socket.AF_UNIX:
            self._listener = await asyncio.start_unix_server(
                self._on_connect,
                sock=sock,
                limit=self.config.max_line_bytes,
                backlog=self.config.accept_batch,
            )
        else:
            self._listener = await asyncio.start_server(
                self._on_connect,
                sock=sock,
                limit=self.config.max_line_bytes,
                backlog=self.config.accept_batch,
            )
        # ``backlog`` above is also the number accepted per pass; the kernel's queue stays
        # long (a full one would make a non-blocking Unix connect fail with EAGAIN).
        sock.listen(LISTEN_BACKLOG)

    async def _on_connect(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._connection_tasks.add(task)
        try:
            await self._serve_client(reader, writer)
        finally:
            if task is not None:
                self._connection_tasks.discard(task)

    async def _serve_client(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        peer = _peer_credentials(writer)
        peername = writer.get_extra_info("peername")
        ctx = ClientContext(
            max_queue=self.config.max_queue,
            max_responses=self.config.max_inflight,
            peer=peer,
            peer_name=str(peername) if peername else "",
            stats=self.stats,
        )
        if self._closing:
            writer.close()
            return
        busy_reason = None
        if len(self._clients) >= self.config.max_clients:
            busy_reason = f"server busy: {self.config.max_clients} clients connected"
        elif peer is not None and self._per_peer.get(peer.pid, 0) >= (
            self.config.max_clients_per_peer
        ):
            busy_reason = (
                f"server busy: {self.config.max_clients_per_peer} connections from process "
                f"{peer.pid} already"
            )
        if busy_reason is not None:
            self.stats.error_responses += 1
            busy = error_response(None, SERVER_BUSY, busy_reason)
            with contextlib.suppress(ConnectionError, OSError):
                writer.write(encode_message(busy))
                writer.close()
            return
        if peer is not None:
            self._per_peer[peer.pid] = self._per_peer.get(peer.pid, 0) + 1
        self._clients.add(ctx)
        self._streams[ctx] = (reader, writer)
        self.stats.clients_connected += 1
        self.stats.clients_total += 1
        log.debug("rpc client connected", client=ctx.client_id, peer=str(peer or peername))
        writer_task = asyncio.create_task(ctx.run_writer(writer, self.config.drain_timeout))
        try:
            await self._read_loop(reader, ctx)
            if ctx.inflight and not ctx.closed:
                await self._wait_inflight(ctx, self.config.eof_grace)
        except (ConnectionError, OSError) as exc:
            ctx.close(f"read failed: {exc}")
        finally:
            ctx.close(
                ctx.close_reason
                or ("server shutting down" if self._closing else "client disconnected")
            )
            # The writer flushes, bounded by drain_timeout, then closes the transport.
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(writer_task), self.config.drain_timeout + 2.0)
            if not writer_task.done():
                writer_task.cancel()
                writer.transport.abort()
            self._clients.discard(ctx)
            if peer is not None:
                left = self._per_peer.pop(peer.pid, 1) - 1
                if left > 0:
                    self._per_peer[peer.pid] = left
            self._streams.pop(ctx, None)
            self.stats.clients_connected -= 1
            await ctx.finalize()
            log.debug("rpc client disconnected", client=ctx.client_id, reason=ctx.close_reason)

    async def _wait_inflight(self, ctx: ClientContext, limit_s: float) -> None:
        tasks = set(ctx.inflight)
        if not tasks:
            return
        _done, pending = await asyncio.wait(tasks, timeout=limit_s)
        for task in pending:
            task.cancel()
        if pending:
            await asyncio.wait(pending, timeout=1.0)

    async def _read_loop(self, reader: asyncio.StreamReader, ctx: ClientContext) -> None:
        limit = self.config.max_line_bytes
        max_inflight, max_queue = self.config.max_inflight, self.config.max_queue
        while not ctx.closed and not self._closing:
            while (len(ctx.inflight) >= max_inflight or ctx.queued >= max_queue) and not (
                ctx.closed or self._closing
            ):
                ctx.capacity.clear()  # back-pressure: read on once a request is answered
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(ctx.capacity.wait(), 1.0)
            if ctx.closed or self._closing:
                return
            try:
                line = await reader.readuntil(b"\n")
            except asyncio.IncompleteReadError as exc:
                if exc.partial.strip() and not self._closing:
                    self._handle_line(exc.partial, ctx)
                return
            except asyncio.LimitOverrunError:
                ctx.send_response_line(
                    encode_message(
                        error_response(
                            None,
                            LINE_TOO_LONG,
                            f"line too long: the limit is {limit} bytes; closing the connection",
                        )
                    )
                )
                self.stats.error_responses += 1
                ctx.close("line too long")
                return
            if len(line) - 1 > limit:  # pragma: no cover - readuntil already enforces it
                ctx.close("line too long")
                return
            if line.strip():
                self._handle_line(line, ctx)

    def _handle_line(self, line: bytes, ctx: ClientContext) -> None:
        message = parse_line(line)
        if isinstance(message, Batch):
            task = asyncio.create_task(self._run_batch(message, ctx))
            ctx.inflight.add(task)
            task.add_done_callback(ctx.request_done)
            return
        if isinstance(message, ErrorResponse):
            self.stats.error_responses += 1
            ctx.send_response_line(self.dispatcher.encode_response(message))
            return
        if len(ctx.inflight) >= self.config.max_inflight:
            if isinstance(message, Request):
                self.stats.error_responses += 1
                ctx.send_response_line(
                    encode_message(
                        error_response(
                            message.id,
                            SERVER_BUSY,
                            f"server busy: {self.config.max_inflight} requests already in "
                            "flight on this connection",
                        )
                    )
                )
            return
        task = asyncio.create_task(self._run_one(message, ctx))
        ctx.inflight.add(task)
        task.add_done_callback(ctx.request_done)

    async def _run_one(self, message: Request | Notification, ctx: ClientContext) -> None:
        self.stats.requests += 1
        response = await self.dispatcher.dispatch(message, ctx)
        if response is None:
            return
        if isinstance(response, ErrorResponse):
            self.stats.error_responses += 1
        ctx.send_response_line(self.dispatcher.encode_response(response))

    async def _run_batch(self, batch: Batch, ctx: ClientContext) -> None:
        async def one(item: Request | Notification | ErrorResponse) -> bytes | None:
            if isinstance(item, ErrorResponse):
                self.stats.error_responses += 1
                return self.dispatcher.encode_response(item)
            self.stats.requests += 1
            response = await self.dispatcher.dispatch(item, ctx)
            if response is None:
                return None
            if isinstance(response, ErrorResponse):
                self.stats.error_responses += 1
            return self.dispatcher.encode_response(response)

        lines = await asyncio.gather(*(one(item) for item in batch.items))
        out = encode_batch([line for line in lines if line is not None])
        if out is not None:
            ctx.send_response_line(out)

    def close(self) -> None:
        """Start a graceful shutdown (idempotent); await :meth:`wait_closed` for its end."""
        if self._close_task is None:
            self._closing = True
            self._close_task = asyncio.get_running_loop().create_task(self._shutdown())

    async def _shutdown(self) -> None:
        try:
            if self._listener is not None:
                self._listener.close()
            for reader, writer in list(self._streams.values()):
                # Stop reading, then end each read loop; the normal EOF path takes over.
                writer.transport.pause_reading()  # type: ignore[attr-defined]
                if not reader.at_eof():
                    reader.feed_eof()
            clients = list(self._clients)
            inflight = {t for ctx in clients for t in ctx.inflight}
            if inflight:
                _done, pending = await asyncio.wait(inflight, timeout=self.config.close_timeout)
                for task in pending:
                    task.cancel()
                if pending:
                    await asyncio.wait(pending, timeout=1.0)
            for ctx in clients:
                ctx.close("server shutting down")
            if self._connection_tasks:
                await asyncio.wait(
                    set(self._connection_tasks), timeout=self.config.drain_timeout + 3.0
                )
            if self._listener is not None:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._listener.wait_closed(), 1.0)
            self._remove_socket_file()
        finally:
            self._closed.set()

    def _remove_socket_file(self) -> None:
        if self.unix_path is None or self._unix_inode is None:
            return
        try:
            st = os.lstat(self.unix_path)
            if st.st_ino == self._unix_inode and stat.S_ISSOCK(st.st_mode):
                os.unlink(self.unix_path)
        except FileNotFoundError:
            pass

    async def wait_closed(self) -> None:
        """Wait until :meth:`close` has finished."""
        await self._closed.wait()

    async def aclose(self) -> None:
        """Close and wait."""
        self.close()
        await self.wait_closed()

    async def __aenter__(self) -> RpcServer:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()


def _remove_stale_socket(path: str) -> None:
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        raise ConfigError(f"{path} exists and is not a socket; refusing to replace it")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(path)
    except ConnectionRefusedError:
        os.unlink(path)  # nobody listens: a leftover of a crashed server
        log.info("rpc removed stale socket", path=path)
        return
    except FileNotFoundError:
        return
    except OSError as exc:
        raise ConfigError(f"cannot probe existing socket {path}: {exc}") from exc
    finally:
        probe.close()
    raise ConfigError(f"another server is already listening on {path}")


async def serve_socket(
    sock: socket.socket, dispatcher: Dispatcher, *, config: ServerConfig | None = None
) -> RpcServer:
    """Serve on an already bound socket (e.g. one passed by systemd socket activation)."""
    unix_path: str | None = None
    if sock.family == socket.AF_UNIX:
        name = sock.getsockname()
        unix_path = name if isinstance(name, str) and name else None
    server = RpcServer(dispatcher, config or ServerConfig(), unix_path=unix_path)
    await server._start(sock)
    return server


async def serve_unix(
    path: str | os.PathLike[str],
    dispatcher: Dispatcher,
    *,
    mode: int = 0o660,
    max_line_bytes: int = DEFAULT_MAX_LINE_BYTES,
    max_queue: int = 256,
    max_inflight: int = 16,
    drain_timeout: float = 5.0,
    close_timeout: float = 5.0,
    eof_grace: float = 30.0,
    max_clients: int = 256,
    max_clients_per_peer: int = 64,
    accept_batch: int = 8,
) -> RpcServer:
    """Listen on a Unix socket at ``path`` (a stale socket file is replaced; ``mode`` is set).

    Raises ``ConfigError`` if the path is too long, is not a socket, or a live server already
    listens there.
    """
    config = ServerConfig(
        max_line_bytes=max_line_bytes,
        max_queue=max_queue,
        max_inflight=max_inflight,
        drain_timeout=drain_timeout,
        close_timeout=close_timeout,
        eof_grace=eof_grace,
        max_clients=max_clients,
        max_clients_per_peer=max_clients_per_peer,
        accept_batch=accept_batch,
    )
    path_str = os.fspath(path)
    if len(os.fsencode(path_str)) > UNIX_PATH_MAX:
        raise ConfigError(
            f"socket path is {len(os.fsencode(path_str))} bytes, AF_UNIX allows {UNIX_PATH_MAX}: "
            f"{path_str}"
        )
    _remove_stale_socket(path_str)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.bind(path_str)
        # chmod before listen(): nobody can connect while the mode is still the umask's.
        os.chmod(path_str, mode)
        inode = os.lstat(path_str).st_ino
    except OSError as exc:
        sock.close()
        raise ConfigError(f"cannot bind {path_str}: {exc}") from exc
    server = RpcServer(dispatcher, config, unix_path=path_str)
    server._unix_inode = inode
    try:
        await server._start(sock)
    except BaseException:
        sock.close()
        server._remove_socket_file()
        raise
    log.info("rpc listening", path=path_str, mode=oct(mode))
    return server


async def serve_tcp(
    host: str,
    port: int,
    dispatcher: Dispatcher,
    *,
    max_line_bytes: int = DEFAULT_MAX_LINE_BYTES,
    max_queue: int = 256,
    max_inflight: int = 16,
    drain_timeout: float = 5.0,
    close_timeout: float = 5.0,
    eof_grace: float = 30.0,
) -> RpcServer:
    """Listen on a loopback TCP address only (``port=0`` picks a free one: see ``tcp_port``)."""
    if host != "localhost" and not ipaddress.ip_address(host).is_loopback:
        raise UsageError(f"serve_tcp only binds loopback addresses, not {host!r}")
    config = ServerConfig(
        max_line_bytes=max_line_bytes,
        max_queue=max_queue,
        max_inflight=max_inflight,
        drain_timeout=drain_timeout,
        close_timeout=close_timeout,
        eof_grace=eof_grace,
    )
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    bind_host = "127.0.0.1" if host == "localhost" else host
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((bind_host, port))
    except OSError as exc:
        sock.close()
        raise ConfigError(f"cannot bind {host}:{port}: {exc}") from exc
    server = RpcServer(dispatcher, config)
    await server._start(sock)
    log.info("rpc listening", host=bind_host, port=server.tcp_port)
    return server
