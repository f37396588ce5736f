"""The client commands against a running daemon (subprocesses, as a user types them)."""

from __future__ import annotations

import asyncio
import json
import sys

import pytest
from daemon_rig import Rig


async def cablectl(*args: str, timeout: float = 30.0) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "cablectl",
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout)
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


async def test_status_move_watch_estop_reset(rig: Rig) -> None:
    sock = ("--socket", rig.daemon.socket_path)
    code, out, _ = await cablectl("status", "--json", *sock)
    assert code == 0
    status = json.loads(out)
    assert status["link"]["state"] == "ready"
    # rods at mid-stroke; the uncalibrated SoftPots of the built robot read them off by up to
    # 3 % gain x 75 mm + 1.03 x 2 mm mounting + 1.5 mm nonlinearity = 5.8 mm
    assert [a["measured_mm"] for a in status["axes"]] == pytest.approx([200] * 3 + [420] * 3, abs=6)

    code, out, _ = await cablectl("status", *sock)
    assert code == 0
    assert "link: ready" in out

    target = ["199", "201", "200", "420", "420", "420"]
    code, out, _ = await cablectl("move", "--lengths-mm", *target, "--no-wait", *sock)
    assert code == 0, out
    assert json.loads(out.splitlines()[0])["lengths_mm"] == [float(v) for v in target]

    code, out, _ = await cablectl("watch", "--rate-hz", "20", "--count", "3", *sock)
    assert code == 0
    assert out.count("axis  target_mm") == 3

    code, out, _ = await cablectl("estop", *sock)
    assert code == 0
    assert json.loads(out)["estopped"] is True
    assert json.loads(out)["via"] == "stop_socket"  # the real-time process's own socket
    code, _, err = await cablectl("move", "--arc", "0", "0", "0", "0", *sock)
    assert code == 1
    assert "-32002" in err  # REJECTED while latched
    code, out, _ = await cablectl("reset", *sock)
    assert code == 0
    code, out, _ = await cablectl("move", "--arc", "0", "0", "0", "0", "--timeout", "30", *sock)
    assert code == 0, out


async def test_client_without_daemon_fails_clearly(tmp_path: object) -> None:
    code, _, err = await cablectl("status", "--socket", "/tmp/cablectl-no-such.sock")
    assert code == 1
    assert "is the server running" in err
