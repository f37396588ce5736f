"""Fixtures: an emulator on a pty and a daemon in-process that opens it like /dev/ttyACM0."""

from __future__ import annotations

import asyncio
import os
import shutil
import tempfile
from collections.abc import AsyncIterator

import pytest
from daemon_rig import Rig

from cablectl.client import CablectlClient
from cablectl.daemon.app import Daemon
from cablectl.daemon.config import ApiConfig, DaemonConfig, LinkConfig
from cablectl.emulator import BoardParams, ClockMode, Emulator, EmulatorParams


@pytest.fixture
async def rig() -> AsyncIterator[Rig]:
    """Real time: the emulator's clock is the wall clock."""
    async for r in _rig(ClockMode.REALTIME):
        yield r


@pytest.fixture
async def fast_rig() -> AsyncIterator[Rig]:
    """Deterministic: emulated time advances 1 ms per event-loop pass, whatever the host does.

    A stall of the host (a VM preempted for 100 ms) then stalls the robot as well, so timing
    figures measured on the board's clock do not depend on the machine's load.
    """
    async for r in _rig(ClockMode.FAST):
        yield r


async def _rig(clock: ClockMode) -> AsyncIterator[Rig]:
    # AF_UNIX paths are limited to 107 bytes: keep the directory short.
    workdir = tempfile.mkdtemp(prefix="cbl-", dir="/tmp")
    link = os.path.join(workdir, "board")
    params = EmulatorParams(seed=11, board=BoardParams(boot_delay_s=0.3))
    emulator = Emulator.pty(params, link=link, clock=clock)
    await emulator.start()
    config = DaemonConfig(
        link=LinkConfig(port=link, backoff_min_s=0.1, backoff_max_s=0.5),
        api=ApiConfig(socket=os.path.join(workdir, "api.sock")),
    )
    daemon = Daemon(config)
    served = asyncio.create_task(daemon.run())
    client: CablectlClient | None = None
    try:
        await daemon.wait_started()
        await daemon.wait_ready(10.0)
        client = await CablectlClient.connect(config.api.socket)
        yield Rig(emulator, daemon, client, workdir)
    finally:
        if client is not None:
            await client.close()
        daemon.request_stop()
        await asyncio.wait_for(served, 10.0)
        await emulator.stop()
        shutil.rmtree(workdir, ignore_errors=True)
