"""Timing of the real firmware ELF in simavr: telemetry sample-start jitter and ESTOP latency.

Builds firmware/ (AVR ELF + simavr runner, needs gcc-avr, arduino-core-avr, libsimavr-dev)
into a temporary directory, then drives the simulated Uno at 16 MHz with a host that sends
MOTOR at 200 Hz. Figures are in simulated time, so they do not depend on this machine.
Note: simavr's UART model takes about 88 us per byte (it ignores U2X), the real link 40 us.

    .venv/bin/python benchmarks/bench_firmware_sim.py [seconds]
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from cablectl import protocol

ROOT = Path(__file__).resolve().parents[1]


class Sim:
    def __init__(self, simrun: Path, elf: Path) -> None:
        self.proc = subprocess.Popen(
            [str(simrun), str(elf)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        self.decoder = protocol.FrameDecoder(protocol.Direction.BOARD_TO_HOST)
        self.encoder = protocol.FrameEncoder()
        self.now_us = 0

    def cmd(self, line: str) -> list[dict[str, object]]:
        assert self.proc.stdin is not None
        assert self.proc.stdout is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        out = []
        while True:
            reply = self.proc.stdout.readline()
            if reply.startswith("{"):
                out.append(json.loads(reply))
            elif reply.startswith("ok"):
                return out
            elif not reply or reply.startswith("err"):
                raise RuntimeError(reply)

    def send(self, message: protocol.Message) -> None:
        self.cmd("rx " + self.encoder.encode(message).hex())

    def run(self, us: int) -> list[tuple[int, int, protocol.Frame]]:
        """(time of first byte, time of last byte, frame) for every frame sent meanwhile."""
        (result,) = self.cmd(f"run {us}")
        self.now_us = int(result["t_us"])  # type: ignore[call-overload]
        data = bytes.fromhex(str(result["tx"]))
        times: list[int] = result["tx_us"]  # type: ignore[assignment]
        frames = []
        for i, byte in enumerate(data):
            for frame in self.decoder.feed(bytes((byte,))):
                first = max(0, i - len(frame.encode()) + 1)
                frames.append((times[first], times[i], frame))
        return frames


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 2.0
    with tempfile.TemporaryDirectory() as tmp:
        build = Path(tmp)
        subprocess.run(
            ["make", "-s", "-C", str(ROOT / "firmware"), f"BUILD={build}", "all", "sim"],
            check=True,
            capture_output=True,
        )
        sim = Sim(build / "sim" / "simrun", build / "cablectl.elf")
        sim.run(20_000)
        sim.send(protocol.Hello())
        sim.run(10_000)
        telemetry: list[int] = []
        for _ in range(int(seconds * 200)):
            sim.send(protocol.MotorCommand(duty=(300, -300, 300, -300, 300, -300)))
            for _, _, frame in sim.run(5_000):
                if isinstance(frame.message, protocol.Telemetry):
                    telemetry.append(frame.message.board_time_us)
        t0 = telemetry[0]
        deviation = [(t - t0) - 5000 * round((t - t0) / 5000) for t in telemetry]
        print(f"telemetry samples: {len(telemetry)} in {seconds:.1f} s simulated (200 Hz)")
        print(
            "sample start vs 5 ms grid: "
            f"mean {statistics.fmean(deviation):+.1f} us, "
            f"stdev {statistics.pstdev(deviation):.1f} us, "
            f"min {min(deviation):+d} us, max {max(deviation):+d} us"
        )
        off_latency, ack_latency = [], []
        for i in range(20):
            sim.send(protocol.MotorCommand(duty=(300,) * 6))
            sim.run(3_000 + (i * 1_237) % 5_000)  # land at varied phases of the sample cycle
            (regs,) = sim.cmd("regs")
            assert int(regs["TCCR1A"]) & 0xA0 == 0xA0  # type: ignore[call-overload]
            sent = sim.now_us
            sim.send(protocol.EStop())
            frames: list[tuple[int, int, protocol.Frame]] = []
            while True:
                frames += sim.run(20)
                (regs,) = sim.cmd("regs")
                com_bits = (int(regs["TCCR0A"]) | int(regs["TCCR1A"]) | int(regs["TCCR2A"])) & 0xF0  # type: ignore[call-overload]
                if not com_bits:
                    off_latency.append(sim.now_us - sent)
                    break
            frames += sim.run(8_000)
            ack = next(f for f in frames if isinstance(f[2].message, protocol.Ack))
            ack_latency.append(ack[0] - sent)
            sim.send(protocol.Clear())
            sim.run(3_000)
        wire = 6 * 88
        print(
            f"ESTOP queued -> all PWM off: median {statistics.median(off_latency):.0f} us, "
            f"max {max(off_latency)} us (20 us resolution; ~{wire} us of it is the 6-byte "
            "ESTOP on simavr's wire)"
        )
        print(
            f"ESTOP queued -> first ACK byte: median {statistics.median(ack_latency):.0f} us, "
            f"max {max(ack_latency)} us (behind the telemetry already queued for TX)"
        )
        assert sim.proc.stdin is not None
        sim.proc.stdin.close()
        sim.proc.wait()


if __name__ == "__main__":
    main()
