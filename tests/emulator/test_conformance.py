"""protocol.md Part 1 rules (the conformance table, §1.8) on both emulator backends.

``model``: the Python model of the firmware (cablectl.emulator.firmware); ``firmware``: the
compiled sketch in simavr (cablectl.emulator.simavr), skipped locally without avr-gcc and
libsimavr, required in CI. Both run behind the same board model, driven sans-I/O by Host.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterator

import pytest
from emulator_harness import Host, fast_params

from cablectl.emulator import BoardModel, EmulatorParams, SensorMode, SensorParams
from cablectl.protocol import (
    Ack,
    BoardConfig,
    Clear,
    EStop,
    Fault,
    FaultCode,
    FrameEncoder,
    Identify,
    MotorCommand,
    MsgType,
    Nack,
    NackCode,
    Ping,
    Pong,
    StateFlag,
    Telemetry,
)

BACKENDS = ("model", "firmware")


def _board_of(backend: str, params: EmulatorParams) -> Iterator[BoardModel]:
    """The model board, or the firmware in simavr (closed after the test)."""
    if backend == "model":
        yield BoardModel(params, 0.0)
        return
    from cablectl.emulator.simavr import SimavrBoard
    from fwbuild import firmware_backend

    elf, simrun = firmware_backend()
    sim = SimavrBoard(elf, params, 0.0, simrun=simrun)
    try:
        yield sim
    finally:
        sim.close()


@pytest.fixture(params=BACKENDS)
def board(request: pytest.FixtureRequest) -> Iterator[BoardModel]:
    yield from _board_of(request.param, fast_params(seed=4))


def booted(board: BoardModel) -> Host:
    host = Host(board)
    host.run(0.02)  # the boot IDENTIFY; the first sample (5 ms + acquisition)
    return host


def armed(board: BoardModel) -> Host:
    host = booted(board)
    host.arm()
    host.run(0.01)
    return host


def nacks(host: Host) -> list[tuple[int, int]]:
    return [(n.acked_type, n.code) for n in host.of(Nack)]


def test_timers_before_buffered_input(board: BoardModel) -> None:
    """R-TIMERS-FIRST: a 150 ms main-loop stall, a MOTOR buffered meanwhile: the trip first."""
    host = armed(board)
    host.run(0.02, duty=[300] * 6)
    board.hang(0.15, host.t)
    host.run(0.02)
    host.send(MotorCommand(duty=(200,) * 6))
    host.clear()
    host.run(0.2)
    faults = host.of(Fault)
    assert [f.code for f in faults] == [FaultCode.WATCHDOG]
    assert faults[0].detail >= 150
    assert host.of(Telemetry)[1].duty == (200,) * 6  # then the buffered MOTOR applies


def test_motor_checks_in_order(board: BoardModel) -> None:
    """R-MOTOR-ORDER: NOT_ARMED, then ESTOP_LATCHED, then BAD_VALUE."""
    host = booted(board)
    host.send(EStop())
    host.send(MotorCommand(duty=(5000,) * 6))
    host.run(0.01)
    host.arm()
    host.run(0.01)
    host.send(MotorCommand(duty=(5000,) * 6))
    host.run(0.01)
    host.send(Clear())
    host.send(MotorCommand(duty=(5000,) * 6))
    host.run(0.01)
    motor = [code for kind, code in nacks(host) if kind == MsgType.MOTOR]
    assert motor == [NackCode.NOT_ARMED, NackCode.ESTOP_LATCHED, NackCode.BAD_VALUE]


def test_last_motor_seq_and_refused_motors(board: BoardModel) -> None:
    """R-LAST-MOTOR-SEQ: 0 until the first accepted MOTOR; refusals and HELLO keep it."""
    host = armed(board)
    assert {t.last_motor_seq for t in host.telemetry()} == {0}
    accepted = host.send(MotorCommand(duty=(100,) * 6))
    host.send(MotorCommand(duty=(1001,) * 6))
    host.arm()
    host.run(0.01)  # the frames' time on the wire (40 us a byte in simavr)
    host.clear()
    host.run(0.02)
    assert {t.last_motor_seq for t in host.telemetry()} == {accepted}


def test_refused_motor_does_not_feed_the_watchdog(board: BoardModel) -> None:
    """R-MOTOR-REFUSED: only an accepted MOTOR restarts the command watchdog.

    The refused MOTORs' bytes keep the line busy, so the trip is the hard bound (R-WATCHDOG).
    """
    host = armed(board)
    host.send(MotorCommand(duty=(100,) * 6))
    host.clear()
    host.run(0.35, duty=[1001] * 6)
    assert [(f.code, f.detail) for f in host.of(Fault)] == [(FaultCode.WATCHDOG, 300)]


def garbled_motor(host: Host) -> bytes:
    """A MOTOR frame whose CRC is spoiled: bytes on the line, but no valid MOTOR."""
    frame = bytearray(host.encoder.encode(MotorCommand(duty=(700,) * 6)))
    frame[-3] ^= 0x01
    return bytes(frame)


def run_garbled(host: Host, duration_s: float, step_s: float = 0.005) -> None:
    """Let ``duration_s`` pass, a garbled MOTOR (now and then after a LEN-like byte) each step.

    The receiver stalls on a byte that reads as a LEN (0x30, or a garbled frame's SEQ) until
    enough bytes came; the last step ends with 63 bytes 0x00 (never a LEN, like ESTOP's
    preamble), so no stall is left and a valid frame sent next is found at once.
    """
    end = host.t + duration_s
    k = 0
    while host.t < end - 1e-12:
        host.t = min(host.t + step_s, end)
        host.deliver(host.board.advance(host.t))
        tail = b"\x00" * 63 if host.t >= end - 1e-12 else b""
        host.send_raw((b"\x30" if k % 4 == 0 else b"") + garbled_motor(host) + tail)
        k += 1


def watchdog_faults(host: Host) -> list[int]:
    """The ``detail`` (ms since the last MOTOR) of every FAULT WATCHDOG."""
    return [f.detail for f in host.of(Fault) if f.code == FaultCode.WATCHDOG]


def test_silent_host_trips_the_watchdog_at_the_timeout(board: BoardModel) -> None:
    """R-WATCHDOG: no MOTOR and no byte at all for watchdog_ms: outputs 0, one FAULT."""
    host = armed(board)
    host.run(0.02, duty=[300] * 6)
    host.clear()
    host.run(0.095)
    assert watchdog_faults(host) == []
    host.run(0.01)
    assert watchdog_faults(host) == [100]
    assert host.telemetry()[-1].duty == (0,) * 6
    assert host.telemetry()[-1].state_flags & StateFlag.WATCHDOG


def test_garbled_line_trips_the_watchdog_at_three_timeouts(board: BoardModel) -> None:
    """R-WATCHDOG: bytes every 5 ms but no valid MOTOR: driven on until 300 ms, then the trip."""
    host = armed(board)
    host.run(0.02, duty=[300] * 6)
    host.clear()
    run_garbled(host, 0.29)
    assert watchdog_faults(host) == []
    assert host.telemetry()[-1].duty == (300,) * 6
    run_garbled(host, 0.02)
    assert watchdog_faults(host) == [300]
    assert host.telemetry()[-1].duty == (0,) * 6


def test_a_valid_motor_restarts_both_watchdog_clocks(board: BoardModel) -> None:
    """R-WATCHDOG: a MOTOR on a garbled line gives 300 ms again; a host then silent, 100 ms."""
    host = armed(board)
    host.run(0.02, duty=[300] * 6)
    run_garbled(host, 0.25)
    host.send(MotorCommand(duty=(200,) * 6))
    run_garbled(host, 0.25)
    host.send(MotorCommand(duty=(250,) * 6))
    host.clear()
    host.run(0.095)
    assert watchdog_faults(host) == []
    assert host.telemetry()[-1].duty == (250,) * 6
    host.run(0.01)
    assert watchdog_faults(host) == [100]


def test_hello_disarms_the_watchdog_until_a_motor(board: BoardModel) -> None:
    """R-HELLO-DISARMS: HELLO every 250 ms for 2 s after driving (a host that cannot hear the
    board, R-HELLO-REPEAT): outputs 0, no trip, no FAULT; the next MOTOR arms it again."""
    host = armed(board)
    host.run(0.02, duty=[300] * 6)
    host.arm()
    host.run(0.01)  # the HELLO's time on the wire
    host.clear()
    for _ in range(8):
        host.run(0.25)
        host.arm()
    host.run(0.25)
    telemetry = host.telemetry()
    assert len(telemetry) > 300
    assert all(t.duty == (0,) * 6 for t in telemetry)
    assert not any(t.state_flags & StateFlag.WATCHDOG for t in telemetry)
    assert watchdog_faults(host) == []
    host.send(MotorCommand(duty=(0,) * 6))
    host.run(0.095)
    assert watchdog_faults(host) == []
    host.run(0.01)
    assert watchdog_faults(host) == [100]


def test_bytes_after_a_watchdog_trip_do_not_resume(board: BoardModel) -> None:
    """R-WATCHDOG: after a trip, garbage, PINGs and refused MOTORs re-arm nothing."""
    host = armed(board)
    host.run(0.02, duty=[300] * 6)
    host.run(0.12)
    assert watchdog_faults(host) == [100]
    host.clear()
    for k in range(20):
        run_garbled(host, 0.005)
        host.send(Ping(token=k) if k % 2 else MotorCommand(duty=(1001,) * 6))
    telemetry = host.telemetry()
    assert telemetry
    assert all(t.duty == (0,) * 6 and t.state_flags & StateFlag.WATCHDOG for t in telemetry)
    assert watchdog_faults(host) == []
    host.run(0.02, duty=[400] * 6)
    assert host.telemetry()[-1].duty == (400,) * 6
    assert not host.telemetry()[-1].state_flags & StateFlag.WATCHDOG


def test_any_first_host_seq_is_accepted(board: BoardModel) -> None:
    """R-HOST-SEQ: the board expects no particular SEQ (early frames die in the bootloader)."""
    host = booted(board)
    host.encoder = FrameEncoder(first_seq=201)
    host.arm()
    host.run(0.01)
    assert len(host.of(Identify)) == 2
    assert host.telemetry()


def test_estop_clear_ping_and_faults_before_hello(board: BoardModel) -> None:
    """R-BEFORE-HELLO: ESTOP, CLEAR, PING honoured and FAULTs sent in WAIT_HELLO; no TELEMETRY."""
    host = booted(board)
    host.send(Ping(token=7))
    host.send(EStop())
    host.send(EStop())  # R-ESTOP-REPEAT: ACKed again, FAULT ESTOP once
    host.run(0.01)
    board.set_sensor_mode(2, SensorMode.OPEN)
    host.run(0.02)
    host.send(Clear())
    host.run(0.01)
    assert [p.token for p in host.of(Pong)] == [7]
    acks = [a.acked_type for a in host.of(Ack)]
    assert acks == [MsgType.ESTOP, MsgType.ESTOP, MsgType.CLEAR]
    codes = [(f.code, f.channel) for f in host.of(Fault)]
    # CLEAR released the rail latch; the wiper is still lifted, so it latches (and reports) again
    assert codes == [(FaultCode.ESTOP, 255), (FaultCode.SENSOR_RAIL, 2), (FaultCode.SENSOR_RAIL, 2)]
    assert host.telemetry() == []


@pytest.mark.parametrize(("window", "accepted"), [(32, False), (33, True)])
def test_config_soft_window_must_exceed_the_hysteresis(
    board: BoardModel, window: int, accepted: bool
) -> None:
    """R-SOFT-WINDOW: CONFIG refuses soft_max - soft_min <= 32 (NACK BAD_VALUE)."""
    host = armed(board)
    config = dataclasses.replace(
        BoardConfig(), soft_min=(8000,) * 6, soft_max=(8000 + window,) + (16368,) * 5
    )
    host.send(config)
    host.run(0.01)
    if accepted:
        assert [a.acked_type for a in host.of(Ack)] == [MsgType.CONFIG]
    else:
        assert nacks(host) == [(MsgType.CONFIG, NackCode.BAD_VALUE)]


def test_config_before_hello_is_not_armed_every_time(board: BoardModel) -> None:
    """R-CONFIG-NOT-ARMED."""
    host = booted(board)
    host.send(BoardConfig())
    host.send(BoardConfig())
    host.run(0.01)
    assert nacks(host) == [(MsgType.CONFIG, NackCode.NOT_ARMED)] * 2


def test_rail_latched_channel_has_no_soft_limit(board: BoardModel) -> None:
    """R-RAIL-LIMITS: a rail-latched channel's limits are not evaluated until CLEAR."""
    host = armed(board)
    host.send(dataclasses.replace(BoardConfig(), soft_min=(1000,) * 6))
    host.run(0.01)
    board.set_sensor_mode(0, SensorMode.OPEN)
    host.clear()
    host.run(0.05, duty=[0] * 6)
    assert [(f.code, f.channel) for f in host.of(Fault)] == [(FaultCode.SENSOR_RAIL, 0)]
    assert all(t.limit_mask == 0 for t in host.telemetry())
    # R-RAIL-CONFIRM: latched by the sample that confirms the low rail (one after it is seen)
    assert all(t.rail_mask == 1 for t in host.telemetry()[2:])


def test_sample_grid_survives_hello_and_stalls(board: BoardModel) -> None:
    """R-GRID: board_time_us is the instant t0 + k/rate; HELLO and stalls keep the phase."""
    host = armed(board)
    host.run(0.05, duty=[0] * 6)
    host.arm()
    host.run(0.05, duty=[0] * 6)
    board.hang(0.033, host.t)
    host.run(0.06, duty=[0] * 6)
    times = [t.board_time_us for t in host.telemetry()]
    steps = [b - a for a, b in itertools.pairwise(times)]
    assert all(s % 5000 == 0 for s in steps), steps
    assert max(steps) >= 30000  # the stall skipped instants: no burst, no re-phasing
    flags = {t.state_flags & StateFlag.ARMED for t in host.telemetry()}
    assert flags == {StateFlag.ARMED}


def test_rate_change_restarts_the_grid(board: BoardModel) -> None:
    """R-GRID: a CONFIG changing the rate starts the grid again one new period on."""
    host = armed(board)
    host.run(0.02, duty=[0] * 6)
    host.send(dataclasses.replace(BoardConfig(), sample_rate_hz=250))
    host.run(0.01, duty=[0] * 6)  # the CONFIG on the wire; a sample under way at 200 Hz
    host.clear()
    host.run(0.05, duty=[0] * 6)
    times = [t.board_time_us for t in host.telemetry()]
    assert {b - a for a, b in itertools.pairwise(times)} == {4000}


@pytest.fixture(params=BACKENDS)
def exact_board(request: pytest.FixtureRequest) -> Iterator[BoardModel]:
    """A board whose SoftPots are linear and noise-free: every reading is set exactly."""
    params = dataclasses.replace(
        fast_params(seed=4, ideal=True), sensor=SensorParams(noise_counts=0.0, nonlinearity_mm=0.0)
    )
    yield from _board_of(request.param, params)


def _position_for_counts(counts: int) -> float:
    """The actuator position (mm) at which a linear SoftPot reads exactly ``counts``."""
    return counts / 1023 * 200.0 - 25.0


def test_hysteresis_bounds_are_exact(exact_board: BoardModel) -> None:
    """R-HYSTERESIS: entered at raw >= soft_max, held at soft_max - 32, released below it."""
    board = exact_board
    host = armed(board)
    host.send(dataclasses.replace(BoardConfig(), soft_max=(9008,) + (16368,) * 5))
    host.run(0.01, duty=[0] * 6)
    steps = [(563, True), (562, True), (561, True), (563, True), (560, False)]  # raw = 16 x
    entries: list[int] = []
    for counts, held in steps:
        board.set_positions_mm([_position_for_counts(counts)] + [75.0] * 5, host.t)
        host.clear()
        host.run(0.02, duty=[0] * 6)
        last = host.telemetry()[-1]
        assert last.raw[0] == counts * 16
        assert bool(last.limit_mask & 1) is held, counts
        entries += [f.detail for f in host.of(Fault) if f.code == FaultCode.SOFT_LIMIT]
    assert entries == [9008]  # reported once, when entered; noise back over it is no new entry


def test_outputs_wait_for_the_first_sample(board: BoardModel) -> None:
    """R-OUTPUTS-ZERO: armed and commanded before the first sample: nothing moves yet."""
    host = Host(board)
    while not host.of(Identify):  # the boot announcement (bytes before it are lost)
        host.run(0.0005)
    host.arm()
    host.send(MotorCommand(duty=(1000,) * 6))
    host.run(0.004 - host.t)  # the first instant is 5 ms after boot
    assert host.t < 0.005
    assert board.positions_mm == (75.0,) * 6
    host.run(0.1, duty=[1000] * 6)
    assert all(p > 75.0 for p in board.positions_mm)


def test_estop_button_latches_reports_and_holds_until_released_and_cleared(
    board: BoardModel,
) -> None:
    """R-ESTOP-BUTTON: the button (its contact opens the SoftPots' supply) latches the stop."""
    from cablectl.emulator.faults import FaultKind, FaultSpec, apply_board_fault

    host = armed(board)
    host.run(0.03, duty=[300] * 6)
    assert host.telemetry()[-1].duty == (300,) * 6
    host.clear()
    host.deliver(apply_board_fault(board, FaultSpec(kind=FaultKind.ESTOP_BUTTON), host.t))
    host.run(0.03, duty=[300] * 6)
    faults = host.of(Fault)
    assert [f.code for f in faults] == [FaultCode.ESTOP_BUTTON]  # no SENSOR_RAIL, no ESTOP
    assert faults[0].channel == 255
    pressed = [t for t in host.telemetry() if t.state_flags & StateFlag.ESTOP_BUTTON]
    assert pressed, "TELEMETRY shows the button"
    assert all(t.state_flags & StateFlag.ESTOP for t in pressed)
    assert all(t.duty == (0,) * 6 for t in pressed)
    assert {t.rail_mask for t in host.telemetry()} == {0}
    # a CLEAR while the button is down releases nothing
    host.send(Clear())
    host.run(0.02, duty=[300] * 6)
    assert (MsgType.CLEAR, NackCode.ESTOP_LATCHED) in nacks(host)
    assert host.telemetry()[-1].state_flags & StateFlag.ESTOP
    # released: the latch holds until a CLEAR
    board.clear_faults()
    host.clear()
    host.run(0.03, duty=[300] * 6)
    last = host.telemetry()[-1]
    assert last.state_flags & StateFlag.ESTOP
    assert not last.state_flags & StateFlag.ESTOP_BUTTON
    assert last.duty == (0,) * 6
    host.send(Clear())
    host.run(0.02)
    assert any(a.acked_type == MsgType.CLEAR for a in host.of(Ack))
    host.clear()
    host.run(0.03, duty=[300] * 6)
    assert host.telemetry()[-1].duty == (300,) * 6
    assert not host.of(Fault)


def test_telemetry_reports_the_duty_the_pins_drive(board: BoardModel) -> None:
    """R-TELEMETRY-DUTY: 1..3 per mille give compare value 0: the pins drive 0, and say so."""
    host = armed(board)
    host.run(0.03, duty=[3, -3, 4, -4, 1000, 0])
    assert host.telemetry()[-1].duty == (0, 0, 4, -4, 1000, 0)


def test_clear_zeroes_every_channel_and_keeps_the_watchdog_flag(board: BoardModel) -> None:
    """R-CLEAR: all outputs 0 until the next MOTOR; WATCHDOG untouched by CLEAR."""
    host = armed(board)
    host.run(0.03, duty=[300] * 6)
    host.run(0.15)  # a silent host: the watchdog trips
    assert host.telemetry()[-1].state_flags & StateFlag.WATCHDOG
    host.clear()
    host.send(Clear())
    host.run(0.02)
    assert any(a.acked_type == MsgType.CLEAR for a in host.of(Ack))
    assert all(t.state_flags & StateFlag.WATCHDOG for t in host.telemetry())
    assert all(t.duty == (0,) * 6 for t in host.telemetry())
    host.run(0.03, duty=[300] * 6)  # a MOTOR clears the flag and applies
    assert host.telemetry()[-1].duty == (300,) * 6
    assert not host.telemetry()[-1].state_flags & StateFlag.WATCHDOG
    host.run(0.01)
    host.send(Clear())  # while driving: every channel to 0, not only released ones
    host.clear()
    host.run(0.02)
    assert host.telemetry()[-1].duty == (0,) * 6


def test_a_duty_held_by_a_soft_limit_applies_again_when_it_releases(board: BoardModel) -> None:
    """R-LIMIT-RESUME, R-CONFIG-APPLY: no new MOTOR needed once the limit lets go."""
    host = armed(board)
    host.send(dataclasses.replace(BoardConfig(), soft_max=(1000,) * 6))  # mid-stroke is past it
    host.run(0.02)
    host.send(MotorCommand(duty=(300,) * 6))  # raises the reading: held back
    host.run(0.02)
    assert host.telemetry()[-1].duty == (0,) * 6
    assert host.telemetry()[-1].limit_mask == 0b111111
    host.send(BoardConfig())  # the window back to the whole track
    host.clear()
    host.run(0.02)
    assert host.telemetry()[-1].limit_mask == 0
    assert host.telemetry()[-1].duty == (300,) * 6


def test_telemetry_comes_in_the_order_of_its_instants(board: BoardModel) -> None:
    """R-TELEMETRY-TIME: each instant's TELEMETRY before any later one's, whatever the delay."""
    host = armed(board)
    host.send(dataclasses.replace(BoardConfig(), sample_rate_hz=500, oversample=3))
    host.run(0.01)
    host.clear()
    host.run(0.2, duty=[100] * 6, step_s=0.002)
    stamps = [t.board_time_us for t in host.telemetry()]
    assert len(stamps) >= 95
    assert all(b - a == 2000 for a, b in itertools.pairwise(stamps))
