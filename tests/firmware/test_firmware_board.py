"""The firmware's board logic (board.cpp), host-compiled, against protocol.md §1.3-§1.5.

The harness runs the exact board code with fake hardware and a fake clock; frames sent to
the board are built by fw_support's own small encoder, frames it sends are printed decoded.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import fw_support as fw
import pytest

HELLO, MOTOR, CONFIG, ESTOP, CLEAR, PING = 1, 2, 3, 4, 5, 6
F_WATCHDOG, F_RAIL, F_LIMIT, F_ESTOP, F_HW_RESET, F_RX_OVERFLOW = 1, 2, 3, 4, 5, 6
F_ESTOP_BUTTON = 7
N_UNKNOWN, N_BAD_VALUE, N_NOT_ARMED, N_ESTOP, N_VERSION = 1, 2, 3, 4, 5
FLAG_ESTOP, FLAG_WATCHDOG, FLAG_ARMED, FLAG_RX_OVERFLOW = 1, 2, 4, 8
FLAG_ESTOP_BUTTON = 16
MID = [512] * 6  # mid-travel conversion values: raw 8192, far from rails and limits
# The grid starts at boot: the first instant one period (5 ms) on, its acquisition (one
# thrown-away + 4 conversions per channel at 120 us, 15 ADC clocks) done 3600 us later; a
# multiple of the harness's 100 us poll step, so later polls stay on multiples of 100 us.
FIRST_SAMPLE_DONE_US = 8600


class Sim:
    """One board in the harness, with an event log and a host-side SEQ counter."""

    def __init__(self, harness: fw.Harness) -> None:
        self.h = harness
        self.events: list[dict[str, Any]] = []
        self.host_seq = 0

    def do(self, line: str) -> list[dict[str, Any]]:
        out = self.h.cmd(line)
        self.events.extend(out)
        return out

    def boot(self, cause: int = 1, build_id: int = 0x1234ABCD, t0: int = 0) -> list[dict[str, Any]]:
        self.events.clear()
        self.host_seq = 0
        self.do(f"adc {' '.join(map(str, MID))}")
        return self.do(f"boot {cause} {build_id} {t0}")

    def send(self, frame_hex: str) -> list[dict[str, Any]]:
        return self.do(f"rx {frame_hex}")

    def seq(self) -> int:
        s = self.host_seq
        self.host_seq = (s + 1) & 0xFF
        return s

    def hello(self, version: int = 1) -> list[dict[str, Any]]:
        return self.send(fw.hello(self.seq(), version))

    def motor(self, duty: list[int]) -> list[dict[str, Any]]:
        return self.send(fw.motor(self.seq(), duty))

    def config(self, **changes: Any) -> list[dict[str, Any]]:
        return self.send(fw.config(self.seq(), **changes))

    def advance(self, us: int, step: int = 100) -> list[dict[str, Any]]:
        return self.do(f"advance {us} {step}")

    def adc(self, values: list[int], odd: list[int] | None = None) -> None:
        self.do(f"adc {' '.join(map(str, values))}")
        if odd is not None:
            self.do(f"adc2 {' '.join(map(str, odd))}")

    def state(self) -> dict[str, Any]:
        (st,) = self.h.cmd("state")
        return st

    def armed(self) -> None:
        """Boot, let the first sample complete (sampling runs from boot), then HELLO."""
        self.boot()
        self.advance(FIRST_SAMPLE_DONE_US)
        self.hello()


def tx(events: list[dict[str, Any]], type_name: str | None = None) -> list[dict[str, Any]]:
    """The frames the board sent (with their time), optionally of one type."""
    return [
        {**e["tx"], "t": e["t"]}
        for e in events
        if "tx" in e and (type_name is None or e["tx"]["type"] == type_name)
    ]


def fields(events: list[dict[str, Any]], type_name: str) -> list[dict[str, Any]]:
    return [f["fields"] for f in tx(events, type_name)]


@pytest.fixture(scope="module")
def harness_exe() -> Path:
    fw.require_tool("make", "g++")
    return fw.build_harness()


@pytest.fixture
def sim(harness_exe: Path) -> Iterator[Sim]:
    harness = fw.Harness(harness_exe)
    yield Sim(harness)
    harness.close()


# ---------------------------------------------------------------- boot and handshake


def test_boot_sends_identify_seq0_and_holds_outputs_at_zero(sim: Sim) -> None:
    out = sim.boot(cause=2, build_id=0xDEADBEEF)
    sent = tx(out)
    assert [f["type"] for f in sent] == ["IDENTIFY"]
    assert sent[0]["seq"] == 0
    assert sent[0]["fields"] == {
        "protocol_version": 1,
        "build_id": 0xDEADBEEF,
        "channel_count": 6,
        "adc_max": 16368,
        "sample_rate_hz": 200,
        "oversample": 4,
        "watchdog_ms": 100,
        "reset_cause": 2,
    }
    assert {(e["out"], e["duty"]) for e in out if "out" in e} == {(ch, 0) for ch in range(6)}
    later = sim.advance(500_000)
    assert tx(later) == []  # no telemetry and no faults before HELLO
    assert sim.state()["state"] == "WAIT_HELLO"


def test_watchdog_reset_cause_reports_hw_reset_once(sim: Sim) -> None:
    out = sim.boot(cause=0x08)
    assert [f["type"] for f in tx(out)] == ["IDENTIFY", "FAULT"]
    fault = tx(out)[1]
    assert fault["seq"] == 1
    assert fault["fields"] == {"code": F_HW_RESET, "channel": 255, "detail": 8, "board_time_us": 0}
    sim.hello()
    assert fields(sim.events, "IDENTIFY")[-1]["reset_cause"] == 8
    assert len(fields(sim.events, "FAULT")) == 1


@pytest.mark.parametrize("cause", [0, 1, 2, 4, 5])
def test_other_reset_causes_send_no_fault(sim: Sim, cause: int) -> None:
    out = sim.boot(cause=cause)
    assert [f["type"] for f in tx(out)] == ["IDENTIFY"]


def test_motor_and_config_before_hello_are_nacked_not_armed(sim: Sim) -> None:
    sim.boot()
    out = sim.motor([100] * 6) + sim.config()
    assert fields(out, "NACK") == [
        {"acked_seq": 0, "acked_type": MOTOR, "code": N_NOT_ARMED},
        {"acked_seq": 1, "acked_type": CONFIG, "code": N_NOT_ARMED},
    ]
    assert [e for e in out if "out" in e] == []


def test_hello_v1_arms_and_telemetry_streams_at_200_hz(sim: Sim) -> None:
    sim.boot(t0=1_000_000)
    out = sim.hello()
    assert [f["type"] for f in tx(out)] == ["IDENTIFY"]
    assert sim.state()["state"] == "ARMED"
    sim.events.clear()
    sim.motor([0] * 6)
    # keep the command watchdog fed so nothing but telemetry is sent
    for _ in range(10):
        sim.advance(50_000)
        sim.motor([0] * 6)
    telemetry = fields(sim.events, "TELEMETRY")
    times = [t["board_time_us"] for t in telemetry]
    # 500 ms: instants 1.005 s ... 1.495 s; the acquisition of 1.5 s ends 3120 us later
    assert len(times) == 99
    assert times[0] == 1_005_000  # the grid runs from boot, HELLO does not re-phase it
    assert {b - a for a, b in itertools.pairwise(times)} == {5000}
    assert all(t["state_flags"] == FLAG_ARMED for t in telemetry)
    assert all(t["raw"] == [8192] * 6 for t in telemetry)  # 512 x 16
    seqs = [f["seq"] for f in tx(sim.events)]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_hello_with_other_version_replies_identify_then_nack_and_stays_disarmed(sim: Sim) -> None:
    sim.boot()
    out = sim.hello(version=2)
    assert [f["type"] for f in tx(out)] == ["IDENTIFY", "NACK"]
    assert tx(out)[1]["fields"] == {"acked_seq": 0, "acked_type": HELLO, "code": N_VERSION}
    assert sim.state()["state"] == "WAIT_HELLO"
    assert tx(sim.advance(200_000)) == []


def test_hello_with_other_version_disarms_an_armed_board(sim: Sim) -> None:
    sim.armed()
    sim.motor([300] * 6)
    assert sim.state()["applied"] == [300] * 6
    sim.hello(version=0)
    st = sim.state()
    assert st["state"] == "WAIT_HELLO"
    assert st["applied"] == [0] * 6


def test_hello_while_armed_zeroes_outputs_and_disarms_the_watchdog(sim: Sim) -> None:
    sim.armed()
    sim.motor([400, -400, 0, 0, 0, 0])
    assert sim.state()["outputs"][:2] == [400, -400]
    sim.advance(60_000)
    out = sim.hello()
    assert [f["type"] for f in tx(out)] == ["IDENTIFY"]
    assert sim.state()["outputs"] == [0] * 6
    # R-HELLO-DISARMS: nothing drives, so a silent host trips nothing after a HELLO ...
    assert fields(sim.advance(1_000_000), "FAULT") == []
    # ... until a MOTOR arms it again: a trip 100 ms after that MOTOR
    sim.motor([0] * 6)
    assert fields(sim.advance(99_000), "FAULT") == []
    faults = fields(sim.advance(1_000), "FAULT")
    assert [(f["code"], f["detail"]) for f in faults] == [(F_WATCHDOG, 100)]


def test_hello_every_250ms_to_a_board_the_host_cannot_hear_trips_no_watchdog(sim: Sim) -> None:
    """R-HELLO-DISARMS: 2 s of R-HELLO-REPEAT after driving, as a host does during a silence."""
    sim.armed()
    sim.motor([300] * 6)
    sim.advance(20_000)
    out = sim.hello()
    for _ in range(8):
        out += sim.advance(250_000)
        out += sim.hello()
    assert fields(out, "FAULT") == []
    assert sim.state()["outputs"] == [0] * 6


# ---------------------------------------------------------------- command watchdog


def test_watchdog_trips_100ms_after_the_last_motor_once(sim: Sim) -> None:
    sim.armed()
    sim.motor([500, 500, -500, -500, 250, -250])
    t_motor = sim.state()["t"]
    assert sim.state()["outputs"] == [500, 500, -500, -500, 250, -250]
    out = sim.advance(99_900)
    assert fields(out, "FAULT") == []
    assert sim.state()["outputs"] == [500, 500, -500, -500, 250, -250]
    out = sim.advance(100)
    (fault,) = tx(out, "FAULT")
    assert fault["fields"] == {
        "code": F_WATCHDOG,
        "channel": 255,
        "detail": 100,
        "board_time_us": t_motor + 100_000,
    }
    zeroed = [e for e in out if "out" in e]
    assert {e["out"] for e in zeroed} == set(range(6))
    assert all(e["duty"] == 0 and e["t"] == t_motor + 100_000 for e in zeroed)
    out = sim.advance(500_000)
    assert fields(out, "FAULT") == []  # reported once
    telemetry = fields(out, "TELEMETRY")
    assert all(t["state_flags"] == FLAG_ARMED | FLAG_WATCHDOG for t in telemetry)
    assert all(t["duty"] == [0] * 6 for t in telemetry)


def test_next_motor_after_a_trip_clears_the_flag_and_applies(sim: Sim) -> None:
    sim.armed()
    sim.motor([100] * 6)
    sim.advance(150_000)
    assert sim.state()["state_flags"] & FLAG_WATCHDOG
    sim.motor([200] * 6)
    st = sim.state()
    assert st["outputs"] == [200] * 6
    assert not st["state_flags"] & FLAG_WATCHDOG
    telemetry = fields(sim.advance(6_000), "TELEMETRY")
    assert telemetry[-1]["last_motor_seq"] == sim.host_seq - 1
    assert telemetry[-1]["duty"] == [200] * 6


def test_watchdog_timeout_follows_config(sim: Sim) -> None:
    sim.armed()
    sim.config(watchdog_ms=500)
    sim.motor([100] * 6)
    assert fields(sim.advance(499_000), "FAULT") == []
    (fault,) = fields(sim.advance(1_000), "FAULT")
    assert fault["code"] == F_WATCHDOG
    assert fault["detail"] == 500


def test_rejected_motor_does_not_feed_the_watchdog(sim: Sim) -> None:
    sim.armed()
    sim.motor([100] * 6)
    t_motor = sim.state()["t"]
    for _ in range(13):
        sim.advance(25_000, step=500)
        sim.motor([1001, 0, 0, 0, 0, 0])  # BAD_VALUE: bytes arrive, but no valid MOTOR
    faults = fields(sim.events, "FAULT")
    assert [(f["code"], f["detail"]) for f in faults] == [(F_WATCHDOG, 300)]
    assert faults[0]["board_time_us"] == t_motor + 300_000


def test_watchdog_waits_for_a_silent_host_not_for_any_gap_in_motors(sim: Sim) -> None:
    """R-WATCHDOG: a byte 50 ms after the last MOTOR moves a silent host's trip to 150 ms."""
    sim.armed()
    sim.motor([300] * 6)
    t_motor = sim.state()["t"]
    sim.advance(50_000)
    sim.send(fw.ping(sim.seq(), 5))  # not a MOTOR, but the host is not silent
    assert fields(sim.advance(99_900), "FAULT") == []
    assert sim.state()["outputs"] == [300] * 6
    (fault,) = fields(sim.advance(100), "FAULT")
    assert (fault["code"], fault["detail"]) == (F_WATCHDOG, 150)
    assert fault["board_time_us"] == t_motor + 150_000
    assert sim.state()["outputs"] == [0] * 6


