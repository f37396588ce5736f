"""The emulator and the daemon in one process, with the emulator's control socket.

Used by ``cablectl demo``, ``benchmarks/bench_calibration.py`` and the end-to-end tests:
the daemon opens the emulated board through a pty exactly like ``/dev/ttyACM0``; the
emulator's clock is the deterministic ``fast`` one in lockstep with the daemon (emulated
time runs as fast as the two keep up, each telemetry frame answered in the same emulated
instant), so minutes of robot time take seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import shutil
import tempfile
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass
from typing import Any

from cablectl.client import CablectlClient
from cablectl.daemon.app import Daemon
from cablectl.daemon.config import (
    ApiConfig,
    BoardSettings,
    DaemonConfig,
    LinkConfig,
    SafetyConfig,
)
from cablectl.emulator import ClockMode, Emulator, EmulatorParams
from cablectl.emulator.control import serve_control

__all__ = ["EmulatedRig", "emulated_rig", "link_config_for", "tip_errors_mm"]

#: How long the daemon hears nothing from a board on the FAST clock before it calls the link
#: lost, s. That board is this process's emulator, not a real-time device: a busy machine keeps
#: it off the CPU for a second or more at a time (two CPU-bound processes and three rigs on two
#: cores: 0.5 s silences cancelled moves), and emulated time then just waits. A hung board is
#: still seen (after this long, or at once when its watchdog reboots it and it says so).
FAST_TELEMETRY_TIMEOUT_S = 10.0


@dataclass(slots=True)
class EmulatedRig:
    """A running emulator + daemon + client."""

    emulator: Emulator[Any]
    daemon: Daemon
    client: CablectlClient
    control_socket: str
    workdir: str


def link_config_for(clock: ClockMode, **fields: Any) -> LinkConfig:
    """The daemon's link settings for an emulator on ``clock`` (``fields``: the rest).

    On the FAST clock emulated time is not physical time: a sample's age on the host clock
    means nothing (the stale-sample filter is off) and a silence on the host clock is the
    machine being busy rather than the board (:data:`FAST_TELEMETRY_TIMEOUT_S`).
    """
    if clock is ClockMode.FAST:
        fields.setdefault("max_sample_age_ms", 1e9)
        fields.setdefault("telemetry_timeout_s", FAST_TELEMETRY_TIMEOUT_S)
    return LinkConfig(**fields)


@contextlib.asynccontextmanager
async def emulated_rig(
    params: EmulatorParams,
    *,
    clock: ClockMode = ClockMode.FAST,
    soft_limit_margin_mm: float = 1.0,
    robot_file: str | None = None,
    safety: SafetyConfig | None = None,
) -> AsyncIterator[EmulatedRig]:
    """Start the emulator (pty + control socket) and the daemon on it; stop both after.

    The board's soft limits sit ``soft_limit_margin_mm`` inside the stroke (negative:
    outside); they are set in raw units from the calibration in force at connect time. The
    sweeps keep every rod 6.5 mm inside the nominal stroke, which covers what an
    uncalibrated SoftPot misreads. ``robot_file`` is the daemon's robot description (the
    emulator's is ``params.robot``: pass the same). The daemon's link settings are
    :func:`link_config_for`'s; ``safety``: its safety settings (default: the defaults).
    """
    workdir = tempfile.mkdtemp(prefix="cbl-", dir="/tmp")  # AF_UNIX paths are short
    link = os.path.join(workdir, "board")
    control = os.path.join(workdir, "ctl")
    lockstep = 1.0 if clock is ClockMode.FAST else None
    boards = 1 if params.robot is None else params.robot.board_count
    if boards > 1:  # a pty per board, one clock (Emulator.group)
        links = [link, *(f"{link}-{b}" for b in range(1, boards))]
        emulator = Emulator.group(params, links=links, clock=clock, lockstep_timeout_s=lockstep)
        ports: dict[str, Any] = {"ports": tuple(links)}
    else:
        emulator = Emulator.pty(params, link=link, clock=clock, lockstep_timeout_s=lockstep)
        ports = {"port": link}
    await emulator.start()
    server = await serve_control(control, emulator)
    config = DaemonConfig(
        robot_file=robot_file,
        link=link_config_for(clock, **ports),
        api=ApiConfig(socket=os.path.join(workdir, "api.sock")),
        board=BoardSettings(soft_limit_margin_mm=soft_limit_margin_mm),
        **({} if safety is None else {"safety": safety}),
    )
    daemon = Daemon(config)
    served = asyncio.create_task(daemon.run(), name="emulated-daemon")
    client: CablectlClient | None = None
    try:
        await daemon.wait_started()
        await daemon.wait_ready(15.0)
        client = await CablectlClient.connect(config.api.socket)
        yield EmulatedRig(emulator, daemon, client, control, workdir)
    finally:
        if client is not None:
            await client.close()
        daemon.request_stop()
        await asyncio.wait_for(served, 15.0)
        await server.aclose()
        await emulator.stop()
        shutil.rmtree(workdir, ignore_errors=True)


async def tip_errors_mm(rig: EmulatedRig, goals: Sequence[Sequence[float]]) -> list[float]:
    """``set_tip`` to each goal (m), settle 0.3 s of board time; |true tip - goal| (mm) each.

    Raises :class:`RuntimeError` if a move does not arrive.
    """
    from cablectl.calibration.procedures import Robot

    robot = Robot(rig.client)
    errors = []
    for goal in goals:
        await rig.client.set_tip(list(goal))
        if not (await rig.client.wait_until_arrived(120))["arrived"]:
            raise RuntimeError(f"set_tip {list(goal)} did not arrive")
        await robot.wait_board_s(0.3)
        errors.append(1e3 * math.dist(goal, rig.emulator.truth().tip_position_m))
    return errors
