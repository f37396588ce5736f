"""BoardSet: several boards per robot, on scripted boards with a fake host clock.

Each board is a few lines on the project's codec (as in test_link.py): it answers the
handshake, sends exactly the telemetry the test asks for on a board clock of its own (an
origin and a rate error against the host clock, both set by the test), and records what the
host sends. The loop driver is a recording fake. These are the conformance tests of the
several-boards rules of protocol.md §2.9.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from fake_clock import FakeClock

from cablectl.daemon.boards import BoardSet
from cablectl.daemon.link import LinkState, LinkTiming
from cablectl.daemon.session import LinkEvent, TelemetrySample
from cablectl.daemon.wiring import Wiring
from cablectl.errors import LinkError
from cablectl.protocol import (
    PROTOCOL_VERSION,
    Ack,
    BoardConfig,
    Clear,
    Direction,
    EStop,
    Fault,
    FaultCode,
    FrameDecoder,
    FrameEncoder,
    Hello,
    Identify,
    Message,
    MotorCommand,
    StateFlag,
    Telemetry,
)
from cablectl.robot.description import RobotDescription
from cablectl.transport import ByteStream
from cablectl.transport.memory import MemoryStream, memory_pair

T = 5.0
ROBOTS = Path(__file__).resolve().parents[2] / "examples/robots"


@dataclass
class Board:
    """The board end of one connection: ``channels`` channels, its own clock."""

    stream: MemoryStream
    channels: int = 6
    origin_us: int = 0
    ppm: float = 0.0
    received: list[Message] = field(default_factory=list)
    encoder: FrameEncoder = field(default_factory=FrameEncoder)
    armed: asyncio.Event = field(default_factory=asyncio.Event)
    mute: bool = False
    raw: tuple[int, ...] = ()
    flags: int = int(StateFlag.ARMED)
    task: asyncio.Task[None] | None = None

    def start(self) -> None:
        if not self.raw:
            self.raw = tuple(1000 + 100 * k for k in range(self.channels))
        self.task = asyncio.create_task(self._serve())

    def send(self, *messages: Message) -> None:
        self.stream.write(b"".join(self.encoder.encode(m) for m in messages))

    def identify(self) -> Identify:
        return Identify(PROTOCOL_VERSION, 0x1234, self.channels, 16368, 200, 4, 100, 0)

    def board_us(self, host_s: float) -> int:
        """This board's clock at host time ``host_s``."""
        return self.origin_us + round((host_s - 1000.0) * 1e6 * (1.0 + self.ppm * 1e-6))

    def telemetry(self, host_s: float, rail_mask: int = 0) -> Telemetry:
        zeros = (0,) * self.channels
        return Telemetry(self.board_us(host_s), self.raw, zeros, self.flags, rail_mask, 0, 0)

    async def _serve(self) -> None:
        decoder = FrameDecoder(Direction.HOST_TO_BOARD, self.channels)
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

    def motors(self) -> list[MotorCommand]:
        return [m for m in self.received if isinstance(m, MotorCommand)]


class Driver:
    """A recording loop driver: answers every cable-order sample with ``duty``."""

    def __init__(self, cables: int) -> None:
        self.ready = asyncio.Event()
        self.readies = 0
        self.samples: list[TelemetrySample] = []
        self.downs: list[str] = []
        self.faults: list[tuple[int, str]] = []
        self.stops: list[str] = []
        self.skipped: list[int] = []
        self.duty = tuple(10 * (i + 1) for i in range(cables))

    def on_link_ready(self, identify: Identify) -> None:
        self.readies += 1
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

    def on_board_fault(self, fault: Fault, where: str) -> None:
        self.faults.append((int(fault.code), where))

    def on_link_down(self, reason: str) -> None:
        self.downs.append(reason)
        self.ready.clear()

    def stop_all(self, reason: str) -> None:
        self.stops.append(reason)


@dataclass
class Rig:
    boards: BoardSet
    driver: Driver
    clock: FakeClock
    ends: list[Board]
    task: asyncio.Task[None]