def test_garbled_line_without_a_valid_motor_trips_at_three_timeouts(sim: Sim) -> None:
    """R-WATCHDOG: bytes every 4 ms but no valid MOTOR: the trip comes at 300 ms, not 100."""
    sim.armed()
    sim.motor([400] * 6)
    t_motor = sim.state()["t"]
    for k in range(74):  # 296 ms of garbage: mangled MOTORs, a LEN-like byte, noise
        sim.advance(4_000)
        sim.send(fw.garbled_motor(sim.seq()) if k % 3 else "30ff00")
    assert fields(sim.events, "FAULT") == []
    assert sim.state()["outputs"] == [400] * 6
    assert sim.state()["rx_counters"]["crc_errors"] > 40
    (fault,) = fields(sim.advance(4_000), "FAULT")
    assert (fault["code"], fault["detail"]) == (F_WATCHDOG, 300)
    assert fault["board_time_us"] == t_motor + 300_000
    assert sim.state()["outputs"] == [0] * 6


def test_a_valid_motor_restarts_both_watchdog_clocks(sim: Sim) -> None:
    """R-WATCHDOG: after a MOTOR, 300 ms again on a garbled line; 100 ms once the host is silent."""
    sim.armed()
    sim.motor([100] * 6)
    for _ in range(50):  # 250 ms of garbage
        sim.advance(5_000)
        sim.send(fw.garbled_motor(sim.seq()))
    sim.motor([200] * 6)
    t_motor = sim.state()["t"]
    for _ in range(59):  # 295 ms more: no trip, the hard bound counts from the new MOTOR
        sim.advance(5_000)
        sim.send(fw.garbled_motor(sim.seq()))
    assert fields(sim.events, "FAULT") == []
    sim.send("00" * 63)  # a garbled SEQ can read as a LEN: flush any stall (as ESTOP's preamble)
    sim.motor([250] * 6)
    t_motor = sim.state()["t"]
    assert fields(sim.advance(99_900), "FAULT") == []  # then silence: the 100 ms stop
    assert sim.state()["outputs"] == [250] * 6
    (fault,) = fields(sim.advance(100), "FAULT")
    assert (fault["code"], fault["detail"]) == (F_WATCHDOG, 100)
    assert fault["board_time_us"] == t_motor + 100_000


