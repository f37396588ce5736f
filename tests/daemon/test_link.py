"""BoardLink on in-memory transports, against a scripted board: timing, losses, reconnects.

The board here is a few lines on the project's codec (no emulator): it answers the handshake
and sends exactly the telemetry frames a test asks for, stamped on a board clock the test
controls, and it records every frame the host sends. The host clock is a fake too, so ages,
stalls and timeouts are exact.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, field

import pytest
from fake_clock import FakeClock

from cablectl.daemon.link import BoardLink, LinkState, LinkTiming
from cablectl.daemon.session import LinkEvent, TelemetrySample
from cablectl.errors import LinkError
from cablectl.protocol import (
    PROTOCOL_VERSION,
    Ack,
    BoardConfig,
    Clear,
    Direction,
    EStop,
    FrameDecoder,
    FrameEncoder,
    Hello,
    Identify,
    Message,
    MotorCommand,
    Telemetry,
)
from cablectl.protocol.messages import Ping, Pong
from cablectl.transport import ByteStream
from cablectl.transport.memory import MemoryStream, memory_pair

T = 5.0


@dataclass
class ScriptedBoard:
    """The board end of one connection."""

    stream: MemoryStream
    version: int = PROTOCOL_VERSION
    build_id: int = 0x1234
    received: list[Message] = field(default_factory=list)
    encoder: FrameEncoder = field(default_factory=FrameEncoder)
    board_us: int = 0
    origin_s: float = 0.0
    armed: asyncio.Event = field(default_factory=asyncio.Event)
    task: asyncio.Task[None] | None = None
    mute: bool = False
    """Answer nothing (a board still starting up)."""

    def start(self) -> None:
        self.task = asyncio.create_task(self._serve())

    def send(self, *messages: Message) -> None:
        self.stream.write(b"".join(self.encoder.encode(m) for m in messages))

    def identify(self) -> Identify:
        return Identify(self.version, self.build_id, 6, 16368, 200, 4, 100, 0)

    def telemetry(self, board_us: int, duty: Sequence[int] = (0,) * 6) -> Telemetry:
        return Telemetry(board_us, (8000,) * 6, tuple(duty), 0, 0, 0, 0)

    async def _serve(self) -> None:
        decoder = FrameDecoder(Direction.HOST_TO_BOARD)
        self.send(self.identify())  # the boot announcement
        with contextlib.suppress(LinkError):
            while True:
                for frame in decoder.feed(await self.stream.read()):
                    msg = frame.message
                    self.received.append(msg)
                    if self.mute:
                        continue
                    if isinstance(msg, Hello):
                        self.send(self.identify())
                    elif isinstance(msg, BoardConfig | EStop | Clear):
                        self.send(Ack(frame.seq, int(msg.TYPE)))
                        if isinstance(msg, BoardConfig):
                            self.armed.set()
                    elif isinstance(msg, Ping):
                        self.send(Pong(msg.token, self.board_us))

    def motors(self) -> list[MotorCommand]:
        return [m for m in self.received if isinstance(m, MotorCommand)]


class RecordingHandler:
    """A LinkHandler that answers every sample with fixed duties and records the calls."""

    def __init__(self) -> None:
        self.samples: list[TelemetrySample] = []
        self.skipped: list[int] = []
        self.ready = asyncio.Event()
        self.downs: list[str] = []
        self.duty = (100, 0, 0, 0, 0, -100)

    def on_link_ready(self, identify: Identify) -> None:
        self.ready.set()

    def on_sample(self, sample: TelemetrySample) -> Sequence[int] | None:
        self.samples.append(sample)
        return self.duty

    def on_cycle_done(self) -> None:
        pass

    def on_cycle_skipped(self, board_time_us: int) -> None:
        self.skipped.append(board_time_us)

    def on_link_event(self, event: LinkEvent) -> None:
        pass

    def on_link_down(self, reason: str) -> None:
        self.downs.append(reason)
        self.ready.clear()


@dataclass
class Rig:
    link: BoardLink
    handler: RecordingHandler
    clock: FakeClock
    boards: list[ScriptedBoard]
    task: asyncio.Task[None]

    @property
    def board(self) -> ScriptedBoard:
        return self.boards[-1]


def _timing(**kw: float) -> LinkTiming:
    base = dict(backoff_min_s=0.05, backoff_max_s=0.2, telemetry_timeout_s=0.5)
    base.update(kw)
    return LinkTiming(**base)


async def _make_rig(timing: LinkTiming, versions: list[int] | None = None) -> Rig:
    boards: list[ScriptedBoard] = []
    queue = list(versions or [])
    clock = FakeClock()

    async def opener() -> ByteStream:
        host, board_end = memory_pair()
        board = ScriptedBoard(board_end, version=queue.pop(0) if queue else PROTOCOL_VERSION)
        board.origin_s = clock.t - 1.0
        boards.append(board)
        board.start()
        return host

    handler = RecordingHandler()
    link = BoardLink(opener, handler, timing=timing, clock=clock)
    task = asyncio.create_task(link.run())
    return Rig(link, handler, clock, boards, task)


@pytest.fixture
async def rig() -> AsyncIterator[Rig]:
    r = await _make_rig(_timing())
    try:
        await asyncio.wait_for(r.handler.ready.wait(), T)
        yield r
    finally:
        r.task.cancel()
        with contextlib.suppress(asyncio.CancelledError, RuntimeError):
            await r.task


async def _settle() -> None:
    for _ in range(20):
        await asyncio.sleep(0)


def _board_now_us(r: Rig) -> int:
    """The board clock: host time with the board's own origin (no drift)."""
    return round((r.clock.t - r.board.origin_s) * 1e6)


