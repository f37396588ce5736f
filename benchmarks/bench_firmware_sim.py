"""The real firmware ELF in simavr, timed in simulated time against protocol.md.

Builds firmware/ (the AVR ELF: gcc-avr, arduino-core-avr) into a temporary directory and the
simavr runner (libsimavr-dev, cc), then drives the simulated Uno at 16 MHz with a host that
answers every TELEMETRY with a MOTOR, as the daemon does. The link runs at the real 40 us a
byte. Every figure is simulated time (the cycle count), so it does not depend on this machine:

* telemetry period and jitter at 200 Hz (oversample 4) and 500 Hz (oversample 3): the period
  of ``board_time_us`` and the spread of the frames' arrival on the wire around it;
* watchdog stop: the last MOTOR's last byte in -> all six PWM outputs off;
* ESTOP -> outputs off: the ESTOP frame written -> all six PWM outputs off, less the frame's
  own 240 us on an idle line (it can queue behind the MOTOR answering the last telemetry);
* CONFIG and HELLO turnaround: the frame's last byte in -> the ACK's / IDENTIFY's last byte out.

With ``mega`` it is the Mega 2560 build (``make BOARD=mega``, 12 channels) in simavr's
ATmega2560, and the rates tried are those around what 12 channels sustain.

    .venv/bin/python benchmarks/bench_firmware_sim.py [seconds per rate] [uno|mega]
"""

from __future__ import annotations

import itertools
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from cablectl import protocol
from cablectl.emulator.simavr import SimrunProcess, build_simrun

ROOT = Path(__file__).resolve().parents[1]
BYTE_US = 40  # 250000 baud, 8N1


class Host:
    """A host on the simulated UART: frames out with their wire times, frames in with theirs."""

    def __init__(self, sim: SimrunProcess) -> None:
        self.sim = sim
        self.encoder = protocol.FrameEncoder()
        self.channels = sim.channels
        self.decoder = protocol.FrameDecoder(protocol.Direction.BOARD_TO_HOST, sim.channels)
        self.outs: list[tuple[int, int, int]] = []
        self.line_free_us = 0  # the last byte queued for the board is in by then
        self.rx_us: list[float] = []  # the board's UART receive interrupt entered (a byte in)

    def send(self, message: protocol.Message) -> int:
        """Send now; return the simulated time its last byte reaches the board (after the
        bytes still queued on the line)."""
        data = self.encoder.encode(message)
        self.sim.send(data)
        self.line_free_us = max(self.line_free_us, self.sim.t_us) + len(data) * BYTE_US
        return self.line_free_us

    def run(self, us: int) -> list[tuple[int, protocol.Message]]:
        """(time of the last byte, message) of every frame the board sent."""
        sent, outs = self.sim.run(us)
        self.outs += outs
        self.rx_us += self.sim.rx_log()
        got = []
        for t, byte in sent:
            got += [(t, f.message) for f in self.decoder.feed(bytes((byte,)))]
        return got


def board_config(
    channels: int, sample_rate_hz: int = 200, oversample: int = 4
) -> protocol.BoardConfig:
    """The default CONFIG for a board of ``channels``, at this rate and oversampling."""
    return protocol.BoardConfig(
        sample_rate_hz=sample_rate_hz,
        oversample=oversample,
        soft_min=(0,) * channels,
        soft_max=(protocol.ADC_MAX,) * channels,
    )


