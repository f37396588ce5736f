"""The test rig type shared by the daemon tests and their fixtures."""

from __future__ import annotations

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