async def _stream_fresh(r: Rig, count: int, period_s: float = 0.005) -> None:
    """Send ``count`` telemetry frames, each stamped with the instant it is sent (fresh)."""
    for _ in range(count):
        r.clock.t += period_s
        r.board.board_us = _board_now_us(r)
        r.board.send(r.board.telemetry(r.board.board_us))
        await _settle()
        await asyncio.sleep(0.001)  # let the link's ticks see host time pass gradually


async def test_every_fresh_sample_is_answered_with_one_motor(rig: Rig) -> None:
    before = len(rig.board.motors())
    await _stream_fresh(rig, 20)
    await _settle()
    assert len(rig.board.motors()) - before == 20
    assert rig.link.timing.stale_samples == 0
    assert rig.link.command_age.count == 20


async def test_backlog_is_drained_and_answered_with_at_most_one_motor(rig: Rig) -> None:
    await _stream_fresh(rig, 10)
    await _settle()
    before = len(rig.board.motors())
    # A 300 ms stall of the host: 60 frames waited in the buffer and arrive in one read.
    rig.clock.t += 0.3
    now_us = _board_now_us(rig)
    backlog = [rig.board.telemetry(now_us - 5000 * k) for k in range(59, -1, -1)]
    rig.board.board_us = now_us
    rig.board.send(*backlog)
    await _settle()
    assert len(rig.board.motors()) - before <= 1
    assert rig.link.timing.backlog_samples >= 59
    assert rig.handler.samples[-1].board_time_us == rig.board.board_us  # the newest, if any


async def test_a_sample_older_than_the_limit_is_never_acted_on(rig: Rig) -> None:
    await _stream_fresh(rig, 10)
    await _settle()
    before = len(rig.board.motors()) - rig.link.command_repeats
    # The next frame, stamped 5 ms after the last one, arrives 55 ms after its instant.
    late = rig.board.board_us + 5000
    rig.clock.t += 0.055
    rig.board.send(rig.board.telemetry(late))
    await _settle()
    assert len(rig.board.motors()) - rig.link.command_repeats == before
    assert rig.link.timing.stale_samples == 1
    assert all(s.board_time_us != late for s in rig.handler.samples)


