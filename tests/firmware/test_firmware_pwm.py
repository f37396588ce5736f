"""PWM/direction sequencing (pwm_seq.cpp) on the harness's model of the Uno's PWM timers.

The model (firmware/host/harness.cpp) buffers OCRx until BOTTOM and freezes the compare
output latch while it is disconnected, as the ATmega328P does (simavr does neither). The
checks hold for seeded random timer phases and command times, and the same checks catch the
sequence the firmware used before (``naive``).
"""

from __future__ import annotations

import itertools
import random
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import fw_support as fw
import pytest

TICK_US = 4
PERIOD_US = 1024
HIGH, FLOAT = 1, 2


@pytest.fixture(scope="module")
def harness_exe() -> Path:
    fw.require_tool("make", "g++")
    return fw.build_harness()


@pytest.fixture
def harness(harness_exe: Path) -> Iterator[fw.Harness]:
    h = fw.Harness(harness_exe)
    yield h
    h.close()


@dataclass(frozen=True)
class Pulse:
    start_us: int
    end_us: int
    dir: int


def compare_value(duty: int) -> int:
    return min(abs(duty), 1000) * 51 // 200


def run(
    h: fw.Harness,
    ch: int,
    script: list[tuple[int, int]],
    phase: int,
    naive: bool = False,
    read_delay_ticks: int = 0,
) -> tuple[list[dict[str, int]], list[int]]:
    """Run ``script`` [(time_us, duty)] on channel ``ch``; return pin events and command times."""
    mode = " naive" if naive else f" delay {read_delay_ticks}" if read_delay_ticks else ""
    h.cmd(f"pwminit {phase} {phase} {phase}{mode}")
    events: list[dict[str, int]] = []
    now = 0
    for at, duty in script:
        events += h.cmd(f"pwmrun {at - now}")
        now = at
        events += h.cmd(f"pwmset {ch} {duty}")
    events += h.cmd("pwmrun 6000")
    return [e for e in events if e["ch"] == ch], [at for at, _ in script]


def pulses(events: list[dict[str, int]]) -> list[Pulse]:
    out: list[Pulse] = []
    start: int | None = None
    direction = 0
    for e in events:
        if e["pin"] == HIGH and start is None:
            start, direction = e["t"], e["dir"]
        elif e["pin"] == HIGH and start is not None:
            assert e["dir"] == direction, f"DIR changed while the pin was high at {e['t']} us"
        elif e["pin"] != HIGH and start is not None:
            out.append(Pulse(start, e["t"], direction))
            start = None
    return out


def violations(
    events: list[dict[str, int]], script: list[tuple[int, int]], stop_slack_us: int = 0
) -> list[str]:
    """Everything the sequence must never do; empty if the waveform is safe (a stop may take
    ``stop_slack_us`` to reach the pin)."""
    bad: list[str] = []
    try:
        ps = pulses(events)
    except AssertionError as exc:
        return [str(exc)]
    for i, (at, duty) in enumerate(script):
        until = script[i + 1][0] if i + 1 < len(script) else 10**9
        v = compare_value(duty)
        for p in ps:
            if not at <= p.start_us < until:
                continue
            if p.end_us <= at + stop_slack_us:
                continue  # the old duty's last instant, before the stop reached the pin
            if duty == 0:
                bad.append(f"pulse at {p.start_us} us after duty 0 at {at} us")
            elif p.dir != (1 if duty > 0 else 0):
                bad.append(f"pulse at {p.start_us} us drives the wrong direction")
            elif v < 255 and p.end_us - p.start_us > (v + 1) * TICK_US:  # 255: always on
                bad.append(f"pulse at {p.start_us} us lasts {p.end_us - p.start_us} us > duty")
        if duty == 0:  # zero means off at once: no pulse running past the command
            bad += [
                f"pulse running past stop at {at} us"
                for p in ps
                if p.start_us < at < p.end_us - stop_slack_us
            ]
    for a, b in itertools.pairwise(ps):
        if a.dir != b.dir and b.start_us - a.end_us < PERIOD_US:
            bad.append(f"reversal with {b.start_us - a.end_us} us dead time at {b.start_us} us")
    # the pin floats (pull-down) only while a frozen-high latch is cleared: at most 2 periods
    start = None
    for e in events:
        if e["pin"] == FLOAT and start is None:
            start = e["t"]
        elif e["pin"] != FLOAT and start is not None:
            if e["t"] - start > 2 * PERIOD_US + 200:
                bad.append(f"pin floated for {e['t'] - start} us")
            start = None
    return bad


