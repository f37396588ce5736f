"""protocol.md Part 1 rules settled for issue 10, on the firmware's board logic (host harness).

Each test names the rule it checks (the conformance table of protocol.md §1.8 points here).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import fw_support as fw
import pytest
from test_firmware_board import (
    CONFIG,
    F_LIMIT,
    F_RAIL,
    F_WATCHDOG,
    FLAG_WATCHDOG,
    MOTOR,
    N_BAD_VALUE,
    N_ESTOP,
    N_NOT_ARMED,
    Sim,
    fields,
    tx,
)


@pytest.fixture(scope="module")
def harness_exe() -> Path:
    fw.require_tool("make", "g++")
    return fw.build_harness()


@pytest.fixture
def sim(harness_exe: Path) -> Iterator[Sim]:
    harness = fw.Harness(harness_exe)
    yield Sim(harness)
    harness.close()


def test_timers_are_serviced_before_buffered_input(sim: Sim) -> None:
    """R-TIMERS-FIRST: a 150 ms stall, then a buffered MOTOR: the watchdog trips first."""
    sim.armed()
    sim.motor([300] * 6)
    sim.advance(20_000)
    sim.do(f"rxq {fw.motor(sim.seq(), [200] * 6)}")  # arrives while the loop is stalled
    sim.events.clear()
    sim.advance(150_000, step=150_000)  # one pass, 150 ms later
    (fault,) = fields(sim.events, "FAULT")
    assert fault["code"] == F_WATCHDOG
    assert fault["detail"] == 170  # ms since the last MOTOR handled (20 ms + the stall)
    outs = [e for e in sim.events if "out" in e]
    # the trip zeroed the outputs, then the buffered MOTOR applied: order on the pins
    assert [e["duty"] for e in outs] == [0] * 6 + [200] * 6
    telemetry = fields(sim.advance(10_000), "TELEMETRY")
    assert telemetry
    assert not telemetry[-1]["state_flags"] & FLAG_WATCHDOG


def test_motor_checks_in_order_not_armed_estop_bad_value(sim: Sim) -> None:
    """R-MOTOR-ORDER: NOT_ARMED before ESTOP_LATCHED before BAD_VALUE."""
    sim.boot()
    sim.send(fw.estop(sim.seq()))
    out = sim.motor([5000] * 6)  # not armed, estopped and out of range: NOT_ARMED
    assert [n["code"] for n in fields(out, "NACK")] == [N_NOT_ARMED]
    sim.advance(10_000)
    sim.hello()
    out = sim.motor([5000] * 6)  # armed, estopped and out of range: ESTOP_LATCHED
    assert [n["code"] for n in fields(out, "NACK")] == [N_ESTOP]
    sim.send(fw.clear(sim.seq()))
    out = sim.motor([5000] * 6)
    assert [n["code"] for n in fields(out, "NACK")] == [N_BAD_VALUE]


def test_last_motor_seq_is_0_until_a_motor_is_accepted_and_refusals_leave_it(sim: Sim) -> None:
    """R-LAST-MOTOR-SEQ: 0 after reset, only an accepted MOTOR sets it, HELLO keeps it."""
    sim.armed()
    assert {t["last_motor_seq"] for t in fields(sim.advance(10_000), "TELEMETRY")} == {0}
    sim.motor([100] * 6)
    accepted = sim.host_seq - 1
    sim.motor([1001] * 6)  # refused
    sim.hello()
    telemetry = fields(sim.advance(10_000), "TELEMETRY")
    assert {t["last_motor_seq"] for t in telemetry} == {accepted}


def test_board_accepts_any_first_seq_and_gaps(sim: Sim) -> None:
    """R-HOST-SEQ: the board expects no particular SEQ from the host."""
    sim.boot()
    sim.host_seq = 200
    assert [f["type"] for f in tx(sim.hello())] == ["IDENTIFY"]
    sim.host_seq = 7
    sim.advance(10_000)
    sim.motor([100] * 6)
    assert fields(sim.advance(10_000), "TELEMETRY")[-1]["last_motor_seq"] == 7


def test_ping_and_clear_are_answered_before_hello(sim: Sim) -> None:
    """R-BEFORE-HELLO: ESTOP, CLEAR and PING are honoured in WAIT_HELLO."""
    sim.boot()
    out = sim.send(fw.ping(sim.seq(), 99)) + sim.send(fw.clear(sim.seq()))
    assert [f["type"] for f in tx(out)] == ["PONG", "ACK"]
    assert sim.state()["state"] == "WAIT_HELLO"


@pytest.mark.parametrize(("window", "accepted"), [(32, False), (33, True), (1, False)])
def test_config_refuses_a_soft_window_not_wider_than_the_hysteresis(
    sim: Sim, window: int, accepted: bool
) -> None:
    """R-SOFT-WINDOW: soft_max - soft_min <= 32 would let both limits hold at once."""
    sim.armed()
    out = sim.config(soft_min=[8000] * 6, soft_max=[8000 + window] + [16368] * 5)
    if accepted:
        assert [f["type"] for f in tx(out)] == ["ACK"]
    else:
        assert fields(out, "NACK") == [
            {"acked_seq": sim.host_seq - 1, "acked_type": CONFIG, "code": N_BAD_VALUE}
        ]


def test_a_window_just_wider_than_the_hysteresis_never_locks_the_channel(sim: Sim) -> None:
    """R-SOFT-WINDOW: with 33 raw units, one direction is always allowed."""
    sim.armed()
    sim.config(soft_min=[8000] * 6, soft_max=[8033] * 6)
    for counts in (500, 501, 502, 503, 502, 501, 500, 501, 502):  # raw 8000 ... 8048
        sim.adc([counts] * 6)
        sim.motor([100] * 6)
        up = fields(sim.advance(5_000), "TELEMETRY")[-1]
        sim.motor([-100] * 6)
        down = sim.state()["outputs"]
        assert up["duty"][0] != 0 or down[0] != 0, counts


def test_rail_latched_channel_has_no_soft_limit_state(sim: Sim) -> None:
    """R-RAIL-LIMITS: a rail-latched channel's limits are not evaluated (no SOFT_LIMIT)."""
    sim.armed()
    sim.config(soft_min=[1000] * 6)
    sim.adc([0, 512, 512, 512, 512, 512])  # ch0 at the rail, and below soft_min
    out = sim.advance(10_000)
    assert [(f["code"], f["channel"]) for f in fields(out, "FAULT")] == [(F_RAIL, 0)]
    assert all(t["limit_mask"] == 0 for t in fields(out, "TELEMETRY"))
    sim.adc([40, 512, 512, 512, 512, 512])  # off the rail (raw 640) but below soft_min
    out = sim.advance(10_000)
    assert all(t["limit_mask"] == 0 for t in fields(out, "TELEMETRY"))  # still latched
    sim.send(fw.clear(sim.seq()))
    out = sim.advance(10_000)
    assert [(f["code"], f["channel"]) for f in fields(out, "FAULT")] == [(F_LIMIT, 0)]
    assert fields(out, "TELEMETRY")[-1]["limit_mask"] == 0b1


def test_refused_motor_types_nack_each_time_before_hello(sim: Sim) -> None:
    """R-CONFIG-NOT-ARMED: CONFIG and MOTOR before HELLO are NACKed NOT_ARMED, every time."""
    sim.boot()
    out = sim.config() + sim.config() + sim.motor([0] * 6)
    assert [(n["acked_type"], n["code"]) for n in fields(out, "NACK")] == [
        (CONFIG, N_NOT_ARMED),
        (CONFIG, N_NOT_ARMED),
        (MOTOR, N_NOT_ARMED),
    ]