async def test_late_cycles_are_counted_from_the_sample_instant(rig: Rig) -> None:
    await _stream_fresh(rig, 10)
    await _settle()
    # 7 ms late (more than the 5 ms period, within the 10 ms age limit): acted on, but late.
    late = rig.board.board_us + 5000
    rig.clock.t += 0.005 + 0.007  # it arrives 7 ms after its instant
    rig.board.send(rig.board.telemetry(late))
    await _settle()
    assert rig.link.timing.late_cycles == 1
    assert rig.link.command_age.max_s == pytest.approx(0.007 + rig.link.board_clock.wire_time_s)


async def test_a_host_stall_is_reported_and_does_not_drop_the_link(rig: Rig) -> None:
    await _stream_fresh(rig, 5)
    # The host clock jumps 0.8 s (longer than the 0.5 s telemetry timeout) between two ticks,
    # as after SIGSTOP/SIGCONT: reported as a stall, not as a silent board.
    rig.clock.t += 0.8
    await asyncio.sleep(0.05)  # a few ticks of the link see the jump
    await _stream_fresh(rig, 20)
    assert rig.link.state is LinkState.READY
    assert rig.link.timing.host_stalls >= 1
    assert rig.link.timing.host_stall_max_s == pytest.approx(0.8, abs=0.05)
    assert rig.link.timing.host_stalls_past_watchdog == 1  # 800 ms >= the board's 100 ms
    assert rig.handler.downs == []
    # a stall shorter than the board's watchdog is counted, but not as one that trips it
    stalls = rig.link.timing.host_stalls
    rig.clock.t += 0.07
    await asyncio.sleep(0.05)
    await _stream_fresh(rig, 5)
    assert rig.link.timing.host_stalls == stalls + 1
    assert rig.link.timing.host_stalls_past_watchdog == 1


async def test_a_silent_board_is_stopped_and_awaited_on_the_same_port(rig: Rig) -> None:
    await _stream_fresh(rig, 5)
    first = rig.board
    rig.board.armed.clear()
    await rig.clock.run_for(0.7)  # silent for longer than the telemetry timeout
    assert rig.handler.downs
    assert "no telemetry" in rig.handler.downs[0]
    zero_at = max(i for i, m in enumerate(first.received) if isinstance(m, MotorCommand))
    assert first.received[zero_at] == MotorCommand((0,) * 6)  # zeroed, the port still open
    # Not reopened (that would reset an Uno): HELLO again on the same port, and it answers.
    assert any(isinstance(m, Hello) for m in first.received[zero_at:])
    await asyncio.wait_for(rig.board.armed.wait(), T)
    await asyncio.wait_for(rig.handler.ready.wait(), T)
    assert len(rig.boards) == 1
    assert rig.link.stats()["board_silences"] == 1
    assert rig.link.stats()["reboots"] == 0  # its clock went on: it was only quiet


async def test_a_board_that_rebooted_while_silent_is_counted(rig: Rig) -> None:
    await _stream_fresh(rig, 5)
    rig.board.armed.clear()
    await rig.clock.run_for(0.7)
    await asyncio.wait_for(rig.handler.ready.wait(), T)
    rig.board.origin_s = rig.clock.t  # its clock restarted: a hang ended by its watchdog
    await _stream_fresh(rig, 3)
    assert rig.link.stats()["reboots"] == 1
    assert rig.link.stats()["board_silences"] == 0  # a reboot is not counted as a silence


