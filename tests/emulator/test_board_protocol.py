"""The board model against protocol.md Part 1, driven by the project's codec in emulated time."""

from __future__ import annotations

import itertools

import pytest
from emulator_harness import Host, fast_params

from cablectl.emulator import BoardModel, BoardState, LinkDirection, SensorMode
from cablectl.emulator.params import EmulatorParams, SensorParams
from cablectl.protocol import (
    ADC_MAX,
    CHANNELS,
    PROTOCOL_VERSION,
    Ack,
    BoardConfig,
    Clear,
    EStop,
    Fault,
    FaultCode,
    Hello,
    Identify,
    MotorCommand,
    MsgType,
    Nack,
    NackCode,
    Ping,
    Pong,
    ResetCause,
    StateFlag,
    Telemetry,
)

FULL = (1000,) * CHANNELS
HALF = (500,) * CHANNELS


def faults(host: Host, code: FaultCode) -> list[Fault]:
    return [f for f in host.of(Fault) if f.code == code]


# ---------------------------------------------------------------- boot and handshake


def test_boot_sends_identify_unsolicited_after_the_boot_delay() -> None:
    host = Host(BoardModel(fast_params(boot_delay_s=0.8)))
    host.run(0.79)
    assert host.frames == []
    host.run(0.02)
    assert [type(f.message) for _, f in host.frames] == [Identify]
    t, frame = host.frames[0]
    assert frame.seq == 0
    assert 0.8 <= t <= 0.81


def test_bytes_sent_during_the_bootloader_are_ignored() -> None:
    host = Host(BoardModel(fast_params(boot_delay_s=0.5)))
    host.run(0.1)
    host.arm()  # lost: the sketch is not running yet
    host.run(1.0)
    assert host.board.state is BoardState.WAIT_HELLO
    assert host.telemetry() == []
    assert host.board.stats()["link_in"]["ignored"] > 0


def test_identify_fields() -> None:
    host = Host()
    host.arm()
    ident = host.of(Identify)
    assert len(ident) == 2  # the boot one and the HELLO reply
    reply = ident[1]
    assert reply.protocol_version == PROTOCOL_VERSION
    assert reply.channel_count == CHANNELS
    assert reply.adc_max == ADC_MAX == 1023 * 16
    assert (reply.sample_rate_hz, reply.oversample, reply.watchdog_ms) == (200, 4, 100)
    assert reply.reset_cause == ResetCause.POWER_ON
    assert reply.build_id == host.board.params.board.build_id
    assert host.board.state is BoardState.ARMED


def test_version_mismatch_nacks_and_never_streams() -> None:
    host = Host()
    seq = host.send(Hello(protocol_version=PROTOCOL_VERSION + 1))
    host.run(0.5, duty=HALF)
    assert [type(m) for m in (f.message for _, f in host.frames[:3])] == [Identify, Identify, Nack]
    nack = host.of(Nack)[0]
    assert (nack.acked_seq, nack.acked_type, nack.code) == (seq, MsgType.HELLO, NackCode.VERSION)
    assert host.telemetry() == []
    assert all(n.code == NackCode.NOT_ARMED for n in host.of(Nack)[1:])
    assert host.positions_mm() == (75.0,) * CHANNELS  # outputs stayed 0


def test_seq_numbers_count_every_frame_sent() -> None:
    host = Host()
    host.arm()
    host.run(0.1, duty=HALF)
    seqs = [f.seq for _, f in host.frames]
    assert seqs == [i & 0xFF for i in range(len(seqs))]


# ---------------------------------------------------------------- telemetry timing


def test_telemetry_at_200_hz_by_board_clock() -> None:
    host = Host()
    host.arm()
    host.run(2.0, duty=(0,) * CHANNELS, step_s=0.0037)  # host steps unrelated to the period
    times = [t.board_time_us for t in host.telemetry()]
    steps = {b - a for a, b in itertools.pairwise(times)}
    assert steps == {5000}
    assert len(times) in (399, 400, 401)