def test_bytes_after_a_trip_do_not_resume_only_a_valid_motor_does(sim: Sim) -> None:
    """R-WATCHDOG: a tripped watchdog stays tripped through garbage, PINGs and refused MOTORs."""
    sim.armed()
    sim.motor([500] * 6)
    sim.advance(100_000)
    assert sim.state()["state_flags"] & FLAG_WATCHDOG
    sim.events.clear()
    for k in range(40):
        sim.advance(5_000)
        sim.send(
            [fw.garbled_motor(sim.seq()), fw.ping(sim.seq(), k), fw.motor(sim.seq(), [1001] * 6)][
                k % 3
            ]
        )
    assert [f["code"] for f in fields(sim.events, "FAULT")] == []  # no second trip either
    telemetry = fields(sim.events, "TELEMETRY")
    assert all(t["state_flags"] == FLAG_ARMED | FLAG_WATCHDOG for t in telemetry)
    assert all(t["duty"] == [0] * 6 for t in telemetry)
    assert sim.state()["outputs"] == [0] * 6
    sim.send("00" * 63)  # no stall left behind a garbled SEQ that reads as a LEN
    sim.motor([600] * 6)
    st = sim.state()
    assert st["outputs"] == [600] * 6
    assert not st["state_flags"] & FLAG_WATCHDOG