def pct(values: Sequence[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def telemetry_timing(host: Host, rate_hz: int, oversample: int, seconds: float) -> None:
    """A MOTOR answering every TELEMETRY; instants served and acquisition start latency."""
    k = oversample
    host.send(board_config(host.channels, sample_rate_hz=rate_hz, oversample=k))
    host.run(50_000)
    host.sim.adc_log()
    arrivals: list[tuple[int, int]] = []  # (board_time_us, arrival of the last byte)
    end = host.sim.t_us + int(seconds * 1e6)
    wall = time.perf_counter()
    while host.sim.t_us < end:
        for t, msg in host.run(250):
            if isinstance(msg, protocol.Telemetry):
                arrivals.append((msg.board_time_us, t))
                host.send(protocol.MotorCommand(duty=(300,) * host.channels))
    wall = time.perf_counter() - wall
    starts, _ = host.sim.adc_log()  # the sketch's micros() at each acquisition start
    period = 1e6 / rate_hz
    stamps = [b for b, _ in arrivals]
    steps = [b - a for a, b in itertools.pairwise(stamps)]
    # each sample's acquisition: the first start within a period after (or 50 us before) it
    latency: list[float] = []
    for stamp in stamps:
        near = [s - stamp for s in starts if -50 <= s - stamp < period]
        if near:
            latency.append(near[0])
    expected = int((stamps[-1] - stamps[0]) / period) + 1
    arrive = [t - b for b, t in arrivals]
    print(
        f"  {rate_hz} Hz x{k}, a MOTOR per sample: {len(stamps)} of {expected} instants served "
        f"(board_time_us steps {min(steps)}..{max(steps)} us); acquisition start after the "
        f"instant (board clock, 4 us steps; {len(latency)} found) min {min(latency):.0f} / p50 "
        f"{pct(latency, 0.5):.0f} / p99 {pct(latency, 0.99):.0f} / max {max(latency):.0f} us; "
        f"TELEMETRY's last byte "
        f"{min(arrive)}..{max(arrive)} us after the instant; simavr {seconds / wall:.1f}x real time"
    )


def all_off_after(host: Host, since_us: int) -> int | None:
    """First time >= since_us at which every channel's pins are off."""
    on = {ch for t, ch, d in host.outs if t < since_us and d != 0}
    state = {ch: True for ch in on}
    for t, ch, d in sorted(host.outs):
        if t < since_us:
            continue
        state[ch] = d != 0
        if not any(state.values()):
            return t
    return None


def drive(host: Host, duty: int, us: int) -> int:
    """MOTOR(duty) after every TELEMETRY for ``us``; return the time the last one arrived."""
    last = host.sim.t_us
    end = host.sim.t_us + us
    while host.sim.t_us < end:
        for _, msg in host.run(250):
            if isinstance(msg, protocol.Telemetry):
                last = host.send(protocol.MotorCommand(duty=(duty,) * host.channels))
    return last


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 5.0
    board = sys.argv[2] if len(sys.argv) > 2 else "uno"
    build = Path(tempfile.mkdtemp(prefix="cablectl-bench-fw-"))
    subprocess.run(
        ["make", "-C", str(ROOT / "firmware"), f"BUILD={build}", f"BOARD={board}", "-j2", "all"],
        check=True,
        capture_output=True,
    )
    sim = SimrunProcess(build / "cablectl.elf", build_simrun(build), seed=1)
    try:
        sim.outlog(True)
        sim.set_inputs([511.5] * sim.channels, 0.5)
        host = Host(sim)
        host.run(50_000)
        print(
            f"firmware in simavr ({sim.mcu}, {sim.channels} channels; simulated time, 16 MHz, "
            "250000 baud):"
        )
        # HELLO turnaround, a few times
        turn: list[int] = []
        for _ in range(5):
            t_in = host.send(protocol.Hello())
            got = host.run(20_000)
            turn += [t - t_in for t, m in got if isinstance(m, protocol.Identify)][:1]
        print(f"  HELLO -> IDENTIFY: {min(turn)}..{max(turn)} us (last byte in -> last byte out)")
        turn = []
        for _ in range(5):
            t_in = host.send(board_config(host.channels))
            got = host.run(20_000)
            turn += [t - t_in for t, m in got if isinstance(m, protocol.Ack)][:1]
        print(f"  CONFIG -> ACK: {min(turn)}..{max(turn)} us")
        rates = [(200, 4), (500, 3)]
        if sim.channels == 12:
            # 12 x (oversample + 1) conversions of ~57 us; a 64-byte TELEMETRY fills the line
            # from 390 Hz on (500 Hz x1 is left out: the board then reports RX_OVERFLOW)
            rates = [(200, 4), (250, 4), (300, 4), (300, 1), (400, 3), (90, 16), (80, 16)]
        for rate_hz, oversample in rates:
            telemetry_timing(host, rate_hz, oversample, seconds)
        host.send(board_config(host.channels))
        host.run(20_000)
        # watchdog: drive, go silent, time the stop
        stops: list[float] = []
        for _ in range(5):
            last = drive(host, 600, 200_000)
            host.run(200_000)
            off = all_off_after(host, last - 1_000)
            if off is not None:
                stops.append(off - max(t for t in host.rx_us if t <= off))
        print(
            f"  watchdog (100 ms): last byte in -> outputs off {min(stops) / 1e3:.3f}.."
            f"{max(stops) / 1e3:.3f} ms"
        )
        # ESTOP while driving: from its last byte in to every output off
        lat: list[float] = []
        for _ in range(20):
            drive(host, 600, 30_000 + 1_357 * len(lat))
            t_in = host.send(protocol.EStop())
            host.run(5_000)
            off = all_off_after(host, t_in - 6 * BYTE_US)
            if off is not None:  # from the receive interrupt of the ESTOP's last byte
                lat.append(off - max(t for t in host.rx_us if t <= off))
            host.send(protocol.Clear())
            host.run(5_000)
        print(
            f"  ESTOP last byte in -> every output off (from the receive interrupt): "
            f"min {min(lat):.1f} / median {statistics.median(lat):.1f} / max {max(lat):.1f} us "
            f"({len(lat)} stops while driving 600 per mille with a MOTOR per sample)"
        )
        print(f"  load average while this ran: {os.getloadavg()}")
    finally:
        sim.close()


if __name__ == "__main__":
    main()
