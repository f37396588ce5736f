"""The emulator on several boards: one robot plant, one board model (and port) per board.

Sans-I/O first (the boards driven by the project codec in emulated time), then the group on
its ptys, opened with pyserial-asyncio like the daemon does.
"""

from __future__ import annotations

import asyncio
import itertools
from collections import Counter
from dataclasses import replace
from pathlib import Path

import serial_asyncio

from cablectl.emulator import BoardParams, ClockMode, Emulator, EmulatorParams
from cablectl.emulator.board import SPARE_INPUT_RAW, BoardModel
from cablectl.emulator.group import BOOT_STAGGER_S, build_boards
from cablectl.protocol import (
    BoardConfig,
    Direction,
    FrameDecoder,
    FrameEncoder,
    Hello,
    Identify,
    Message,
    MotorCommand,
    Telemetry,
)
from cablectl.robot.description import RobotDescription

ROBOTS = Path(__file__).resolve().parents[2] / "examples" / "robots"
TWO_UNOS = RobotDescription.from_toml(ROBOTS / "cablectl-3seg-2uno.toml")
MEGA = RobotDescription.from_toml(ROBOTS / "cablectl-3seg-mega.toml")


class Wire:
    """The host's end of one board, in emulated time."""

    def __init__(self, board: BoardModel) -> None:
        self.board = board
        self.enc = FrameEncoder()
        self.dec = FrameDecoder(Direction.BOARD_TO_HOST, board.board_channels)
        self.got: list[Message] = []

    def send(self, message: Message, t: float) -> None:
        self._take(self.board.receive(self.enc.encode(message), t))

    def run(self, t: float) -> None:
        self._take(self.board.advance(t))

    def _take(self, data: bytes) -> None:
        self.got.extend(f.message for f in self.dec.feed(data))

    def telemetry(self) -> list[Telemetry]:
        return [m for m in self.got if isinstance(m, Telemetry)]


def _params(robot: RobotDescription) -> EmulatorParams:
    return EmulatorParams.ideal(seed=2, robot=robot, board=BoardParams(boot_delay_s=0.0))


def _arm(wires: list[Wire], t: float) -> None:
    for w in wires:
        n = w.board.board_channels
        w.send(Hello(), t)
        w.send(BoardConfig(soft_min=(0,) * n, soft_max=(16368,) * n), t)


def test_two_unos_share_one_plant_each_driving_its_own_cables() -> None:
    boards = build_boards(_params(TWO_UNOS))
    assert [b.board_channels for b in boards] == [6, 6]
    assert boards[0].plant is boards[1].plant
    for b in boards:
        b.reset(0.0)
    wires = [Wire(b) for b in boards]
    t = 0.01
    for w in wires:
        w.run(t)
    _arm(wires, t)
    start = boards[0].plant.actuators.positions_mm
    for _ in range(400):  # 2 s: board 1 drives its channel 1 (cable 8) only
        t += 0.005
        wires[1].send(MotorCommand((0, 700, 0, 0, 0, 0)), t)
        wires[0].send(MotorCommand((0,) * 6), t)
    after = boards[0].plant.actuators.positions_mm
    assert after[7] > start[7] + 3.0
    assert [
        round(a - s, 6) for i, (a, s) in enumerate(zip(after, start, strict=True)) if i != 7
    ] == [0.0] * 8
    # board 1 reads cables 7-9 on its channels 0-2, and mid-scale on the unused 3-5
    tel = wires[1].telemetry()[-1]
    assert tel.raw[3:] == (SPARE_INPUT_RAW,) * 3
    assert tel.rail_mask == 0
    t0 = wires[0].telemetry()[-1]
    assert abs(t0.raw[0] - tel.raw[0]) < 50  # cable 1 and cable 7 both near mid-stroke


def test_each_board_has_its_own_clock_offset_drift_and_sampling_phase() -> None:
    boards = build_boards(_params(TWO_UNOS))
    specs = TWO_UNOS.boards
    for b in boards:
        b.reset(0.0)
    wires = [Wire(b) for b in boards]
    _arm(wires, 0.01)
    for w in wires:
        w.run(20.0)
    t = 20.0
    times = [b.board_time_at(t) for b in boards]
    assert None not in times
    # board time = clock_offset_us + (t - sketch start) (1 + ppm): the file's clocks
    for b, spec, got in zip(boards, specs, times, strict=True):
        start = b.params.board.boot_delay_s
        expected = spec.clock_offset_us + (t - start) * 1e6 * (1 + spec.clock_ppm * 1e-6)
        assert abs(got - expected) <= 1  # type: ignore[operator]
    assert boards[1].params.board.boot_delay_s - boards[0].params.board.boot_delay_s == (
        BOOT_STAGGER_S
    )
    stamps = [[tel.board_time_us for tel in w.telemetry()] for w in wires]
    steps = [Counter(b - a for a, b in itertools.pairwise(s)).most_common(1)[0][0] for s in stamps]
    # each board samples every 5 ms of its own clock
    assert steps == [5000, 5000]


def test_a_mega_board_has_twelve_channels_for_nine_cables() -> None:
    [mega] = build_boards(_params(MEGA))
    assert mega.board_channels == 12
    mega.reset(0.0)
    wire = Wire(mega)
    _arm([wire], 0.01)
    for k in range(1, 50):
        wire.send(MotorCommand((0,) * 12), 0.01 + 0.005 * k)
    tel = wire.telemetry()[-1]
    assert len(tel.raw) == 12
    assert tel.raw[9:] == (SPARE_INPUT_RAW,) * 3
    ident = [m for m in wire.got if isinstance(m, Identify)][-1]
    assert ident.channel_count == 12


async def test_the_group_serves_a_pty_per_board_on_one_clock(tmp_path: Path) -> None:
    params = replace(_params(TWO_UNOS), board=BoardParams(boot_delay_s=0.0))
    links = [str(tmp_path / "a"), str(tmp_path / "b")]
    emu = Emulator.group(params, links=links, clock=ClockMode.FAST)
    async with emu:
        assert [e.link_path for e in emu.boards] == links
        assert emu.followers[0].now() == emu.now()
        idents = []
        for link in links:
            reader, writer = await serial_asyncio.open_serial_connection(url=link, baudrate=250000)
            decoder = FrameDecoder(Direction.BOARD_TO_HOST)
            writer.write(FrameEncoder().encode(Hello()))
            found = None
            for _ in range(200):
                data = await asyncio.wait_for(reader.read(256), 5.0)
                found = next(
                    (f.message for f in decoder.feed(data) if isinstance(f.message, Identify)),
                    None,
                )
                if found is not None:
                    break
            idents.append(found)
            writer.close()
        assert [i.channel_count if i else None for i in idents] == [6, 6]
        times = emu.board_times_us()
        assert times[0] is not None
        assert times[1] is not None
        assert times[1] >= 2_500_000  # board 1's clock starts at 2.5 s