# ---------------------------------------------------------------- emergency stop


def test_estop_zeroes_outputs_before_the_ack_then_reports_fault(sim: Sim) -> None:
    sim.armed()
    sim.motor([900, -900, 900, -900, 900, -900])
    out = sim.send(fw.estop(sim.seq()))
    kinds = ["out" if "out" in e else e["tx"]["type"] for e in out if "out" in e or "tx" in e]
    assert kinds == ["out"] * 6 + ["ACK", "FAULT"]
    assert all(e["duty"] == 0 for e in out if "out" in e)
    ack, fault = tx(out)
    assert ack["fields"] == {"acked_seq": sim.host_seq - 1, "acked_type": ESTOP}
    assert fault["fields"]["code"] == F_ESTOP
    assert fault["fields"]["channel"] == 255
    assert fault["fields"]["detail"] == 0


def test_estop_latch_holds_through_hello_and_config_until_clear(sim: Sim) -> None:
    sim.armed()
    sim.send(fw.estop(sim.seq()))
    sim.hello()
    assert fields(sim.config(), "ACK") == [{"acked_seq": sim.host_seq - 1, "acked_type": CONFIG}]
    out = sim.motor([300] * 6)
    assert fields(out, "NACK") == [
        {"acked_seq": sim.host_seq - 1, "acked_type": MOTOR, "code": N_ESTOP}
    ]
    assert sim.state()["outputs"] == [0] * 6
    telemetry = fields(sim.advance(10_000), "TELEMETRY")
    assert telemetry
    assert all(t["state_flags"] & FLAG_ESTOP for t in telemetry)
    # a retransmitted ESTOP is ACKed again but the FAULT is not repeated
    out = sim.send(fw.estop(sim.seq()))
    assert [f["type"] for f in tx(out)] == ["ACK"]
    out = sim.send(fw.clear(sim.seq()))
    assert fields(out, "ACK") == [{"acked_seq": sim.host_seq - 1, "acked_type": CLEAR}]
    assert sim.state()["outputs"] == [0] * 6  # CLEAR does not restart the motors
    assert not sim.state()["state_flags"] & FLAG_ESTOP
    sim.motor([300] * 6)
    assert sim.state()["outputs"] == [300] * 6


def test_estop_nack_is_rate_limited_to_one_per_100ms(sim: Sim) -> None:
    sim.armed()
    sim.send(fw.estop(sim.seq()))
    sim.events.clear()
    for _ in range(25):  # one MOTOR every 10 ms for 250 ms
        sim.motor([100] * 6)
        sim.advance(10_000)
    nacks = tx(sim.events, "NACK")
    assert [n["fields"]["code"] for n in nacks] == [N_ESTOP] * 3
    assert [n["t"] - nacks[0]["t"] for n in nacks] == [0, 100_000, 200_000]


def test_estop_works_before_hello(sim: Sim) -> None:
    sim.boot()
    out = sim.send(fw.estop(sim.seq()))
    assert [f["type"] for f in tx(out)] == ["ACK", "FAULT"]
    sim.hello()
    sim.advance(3000)
    assert sim.state()["state_flags"] == FLAG_ARMED | FLAG_ESTOP


# ---------------------------------------------------------------- soft limits


def test_soft_max_refuses_drive_further_up_but_allows_drive_away(sim: Sim) -> None:
    sim.armed()
    sim.config(soft_max=[9000, 16368, 16368, 16368, 16368, 16368])
    sim.adc([600, 512, 512, 512, 512, 512])  # ch0 raw 9600 >= 9000
    sim.motor([500, 500, 0, 0, 0, 0])
    out = sim.advance(5_000)
    (fault,) = fields(out, "FAULT")
    assert (fault["code"], fault["channel"], fault["detail"]) == (F_LIMIT, 0, 9600)
    telemetry = fields(out, "TELEMETRY")[-1]
    assert telemetry["limit_mask"] == 0b1
    assert telemetry["duty"][:2] == [0, 500]
    sim.motor([-500, 500, 0, 0, 0, 0])
    assert sim.state()["outputs"][:2] == [-500, 500]
    out = sim.advance(50_000)
    assert fields(out, "FAULT") == []  # not repeated while held
    sim.adc(MID)
    sim.motor([500, 500, 0, 0, 0, 0])
    telemetry = fields(sim.advance(10_000), "TELEMETRY")[-1]
    assert telemetry["limit_mask"] == 0
    assert telemetry["duty"][:2] == [500, 500]