SCRIPTS = {
    "reversal +1000 -> -100": [(2_000, 1000), (5_000, -100)],
    "stop then quick restart backwards": [(2_000, 1000), (5_000, 0), (5_300, -100)],
    "stop then quick restart forwards": [(2_000, 1000), (5_000, 0), (5_100, 300)],
    "reversal -500 -> +500 -> -500": [(1_000, -500), (4_000, 500), (4_500, -500)],
    "duty changes in one direction": [(1_000, 200), (3_000, 900), (3_500, 100)],
}


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_sequencing_is_safe_at_any_timer_phase(harness: fw.Harness, name: str) -> None:
    rng = random.Random(f"pwm-{name}")
    for trial in range(40):
        jitter = rng.randrange(0, PERIOD_US, TICK_US)  # commands on model ticks
        script = [(at + jitter, duty) for at, duty in SCRIPTS[name]]
        ch = trial % 6
        events, _ = run(harness, ch, script, phase=rng.randrange(256))
        assert violations(events, script) == [], (name, trial, script)
        # the last request is what the pin settles to: (v + 1) ticks high every period
        last = script[-1][1]
        tail = [p for p in pulses(events) if p.start_us > script[-1][0] + 3 * PERIOD_US]
        if last:
            assert tail, (name, trial)
            assert {p.end_us - p.start_us for p in tail} == {(compare_value(last) + 1) * TICK_US}
            assert {b.start_us - a.start_us for a, b in itertools.pairwise(tail)} <= {PERIOD_US}


def test_stop_is_immediate(harness: fw.Harness) -> None:
    events, _ = run(harness, 3, [(2_000, 1000), (3_332, 0)], phase=17)
    at_stop = [e for e in events if e["t"] == 3_332]
    assert at_stop
    assert at_stop[-1]["pin"] != HIGH


def test_the_checks_catch_the_old_sequence(harness: fw.Harness) -> None:
    """Without the sequencer, +1000 -> -100 drives far more than 10 % backwards, at once."""
    rng = random.Random("pwm-naive")
    caught = 0
    for _ in range(20):
        jitter = rng.randrange(0, PERIOD_US, TICK_US)  # commands on model ticks
        script = [(2_000 + jitter, 1000), (5_000 + jitter, -100)]
        events, _ = run(harness, 0, script, phase=rng.randrange(256), naive=True)
        caught += bool(violations(events, script))
    assert caught == 20


RACE_SCRIPTS = {
    "stop then restart backwards": [(2_000, 500), (5_000, 0), (5_300, -100)],
    "reversal +500 -> -100": [(2_000, 500), (5_000, -100)],
}


@pytest.mark.parametrize("script_name", sorted(RACE_SCRIPTS))
def test_a_bottom_between_the_pin_read_and_the_disconnect_is_caught(
    harness: fw.Harness, script_name: str
) -> None:
    """The latch is read from the pin, then the output disconnected a few cycles later: a
    BOTTOM in between sets the latch unseen. Every phase, so one stop lands on that BOTTOM."""
    script = RACE_SCRIPTS[script_name]
    for phase in range(256):
        events, _ = run(harness, 1, script, phase=phase, read_delay_ticks=1)
        assert violations(events, script, stop_slack_us=TICK_US) == [], (script_name, phase)