def test_configured_telemetry_rate() -> None:
    host = Host()
    host.arm()
    seq = host.send(BoardConfig(sample_rate_hz=50))
    ack = host.of(Ack)[-1]
    assert (ack.acked_seq, ack.acked_type) == (seq, MsgType.CONFIG)
    host.clear()
    host.run(1.0, duty=(0,) * CHANNELS)
    times = [t.board_time_us for t in host.telemetry()]
    assert {b - a for a, b in itertools.pairwise(times)} == {20000}
    host.send(Hello())
    assert host.of(Identify)[-1].sample_rate_hz == 50


def test_rate_that_does_not_divide_a_second_keeps_its_mean_period() -> None:
    host = Host()
    host.arm()
    host.send(BoardConfig(sample_rate_hz=300))
    host.clear()
    host.run(3.0, duty=(0,) * CHANNELS)
    times = [t.board_time_us for t in host.telemetry()]
    assert {b - a for a, b in itertools.pairwise(times)} <= {3333, 3334}
    assert (times[-1] - times[0]) / (len(times) - 1) == pytest.approx(1e6 / 300, abs=0.01)


def test_board_clock_wraps_like_micros() -> None:
    host = Host(BoardModel(fast_params(clock_start_us=2**32 - 20_000)))
    host.arm()
    host.run(0.1, duty=(0,) * CHANNELS)
    times = [t.board_time_us for t in host.telemetry()]
    assert max(times) > 2**32 - 10_000
    assert min(times) < 100_000
    steps = {(b - a) % 2**32 for a, b in itertools.pairwise(times)}
    assert steps == {5000}


def test_board_clock_drift_is_visible_against_true_time() -> None:
    host = Host(BoardModel(fast_params(clock_ppm=2000.0)))  # a 0.2 % fast resonator
    host.arm()
    host.clear()
    host.run(10.0, duty=(0,) * CHANNELS)
    tele = host.telemetry()
    arrival = [t for t, f in host.frames if isinstance(f.message, Telemetry)]
    board_s = (tele[-1].board_time_us - tele[0].board_time_us) / 1e6
    true_s = arrival[-1] - arrival[0]
    assert board_s / true_s == pytest.approx(1.002, abs=2e-4)


def test_bad_config_is_refused_whole() -> None:
    host = Host()
    host.arm()
    for bad in (
        BoardConfig(sample_rate_hz=501),
        BoardConfig(oversample=0),
        BoardConfig(watchdog_ms=10),
        BoardConfig(soft_min=(100,) * 6, soft_max=(100,) * 6),
    ):
        seq = host.send(bad)
        nack = host.of(Nack)[-1]
        assert (nack.acked_seq, nack.code) == (seq, NackCode.BAD_VALUE)
    host.send(Hello())
    assert host.of(Identify)[-1].sample_rate_hz == 200
    assert host.board.firmware is not None
    assert host.board.firmware.config == BoardConfig()


def test_config_before_hello_is_not_armed() -> None:
    host = Host()
    host.send(BoardConfig())
    assert host.of(Nack)[-1].code == NackCode.NOT_ARMED


# ---------------------------------------------------------------- motor, watchdog


def test_motor_moves_and_is_acknowledged_in_telemetry() -> None:
    host = Host()
    host.arm()
    host.run(1.0, duty=HALF)
    host.run(0.005)  # one more sample after the last MOTOR
    last = host.telemetry()[-1]
    assert last.duty == HALF
    assert last.last_motor_seq == host.encoder.last_seq
    assert all(p > 75.0 for p in host.positions_mm())  # positive duty pulls: higher reading
    first = host.telemetry()[0]
    assert all(b > a for a, b in zip(first.raw, last.raw, strict=True))


def test_motor_out_of_range_is_bad_value_and_changes_nothing() -> None:
    host = Host()
    host.arm()
    host.run(0.05, duty=HALF)
    seq = host.send(MotorCommand(duty=(1001, 0, 0, 0, 0, 0)))
    nack = host.of(Nack)[-1]
    assert (nack.acked_seq, nack.acked_type, nack.code) == (seq, MsgType.MOTOR, NackCode.BAD_VALUE)
    host.run(0.01)
    assert host.telemetry()[-1].duty == HALF