def test_soft_limit_releases_only_past_the_hysteresis(sim: Sim) -> None:
    """protocol.md §1.5: held until the reading is 32 raw (2 ADC counts) back inside."""
    sim.armed()
    sim.config(soft_max=[9000, 16368, 16368, 16368, 16368, 16368])
    # (ADC counts on ch0, raw = 16 x counts, limit held?, FAULTs expected in this sample)
    steps = [
        (563, True, 1),  # 9008 >= 9000: enters the limit, reported once
        (562, True, 0),  # 8992: inside, but not by 32 yet
        (561, True, 0),  # 8976: 8976 + 32 >= 9000, still held
        (563, True, 0),  # noise back over the limit: no repeated FAULT
        (560, False, 0),  # 8960 < 9000 - 32: released
        (563, True, 1),  # a new entry is a new FAULT
    ]
    for counts, held, faults in steps:
        sim.adc([counts, 512, 512, 512, 512, 512])
        sim.motor([500, 0, 0, 0, 0, 0])
        out = sim.advance(5_000)
        telemetry = fields(out, "TELEMETRY")[-1]
        assert bool(telemetry["limit_mask"] & 1) == held, counts
        assert telemetry["duty"][0] == (0 if held else 500), counts
        assert len(fields(out, "FAULT")) == faults, counts


def test_soft_min_refuses_drive_further_down(sim: Sim) -> None:
    sim.armed()
    sim.config(soft_min=[0, 0, 0, 5000, 0, 0])
    sim.adc([512, 512, 512, 300, 512, 512])  # ch3 raw 4800 <= 5000
    sim.advance(5_000)
    sim.motor([0, 0, 0, -200, 0, 0])
    assert sim.state()["outputs"][3] == 0
    sim.motor([0, 0, 0, 200, 0, 0])
    assert sim.state()["outputs"][3] == 200


def test_invert_mask_flips_which_direction_the_limit_refuses(sim: Sim) -> None:
    sim.armed()
    sim.config(soft_max=[9000] * 6, invert_mask=0b000001)
    sim.adc([600] * 6)  # every channel at its soft_max
    sim.advance(5_000)
    sim.motor([-300, -300, 300, 0, 0, 0])
    # ch0 is inverted: negative duty raises its reading, so it is the refused direction
    assert sim.state()["outputs"] == [0, -300, 0, 0, 0, 0]
    sim.motor([300, 300, 300, 300, 300, 300])
    assert sim.state()["outputs"] == [300, 0, 0, 0, 0, 0]


# ---------------------------------------------------------------- sensor rail


@pytest.mark.parametrize(("value", "raw"), [(0, 0), (4, 64), (1019, 16304), (1023, 16368)])
def test_rail_reading_stops_the_channel_and_latches_until_clear(
    sim: Sim, value: int, raw: int
) -> None:
    sim.armed()
    sim.motor([400] * 6)
    sim.adc([512, 512, value, 512, 512, 512])
    out = sim.advance(5_000)
    if value < 512:  # R-RAIL-CONFIRM: the low rail stops the channel at once, latches next
        assert sim.state()["outputs"] == [400, 400, 0, 400, 400, 400]
        assert fields(out, "FAULT") == []
        out = sim.advance(5_000)
    rail = [f for f in fields(out, "FAULT") if f["code"] == F_RAIL]
    assert [(f["channel"], f["detail"]) for f in rail] == [(2, raw)]
    assert sim.state()["outputs"] == [400, 400, 0, 400, 400, 400]
    sim.adc(MID)  # the reading recovers: still latched
    sim.motor([400] * 6)
    telemetry = fields(sim.advance(20_000), "TELEMETRY")
    assert all(t["rail_mask"] == 0b100 for t in telemetry)
    assert sim.state()["outputs"][2] == 0
    assert [f["code"] for f in fields(sim.events, "FAULT")].count(F_RAIL) == 1
    sim.send(fw.clear(sim.seq()))
    assert sim.state()["outputs"] == [0] * 6
    sim.motor([400] * 6)
    assert sim.state()["outputs"] == [400] * 6
    assert fields(sim.advance(10_000), "TELEMETRY")[-1]["rail_mask"] == 0


def test_just_inside_the_rails_is_no_fault(sim: Sim) -> None:
    sim.armed()
    sim.adc([5, 5, 5, 1018, 1018, 1018])  # raw 80 and 16288
    sim.motor([100] * 6)
    out = sim.advance(20_000)
    assert fields(out, "FAULT") == []
    assert sim.state()["outputs"] == [100] * 6


def test_one_sample_at_the_low_rail_stops_the_channel_but_latches_nothing(sim: Sim) -> None:
    """R-RAIL-CONFIRM: a press of the e-stop during an acquisition reads only some channels."""
    sim.armed()
    sim.motor([400] * 6)
    sim.adc([512, 512, 512, 0, 0, 0])
    sim.advance(5_000)
    assert sim.state()["outputs"] == [400, 400, 400, 0, 0, 0]
    sim.adc(MID)
    out = sim.advance(5_000)
    assert fields(out, "FAULT") == []
    assert fields(out, "TELEMETRY")[-1]["rail_mask"] == 0
    assert sim.state()["outputs"] == [400] * 6  # the commanded duty applies again


