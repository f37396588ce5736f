"""Fixtures: an emulator on a pty and a daemon in-process that opens it like /dev/ttyACM0."""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import tempfile
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from daemon_rig import Rig, RigFactory

from cablectl.calibration.emulated import link_config_for
from cablectl.client import CablectlClient
from cablectl.daemon.app import Daemon
from cablectl.daemon.config import ApiConfig, DaemonConfig
from cablectl.emulator import BoardModel, BoardParams, ClockMode, Emulator, EmulatorParams
from cablectl.emulator.group import build_boards, needs_pins
from cablectl.robot.description import RobotDescription

#: The board behind the pty: the Python model of the firmware, or the compiled firmware in
#: simavr (tests/fwbuild.py: skipped locally without avr-gcc/libsimavr, required in CI). Its
#: variants are in the slow tier (--full); in real time they first check that simavr keeps up.
BACKENDS = ("model", pytest.param("firmware", marks=pytest.mark.slow))

#: How long (wall) the FAST clock waits for the daemon's answer to each telemetry frame. A
#: busy machine can keep the daemon's real-time process off the CPU for a few hundred ms;
#: a host that stays silent costs this once (the emulator then stops waiting for it).
LOCKSTEP_PATIENCE_S = 1.0


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    """Which board the rig runs: ``model`` or ``firmware``."""
    name: str = request.param
    return name


def make_board(backend: str, params: EmulatorParams) -> BoardModel | None:
    """The board for ``backend`` (None: the Emulator's own model board)."""
    if backend == "model":
        return None
    from cablectl.emulator.simavr import SimavrBoard
    from fwbuild import firmware_backend

    elf, simrun = firmware_backend()
    return SimavrBoard(elf, params, powered=False, simrun=simrun)


@pytest.fixture
async def rig(backend: str) -> AsyncIterator[Rig]:
    """Real time: the emulator's clock is the wall clock."""
    async for r in _rig(ClockMode.REALTIME, backend=backend):
        yield r


@pytest.fixture
async def fast_rig(backend: str) -> AsyncIterator[Rig]:
    """Deterministic: emulated time advances 1 ms per event-loop pass, in lockstep with the host.

    After each telemetry frame the emulator waits for the daemon's answer before time goes on,
    so a stall of the host (a VM preempted for 100 ms, a pty delivering late) stalls the robot
    as well: timing figures on the board's clock do not depend on the machine's load.
    """
    async for r in _rig(ClockMode.FAST, lockstep_timeout_s=LOCKSTEP_PATIENCE_S, backend=backend):
        yield r


@pytest.fixture
async def short_handshake_rig() -> AsyncIterator[Rig]:
    """As ``fast_rig`` on the model board, with a 1 s handshake timeout (a connection soon
    older than it)."""
    async for r in _rig(ClockMode.FAST, lockstep_timeout_s=0.05, handshake_timeout_s=1.0):
        yield r


@pytest.fixture
async def ideal_fast_rig() -> AsyncIterator[Rig]:
    """As ``fast_rig``, on the robot as drawn (``EmulatorParams.ideal``: linear SoftPots)."""
    async for r in _rig(ClockMode.FAST, lockstep_timeout_s=LOCKSTEP_PATIENCE_S, ideal=True):
        yield r


@pytest.fixture
def ideal_rig_with() -> RigFactory:
    """``ideal_fast_rig`` started with the test's own config settings (``model_file=...``)."""

    def start(**fields: Any) -> contextlib.AbstractAsyncContextManager[Rig]:
        rig = contextlib.asynccontextmanager(_rig)
        return rig(ClockMode.FAST, LOCKSTEP_PATIENCE_S, ideal=True, config_fields=fields)

    return start


THREE_SEGMENTS = str(Path(__file__).resolve().parents[2] / "examples/robots/cablectl-3seg.toml")


