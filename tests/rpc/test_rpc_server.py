"""Server and client over real Unix sockets: every error path, notifications, slow clients."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import socket
import stat
import sys
import tempfile
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from cablectl.errors import (
    ApiError,
    ConfigError,
    LinkError,
    LinkTimeoutError,
    RemoteProtocolError,
    UsageError,
)
from cablectl.rpc import (
    ClientContext,
    Dispatcher,
    ErrorCode,
    NoParams,
    Notification,
    RpcClient,
    RpcError,
    RpcServer,
    ServerConfig,
    call_sync,
    serve_socket,
    serve_tcp,
    serve_unix,
)

T = 5.0  # upper bound of every wait inside a test, seconds


@pytest.fixture
def sock_path() -> Iterator[Path]:
    """A short socket path: AF_UNIX allows 107 bytes, pytest's tmp_path may be longer."""
    directory = Path(tempfile.mkdtemp(prefix="rpc", dir="/tmp"))
    try:
        yield directory / "s.sock"
    finally:
        shutil.rmtree(directory, ignore_errors=True)


class AddParams(BaseModel):
    a: float
    b: float = 0.0


class SleepParams(BaseModel):
    seconds: float
    tag: str = ""


class Subscribe(BaseModel):
    topic: str = "telemetry"


class App:
    """A small application on a dispatcher, recording what the server side saw."""

    def __init__(self) -> None:
        self.dispatcher = Dispatcher(default_timeout_s=T)
        self.subscribers: dict[int, ClientContext] = {}
        self.disconnected: list[int] = []
        self.gone = asyncio.Event()
        self.seen_ctx: ClientContext | None = None
        d = self.dispatcher

        @d.method("add")
        async def add(params: AddParams, ctx: ClientContext) -> float:
            return params.a + params.b

        @d.method("sleep")
        async def sleep(params: SleepParams, ctx: ClientContext) -> str:
            await asyncio.sleep(params.seconds)
            return params.tag

        @d.method("crash")
        async def crash(params: NoParams, ctx: ClientContext) -> None:
            raise RuntimeError("handler bug")

        @d.method("reject")
        async def reject(params: NoParams, ctx: ClientContext) -> None:
            raise RpcError(ErrorCode.REJECTED, "estop latched", {"estop": True})

        @d.method("whoami")
        async def whoami(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
            self.seen_ctx = ctx
            assert ctx.peer is not None
            return {"pid": ctx.peer.pid, "uid": ctx.peer.uid, "client": ctx.client_id}

        @d.method("subscribe")
        async def subscribe(params: Subscribe, ctx: ClientContext) -> bool:
            self.subscribers[ctx.client_id] = ctx

            async def left(c: ClientContext) -> None:
                self.subscribers.pop(c.client_id, None)
                self.disconnected.append(c.client_id)
                self.gone.set()

            ctx.on_disconnect(left)
            return True

    def publish(self, params: dict[str, Any]) -> list[bool]:
        return [ctx.notify("telemetry", params) for ctx in list(self.subscribers.values())]


@pytest.fixture
async def app() -> App:
    return App()


@pytest.fixture
async def server(app: App, sock_path: Path) -> AsyncIterator[RpcServer]:
    srv = await serve_unix(sock_path, app.dispatcher, close_timeout=1.0, drain_timeout=0.5)
    try:
        yield srv
    finally:
        await asyncio.wait_for(srv.aclose(), T + 5)


@pytest.fixture
async def client(server: RpcServer, sock_path: Path) -> AsyncIterator[RpcClient]:
    c = await RpcClient.connect_unix(sock_path, timeout=T)
    try:
        yield c
    finally:
        await c.close()


def _exists(path: Path) -> bool:
    return path.exists()


class Raw:
    """A hand-driven client: exact bytes in, lines out."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer

    @classmethod
    async def connect(cls, path: Path) -> Raw:
        reader, writer = await asyncio.wait_for(
            asyncio.open_unix_connection(str(path), limit=1 << 22), T
        )
        return cls(reader, writer)

    async def send(self, data: bytes) -> None:
        self.writer.write(data)
        await asyncio.wait_for(self.writer.drain(), T)

    async def line(self) -> dict[str, Any]:
        raw = await asyncio.wait_for(self.reader.readline(), T)
        assert raw.endswith(b"\n"), raw
        result: dict[str, Any] = json.loads(raw)
        return result

    async def at_eof(self) -> bool:
        return await asyncio.wait_for(self.reader.read(), T) == b""

    async def close(self) -> None:
        self.writer.close()
        with contextlib.suppress(ConnectionError, OSError):
            await asyncio.wait_for(self.writer.wait_closed(), T)


# --- basics ---------------------------------------------------------------------------------


async def test_call_and_api_errors(client: RpcClient) -> None:
    assert await client.call("add", {"a": 2, "b": 3}) == 5
    assert await client.call("add", [2, 3]) == 5
    with pytest.raises(ApiError) as info:
        await client.call("no.such.method")
    assert info.value.code == ErrorCode.METHOD_NOT_FOUND
    with pytest.raises(ApiError) as info:
        await client.call("add", {"a": "two"})
    assert info.value.code == ErrorCode.INVALID_PARAMS
    assert isinstance(info.value.data, dict)
    assert info.value.data["errors"][0]["loc"] == "a"
    with pytest.raises(ApiError) as info:
        await client.call("reject")
    assert (info.value.code, info.value.message, info.value.data) == (
        ErrorCode.REJECTED,
        "estop latched",
        {"estop": True},
    )


async def test_handler_crash_keeps_the_server_serving(client: RpcClient, sock_path: Path) -> None:
    with pytest.raises(ApiError) as info:
        await client.call("crash")
    assert info.value.code == ErrorCode.INTERNAL_ERROR
    assert await client.call("add", {"a": 1}) == 1
    async with await RpcClient.connect_unix(sock_path) as other:
        assert await other.call("add", {"a": 7}) == 7


async def test_socket_mode_and_peer_credentials(
    client: RpcClient, sock_path: Path, app: App
) -> None:
    assert stat.S_IMODE(os.stat(sock_path).st_mode) == 0o660
    who = await client.call("whoami")
    assert who["pid"] == os.getpid()
    assert who["uid"] == os.getuid()


async def test_custom_mode(app: App, sock_path: Path) -> None:
    async with await serve_unix(sock_path, app.dispatcher, mode=0o600):
        assert stat.S_IMODE(os.stat(sock_path).st_mode) == 0o600
    assert not _exists(sock_path)


# --- raw protocol errors ----------------------------------------------------------------------


async def test_raw_error_paths(server: RpcServer, sock_path: Path) -> None:
    raw = await Raw.connect(sock_path)
    try:
        await raw.send(b"this is not json\n")
        resp = await raw.line()
        assert resp["error"]["code"] == ErrorCode.PARSE_ERROR
        assert resp["id"] is None
        await raw.send(b"[]\n")
        assert (await raw.line())["error"]["code"] == ErrorCode.INVALID_REQUEST
        await raw.send(b'{"jsonrpc":"2.0","method":"add","id":{"x":1}}\n')
        assert (await raw.line())["error"]["code"] == ErrorCode.INVALID_REQUEST
        await raw.send(b'{"jsonrpc":"2.0","method":"add","params":{"a":NaN},"id":2}\n')
        resp = await raw.line()
        assert resp == {
            "jsonrpc": "2.0",
            "error": {
                "code": ErrorCode.INVALID_PARAMS,
                "message": resp["error"]["message"],
                "data": {
                    "errors": [
                        {"loc": "a", "msg": "NaN and Infinity are not allowed", "type": "finite"}
                    ]
                },
            },
            "id": 2,
        }
        await raw.send(b'{"jsonrpc":"2.0","method":"add","params":{"a":-Infinity},"id":3}\n')
        assert (await raw.line())["error"]["code"] == ErrorCode.INVALID_PARAMS
        # Blank lines and CRLF endings are tolerated; a notification is never answered.
        await raw.send(b'\n  \r\n{"jsonrpc":"2.0","method":"add","params":{"a":NaN}}\n')
        await raw.send(b'{"jsonrpc":"2.0","method":"add","params":{"a":1},"id":4}\r\n')
        assert await raw.line() == {"jsonrpc": "2.0", "result": 1.0, "id": 4}
    finally:
        await raw.close()


async def test_line_length_limit(app: App, sock_path: Path) -> None:
    limit = 1024
    async with await serve_unix(sock_path, app.dispatcher, max_line_bytes=limit):
        head = b'{"jsonrpc":"2.0","method":"add","params":{"a":1,"pad":"'
        tail = b'"},"id":1}'
        exact = head + b"x" * (limit - len(head) - len(tail)) + tail
        assert len(exact) == limit
        raw = await Raw.connect(sock_path)
        try:
            # A line of exactly the limit passes validation of length; "pad" is an unknown
            # field, so AddParams (extra ignored) still adds up.
            await raw.send(exact + b"\n")
            assert (await raw.line())["result"] == 1
            too_long = head + b"x" * (limit - len(head) - len(tail) + 1) + tail
            await raw.send(too_long + b"\n")
            resp = await raw.line()
            assert resp["error"]["code"] == ErrorCode.LINE_TOO_LONG
            assert resp["id"] is None
            assert await raw.at_eof()
        finally:
            await raw.close()
        # A line that never ends is cut off the same way, and the server still serves.
        raw = await Raw.connect(sock_path)
        try:
            await raw.send(b"x" * (limit * 8))
            assert (await raw.line())["error"]["code"] == ErrorCode.LINE_TOO_LONG
            assert await raw.at_eof()
        finally:
            await raw.close()
        async with await RpcClient.connect_unix(sock_path) as c:
            assert await c.call("add", {"a": 2}) == 2


async def test_half_closed_client_still_gets_its_answer(server: RpcServer, sock_path: Path) -> None:
    raw = await Raw.connect(sock_path)
    try:
        await raw.send(b'{"jsonrpc":"2.0","method":"sleep","params":{"seconds":0.1,"tag":"t"},')
        await raw.send(b'"id":"h"}')  # no trailing newline: EOF ends the line
        raw.writer.write_eof()
        assert await raw.line() == {"jsonrpc": "2.0", "result": "t", "id": "h"}
        assert await raw.at_eof()
    finally:
        await raw.close()


async def test_requests_beyond_max_inflight_wait_and_are_all_answered(
    app: App, sock_path: Path
) -> None:
    async with (
        await serve_unix(sock_path, app.dispatcher, max_inflight=2),
        await RpcClient.connect_unix(sock_path) as c,
    ):
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        calls = [c.call("sleep", {"seconds": 0.2, "tag": str(i)}) for i in range(5)]
        results = await asyncio.gather(*calls)
        assert sorted(results) == ["0", "1", "2", "3", "4"]
        # Two at a time: the server read the later requests only as earlier ones finished.
        assert loop.time() - t0 >= 0.55


async def test_400_pipelined_requests_on_one_connection_all_answered(
    server: RpcServer, sock_path: Path
) -> None:
    raw = await Raw.connect(sock_path)
    try:
        lines = b"".join(
            b'{"jsonrpc":"2.0","method":"add","params":{"a":%d},"id":%d}\n' % (i, i)
            for i in range(400)
        )
        raw.writer.write(lines)
        await raw.writer.drain()
        answers = [await raw.line() for _ in range(400)]
        assert sorted(a["id"] for a in answers) == list(range(400))
        assert all("result" in a for a in answers)
    finally:
        await raw.close()


async def test_a_batch_is_answered_with_an_array(server: RpcServer, sock_path: Path) -> None:
    raw = await Raw.connect(sock_path)
    try:
        await raw.send(
            b'[{"jsonrpc":"2.0","method":"add","params":{"a":1},"id":1},'
            b'{"jsonrpc":"2.0","method":"add","params":{"a":2}},'
            b'{"jsonrpc":"2.0","method":"nope","id":"x"},'
            b'{"foo":1}]\n'
        )
        line = await asyncio.wait_for(raw.reader.readline(), T)
        answers = json.loads(line)
        assert isinstance(answers, list)
        by_id = {a["id"]: a for a in answers}
        assert by_id[1]["result"] == 1
        assert by_id["x"]["error"]["code"] == ErrorCode.METHOD_NOT_FOUND
        assert by_id[None]["error"]["code"] == ErrorCode.INVALID_REQUEST
        assert len(answers) == 3  # the notification gets no entry
        await raw.send(b'[{"jsonrpc":"2.0","method":"add","params":{"a":2}}]\n')
        await raw.send(b'{"jsonrpc":"2.0","method":"add","params":{"a":3},"id":9}\n')
        assert (await raw.line())["id"] == 9  # a batch of notifications only: no answer
    finally:
        await raw.close()


async def test_lone_surrogate_string_id_is_answered(server: RpcServer, sock_path: Path) -> None:
    raw = await Raw.connect(sock_path)
    try:
        await raw.send(b'{"jsonrpc":"2.0","method":"add","params":{"a":1},"id":"\\ud800"}\n')
        answer = await raw.line()
        assert answer["id"] == "\ud800"
        assert answer["result"] == 1
        await raw.send(b'{"jsonrpc":"2.0","method":"add","params":{"a":2},"id":1}\n')
        assert (await raw.line())["result"] == 2  # the connection lives on
    finally:
        await raw.close()


async def test_clients_beyond_max_clients_get_server_busy(app: App, sock_path: Path) -> None:
    config = ServerConfig(max_clients=2)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.bind(str(sock_path))
    async with await serve_socket(sock, app.dispatcher, config=config):
        first = await RpcClient.connect_unix(sock_path)
        second = await RpcClient.connect_unix(sock_path)
        try:
            assert await first.call("add", {"a": 1}) == 1
            assert await second.call("add", {"a": 1}) == 1
            third = await Raw.connect(sock_path)
            try:
                reply = await third.line()
                assert reply["error"]["code"] == ErrorCode.SERVER_BUSY
                assert await third.at_eof()
            finally:
                await third.close()
        finally:
            await first.close()
            await second.close()


async def test_connections_beyond_the_per_peer_limit_get_server_busy_others_do_not(
    app: App, sock_path: Path
) -> None:
    """One process cannot take every connection (a storm); another process still gets in."""
    config = ServerConfig(max_clients=10, max_clients_per_peer=2)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.bind(str(sock_path))
    async with await serve_socket(sock, app.dispatcher, config=config):
        first = await RpcClient.connect_unix(sock_path)
        second = await RpcClient.connect_unix(sock_path)
        try:
            assert await second.call("add", {"a": 1}) == 1
            third = await Raw.connect(sock_path)
            try:
                reply = await third.line()
                assert reply["error"]["code"] == ErrorCode.SERVER_BUSY
                assert "connections from process" in reply["error"]["message"]
                assert await third.at_eof()
            finally:
                await third.close()
            other = await asyncio.create_subprocess_exec(
                sys.executable,
                "-c",
                "import socket, sys; s = socket.socket(socket.AF_UNIX); s.connect(sys.argv[1]);"
                ' s.sendall(b\'{"jsonrpc":"2.0","method":"add","params":'
                '{"a":1},"id":7}\\n\'); print(s.makefile().readline())',
                str(sock_path),
                stdout=asyncio.subprocess.PIPE,
            )
            out, _ = await asyncio.wait_for(other.communicate(), 30.0)
            assert json.loads(out)["result"] == 1  # another peer is served
        finally:
            await first.close()
            await second.close()
        for _ in range(200):  # the server sees the close
            fourth = await Raw.connect(sock_path)
            try:
                await fourth.send(b'{"jsonrpc":"2.0","method":"add","params":{"a":2},"id":1}\n')
                reply = await fourth.line()
            finally:
                await fourth.close()
            if "result" in reply:
                break
            await asyncio.sleep(0.01)
        assert reply["result"] == 2  # the count went down again


# --- concurrency and id matching ---------------------------------------------------------------


async def test_concurrent_calls_from_several_clients(server: RpcServer, sock_path: Path) -> None:
    clients = [await RpcClient.connect_unix(sock_path) for _ in range(5)]
    try:

        async def work(k: int, c: RpcClient) -> list[float]:
            return list(await asyncio.gather(*(c.call("add", {"a": k, "b": i}) for i in range(20))))

        results = await asyncio.wait_for(
            asyncio.gather(*(work(k, c) for k, c in enumerate(clients))), T
        )
        for k, got in enumerate(results):
            assert got == [k + i for i in range(20)]
        assert server.stats.clients_connected == 5
    finally:
        for c in clients:
            await c.close()


async def test_slow_request_does_not_hold_up_a_fast_one(client: RpcClient) -> None:
    order: list[str] = []

    async def call(seconds: float, tag: str) -> str:
        result: str = await client.call("sleep", {"seconds": seconds, "tag": tag})
        order.append(result)
        return result

    slow, fast = await asyncio.gather(call(0.3, "slow"), call(0.0, "fast"))
    assert (slow, fast) == ("slow", "fast")
    assert order == ["fast", "slow"]


async def test_client_matches_out_of_order_responses_by_id(sock_path: Path) -> None:
    """A hand-written server answers two requests in reverse order."""

    async def reverse(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        first = json.loads(await reader.readline())
        second = json.loads(await reader.readline())
        for req in (second, first):
            line = {"jsonrpc": "2.0", "result": req["params"]["v"] * 10, "id": req["id"]}
            writer.write(json.dumps(line).encode() + b"\n")
        # An answer nobody asked for is ignored by the client.
        writer.write(b'{"jsonrpc":"2.0","result":0,"id":999}\n')
        await writer.drain()
        await reader.read()
        writer.close()

    srv = await asyncio.start_unix_server(reverse, path=str(sock_path))
    try:
        async with await RpcClient.connect_unix(sock_path) as c:
            a = asyncio.create_task(c.call("m", {"v": 1}))
            await asyncio.sleep(0.01)
            b = asyncio.create_task(c.call("m", {"v": 2}))
            assert list(await asyncio.wait_for(asyncio.gather(a, b), T)) == [10, 20]
            assert c.pending_calls == 0
    finally:
        srv.close()
        await srv.wait_closed()


async def test_client_timeout_then_late_answer_is_ignored(client: RpcClient) -> None:
    with pytest.raises(LinkTimeoutError, match="sleep"):
        await client.call("sleep", {"seconds": 0.3, "tag": "late"}, timeout=0.05)
    assert client.pending_calls == 0
    await asyncio.sleep(0.35)  # the late answer arrives and is dropped
    assert await client.call("sleep", {"seconds": 0, "tag": "next"}) == "next"


async def test_connection_loss_fails_pending_calls(sock_path: Path) -> None:
    async def hang_up(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await reader.readline()
        writer.close()

    srv = await asyncio.start_unix_server(hang_up, path=str(sock_path))
    try:
        c = await RpcClient.connect_unix(sock_path)
        with pytest.raises(LinkError) as info:
            await c.call("anything", timeout=T)
        assert not isinstance(info.value, LinkTimeoutError)
        assert c.closed
        with pytest.raises(LinkError):
            await c.call("again")
        await c.close()
    finally:
        srv.close()
        await srv.wait_closed()


async def test_garbage_from_the_server_fails_pending_calls(sock_path: Path) -> None:
    async def babble(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await reader.readline()
        writer.write(b"<html>not json-rpc</html>\n")
        await writer.drain()
        await reader.read()
        writer.close()

    srv = await asyncio.start_unix_server(babble, path=str(sock_path))
    try:
        async with await RpcClient.connect_unix(sock_path) as c:
            with pytest.raises(RemoteProtocolError, match="unparsable"):
                await c.call("anything", timeout=T)
            assert c.closed
    finally:
        srv.close()
        await srv.wait_closed()


async def test_connect_errors(sock_path: Path) -> None:
    with pytest.raises(LinkError, match="cannot connect"):
        await RpcClient.connect_unix(sock_path, timeout=1.0)


async def test_call_sync_from_a_thread(server: RpcServer, sock_path: Path) -> None:
    assert await asyncio.to_thread(call_sync, sock_path, "add", {"a": 1, "b": 1}) == 2
    with pytest.raises(ApiError):
        await asyncio.to_thread(call_sync, sock_path, "nope")


# --- notifications, disconnects, slow clients --------------------------------------------------


async def test_notifications_reach_subscribers(
    app: App, server: RpcServer, sock_path: Path
) -> None:
    seen: list[Notification] = []
    c = await RpcClient.connect_unix(sock_path, on_notification=seen.append)
    try:
        assert await c.call("subscribe") is True
        assert app.publish({"t": 1}) == [True]
        assert server.notify_all("status", {"ok": True}) == 1
        stream = c.notifications()
        first = await asyncio.wait_for(anext(stream), T)
        second = await asyncio.wait_for(anext(stream), T)
        assert (first.method, first.params) == ("telemetry", {"t": 1})
        assert (second.method, second.params) == ("status", {"ok": True})
        assert [n.method for n in seen] == ["telemetry", "status"]
    finally:
        await c.close()
    # The iterator ends when the connection is closed.
    rest = [n async for n in c.notifications()]
    assert rest == []


async def test_disconnect_callback_ends_subscription(
    app: App, server: RpcServer, sock_path: Path
) -> None:
    c = await RpcClient.connect_unix(sock_path)
    await c.call("subscribe")
    (ctx,) = app.subscribers.values()
    await c.close()
    await asyncio.wait_for(app.gone.wait(), T)
    assert app.disconnected == [ctx.client_id]
    assert app.subscribers == {}
    await asyncio.wait_for(ctx.wait_closed(), T)
    assert ctx.notify("telemetry", {}) is False  # a closed client refuses quietly
    # Registering on a closed context still runs the callback.
    late = asyncio.Event()
    ctx.on_disconnect(lambda _c: late.set())
    await asyncio.wait_for(late.wait(), T)


async def test_client_that_never_reads_does_not_block_the_publisher(
    app: App, server: RpcServer, sock_path: Path
) -> None:
    # A plain socket that subscribes, reads the answer, then never reads again.
    loop = asyncio.get_running_loop()
    stuck = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stuck.setblocking(False)
    await asyncio.wait_for(loop.sock_connect(stuck, str(sock_path)), T)
    healthy = await RpcClient.connect_unix(sock_path)
    try:
        await loop.sock_sendall(stuck, b'{"jsonrpc":"2.0","method":"subscribe","id":1}\n')
        answer = await asyncio.wait_for(loop.sock_recv(stuck, 4096), T)
        assert json.loads(answer)["result"] is True
        (stuck_ctx,) = app.subscribers.values()
        assert await healthy.call("subscribe") is True
        payload = {"blob": "x" * 4096}
        sent = 0
        refused = 0

        async def publisher() -> None:
            nonlocal sent, refused
            for i in range(3000):  # ~12 MB: far beyond what socket buffers hold
                ok = stuck_ctx.notify("telemetry", payload)
                sent += ok
                refused += not ok
                if i % 50 == 0:
                    await asyncio.sleep(0)  # let the writer tasks run

        # Every notify() is a plain call that queues or drops; the loop finishes promptly
        # although the stuck client has not read a byte.
        await asyncio.wait_for(publisher(), T)
        assert sent > 0
        assert refused > 0
        assert stuck_ctx.dropped_notifications >= refused - 1  # the last may hit a closed ctx
        assert server.stats.notifications_dropped >= stuck_ctx.dropped_notifications
        # With no progress for drain_timeout (0.5 s) the stuck client is disconnected ...
        await asyncio.wait_for(stuck_ctx.wait_closed(), T)
        assert "too slow" in stuck_ctx.close_reason or "overflow" in stuck_ctx.close_reason
        assert server.stats.clients_disconnected_slow == 1
        # ... while the healthy client was served all along and still is.
        assert await healthy.call("add", {"a": 3}) == 3
    finally:
        stuck.close()
        await healthy.close()


async def test_client_notification_buffer_drops_oldest(
    app: App, server: RpcServer, sock_path: Path
) -> None:
    async with await RpcClient.connect_unix(sock_path, notification_buffer=3) as c:
        await c.call("subscribe")
        for i in range(10):
            app.publish({"i": i})
        await c.call("add", {"a": 0})  # responses follow the notifications on the wire
        stream = c.notifications()
        got = [(await asyncio.wait_for(anext(stream), T)).params for _ in range(3)]
        assert got == [{"i": 7}, {"i": 8}, {"i": 9}]
        assert c.dropped_notifications == 7


# --- lifecycle -------------------------------------------------------------------------------


async def test_graceful_close_finishes_in_flight_calls(app: App, sock_path: Path) -> None:
    srv = await serve_unix(sock_path, app.dispatcher, close_timeout=2.0)
    c = await RpcClient.connect_unix(sock_path)
    call = asyncio.create_task(c.call("sleep", {"seconds": 0.2, "tag": "done"}))
    await asyncio.sleep(0.05)
    await asyncio.wait_for(srv.aclose(), T)
    assert await asyncio.wait_for(call, T) == "done"
    assert not _exists(sock_path)
    await asyncio.sleep(0)
    with pytest.raises(LinkError):
        await c.call("add", {"a": 1})
    await c.close()


async def test_close_cancels_handlers_that_overrun(app: App, sock_path: Path) -> None:
    srv = await serve_unix(sock_path, app.dispatcher, close_timeout=0.1)
    c = await RpcClient.connect_unix(sock_path)
    call = asyncio.create_task(c.call("sleep", {"seconds": 30}, timeout=T))
    await asyncio.sleep(0.05)
    await asyncio.wait_for(srv.aclose(), T)
    with pytest.raises(LinkError):
        await asyncio.wait_for(call, T)
    await c.close()


async def test_stale_socket_is_replaced_but_live_one_and_files_are_not(
    app: App, sock_path: Path
) -> None:
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(sock_path))
    stale.close()  # the file stays behind, nobody listens
    assert _exists(sock_path)
    async with await serve_unix(sock_path, app.dispatcher):
        async with await RpcClient.connect_unix(sock_path) as c:
            assert await c.call("add", {"a": 1}) == 1
        with pytest.raises(ConfigError, match="already listening"):
            await serve_unix(sock_path, app.dispatcher)
        async with await RpcClient.connect_unix(sock_path) as c:
            assert await c.call("add", {"a": 2}) == 2  # the live server was left alone
    regular = sock_path.with_name("file.sock")
    regular.write_text("keep me")
    with pytest.raises(ConfigError, match="not a socket"):
        await serve_unix(regular, app.dispatcher)
    assert regular.read_text() == "keep me"
    with pytest.raises(ConfigError, match="AF_UNIX"):
        await serve_unix("/tmp/" + "x" * 200, app.dispatcher)


async def test_tcp_loopback(app: App) -> None:
    with pytest.raises(UsageError):
        await serve_tcp("0.0.0.0", 0, app.dispatcher)
    async with await serve_tcp("127.0.0.1", 0, app.dispatcher) as srv:
        assert srv.tcp_port
        async with await RpcClient.connect_tcp("127.0.0.1", srv.tcp_port) as c:
            assert await c.call("add", {"a": 1, "b": 2}) == 3