def test_estop_button_latches_until_released_and_cleared(sim: Sim) -> None:
    """R-ESTOP-BUTTON: all six at the low rail at once is the button: ESTOP, its own FAULT."""
    sim.armed()
    sim.motor([400] * 6)
    sim.adc([0] * 6)
    out = sim.advance(5_000)
    assert [(f["code"], f["channel"]) for f in fields(out, "FAULT")] == [(F_ESTOP_BUTTON, 255)]
    assert sim.state()["outputs"] == [0] * 6
    flags = fields(out, "TELEMETRY")[-1]["state_flags"]
    assert flags & FLAG_ESTOP
    assert flags & FLAG_ESTOP_BUTTON
    sim.send(fw.clear(sim.seq()))  # still pressed: refused, nothing released
    assert (CLEAR, N_ESTOP) in [(n["acked_type"], n["code"]) for n in fields(sim.events, "NACK")]
    sim.adc(MID)  # released: the latch holds until CLEAR
    sim.motor([400] * 6)
    out = sim.advance(10_000)
    assert not fields(out, "TELEMETRY")[-1]["state_flags"] & FLAG_ESTOP_BUTTON
    assert sim.state()["outputs"] == [0] * 6
    sim.send(fw.clear(sim.seq()))
    sim.motor([400] * 6)
    assert sim.state()["outputs"] == [400] * 6
    assert [f["code"] for f in fields(sim.events, "FAULT")].count(F_ESTOP_BUTTON) == 1


def test_rail_fault_reappears_after_clear_while_still_at_the_rail(sim: Sim) -> None:
    sim.armed()
    sim.adc([0, 512, 512, 512, 512, 512])
    sim.advance(10_000)
    sim.send(fw.clear(sim.seq()))
    out = sim.advance(5_000)
    assert [(f["code"], f["channel"]) for f in fields(out, "FAULT")] == [(F_RAIL, 0)]


# ---------------------------------------------------------------- NACKs and replies


@pytest.mark.parametrize(
    "duty", [[1001, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, -1001], [32767, -32768, 0, 0, 0, 0]]
)
def test_motor_out_of_range_is_nacked_bad_value_and_changes_nothing(
    sim: Sim, duty: list[int]
) -> None:
    sim.armed()
    sim.motor([100] * 6)
    out = sim.motor(duty)
    assert fields(out, "NACK") == [
        {"acked_seq": sim.host_seq - 1, "acked_type": MOTOR, "code": N_BAD_VALUE}
    ]
    assert sim.state()["outputs"] == [100] * 6


def test_full_scale_motor_is_accepted(sim: Sim) -> None:
    sim.armed()
    out = sim.motor([1000, -1000, 1, -1, 0, 999])
    assert tx(out) == []
    assert sim.state()["outputs"] == [1000, -1000, 1, -1, 0, 999]


@pytest.mark.parametrize(
    "changes",
    [
        {"sample_rate_hz": 9},
        {"sample_rate_hz": 501},
        {"oversample": 0},
        {"oversample": 17},
        {"watchdog_ms": 19},
        {"watchdog_ms": 2001},
        {"soft_min": [0, 0, 0, 0, 0, 100], "soft_max": [16368] * 5 + [100]},
    ],
)
def test_bad_config_is_refused_whole(sim: Sim, changes: dict[str, Any]) -> None:
    sim.armed()
    before = sim.state()["config"]
    out = sim.config(**{**changes, "watchdog_ms": changes.get("watchdog_ms", 777)})
    assert fields(out, "NACK") == [
        {"acked_seq": sim.host_seq - 1, "acked_type": CONFIG, "code": N_BAD_VALUE}
    ]
    assert sim.state()["config"] == before


def test_config_limits_are_inclusive(sim: Sim) -> None:
    sim.armed()
    for changes in (
        {"sample_rate_hz": 10, "oversample": 1, "watchdog_ms": 20},
        {"sample_rate_hz": 500, "oversample": 16, "watchdog_ms": 2000},
    ):
        out = sim.config(**changes)
        assert [f["type"] for f in tx(out)] == ["ACK"]
        st = sim.state()["config"]
        assert {k: st[k] for k in changes} == changes


def test_good_config_is_acked_and_reported_by_identify(sim: Sim) -> None:
    sim.armed()
    sim.motor([100] * 6)
    out = sim.config(sample_rate_hz=50, oversample=2, watchdog_ms=250)
    assert [f["type"] for f in tx(out)] == ["ACK"]
    assert sim.state()["outputs"] == [100] * 6  # CONFIG zeroes no output
    out = sim.hello()
    (identify,) = fields(out, "IDENTIFY")
    assert (identify["sample_rate_hz"], identify["oversample"], identify["watchdog_ms"]) == (
        50,
        2,
        250,
    )


def test_unknown_type_with_good_crc_is_nacked(sim: Sim) -> None:
    sim.boot()
    out = sim.send(fw.frame(0x07, 42, b"\x01\x02"))
    assert fields(out, "NACK") == [{"acked_seq": 42, "acked_type": 7, "code": N_UNKNOWN}]
    # a board->host type sent to the board is unknown in this direction too (after the
    # idle-line flush of the first frame's remaining bytes: its SEQ 42 looks like a LEN)
    sim.advance(10_000)
    out = sim.send(fw.frame(0x83, 43, b"\x00\x00"))
    assert fields(out, "NACK") == [{"acked_seq": 43, "acked_type": 0x83, "code": N_UNKNOWN}]
    # a known type with the wrong payload size is only counted malformed
    sim.advance(10_000)
    out = sim.send(fw.frame(MOTOR, 44, b"\x00" * 10))
    assert tx(out) == []
    assert sim.state()["rx_counters"]["malformed"] == 3


