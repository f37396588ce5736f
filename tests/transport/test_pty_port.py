"""The pty transport, with pyserial on the host side as the daemon uses it."""

from __future__ import annotations

import asyncio
import os
import stat
import termios

import pytest
import serial
import serial_asyncio

from cablectl.errors import LinkError
from cablectl.transport import ByteStream
from cablectl.transport.pty import TIOCPKT_FLUSHREAD, PtyPort


async def test_slave_is_a_raw_char_device_and_bytes_flow_both_ways() -> None:
    port = PtyPort()
    try:
        assert stat.S_ISCHR(os.stat(port.slave_path).st_mode)
        stream = port.stream()
        assert isinstance(stream, ByteStream)
        flushes: list[int] = []
        stream.on_flush = flushes.append
        reader, writer = await serial_asyncio.open_serial_connection(
            url=port.slave_path, baudrate=250000
        )
        await asyncio.sleep(0.02)
        assert flushes
        assert flushes[0] & TIOCPKT_FLUSHREAD  # pyserial's open flushes input: a "DTR reset"
        writer.write(b"\x06\x00\x05\x00\x00\x7e")
        got = b""
        async with asyncio.timeout(2):
            while len(got) < 6:
                got += await stream.read()
        assert got == b"\x06\x00\x05\x00\x00\x7e"
        stream.write(bytes(range(256)))  # raw: no byte is translated or swallowed
        echo = await asyncio.wait_for(reader.readexactly(256), 2)
        assert echo == bytes(range(256))
        writer.close()
    finally:
        port.close()


def test_raw_mode_on_the_slave() -> None:
    port = PtyPort()
    try:
        fd = os.open(port.slave_path, os.O_RDWR | os.O_NOCTTY)
        try:
            attrs = termios.tcgetattr(fd)
            lflag = attrs[3]
            assert not lflag & (termios.ECHO | termios.ICANON | termios.ISIG)
        finally:
            os.close(fd)
    finally:
        port.close()


async def test_unplug_fails_host_reads_and_reopen_of_the_old_path() -> None:
    port = PtyPort()
    stream = port.stream()
    path = port.slave_path
    reader, writer = await serial_asyncio.open_serial_connection(url=path, baudrate=250000)
    pending = asyncio.create_task(reader.read(100))
    await asyncio.sleep(0.02)
    await stream.close()  # unplug
    with pytest.raises(serial.SerialException):
        await asyncio.wait_for(pending, 2)
    assert stream.is_closed
    assert port.closed
    with pytest.raises(LinkError):
        await stream.read()
    with pytest.raises(LinkError):
        stream.write(b"x")
    writer.close()
    assert not await asyncio.to_thread(os.path.exists, path)
    with pytest.raises(serial.SerialException):
        serial.Serial(path, 250000)


async def test_unread_output_is_bounded_and_flushed_by_the_host_open() -> None:
    port = PtyPort()
    try:
        stream = port.stream()
        for _ in range(200):
            stream.write(b"x" * 1000)  # nobody has the port open: fills the tty, then drops
        await asyncio.sleep(0.01)
        assert stream.tx_dropped > 0
        reader, writer = await serial_asyncio.open_serial_connection(
            url=port.slave_path, baudrate=250000
        )
        await asyncio.sleep(0.05)
        stream.write(b"fresh")
        got = await asyncio.wait_for(reader.read(100), 2)
        assert got == b"fresh"  # what waited before the open is gone, as on a real port
        writer.close()
    finally:
        port.close()