async def _settle() -> None:
    for _ in range(30):
        await asyncio.sleep(0)


async def _make(
    robot_file: str,
    channels: Sequence[int],
    *,
    origins_us: Sequence[int] = (0, 0),
    ppm: Sequence[float] = (0.0, 0.0),
    mute: Sequence[bool] = (False, False),
) -> Rig:
    robot = RobotDescription.from_toml(ROBOTS / robot_file)
    wiring = Wiring.of(robot)
    clock = FakeClock()
    ends: list[Board] = []

    def opener(b: int) -> Callable[[], Awaitable[ByteStream]]:
        async def open_port() -> ByteStream:
            host, board_end = memory_pair()
            board = Board(
                board_end, channels=channels[b], origin_us=origins_us[b], ppm=ppm[b], mute=mute[b]
            )
            ends.append(board)
            board.start()
            board.send(board.identify())  # the boot announcement
            return host

        return open_port

    driver = Driver(wiring.cables)
    config = BoardConfig(soft_min=(100,) * wiring.cables, soft_max=(16000,) * wiring.cables)
    boards = BoardSet(
        wiring,
        [opener(b) for b in range(wiring.boards)],
        driver,
        board_config=config,
        timing=LinkTiming(backoff_min_s=0.05, backoff_max_s=0.2, telemetry_timeout_s=0.5),
        clock=clock,
    )
    task = asyncio.create_task(boards.run())
    for _ in range(200):
        await asyncio.sleep(0.001)
        if len(ends) == wiring.boards:
            break
    return Rig(boards, driver, clock, ends, task)


@pytest.fixture
async def two_unos() -> AsyncIterator[Rig]:
    rig = await _make("cablectl-3seg-2uno.toml", (6, 6))
    try:
        await asyncio.wait_for(rig.driver.ready.wait(), T)
        yield rig
    finally:
        rig.task.cancel()
        with contextlib.suppress(asyncio.CancelledError, RuntimeError):
            await rig.task


async def _cycle(rig: Rig, *, secondary: bool = True, step_s: float = 0.005) -> None:
    """One sample period: board 1 samples 1.7 ms after board 0 (if ``secondary``)."""
    primary, other = rig.ends[0], rig.ends[-1]
    rig.clock.t += 0.0017
    if secondary and len(rig.ends) > 1:
        other.send(other.telemetry(rig.clock.t))
    await _settle()
    rig.clock.t += step_s - 0.0017
    primary.send(primary.telemetry(rig.clock.t))
    await _settle()
    await asyncio.sleep(0.001)


async def test_the_loops_step_on_one_cable_order_sample_and_every_board_gets_its_duties(
    two_unos: Rig,
) -> None:
    rig = two_unos
    for _ in range(5):
        await _cycle(rig)
    assert rig.driver.readies == 1
    sample = rig.driver.samples[-1]
    b0, b1 = rig.ends
    # cables 1-6 are board 0's channels 0-5, cables 7-9 board 1's channels 0-2
    assert sample.telemetry.raw == b0.raw[:6] + b1.raw[:3]
    assert sample.board_time_us == b0.board_us(rig.clock.t)  # the primary's clock
    duty = rig.driver.duty
    assert b0.motors()[-1].duty == duty[:6]
    assert b1.motors()[-1].duty == (*duty[6:], 0, 0, 0)  # padded: channels 3-5 at zero
    assert rig.boards.state is LinkState.READY


async def test_nothing_moves_until_every_board_is_ready() -> None:
    rig = await _make("cablectl-3seg-2uno.toml", (6, 6), mute=(False, True))
    try:
        await asyncio.wait_for(rig.ends[0].armed.wait(), T)
        for _ in range(10):
            await _cycle(rig, secondary=False)
        assert rig.driver.readies == 0
        assert rig.driver.samples == []
        assert rig.boards.state is not LinkState.READY
        assert all(not any(m.duty) for m in rig.ends[0].motors())  # only zeros went out
        rig.ends[1].mute = False
        rig.ends[1].send(rig.ends[1].identify())
        for _ in range(100):  # its CONFIG is re-sent every 20 ms of host time: now answered
            await _cycle(rig, secondary=False)
            if rig.driver.ready.is_set():
                break
        assert rig.driver.readies == 1
        for _ in range(3):
            await _cycle(rig)
        assert rig.driver.samples
    finally:
        rig.task.cancel()
        with contextlib.suppress(asyncio.CancelledError, RuntimeError):
            await rig.task