def test_ping_answers_pong_with_token_and_board_time(sim: Sim) -> None:
    sim.boot(t0=123_456_789)
    sim.advance(1_000)
    out = sim.send(fw.ping(sim.seq(), 0xCAFEF00D))
    assert fields(out, "PONG") == [{"token": 0xCAFEF00D, "board_time_us": 123_457_789}]


def test_board_resynchronises_after_garbage(sim: Sim) -> None:
    sim.boot()
    out = sim.send("00ff7e7e" + fw.hello(0)[:-4] + fw.hello(1))
    assert [f["type"] for f in tx(out)] == ["IDENTIFY"]
    assert sim.state()["state"] == "ARMED"
    counters = sim.state()["rx_counters"]
    assert counters["frames"] == 1
    assert counters["bytes_skipped"] == 4 + 5
    assert counters["resyncs"] == 1


def test_frame_stuck_behind_a_len_like_byte_is_released_when_the_line_goes_idle(
    sim: Sim,
) -> None:
    # 0x30 looks like LEN 48: by §1.2 alone the ESTOP behind it waits for 48 bytes
    sim.armed()
    sim.motor([500] * 6)
    out = sim.send("30" + fw.estop(sim.seq()))
    assert tx(out) == []
    assert sim.state()["outputs"] == [500] * 6
    out = sim.advance(9_900)
    assert tx(out, "ACK") == []
    out = sim.advance(100)  # 10 ms of silence: the receiver flushes the stalled byte
    (ack,) = tx(out, "ACK")
    assert ack["fields"]["acked_type"] == ESTOP
    assert sim.state()["outputs"] == [0] * 6
    counters = sim.state()["rx_counters"]
    assert (counters["bytes_skipped"], counters["resyncs"]) == (1, 1)


def test_truncated_frame_on_an_idle_line_is_flushed_and_counted(sim: Sim) -> None:
    sim.boot()
    sim.send(fw.hello(0)[:-2])  # SYNC never comes
    sim.advance(20_000)
    assert sim.state()["rx_counters"]["bytes_skipped"] == 6
    out = sim.send(fw.hello(1))
    assert [f["type"] for f in tx(out)] == ["IDENTIFY"]


def test_board_seq_counts_every_frame_sent(sim: Sim) -> None:
    sim.boot(cause=8)  # IDENTIFY 0, FAULT 1
    sim.hello()  # IDENTIFY 2
    sim.send(fw.ping(sim.seq(), 1))
    sim.advance(300_000)  # telemetry, a watchdog FAULT
    sim.send(fw.estop(sim.seq()))
    seqs = [f["seq"] for f in tx(sim.events)]
    assert len(seqs) > 60
    assert seqs == [s & 0xFF for s in range(len(seqs))]


# ---------------------------------------------------------------- sampling and telemetry