def test_watchdog_stops_outputs_in_time_and_faults_once() -> None:
    host = Host()
    host.arm()
    host.run(0.5, duty=FULL)
    last_motor_t = host.t
    host.run(1.0)
    period = 1 / 200
    stopped = [
        t for t, f in host.frames if isinstance(f.message, Telemetry) and f.message.duty == (0,) * 6
    ]
    assert stopped
    assert stopped[0] - last_motor_t <= 0.100 + period + 1e-9
    running = [
        t for t, f in host.frames if isinstance(f.message, Telemetry) and f.message.duty == FULL
    ]
    assert running[-1] - last_motor_t >= 0.095  # not earlier than the timeout either
    wd = faults(host, FaultCode.WATCHDOG)
    assert len(wd) == 1
    assert wd[0].channel == 255
    assert wd[0].detail == 100
    assert all(t.state_flags & StateFlag.WATCHDOG for t in host.telemetry()[-50:])
    # the motors stop moving
    p = host.positions_mm()
    host.run(0.5)
    assert host.positions_mm() == pytest.approx(p, abs=1e-6)


def test_watchdog_trip_is_not_latched() -> None:
    host = Host()
    host.arm()
    host.run(0.05, duty=HALF)
    host.run(0.3)
    assert len(faults(host, FaultCode.WATCHDOG)) == 1
    host.run(0.1, duty=HALF)
    last = host.telemetry()[-1]
    assert last.duty == HALF
    assert not last.state_flags & StateFlag.WATCHDOG
    host.run(0.3)
    assert len(faults(host, FaultCode.WATCHDOG)) == 2  # a new event


def test_configured_watchdog_timeout() -> None:
    host = Host()
    host.arm()
    host.send(BoardConfig(watchdog_ms=300))
    host.run(0.2, duty=HALF)
    t0 = host.t
    host.run(0.6)
    wd_times = [
        t
        for t, f in host.frames
        if isinstance(f.message, Fault) and f.message.code == FaultCode.WATCHDOG
    ]
    assert len(wd_times) == 1
    assert 0.3 - 1e-9 <= wd_times[0] - t0 <= 0.3 + 0.005 + 1e-9


# ---------------------------------------------------------------- estop


def test_estop_acks_faults_once_and_latches_through_hello_until_clear() -> None:
    host = Host()
    host.arm()
    host.run(0.2, duty=HALF)
    seq = host.send(EStop())
    kinds = [type(f.message) for _, f in host.frames[-2:]]
    assert kinds == [Ack, Fault]
    ack = host.of(Ack)[-1]
    assert (ack.acked_seq, ack.acked_type) == (seq, MsgType.ESTOP)
    assert host.board.firmware is not None
    assert host.board.firmware.applied == (0,) * 6
    host.send(EStop())  # the host retransmits until it sees the ACK: no second FAULT
    assert len(faults(host, FaultCode.ESTOP)) == 1
    host.send(Hello())
    host.run(0.35, duty=HALF)
    tele = host.telemetry()[-10:]
    assert all(t.duty == (0,) * 6 and t.state_flags & StateFlag.ESTOP for t in tele)
    latched = [n for n in host.of(Nack) if n.code == NackCode.ESTOP_LATCHED]
    assert 3 <= len(latched) <= 4  # at most one per 100 ms over 350 ms of MOTOR at 200 Hz
    seq = host.send(Clear())
    assert host.of(Ack)[-1].acked_seq == seq
    host.run(0.05)
    assert host.telemetry()[-1].duty == (0,) * 6  # stays 0 until the next MOTOR
    assert not host.telemetry()[-1].state_flags & StateFlag.ESTOP
    host.run(0.05, duty=HALF)
    assert host.telemetry()[-1].duty == HALF


def test_estop_is_honoured_before_hello() -> None:
    host = Host()
    host.send(EStop())
    assert host.of(Ack)[-1].acked_type == MsgType.ESTOP
    host.arm()
    host.run(0.05, duty=HALF)
    assert host.telemetry()[-1].state_flags & StateFlag.ESTOP


# ---------------------------------------------------------------- sensor rail, soft limits


def test_sensor_open_latches_rail_until_clear() -> None:
    host = Host()
    host.arm()
    host.run(0.1, duty=HALF)
    host.board.set_sensor_mode(2, SensorMode.OPEN)
    host.run(0.2, duty=HALF)
    rail = faults(host, FaultCode.SENSOR_RAIL)
    assert len(rail) == 1
    assert rail[0].channel == 2
    assert rail[0].detail <= 64
    last = host.telemetry()[-1]
    assert last.rail_mask == 0b100
    assert last.raw[2] <= 64
    assert last.duty == (500, 500, 0, 500, 500, 500)
    host.board.set_sensor_mode(2, SensorMode.OK)  # contact restored: still latched
    host.run(0.1, duty=HALF)
    assert host.telemetry()[-1].rail_mask == 0b100
    host.send(Clear())
    host.run(0.1, duty=HALF)
    assert host.telemetry()[-1].rail_mask == 0
    assert host.telemetry()[-1].duty == HALF


