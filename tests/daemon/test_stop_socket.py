"""The real-time process's stop socket (issue 19, protocol.md §2.1a): estop without the API."""

from __future__ import annotations

import asyncio
import os
import threading
from typing import Any

import pytest
from daemon_rig import Rig

from cablectl.daemon.stopsocket import STOP_SOCKET_MAX_CLIENTS, stop_socket_path, urgent_call
from cablectl.errors import ApiError
from cablectl.protocol import StateFlag
from cablectl.rpc import ErrorCode, RpcClient


def test_the_stop_socket_sits_beside_the_api_socket() -> None:
    assert stop_socket_path("/run/cablectl/cablectl.sock") == "/run/cablectl/cablectl.stop.sock"
    assert stop_socket_path("/run/cablectl/arm2.sock") == "/run/cablectl/arm2.stop.sock"
    assert stop_socket_path("/tmp/x/api") == "/tmp/x/api.stop.sock"


async def test_estop_is_answered_and_sent_while_the_api_process_is_blocked(fast_rig: Rig) -> None:
    """The API process (this test's event loop) is blocked; the stop socket still answers."""
    api = fast_rig.daemon.socket_path
    result: list[dict[str, Any]] = []
    answered = threading.Event()

    def estop_from_another_process_s_view() -> None:
        result.append(asyncio.run(urgent_call(api, "estop")))
        answered.set()

    worker = threading.Thread(target=estop_from_another_process_s_view, daemon=True)
    worker.start()
    # Block the API process's loop (no await, on purpose) until the answer comes, at most 30 s.
    assert answered.wait(30.0), "estop was not answered while the API process was blocked"
    worker.join(5.0)
    written = result[0].pop("written_monotonic_s")
    assert isinstance(written, float)
    assert result[0] == {"estopped": True, "sent_to_board": True, "via": "stop_socket"}
    # The board latched it (the emulator reads its port again now that the loop runs).
    for _ in range(500):
        if fast_rig.emulator.board.stats()["flags"] & StateFlag.ESTOP:
            break
        await asyncio.sleep(0.01)
    stats = fast_rig.emulator.board.stats()
    assert stats["flags"] & StateFlag.ESTOP, stats
    for _ in range(500):
        status = await fast_rig.client.get_status()
        if status["estopped"]:
            break
        await asyncio.sleep(0.01)
    assert status["estopped"] is True
    with pytest.raises(ApiError) as refused:
        await fast_rig.client.set_arcs([(1.0, 0.0), (0.0, 0.0)])
    assert refused.value.code == ErrorCode.REJECTED


async def test_the_python_client_and_stop_use_the_stop_socket(fast_rig: Rig) -> None:
    stopped = await fast_rig.client.stop()
    assert stopped["via"] == "stop_socket"
    assert "stopping" in stopped
    estopped = await fast_rig.client.estop()
    assert estopped.pop("written_monotonic_s") > 0.0
    assert estopped == {"estopped": True, "sent_to_board": True, "via": "stop_socket"}
    assert (await fast_rig.client.reset())["estopped"] is False


async def test_the_stop_socket_serves_only_ping_estop_and_stop(fast_rig: Rig) -> None:
    client = await RpcClient.connect_unix(stop_socket_path(fast_rig.daemon.socket_path))
    try:
        assert (await client.call("ping"))["stop_socket"] is True
        for method in ("get_status", "reset", "set_arcs"):
            with pytest.raises(ApiError) as exc:
                await client.call(method)
            assert exc.value.code == ErrorCode.METHOD_NOT_FOUND
    finally:
        await client.close()


async def test_without_a_stop_socket_estop_falls_back_to_the_api(fast_rig: Rig) -> None:
    # A daemon of an older version: no stop socket (the path does not exist).
    client = await RpcClient.connect_unix(fast_rig.daemon.socket_path)
    try:
        missing = os.path.join(fast_rig.workdir, "old-daemon.sock")
        answer = await urgent_call(missing, "estop", fallback=client)
        assert answer["via"] == "api"
        assert answer["estopped"] is True
    finally:
        await client.close()


async def test_a_full_stop_socket_falls_back_to_the_api(fast_rig: Rig) -> None:
    """Eight idle connections hold every slot: the ninth is busy, estop goes via the API."""
    path = stop_socket_path(fast_rig.daemon.socket_path)
    holders = [await RpcClient.connect_unix(path) for _ in range(STOP_SOCKET_MAX_CLIENTS)]
    try:
        for holder in holders:
            assert (await holder.call("ping"))["stop_socket"] is True  # each one is in
        answer = await urgent_call(fast_rig.daemon.socket_path, "estop")
        assert answer["via"] == "api"
        assert answer["estopped"] is True
    finally:
        for holder in holders:
            await holder.close()
