"""The socket pair between the API and the real-time process: state may be dropped, never queued."""

from __future__ import annotations

import asyncio
import socket

from cablectl.daemon.ipc import Channel, socket_pair


async def test_a_peer_behind_gets_every_command_but_no_stale_state() -> None:
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    got: list[object] = []
    sender = Channel(ours, lambda m: None, lambda: None)
    receiver = Channel(theirs, got.append, lambda: None)
    sender.start()
    try:
        sent = 0
        while sender.send(("command", sent)):  # until the socket is full: then it queues
            sent += 1
            if sender._queue:
                break
        assert sender._queue
        assert sender.send(("state", 0), droppable=True) is False
        assert sender.dropped == 1
        assert sender.send(("command", sent)) is True  # queued, not dropped
        receiver.start()  # the peer catches up: everything but the dropped state arrives
        for _ in range(200):
            if len(got) == sent + 1:
                break
            await asyncio.sleep(0.005)
        assert got == [("command", k) for k in range(sent + 1)]
    finally:
        sender.close()
        receiver.close()


async def test_a_message_larger_than_the_socket_buffers_crosses_whole() -> None:
    """A 10-minute trajectory's table is 5.8 MB: fragmented, reassembled (issue 19)."""
    ours, theirs = socket_pair()
    got: list[object] = []
    sender = Channel(ours, lambda m: None, lambda: None)
    receiver = Channel(theirs, got.append, lambda: None)
    sender.start()
    receiver.start()
    big = bytes(range(256)) * (6 * 1024 * 1024 // 256)
    try:
        assert sender.send(("table", big)) is True
        assert sender.send(("after", 1)) is True  # order kept behind the fragments
        for _ in range(2000):
            if len(got) == 2:
                break
            await asyncio.sleep(0.005)
        assert got == [("table", big), ("after", 1)]
        assert not sender.closed
        assert not receiver.closed
    finally:
        sender.close()
        receiver.close()