def test_sensor_short_is_a_rail_fault_too() -> None:
    host = Host()
    host.arm()
    host.board.set_sensor_mode(5, SensorMode.SHORT)
    host.run(0.05, duty=HALF)
    last = host.telemetry()[-1]
    assert last.rail_mask == 0b100000
    assert last.raw[5] >= 16304
    assert last.duty[5] == 0


def test_soft_limit_refuses_drive_toward_it_and_allows_away() -> None:
    host = Host(BoardModel(fast_params(ideal=True)))  # nominal map: predicts where it stops
    host.arm()
    start_raw = host.board.params.sensor.raw_from_position(75.0)
    soft_max = (round(start_raw + 400), *([ADC_MAX] * 5))  # about 5 mm above the start
    host.send(BoardConfig(soft_max=soft_max))
    host.run(3.0, duty=FULL)
    tele = host.telemetry()
    assert tele[-1].limit_mask & 1
    assert tele[-1].duty[0] == 0
    assert tele[-1].duty[1:] == FULL[1:]
    assert len(faults(host, FaultCode.SOFT_LIMIT)) == 1
    assert faults(host, FaultCode.SOFT_LIMIT)[0].channel == 0
    # it stopped near the limit (within the ~0.25 mm it travels in one period + the lag)
    reached = host.board.params.sensor.position_from_raw(soft_max[0])
    assert host.positions_mm()[0] == pytest.approx(reached, abs=2.0)
    host.run(0.5, duty=(-1000, *FULL[1:]))
    assert host.telemetry()[-1].duty[0] == -1000
    assert not host.telemetry()[-1].limit_mask & 1


def test_invert_mask_only_flips_the_soft_limit_sense() -> None:
    host = Host()
    host.arm()
    host.send(BoardConfig(invert_mask=0b1))
    host.run(1.0, duty=HALF)
    pos = host.positions_mm()
    assert pos[0] > 75.0  # the mask does not change what a duty does at the pins
    assert pos[1] > 75.0
    # Channel 0 is declared inverted: the board takes positive duty as lowering its reading,
    # so a soft_min just below the present reading refuses positive duty on that channel.
    raw0 = host.telemetry()[-1].raw[0]
    host.send(BoardConfig(invert_mask=0b1, soft_min=(raw0 - 200, 0, 0, 0, 0, 0)))
    host.run(0.2, duty=HALF)
    assert host.telemetry()[-1].duty[0] == HALF[0]  # still above soft_min: allowed
    host.send(BoardConfig(invert_mask=0b1, soft_min=(raw0 + 2000, 0, 0, 0, 0, 0)))
    host.run(0.2, duty=HALF)
    last = host.telemetry()[-1]
    assert last.limit_mask & 1
    assert last.duty[0] == 0
    host.run(0.2, duty=(-500, *HALF[1:]))
    assert host.telemetry()[-1].duty[0] == -500


# ---------------------------------------------------------------- ping, link faults


def test_ping_pong_carries_token_and_board_time() -> None:
    host = Host()
    host.run(0.123)
    host.send(Ping(token=0xDEADBEEF))
    pong = host.of(Pong)[-1]
    assert pong.token == 0xDEADBEEF
    assert abs(pong.board_time_us - 123_000) <= 1


def test_corruption_counts_crc_errors_at_both_ends_and_recovers() -> None:
    host = Host()
    host.arm()
    host.run(0.2, duty=HALF)
    host.board.set_link_noise(LinkDirection.BOTH, corrupt_rate=0.01)
    host.run(2.0, duty=HALF)
    host.board.set_link_noise(LinkDirection.BOTH)
    host.clear()
    host.run(0.5, duty=HALF)
    assert host.decoder.counters.crc_errors > 0
    assert host.board.stats()["decoder"]["crc_errors"] > 0
    times = [t.board_time_us for t in host.telemetry()]
    assert len(times) >= 99
    assert {b - a for a, b in itertools.pairwise(times)} == {5000}


