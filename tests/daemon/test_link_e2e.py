"""The one connection state machine end to end: emulator on a pty, daemon in its processes."""

from __future__ import annotations

import asyncio
from typing import Any

from daemon_rig import Rig

from cablectl.protocol import ResetCause


async def _link(rig: Rig) -> dict[str, Any]:
    link: dict[str, Any] = (await rig.client.get_status())["link"]
    return link


async def test_a_reboot_older_than_the_handshake_timeout_is_handshaken_on_the_same_port(
    short_handshake_rig: Rig,
) -> None:
    rig = short_handshake_rig
    await asyncio.sleep(2.0)  # host time: the connection is older than its 1 s handshake timeout
    before = await _link(rig)
    assert (before["state"], before["connects"], before["reboots"]) == ("ready", 1, 0)
    rig.emulator.board.reset(rig.emulator.now(), ResetCause.BROWN_OUT)  # motor inrush
    link = before
    for _ in range(2000):  # up to 20 s of host time
        link = await _link(rig)
        if link["reboots"] == 1 and link["state"] == "ready":
            break
        await asyncio.sleep(0.01)
    await asyncio.sleep(1.5)  # longer than the handshake timeout: nothing reopens the port
    link = await _link(rig)
    assert link["state"] == "ready"
    assert link["reboots"] == 1
    assert link["connects"] == 1  # the same port: reopening would reset the Uno again
    assert link["last_reset_cause"] == "BROWN_OUT"  # the real cause, kept
    assert link["board_silences"] == 0
    assert rig.emulator.plugs == 1