@pytest.fixture
async def three_segment_rig() -> AsyncIterator[Rig]:
    """As ``ideal_fast_rig``, on the three-segment, nine-cable robot (a nine-channel board)."""
    async for r in _rig(
        ClockMode.FAST,
        lockstep_timeout_s=LOCKSTEP_PATIENCE_S,
        ideal=True,
        robot_file=THREE_SEGMENTS,
    ):
        yield r


MEGA = str(Path(__file__).resolve().parents[2] / "examples/robots/cablectl-3seg-mega.toml")
TWO_UNOS = str(Path(__file__).resolve().parents[2] / "examples/robots/cablectl-3seg-2uno.toml")


@pytest.fixture
async def mega_rig() -> AsyncIterator[Rig]:
    """The three-segment robot on one Mega 2560 (12 channels, 9 used), deterministic clock."""
    async for r in _rig(
        ClockMode.FAST, lockstep_timeout_s=LOCKSTEP_PATIENCE_S, ideal=True, robot_file=MEGA
    ):
        yield r


@pytest.fixture
async def two_uno_rig() -> AsyncIterator[Rig]:
    """The three-segment robot on two Unos (6 + 3 channels used), a pty each, deterministic
    clock (the emulator advances both boards together and waits for the daemon's answer to
    board 0's telemetry)."""
    async for r in _rig(
        ClockMode.FAST, lockstep_timeout_s=LOCKSTEP_PATIENCE_S, ideal=True, robot_file=TWO_UNOS
    ):
        yield r


@pytest.fixture
async def mega_firmware_rig() -> AsyncIterator[Rig]:
    """As ``mega_rig``, the board the Mega 2560 build of the sketch in simavr."""
    async for r in _rig(
        ClockMode.FAST,
        lockstep_timeout_s=LOCKSTEP_PATIENCE_S,
        backend="firmware",
        ideal=True,
        robot_file=MEGA,
    ):
        yield r


@pytest.fixture
async def two_uno_firmware_rig() -> AsyncIterator[Rig]:
    """As ``two_uno_rig``, each board the Uno build of the sketch in simavr (one simavr
    process per board, stepped together by the emulator's FAST clock)."""
    async for r in _rig(
        ClockMode.FAST,
        lockstep_timeout_s=LOCKSTEP_PATIENCE_S,
        backend="firmware",
        ideal=True,
        robot_file=TWO_UNOS,
    ):
        yield r


@pytest.fixture
async def two_uno_realtime_rig() -> AsyncIterator[Rig]:
    """The three-segment robot on two Unos in real time: their clocks (offset, drift) are the
    robot file's, so that the daemon's clock alignment is against physical time."""
    async for r in _rig(ClockMode.REALTIME, ideal=True, robot_file=TWO_UNOS):
        yield r


@pytest.fixture
async def two_uno_firmware_realtime_rig() -> AsyncIterator[Rig]:
    """As ``two_uno_realtime_rig``, each board the Uno build of the sketch in simavr, paced
    against the wall clock at its own rate (the robot file's clock offset and ppm)."""
    async for r in _rig(ClockMode.REALTIME, backend="firmware", ideal=True, robot_file=TWO_UNOS):
        yield r


_REALTIME_TEST_LAG_MS = 10.0


async def _require_real_time(emulator: Emulator[str]) -> None:
    """A real-time test on the firmware needs simavr to keep up: measure that first (one
    second of the emulator's own real-time factor and worst lag) and skip, saying so, when it
    does not."""
    seen = emulator.realtime.windows
    for _ in range(100):  # a whole window after the start-up (which the daemon, in this
        if emulator.realtime.windows > seen + 1:  # event loop, holds up): up to 2 s
            break
        await asyncio.sleep(0.05)
    factor = emulator.realtime.factor_last
    if factor is not None and factor < 0.99:
        pytest.skip(
            f"the firmware in simavr ran at {factor:.2f}x real time on this machine (busy): "
            "this test needs a board that keeps real time"
        )
    # A board on time on average can still fall behind for a moment (the OS woke its pacing
    # thread late); past two sample periods at 200 Hz the daemon takes its samples for stale,
    # and the test would fail for the machine's sake, not the code's.
    lags_ms = emulator.realtime.recent_lag_ms
    if lags_ms and lags_ms[-1] > _REALTIME_TEST_LAG_MS:
        pytest.skip(
            f"the firmware in simavr fell {lags_ms[-1]:.1f} ms behind real time on this machine "
            f"(busy; more than {_REALTIME_TEST_LAG_MS:.0f} ms, two sample periods): this test "
            "needs a board that keeps real time"
        )