async def test_the_last_command_is_repeated_on_a_lossy_link_while_fresh(rig: Rig) -> None:
    await _stream_fresh(rig, 5)
    before = len(rig.board.motors())
    # No telemetry gets through for 100 ms: the command of the last sample is repeated
    # unchanged (the board's 100 ms watchdog must not trip for a few lost frames)...
    await rig.clock.run_for(0.1, step_s=0.002)
    repeated = len(rig.board.motors()) - before
    assert repeated >= 1
    assert all(m.duty == rig.handler.duty for m in rig.board.motors()[before:])
    # ...then, without fresh samples, faded to zero by 400 ms and held there.
    await rig.clock.run_for(0.4, step_s=0.002)
    motors = rig.board.motors()
    assert motors[-1].duty == (0,) * 6
    mags = [abs(m.duty[0]) for m in motors[before:]]
    assert mags == sorted(mags, reverse=True)  # never more than the last command


async def test_cancelling_the_link_writes_zero_duties_first(rig: Rig) -> None:
    await _stream_fresh(rig, 5)
    await _settle()
    assert rig.board.motors()[-1].duty == rig.handler.duty
    rig.task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await rig.task
    await _settle()
    assert rig.board.motors()[-1].duty == (0,) * 6


async def test_estop_is_sent_again_on_every_reconnect(rig: Rig) -> None:
    assert rig.link.estop()
    await _settle()
    assert any(isinstance(m, EStop) for m in rig.board.received)
    await rig.board.stream.close()  # unplugged
    await asyncio.wait_for(
        _wait_for(lambda: len(rig.boards) == 2 and rig.link.state is LinkState.READY), T
    )
    await _settle()
    assert any(isinstance(m, EStop) for m in rig.board.received)
    rig.link.clear()
    await rig.board.stream.close()
    await asyncio.wait_for(
        _wait_for(lambda: len(rig.boards) == 3 and rig.link.state is LinkState.READY), T
    )
    await _settle()
    assert not any(isinstance(m, EStop) for m in rig.board.received)


async def test_a_board_reboot_while_ready_is_counted_and_handshaken_again(rig: Rig) -> None:
    await _stream_fresh(rig, 5)
    rig.board.armed.clear()
    rig.board.origin_s = rig.clock.t  # its clock restarts at 0
    rig.board.send(rig.board.identify())  # unsolicited: it reset
    await asyncio.wait_for(rig.board.armed.wait(), T)
    await asyncio.wait_for(rig.handler.ready.wait(), T)
    assert rig.handler.downs == ["board rebooted"]
    assert rig.link.stats()["reboots"] == 1
    await _stream_fresh(rig, 5)  # the new time base is taken: fresh samples are answered
    assert rig.handler.samples[-1].board_time_us == rig.board.board_us


async def test_a_rebooted_board_gets_no_command_from_before_its_reboot(rig: Rig) -> None:
    """Nothing moves without a command: a new READY does not inherit the last session's."""
    await _stream_fresh(rig, 5)
    assert rig.board.motors()[-1].duty == rig.handler.duty
    rig.board.armed.clear()
    rig.board.origin_s = rig.clock.t
    rig.board.send(rig.board.identify())  # it reset
    await asyncio.wait_for(rig.board.armed.wait(), T)
    await asyncio.wait_for(rig.handler.ready.wait(), T)
    before = len(rig.board.motors())
    await rig.clock.run_for(0.03, step_s=0.002)  # repeat time passes, no sample yet
    assert rig.board.motors()[before:] == []


async def test_a_refused_board_stays_refused_on_the_open_port_until_it_can_be_driven() -> None:
    """Another protocol version: ``refused`` with the reason, the port not reopened (each
    reopening resets an Uno), until the board (reflashed) announces a version we speak."""
    r = await _make_rig(_timing(handshake_timeout_s=1.0), versions=[PROTOCOL_VERSION + 1])
    try:
        await asyncio.wait_for(_wait_for(lambda: r.link.state is LinkState.REFUSED), T)
        assert "version" in (r.link.last_error or "")
        await r.clock.run_for(3.0, step_s=0.02)  # three handshake timeouts of host time
        assert r.link.state is LinkState.REFUSED
        assert (len(r.boards), r.link.connects) == (1, 1)
        assert not any(isinstance(m, Hello) for m in r.board.received[1:])  # left alone
        r.board.version = PROTOCOL_VERSION  # reflashed: it boots and announces itself
        r.board.send(r.board.identify())
        await asyncio.wait_for(r.handler.ready.wait(), T)
        assert r.link.state.value == "ready"
        assert r.link.last_error is None
        assert r.link.connects == 1
    finally:
        r.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await r.task


