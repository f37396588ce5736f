"""The test rig type shared by the daemon tests and their fixtures."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
from collections.abc import Callable
from dataclasses import dataclass

from cablectl.client import CablectlClient
from cablectl.daemon.app import Daemon
from cablectl.emulator import Emulator


@dataclass
class Rig:
    """A running emulator + daemon + connected client."""

    emulator: Emulator[str]
    daemon: Daemon
    client: CablectlClient
    workdir: str

    async def sleep_emulated(self, seconds: float) -> None:
        """Wait until ``seconds`` of emulated time have passed (not wall time).

        The emulator lets its time slip behind the wall clock when the machine cannot keep up
        (the firmware under simavr on a loaded machine): a wall-clock sleep would then cover
        less of the robot's time than the test means.
        """
        end = self.emulator.now() + seconds
        for _ in itertools.count():
            left = end - self.emulator.now()
            if left <= 0.0:
                return
            await asyncio.sleep(min(left, 0.01))  # about real time: seldom more than one wait


#: Starts a rig with config settings of the test's (the ``ideal_rig_with`` fixture).
RigFactory = Callable[..., contextlib.AbstractAsyncContextManager[Rig]]