async def _rig(
    clock: ClockMode,
    lockstep_timeout_s: float | None = None,
    backend: str = "model",
    *,
    ideal: bool = False,
    tick_s: float = 0.001,
    handshake_timeout_s: float = 5.0,
    robot_file: str | None = None,
    config_fields: dict[str, Any] | None = None,
) -> AsyncIterator[Rig]:
    # AF_UNIX paths are limited to 107 bytes: keep the directory short.
    workdir = tempfile.mkdtemp(prefix="cbl-", dir="/tmp")
    link = os.path.join(workdir, "board")
    make = EmulatorParams.ideal if ideal else EmulatorParams
    robot = None if robot_file is None else RobotDescription.from_toml(robot_file)
    params = make(seed=11, board=BoardParams(boot_delay_s=0.3), robot=robot)
    boards = 1 if robot is None else robot.board_count
    ports: dict[str, Any] = {"port": link}
    if boards > 1 or (robot is not None and needs_pins(robot)):
        # a pty per board (link, link-1, ...), one plant, one clock
        links = [link, *(f"{link}-{b}" for b in range(1, boards))]
        ports = {"ports": tuple(links)} if boards > 1 else {"port": link}
        group = None
        if backend == "firmware":
            assert robot is not None
            from fwbuild import firmware_backend

            builds = [
                firmware_backend("mega" if robot.board_spec(b).model == "mega2560" else "uno")
                for b in range(boards)
            ]
            group = build_boards(params, firmware=[e for e, _ in builds], simrun=builds[0][1])
        emulator = Emulator.group(
            params,
            links=links,
            clock=clock,
            lockstep_timeout_s=lockstep_timeout_s,
            tick_s=tick_s,
            boards=group,
        )
    else:
        board = make_board(backend, params)
        emulator = Emulator.pty(
            params,
            link=link,
            clock=clock,
            lockstep_timeout_s=lockstep_timeout_s,
            board=board,
            tick_s=tick_s,
        )
    await emulator.start()
    # On the FAST clock emulated time is not physical time (link_config_for), and the firmware
    # under simavr lets emulated time slip when the machine cannot keep up: a sample's age on
    # the host clock means nothing there and the stale-sample filter is off (it is tested in
    # real time on the model board, and on a scripted board in test_link.py).
    config = DaemonConfig(
        robot_file=robot_file,
        link=link_config_for(
            clock,
            **ports,
            handshake_timeout_s=handshake_timeout_s,
            backoff_min_s=0.1,
            backoff_max_s=0.5,
            **({"max_sample_age_ms": 1e9} if backend == "firmware" else {}),
        ),
        api=ApiConfig(socket=os.path.join(workdir, "api.sock")),
        **(config_fields or {}),
    )
    daemon = Daemon(config)
    served = asyncio.create_task(daemon.run())
    client: CablectlClient | None = None
    try:
        await daemon.wait_started()
        await daemon.wait_ready(10.0)
        client = await CablectlClient.connect(config.api.socket)
        if backend == "firmware" and clock is ClockMode.REALTIME:
            await _require_real_time(emulator)
        yield Rig(emulator, daemon, client, workdir)
    finally:
        if client is not None:
            await client.close()
        daemon.request_stop()
        await asyncio.wait_for(served, 10.0)
        await emulator.stop()
        shutil.rmtree(workdir, ignore_errors=True)
