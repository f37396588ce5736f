"""LoopDriver (the real-time side's LinkHandler) with a BoardLink on in-memory transports."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass

import pytest
from fake_clock import FakeClock
from test_link import ScriptedBoard, _settle, _wait_for

from cablectl.control.calibration import Calibration
from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.ipc import EStop, Event, LoadCalibration, LoopState, MoveTo, Reset, Stop
from cablectl.daemon.link import BoardLink, LinkState, LinkTiming
from cablectl.daemon.rtcore import CommandRefusedError, LoopDriver
from cablectl.protocol import EStop as EStopMessage
from cablectl.protocol import Fault, FaultCode, StateFlag, Telemetry
from cablectl.rpc import ErrorCode
from cablectl.transport import ByteStream
from cablectl.transport.memory import memory_pair

T = 5.0
MID_RAW = 8184  # 75 mm on the nominal SoftPot map


@dataclass
class Rig:
    driver: LoopDriver
    link: BoardLink
    board: ScriptedBoard
    clock: FakeClock
    states: list[LoopState]
    events: list[Event]

    async def sample(
        self, raw: tuple[int, ...] = (MID_RAW,) * 6, rail_mask: int = 0, flags: int = 0
    ) -> None:
        self.clock.t += 0.005
        self.board.board_us = round((self.clock.t - self.board.origin_s) * 1e6)
        self.board.send(Telemetry(self.board.board_us, raw, (0,) * 6, flags, rail_mask, 0, 0))
        await _settle()


@pytest.fixture
async def rig() -> AsyncIterator[Rig]:
    clock = FakeClock()
    boards: list[ScriptedBoard] = []

    async def opener() -> ByteStream:
        host, board_end = memory_pair()
        board = ScriptedBoard(board_end)
        board.origin_s = clock.t - 1.0
        boards.append(board)
        board.start()
        return host

    states: list[LoopState] = []
    events: list[Event] = []
    driver = LoopDriver(DaemonConfig(), publish=states.append, emit=events.append)
    link = BoardLink(opener, driver, timing=LinkTiming(), clock=clock)
    driver.attach(link)
    task = asyncio.create_task(link.run())
    try:
        await asyncio.wait_for(_wait_for(lambda: link.state is LinkState.READY), T)
        r = Rig(driver, link, boards[-1], clock, states, events)
        for _ in range(3):
            await r.sample()
        yield r
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def test_a_move_drives_and_publishes_its_state(rig: Rig) -> None:
    result = rig.driver.execute(MoveTo((80.0,) * 6))
    assert result["move_id"] == 1
    assert result["command_id"] == rig.states[-1].command_id
    await rig.sample()
    assert any(rig.board.motors()[-1].duty)
    state = rig.states[-1]
    assert state.moving
    assert state.move is not None
    assert state.move.goal_mm == (80.0,) * 6


async def test_out_of_stroke_is_refused_with_out_of_range(rig: Rig) -> None:
    with pytest.raises(CommandRefusedError) as info:
        rig.driver.execute(MoveTo((200.0,) * 6))
    assert info.value.info.code == ErrorCode.OUT_OF_RANGE


async def test_estop_latches_suppresses_duties_and_its_watchdog_fault(rig: Rig) -> None:
    rig.driver.execute(MoveTo((80.0,) * 6))
    await rig.sample()
    rig.driver.execute(EStop())
    await _settle()
    assert any(m.TYPE.name == "ESTOP" for m in rig.board.received)
    sent = len(rig.board.motors())
    await rig.sample()
    assert len(rig.board.motors()) == sent  # nothing commanded while latched
    with pytest.raises(CommandRefusedError) as info:
        rig.driver.execute(MoveTo((80.0,) * 6))
    assert info.value.info.code == ErrorCode.REJECTED
    errors = len([e for e in rig.events if e.kind == "error"])
    rig.board.send(Fault(int(FaultCode.WATCHDOG), 255, 100, rig.board.board_us))
    await _settle()
    assert len([e for e in rig.events if e.kind == "error"]) == errors  # expected, not new
    rig.driver.execute(Reset())
    await rig.sample()
    assert not rig.states[-1].estopped
    assert rig.states[-1].mode == "idle"  # nothing moves without a new command


async def test_stop_with_a_lost_sensor_idles_every_axis(rig: Rig) -> None:
    rig.driver.execute(MoveTo((80.0,) * 6))
    await rig.sample()
    await rig.sample(raw=(MID_RAW,) * 2 + (0,) + (MID_RAW,) * 3, rail_mask=0b100)
    result = rig.driver.execute(Stop())
    assert result["stopping"] is False
    await rig.sample(raw=(MID_RAW,) * 2 + (0,) + (MID_RAW,) * 3, rail_mask=0b100)
    assert rig.board.motors()[-1].duty == (0,) * 6
    ended = [e for e in rig.events if e.kind == "move_ended"]
    assert ended[-1].fields["arrived"] is False


async def test_link_loss_cancels_the_move_and_reports_it(rig: Rig) -> None:
    rig.driver.execute(MoveTo((80.0,) * 6))
    await rig.sample()
    await rig.board.stream.close()
    await asyncio.wait_for(_wait_for(lambda: any(e.source == "link" for e in rig.events)), T)
    assert "during a move" in [e for e in rig.events if e.source == "link"][-1].message
    assert rig.states[-1].move is not None
    assert rig.states[-1].move.cancelled


async def test_a_move_that_chatters_in_place_ends_in_a_no_progress_fault(rig: Rig) -> None:
    # A sensor that reads ±1 mm about a rod that never moves, a square wave of 20 ms: the
    # loop's duty flips sign every 10 ms, never the stall detector's steady 400 ‰ for 0.4 s;
    # the move cannot arrive.
    result = rig.driver.execute(MoveTo((75.3,) * 6))
    planned_s = float(result["duration_s"])
    samples = 0
    while rig.driver.fault is None and samples < 3000:
        await rig.sample(raw=(MID_RAW + (109 if samples % 4 < 2 else -109),) * 6)
        samples += 1
    fault = rig.driver.fault
    assert fault is not None, "the move never ended"
    assert fault.cause == "no_progress"
    assert "axes 0, 1, 2, 3, 4, 5" in fault.message
    elapsed_s = samples * 0.005
    assert elapsed_s <= planned_s + 4.5, (elapsed_s, planned_s)
    await rig.sample()
    assert rig.board.motors()[-1].duty == (0,) * 6  # all axes stopped together
    assert rig.states[-1].mode == "idle"
    ended = [e for e in rig.events if e.kind == "move_ended"]
    assert ended[-1].fields["arrived"] is False
    chatter = rig.driver.motion_summary()["chatter"]
    assert min(chatter["events"]) > 0
    with pytest.raises(CommandRefusedError) as info:
        rig.driver.execute(MoveTo((77.0,) * 6))
    assert info.value.info.code == ErrorCode.REJECTED


async def test_a_board_of_another_protocol_version_is_published_refused_at_once() -> None:
    """The API process sees ``refused`` (not "starting"), with an error saying why (issue 20)."""
    clock = FakeClock()
    boards: list[ScriptedBoard] = []

    async def opener() -> ByteStream:
        host, board_end = memory_pair()
        board = ScriptedBoard(board_end, version=2)
        boards.append(board)
        board.start()
        return host

    states: list[LoopState] = []
    events: list[Event] = []
    driver = LoopDriver(DaemonConfig(), publish=states.append, emit=events.append)
    link = BoardLink(opener, driver, timing=LinkTiming(handshake_timeout_s=1.0), clock=clock)
    driver.attach(link)
    task = asyncio.create_task(link.run())
    try:
        await asyncio.wait_for(_wait_for(lambda: bool(states)), T)
        assert states[-1].link_state == "refused"
        assert any("version" in e.message for e in events if e.kind == "error")
        await clock.run_for(3.0, step_s=0.02)  # past the handshake timeout three times
        assert len(boards) == 1  # not reopened
        assert link.stats()["state"] == "refused"
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def test_a_move_right_after_a_new_calibration_starts_from_the_last_sample(rig: Rig) -> None:
    # The calibration client loads the SoftPot file and sends its next target at once: the
    # real-time process may see that target before the next sample (it once refused it).
    rig.driver.execute(LoadCalibration(Calibration.nominal()))
    result = rig.driver.execute(MoveTo((76.0,) * 6))
    assert result["move_id"] >= 1
    await rig.sample()
    assert any(rig.board.motors()[-1].duty)


async def test_a_move_whose_samples_are_never_acted_on_still_ends_in_a_fault(rig: Rig) -> None:
    rig.driver.execute(MoveTo((80.0,) * 6))
    await rig.sample()
    assert rig.states[-1].moving
    # from now on no sample is usable (too old, or held for another board): the loops do not
    # step, so only the skipped cycles can end the move — on the board's clock
    t_us = rig.board.board_us
    for _ in range(10_000):  # 50 s of board time at most
        t_us += 5000
        rig.driver.on_cycle_skipped(t_us)
        if rig.driver.fault is not None:
            break
    fault = rig.driver.fault
    assert fault is not None, "the move never ended"
    assert fault.cause == "no_progress"
    assert (t_us - rig.board.board_us) * 1e-6 < 25.0  # by the deadline at the latest
    ended = [e for e in rig.events if e.kind == "move_ended"]
    assert ended
    assert ended[-1].fields["arrived"] is False
    assert not rig.states[-1].moving


async def test_the_e_stop_button_seen_in_telemetry_latches_the_emergency_stop_everywhere(
    rig: Rig,
) -> None:
    rig.driver.execute(MoveTo((80.0,) * 6))
    await rig.sample()
    # the button's FAULT was lost: its flag in the telemetry is all the host sees
    await rig.sample(raw=(0,) * 6, flags=int(StateFlag.ARMED | StateFlag.ESTOP_BUTTON))
    assert rig.driver.estopped
    assert any(isinstance(m, EStopMessage) for m in rig.board.received)  # latched on the link
    assert not rig.states[-1].moving