def test_raw_is_floor_of_16_times_the_mean(sim: Sim) -> None:
    sim.armed()
    sim.config(oversample=3)
    # conversions per channel: a, b, a (rounds 0, 1, 2)
    a = [100, 0, 1023, 7, 500, 1]
    b = [101, 1, 1022, 8, 500, 2]
    sim.adc(a, odd=b)
    sim.motor([0] * 6)
    telemetry = fields(sim.advance(10_000), "TELEMETRY")[-1]
    expected = [(16 * (2 * x + y)) // 3 for x, y in zip(a, b, strict=True)]
    assert telemetry["raw"] == expected


def test_oversample_one_and_sixteen_scale_to_raw_units(sim: Sim) -> None:
    sim.armed()
    for k in (1, 16):
        sim.config(oversample=k)
        sim.adc([1023, 0, 5, 6, 511, 512], odd=[1022, 1, 5, 6, 512, 513])
        sim.motor([0] * 6)
        telemetry = fields(sim.advance(25_000), "TELEMETRY")[-1]
        if k == 1:
            assert telemetry["raw"] == [16368, 0, 80, 96, 8176, 8192]
        else:
            assert telemetry["raw"] == [16360, 8, 80, 96, 8184, 8200]


@pytest.mark.parametrize("rate", [10, 50, 300, 333, 500])
def test_telemetry_rate_follows_config_without_drift(sim: Sim, rate: int) -> None:
    sim.armed()
    sim.config(sample_rate_hz=rate, oversample=1, watchdog_ms=2000)
    sim.motor([0] * 6)
    sim.events.clear()
    sim.advance(1_000_000, step=1)
    sim.motor([0] * 6)
    times = [t["board_time_us"] for t in fields(sim.events, "TELEMETRY")]
    assert len(times) in (rate - 1, rate, rate + 1)
    period = 1_000_000 / rate
    steps = {b - a for a, b in itertools.pairwise(times)}
    assert steps <= {int(period), int(period) + 1}
    # instants stay on the t0 + k / rate grid
    k = len(times) - 1
    assert abs((times[-1] - times[0]) - k * period) < 1


def test_slow_acquisition_skips_instants_but_keeps_the_grid(sim: Sim) -> None:
    # 500 Hz with oversample 8: 6 x 9 conversions even at 250 kHz (52 us) take 2.8 ms, so
    # every other instant is skipped (protocol.md §1.6)
    sim.armed()
    sim.config(sample_rate_hz=500, oversample=8)
    sim.motor([0] * 6)
    sim.events.clear()
    sim.advance(50_000, step=10)
    sim.motor([0] * 6)
    starts = [e for e in sim.events if "adc_start" in e]
    assert {e["fast"] for e in starts} == {1}
    times = [t["board_time_us"] for t in fields(sim.events, "TELEMETRY")]
    assert {b - a for a, b in itertools.pairwise(times)} == {4000}


def test_500hz_with_oversample_3_is_sustained_on_the_grid(sim: Sim) -> None:
    """6 x (3 + 1) conversions: 2.5 ms at 125 kHz would not fit 2 ms; at 250 kHz 1.25 ms does."""
    sim.armed()
    out = sim.config(sample_rate_hz=500, oversample=3)
    config_at = tx(out, "ACK")[0]["t"]
    sim.events.clear()
    for _ in range(10):
        sim.advance(10_000, step=10)
        sim.motor([0] * 6)
    starts = [e for e in sim.events if "adc_start" in e]
    assert {(e["adc_start"], e["fast"]) for e in starts} == {(3, 1)}
    times = [t["board_time_us"] for t in fields(sim.events, "TELEMETRY")]
    assert len(times) >= 49
    assert {b - a for a, b in itertools.pairwise(times)} == {2000}
    # the rate change restarted the grid at the CONFIG: instants config + k x 2 ms
    assert all((t - config_at) % 2000 == 0 for t in times)
    # board_time_us is the instant the acquisition started, not when it was processed
    assert [e["t"] for e in starts][: len(times)] == times


def test_200hz_keeps_the_125khz_adc_clock(sim: Sim) -> None:
    sim.armed()
    starts = [e for e in sim.advance(20_000) if "adc_start" in e]
    assert starts
    assert {(e["adc_start"], e["fast"]) for e in starts} == {(4, 0)}


def test_outputs_wait_for_the_first_sample_after_boot(sim: Sim) -> None:
    sim.boot()
    sim.hello()
    sim.motor([250] * 6)
    assert sim.state()["outputs"] == [0] * 6  # no reading yet: limits cannot be checked
    out = sim.advance(FIRST_SAMPLE_DONE_US)
    (telemetry,) = fields(out, "TELEMETRY")
    assert telemetry["duty"] == [250] * 6
    assert sim.state()["outputs"] == [250] * 6


def test_wait_hello_samples_and_reports_rail_faults_but_sends_no_telemetry(sim: Sim) -> None:
    """protocol.md §1.5: the rail and soft-limit checks run in WAIT_HELLO too."""
    sim.boot()
    sim.adc([512, 0, 512, 512, 512, 512])
    out = sim.advance(20_000)
    assert [e["adc_start"] for e in out if "adc_start" in e] == [4, 4, 4, 4]
    assert [(f["code"], f["channel"]) for f in fields(out, "FAULT")] == [(F_RAIL, 1)]
    assert fields(out, "TELEMETRY") == []
    sim.hello()
    telemetry = fields(sim.advance(10_000), "TELEMETRY")
    assert telemetry
    assert all(t["rail_mask"] == 0b10 for t in telemetry)


def test_telemetry_is_dropped_not_queued_when_tx_is_full(sim: Sim) -> None:
    sim.armed()
    sim.do("txroom 20")
    sim.events.clear()
    sim.motor([0] * 6)
    sim.advance(20_000)
    sim.send(fw.ping(sim.seq(), 7))
    assert [f["type"] for f in tx(sim.events)] == ["PONG"]  # replies still go out
    assert sim.state()["telemetry_dropped"] >= 4
    sim.do("txroom 255")
    sim.advance(5_000)
    seqs = [f["seq"] for f in tx(sim.events)]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # no SEQ used by dropped frames


def test_rx_overflow_is_reported_once_and_flagged_in_the_next_telemetry(sim: Sim) -> None:
    sim.armed()
    sim.motor([0] * 6)
    sim.events.clear()
    sim.do("overflow")
    sim.advance(5_000)
    sim.do("overflow")
    sim.advance(5_000)
    sim.motor([0] * 6)
    faults = fields(sim.events, "FAULT")
    assert faults == [
        {
            "code": F_RX_OVERFLOW,
            "channel": 255,
            "detail": 0,
            "board_time_us": faults[0]["board_time_us"],
        }
    ]
    flags = [t["state_flags"] & FLAG_RX_OVERFLOW for t in fields(sim.events, "TELEMETRY")]
    assert flags == [FLAG_RX_OVERFLOW, FLAG_RX_OVERFLOW]
    sim.events.clear()
    sim.advance(90_000)  # within the command watchdog's 100 ms
    sim.motor([0] * 6)
    assert all(t["state_flags"] == FLAG_ARMED for t in fields(sim.events, "TELEMETRY"))
    sim.do("overflow")
    assert [f["code"] for f in fields(sim.advance(100), "FAULT")] == [F_RX_OVERFLOW]


def test_clock_wrap_keeps_telemetry_period_and_watchdog(sim: Sim) -> None:
    t0 = 2**32 - 52_000
    sim.boot(t0=t0)
    sim.hello()
    sim.motor([100] * 6)
    out = sim.advance(150_000)
    times = [t["board_time_us"] for t in fields(out, "TELEMETRY")]
    assert times[0] == t0 + 5000
    assert times[-1] < t0
    assert {(b - a) % 2**32 for a, b in itertools.pairwise(times)} == {5000}
    (fault,) = fields(out, "FAULT")
    assert fault["code"] == F_WATCHDOG
    assert fault["board_time_us"] == (t0 + 100_000) % 2**32
