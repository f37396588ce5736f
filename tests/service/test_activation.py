"""Socket activation: a child gets a listening socket as fd 3, as systemd passes it."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

from cablectl.service.activation import listen_fds

CHILD = textwrap.dedent(
    """
    import asyncio, os
    from cablectl.rpc import ClientContext, Dispatcher, NoParams, serve_socket
    from cablectl.service import listen_fds

    d = Dispatcher()

    @d.method("pid")
    async def pid(p: NoParams, ctx: ClientContext) -> int:
        return os.getpid()

    async def main() -> None:
        (sock,) = listen_fds()
        assert "LISTEN_FDS" not in os.environ
        server = await serve_socket(sock, d)
        print("READY", flush=True)
        await asyncio.sleep(30)  # killed by the test

    asyncio.run(main())
    """
)


def test_serving_a_passed_socket() -> None:
    directory = Path(tempfile.mkdtemp(prefix="act", dir="/tmp"))
    path = str(directory / "s.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen()
    fd = listener.fileno()
    # Like systemd: move the socket to fd 3, set LISTEN_PID to the pid that exec keeps.
    launcher = (
        "import os, sys\n"
        f"os.dup2({fd}, 3)\n"
        f"os.close({fd})\n"
        "os.environ.update(LISTEN_PID=str(os.getpid()), LISTEN_FDS='1')\n"
        "os.execv(sys.executable, [sys.executable, '-c', sys.argv[1]])\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", launcher, CHILD],
        pass_fds=[fd],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    listener.close()
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "READY"
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
            c.settimeout(10)
            c.connect(path)
            c.sendall(b'{"jsonrpc":"2.0","method":"pid","id":1}\n')
            answer = c.makefile("rb").readline()
        assert answer == f'{{"jsonrpc":"2.0","result":{proc.pid},"id":1}}\n'.encode()
    finally:
        proc.kill()
        proc.communicate(timeout=10)
        shutil.rmtree(directory, ignore_errors=True)


def test_not_activated_or_for_another_process() -> None:
    assert listen_fds(env={}) == []
    env = {"LISTEN_PID": str(os.getpid() + 1), "LISTEN_FDS": "1", "LISTEN_FDNAMES": "api"}
    assert listen_fds(env=env) == []
    assert env == {}  # unset so that children do not inherit them
    env = {"LISTEN_PID": "x", "LISTEN_FDS": "1"}
    assert listen_fds(env=env, unset_environment=False) == []
    assert env == {"LISTEN_PID": "x", "LISTEN_FDS": "1"}