async def test_another_boards_stale_sample_keeps_the_cycle_from_being_acted_on(
    two_unos: Rig,
) -> None:
    rig = two_unos
    for _ in range(5):
        await _cycle(rig)
    stepped = len(rig.driver.samples)
    for _ in range(4):  # board 1 silent for 20 ms: its newest sample is older than 10 ms
        await _cycle(rig, secondary=False)
    assert rig.boards.stale_cycles >= 2
    assert len(rig.driver.samples) - stepped == 4 - rig.boards.stale_cycles
    assert rig.boards.links[0].timing.stale_samples == rig.boards.stale_cycles
    # a cycle not acted on is still handed to the driver (its move supervisor), on board 0's
    # clock: a move whose samples stay unusable must still end
    assert len(rig.driver.skipped) == rig.boards.stale_cycles
    assert rig.driver.skipped[-1] == rig.ends[0].board_us(rig.clock.t)  # the newest primary
    await _cycle(rig)
    assert len(rig.driver.samples) > stepped  # fresh again: stepped again


async def test_a_board_that_never_samples_after_it_is_ready_stops_every_axis(
    two_unos: Rig,
) -> None:
    rig = two_unos
    # board 1 identified and took its CONFIG, then sends no telemetry at all: the loops hold
    # still for it, and not for ever
    for _ in range(60):  # 300 ms, under the link's 0.5 s telemetry timeout
        await _cycle(rig, secondary=False)
    assert rig.driver.samples == []  # nothing was stepped without board 1
    assert rig.driver.stops
    assert rig.driver.stops[0].startswith("no sample from board 1")
    assert rig.driver.downs == []
    assert len(rig.driver.skipped) >= 50  # and every held cycle was watched


async def test_a_board_lost_stops_every_axis_on_every_board(two_unos: Rig) -> None:
    rig = two_unos
    for _ in range(5):
        await _cycle(rig)
    assert any(rig.ends[0].motors()[-1].duty)
    # board 1 falls silent (and deaf) for longer than the telemetry timeout; board 0 goes on
    rig.ends[1].mute = True
    for _ in range(120):
        await _cycle(rig, secondary=False)
        if rig.driver.downs:
            break
    # first: unheard for longer than a command is repeated unchanged (150 ms) stops all
    assert rig.driver.stops
    assert rig.driver.stops[0].startswith("no sample from board 1")
    assert rig.driver.downs
    assert rig.driver.downs[0].startswith("board 1")
    assert rig.ends[0].motors()[-1].duty == (0,) * 6  # the other board zeroed at once
    assert rig.boards.state is not LinkState.READY
    stepped = len(rig.driver.samples)
    for _ in range(5):
        await _cycle(rig, secondary=False)
    assert len(rig.driver.samples) == stepped  # nothing is stepped while one board is down


async def test_a_host_stall_that_reads_the_primarys_backlog_first_stops_nothing(
    two_unos: Rig,
) -> None:
    rig = two_unos
    for _ in range(5):
        await _cycle(rig)
    # the host was off the CPU for 300 ms: both boards' frames waited; board 0's are read first
    start = rig.clock.t
    rig.clock.t += 0.3
    b0, b1 = rig.ends
    b0.send(*(b0.telemetry(start + 0.005 * k) for k in range(1, 61)))
    await _settle()
    b1.send(*(b1.telemetry(start + 0.005 * k - 0.0033) for k in range(1, 61)))
    await _settle()
    for _ in range(5):
        await _cycle(rig)
    assert rig.driver.stops == []
    assert rig.driver.downs == []
    assert any(rig.ends[0].motors()[-1].duty)  # driving on