@pytest.mark.parametrize("age_s", [1.0, 60.0])
async def test_a_reboot_at_any_connection_age_is_handshaken_again_on_the_same_port(
    age_s: float,
) -> None:
    """The handshake deadline counts from the reboot, not from the port's opening."""
    # Ticks of 1 ms: each sees about one 40 ms step of host time, far from a stall (a stall
    # would restart the deadline and hide a deadline kept from the port's opening).
    r = await _make_rig(_timing(handshake_timeout_s=5.0, tick_s=0.001))
    try:
        await asyncio.wait_for(r.handler.ready.wait(), T)
        # The connection gets ``age_s`` old, telemetry flowing.
        await _stream_fresh(r, round(age_s / 0.04), period_s=0.04)
        assert r.link.state is LinkState.READY
        r.board.armed.clear()
        r.board.origin_s = r.clock.t  # its clock restarts at 0
        r.board.mute = True  # starting up: the first HELLOs go unanswered
        r.board.send(r.board.identify())  # unsolicited: it reset
        await r.clock.run_for(0.6)
        r.board.mute = False
        await r.clock.run_for(0.3)  # the next HELLO is answered
        await asyncio.wait_for(r.board.armed.wait(), T)
        await asyncio.wait_for(r.handler.ready.wait(), T)
        await _stream_fresh(r, 5)
        await r.clock.run_for(0.1)
        assert r.link.state is LinkState.READY
        stats = r.link.stats()
        assert (stats["connects"], stats["reboots"], stats["board_silences"]) == (1, 1, 0)
        assert len(r.boards) == 1
    finally:
        r.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await r.task


async def test_failed_opens_back_off_exponentially() -> None:
    times: list[float] = []

    async def opener() -> ByteStream:
        times.append(asyncio.get_running_loop().time())
        raise LinkError("no such port")

    link = BoardLink(
        opener, RecordingHandler(), timing=_timing(backoff_min_s=0.02, backoff_max_s=0.08)
    )
    task = asyncio.create_task(link.run())
    try:
        await asyncio.wait_for(_wait_for(lambda: len(times) >= 6), T)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    gaps = [b - a for a, b in itertools.pairwise(times)]
    # A sleep can end late on a busy machine, never early: each wait is at least its
    # back-off (less the loop clock's millisecond), doubling from 20 ms to the 80 ms cap.
    slack = 0.002
    assert gaps[0] >= 0.02 - slack
    assert gaps[1] >= 0.04 - slack
    assert all(g >= 0.08 - slack for g in gaps[3:])
    assert min(gaps[1:]) > 1.5 * 0.02  # it did back off: no wait stayed at the minimum
    assert "no such port" in (link.last_error or "")


async def test_a_bug_in_the_handler_propagates_after_zeroing(rig: Rig) -> None:
    await _stream_fresh(rig, 3)

    def broken(sample: TelemetrySample) -> Sequence[int] | None:
        raise RuntimeError("bug")

    rig.handler.on_sample = broken  # type: ignore[method-assign]
    await _stream_fresh(rig, 1)
    with pytest.raises(RuntimeError, match="bug"):
        await asyncio.wait_for(asyncio.shield(rig.task), T)
    assert rig.board.motors()[-1].duty == (0,) * 6


async def _wait_for(predicate: object) -> None:
    assert callable(predicate)
    while not predicate():  # noqa: ASYNC110 - polling a plain condition of the fakes
        await asyncio.sleep(0.005)