def test_garbage_burst_is_skipped_and_the_next_frame_found() -> None:
    host = Host()
    host.arm()
    host.run(0.1, duty=HALF)
    before = host.decoder.counters
    host.deliver(host.board.inject_garbage(200, LinkDirection.TO_HOST, host.t))
    host.clear()
    host.run(0.1, duty=HALF)
    after = host.decoder.counters
    assert after.bytes_skipped > before.bytes_skipped
    assert len(host.telemetry()) >= 19


def test_dropped_bytes_show_as_seq_gaps() -> None:
    host = Host()
    host.arm()
    host.board.set_link_noise(LinkDirection.TO_HOST, drop_rate=0.002)
    host.run(5.0, duty=HALF)
    seqs = [f.seq for _, f in host.frames]
    gaps = sum(((b - a) & 0xFF) - 1 for a, b in itertools.pairwise(seqs))
    assert gaps > 0
    assert host.board.stats()["link_out"]["dropped"] > 0


def test_silent_board_sends_nothing_and_ignores_input_but_runs() -> None:
    host = Host()
    host.arm()
    host.run(0.1, duty=HALF)
    host.board.silent = True
    host.clear()
    host.run(0.5, duty=HALF)
    assert host.frames == []
    assert host.board.state is BoardState.ARMED
    fw = host.board.firmware
    assert fw is not None
    assert fw.watchdog_tripped
    host.board.silent = False
    host.run(0.1, duty=HALF)
    assert host.telemetry()


def test_main_loop_hang_overflows_rx_buffer() -> None:
    host = Host()
    host.arm()
    host.run(0.1, duty=HALF)
    host.board.hang(0.2, host.t)
    host.clear()
    host.run(0.3, duty=HALF)
    ovf = faults(host, FaultCode.RX_OVERFLOW)
    assert len(ovf) == 1
    assert any(t.state_flags & StateFlag.RX_OVERFLOW for t in host.telemetry())
    assert len(faults(host, FaultCode.WATCHDOG)) == 1  # 200 ms without a MOTOR processed
    assert host.telemetry()[-1].duty == HALF  # recovered


def test_long_hang_resets_through_the_hardware_watchdog() -> None:
    host = Host()
    host.arm()
    host.run(0.1, duty=HALF)
    host.board.hang(2.0, host.t)
    host.clear()
    host.run(1.0)
    ident = host.of(Identify)
    assert len(ident) == 1
    assert ident[0].reset_cause & ResetCause.WATCHDOG
    hw = faults(host, FaultCode.HW_RESET)
    assert len(hw) == 1
    assert hw[0].detail == ident[0].reset_cause
    assert host.board.state is BoardState.WAIT_HELLO


def test_noise_free_board_is_deterministic_per_seed() -> None:
    def run(seed: int) -> list[tuple[int, ...]]:
        host = Host(BoardModel(fast_params(seed=seed)))
        host.arm()
        host.run(0.5, duty=HALF)
        return [t.raw for t in host.telemetry()]

    assert run(3) == run(3)
    assert run(3) != run(4)


def test_ideal_sensor_reads_the_nominal_mapping() -> None:
    params = EmulatorParams.ideal(
        sensor=SensorParams(nonlinearity_mm=0.0, noise_counts=0.0), board=fast_params().board
    )
    assert params.sensor.raw_from_position(75.0) == ADC_MAX / 2
    assert params.sensor.raw_from_position(0.0) == pytest.approx(2046)
    assert params.sensor.raw_from_position(150.0) == pytest.approx(14322)
    host = Host(BoardModel(params))
    host.arm()
    half_count_mm = 200.0 / 1023 / 2  # 10-bit quantisation: half a count of the 200 mm track
    for p in (0.0, 12.3, 75.0, 101.01, 150.0):
        host.board.plant.actuators.set_positions_mm([p] * 6)
        host.clear()
        host.run(0.01)
        raw = host.telemetry()[-1].raw
        assert len(set(raw)) == 1
        assert raw[0] % 16 == 0
        assert params.sensor.position_from_raw(raw[0]) == pytest.approx(p, abs=half_count_mm)