async def test_estop_and_clear_go_to_every_board(two_unos: Rig) -> None:
    rig = two_unos
    assert rig.boards.estop() is True
    await _settle()
    assert all(any(isinstance(m, EStop) for m in b.received) for b in rig.ends)
    assert rig.boards.clear() is True
    await _settle()
    assert all(any(isinstance(m, Clear) for m in b.received) for b in rig.ends)


async def test_a_board_watchdog_zeroes_all_a_reset_stops_all_an_estop_on_one_holds_all(
    two_unos: Rig,
) -> None:
    rig = two_unos
    for _ in range(3):
        await _cycle(rig)
    assert any(rig.ends[0].motors()[-1].duty)
    rig.ends[1].send(Fault(FaultCode.WATCHDOG, Fault.BOARD_CHANNEL, 100, 0))
    await _settle()
    assert rig.ends[0].motors()[-1].duty == (0,) * 6  # board 0 zeroed with board 1
    assert rig.driver.faults[-1][1] == "board 1 (board 1) (every board zeroed)"
    assert rig.driver.stops == []  # the move goes on at the next sample, all boards together
    await _cycle(rig)
    assert any(rig.ends[0].motors()[-1].duty)
    rig.ends[1].send(Fault(FaultCode.HW_RESET, Fault.BOARD_CHANNEL, 0, 0))
    await _settle()
    assert rig.driver.stops
    assert "HW_RESET on board 1" in rig.driver.stops[0]
    rig.ends[1].send(Fault(FaultCode.ESTOP_BUTTON, Fault.BOARD_CHANNEL, 0, 0))
    await _settle()
    await _settle()
    assert any(isinstance(m, EStop) for m in rig.ends[0].received)  # fanned out


async def test_a_board_whose_flags_show_a_tripped_watchdog_holds_every_board_at_zero(
    two_unos: Rig,
) -> None:
    rig = two_unos
    for _ in range(3):
        await _cycle(rig)
    assert any(rig.ends[0].motors()[-1].duty)
    # board 1's watchdog tripped and its FAULT was lost: its flags say so
    rig.ends[1].flags = int(StateFlag.ARMED | StateFlag.WATCHDOG)
    await _cycle(rig)
    assert rig.ends[0].motors()[-1].duty == (0,) * 6  # board 0 held with it
    assert rig.ends[1].motors()[-1].duty == (0,) * 6  # and board 1 sent a MOTOR that re-arms it
    assert rig.boards.watchdog_holds == 1
    rig.ends[1].flags = int(StateFlag.ARMED)  # that MOTOR reached it
    await _cycle(rig)
    assert any(rig.ends[0].motors()[-1].duty)  # every board drives on together
    assert rig.driver.stops == []
    # ... and a board that never hears its commands again stops every axis, named
    rig.ends[1].flags = int(StateFlag.ARMED | StateFlag.WATCHDOG)
    for _ in range(40):  # 200 ms
        await _cycle(rig)
    assert all(m.duty == (0,) * 6 for m in rig.ends[0].motors()[-30:])
    assert rig.driver.stops
    assert "watchdog of board 1" in rig.driver.stops[0]
    assert "stays tripped" in rig.driver.stops[0]
    assert len(rig.driver.stops) == 1
    assert len(rig.driver.skipped) >= 30  # the held cycles were watched


async def test_a_fault_on_a_channel_no_cable_uses_is_not_monitored(two_unos: Rig) -> None:
    rig = two_unos
    rig.ends[1].send(Fault(FaultCode.SENSOR_RAIL, 4, 0, 0))  # board 1 channel 4: unused
    rig.ends[1].send(Fault(FaultCode.SENSOR_RAIL, 1, 0, 0))  # board 1 channel 1: cable 8
    await _settle()
    assert rig.driver.faults == [
        (int(FaultCode.SENSOR_RAIL), "board 1 (board 1) channel 1 (axis 7)")
    ]
    # and its rail bit never reaches the loops
    await _cycle(rig)
    await _cycle(rig)
    stepped = len(rig.driver.samples)
    rig.clock.t += 0.0017
    rig.ends[1].send(rig.ends[1].telemetry(rig.clock.t, rail_mask=0b110000))
    await _settle()
    rig.clock.t += 0.0033
    rig.ends[0].send(rig.ends[0].telemetry(rig.clock.t))
    await _settle()
    assert len(rig.driver.samples) == stepped + 1
    assert rig.driver.samples[-1].telemetry.rail_mask == 0


async def test_one_mega_pads_config_and_motor_to_twelve_channels() -> None:
    rig = await _make("cablectl-3seg-mega.toml", (12,))
    try:
        await asyncio.wait_for(rig.driver.ready.wait(), T)
        for _ in range(3):
            await _cycle(rig)
        mega = rig.ends[0]
        [config] = [m for m in mega.received if isinstance(m, BoardConfig)][-1:]
        assert config.channels() == 12
        assert config.soft_min == (100,) * 9 + (0,) * 3
        assert config.soft_max == (16000,) * 9 + (16368,) * 3
        assert mega.motors()[-1].duty == (*rig.driver.duty, 0, 0, 0)
        assert rig.driver.samples[-1].telemetry.raw == mega.raw[:9]
    finally:
        rig.task.cancel()
        with contextlib.suppress(asyncio.CancelledError, RuntimeError):
            await rig.task


async def test_a_board_without_a_channel_the_robot_needs_is_refused() -> None:
    rig = await _make("cablectl-3seg-mega.toml", (6,))  # an Uno where the Mega should be
    try:
        for _ in range(200):
            await asyncio.sleep(0.002)
            if rig.boards.state is LinkState.REFUSED:
                break
        assert rig.boards.state is LinkState.REFUSED
        assert "6 channels" in (rig.boards.last_error or "")
        assert not [m for m in rig.ends[0].received if isinstance(m, BoardConfig)]
        assert rig.driver.readies == 0
    finally:
        rig.task.cancel()
        with contextlib.suppress(asyncio.CancelledError, RuntimeError):
            await rig.task


async def test_each_boards_clock_offset_and_rate_against_the_primary_are_measured() -> None:
    """Board 1's clock starts 2.5 s ahead and runs 500 ppm faster than board 0's; the
    fastest deliveries of both carry 0.2 ms of transport delay, the others up to 2 ms more."""
    rig = await _make(
        "cablectl-3seg-2uno.toml", (6, 6), origins_us=(0, 2_500_000), ppm=(-150.0, 350.0)
    )
    try:
        await asyncio.wait_for(rig.driver.ready.wait(), T)
        b0, b1 = rig.ends
        delays0 = [0.0002, 0.0009, 0.0005, 0.0007]
        delays1 = [0.0002, 0.0012, 0.0022, 0.0007]
        t = rig.clock.t
        for k in range(1600):  # 8 s of host time at 200 Hz; board 1 samples 1.7 ms after 0
            taken1 = t + 0.0017
            rig.clock.t = taken1 + delays1[k % 4]
            b1.send(b1.telemetry(taken1))
            await asyncio.sleep(0)
            taken0 = t + 0.005
            rig.clock.t = taken0 + delays0[k % 4]
            b0.send(b0.telemetry(taken0))
            await asyncio.sleep(0)
            t += 0.005
        await _settle()
        [_, second] = rig.boards.boards_summary()
        clock = second["clock"]
        true_offset = b1.board_us(rig.clock.t) - b0.board_us(rig.clock.t)
        print(
            f"offset {clock['offset_us']:.1f} us (true {true_offset} us), rate "
            f"{clock['rate_ppm']:.1f} ppm (true 500), fit RMS {clock['fit_residual_us']:.1f} us"
        )
        assert clock["offset_us"] == pytest.approx(true_offset, abs=50.0)
        assert clock["rate_ppm"] == pytest.approx(500.0, abs=20.0)
        skew = clock["skew"]
        assert skew["count"] > 1000
        assert -3000.0 < skew["p50_us"] < 6000.0
    finally:
        rig.task.cancel()
        with contextlib.suppress(asyncio.CancelledError, RuntimeError):
            await rig.task
