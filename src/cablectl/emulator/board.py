"""The virtual board, sans-I/O: bytes in, bytes out, stepped with ``now``.

:class:`BoardModel` is the whole emulated device behind the USB connector: the
bootloader delay, the :class:`~cablectl.emulator.firmware.Firmware`, the
:class:`~cablectl.emulator.plant.Plant` (actuators and SoftPots) and the faults
one can inject between them and the wire. It never reads a clock and never
touches I/O; a runner (in-memory or pty) calls :meth:`BoardModel.receive` with
the bytes the host wrote and :meth:`BoardModel.advance` as time passes, and
forwards what they return to the host.

Time ``now`` is true time in seconds (any origin, never decreasing). The board's
own clock may run off true time by ``clock_ppm``.
"""

from __future__ import annotations

import enum
import random
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from cablectl.emulator.actuators import SlipFault
from cablectl.emulator.firmware import BoardState, Firmware
from cablectl.emulator.params import EmulatorParams
from cablectl.emulator.plant import Plant
from cablectl.emulator.sensors import SensorMode
from cablectl.emulator.truth import Truth
from cablectl.errors import UsageError
from cablectl.protocol import ResetCause

__all__ = [
    "HW_WATCHDOG_S",
    "RX_BUFFER_BYTES",
    "SPARE_INPUT_RAW",
    "BoardModel",
    "ChannelPins",
    "LinkDirection",
    "LinkNoise",
    "PlantClock",
    "PowerState",
]

HW_WATCHDOG_S = 0.5  # the AVR watchdog timeout of the sketch (protocol.md §1.5 rule 2)
RX_BUFFER_BYTES = 64  # HardwareSerial's RX ring


class LinkDirection(enum.StrEnum):
    """Which way the bytes a link fault hits travel."""

    TO_BOARD = "to_board"
    TO_HOST = "to_host"
    BOTH = "both"


class PowerState(enum.StrEnum):
    """Whether the board is running, in its bootloader, or without power."""

    OFF = "off"
    BOOTLOADER = "bootloader"
    RUNNING = "running"


@dataclass(frozen=True, slots=True)
class LinkNoise:
    """Per-byte loss and corruption rates of one direction of the link."""

    drop_rate: float = 0.0
    corrupt_rate: float = 0.0

    def __post_init__(self) -> None:
        if not (0 <= self.drop_rate <= 1 and 0 <= self.corrupt_rate <= 1):
            raise UsageError("link drop_rate and corrupt_rate must be in 0…1")


SPARE_INPUT_RAW = 8184
"""What a board channel no cable uses reads, raw: mid-scale, as if a fixed divider were fitted
on the SoftPots' supply (the compiled firmware in simavr reads the same on a Mega's spare
inputs)."""


class PlantClock:
    """The time the plant has been integrated to, shared by the boards that drive it."""

    __slots__ = ("t",)

    def __init__(self, t: float = 0.0) -> None:
        self.t = t


class ChannelPins:
    """One board's pins on a plant of the robot's cables (several boards share one plant).

    Channel ``k`` of the board drives and reads cable ``cable_of[k]`` (None: no cable on it:
    it drives nothing and reads :data:`SPARE_INPUT_RAW`). ``duties`` is the plant's
    per-cable duty, shared by every board's pins.
    """

    __slots__ = ("_cable_of", "_duties", "_plant")

    def __init__(self, plant: Plant, cable_of: Sequence[int | None], duties: list[int]) -> None:
        self._plant = plant
        self._cable_of = tuple(cable_of)
        self._duties = duties

    @property
    def channels(self) -> int:
        """The board's channel count."""
        return len(self._cable_of)

    def apply(self, motor_duty: Sequence[int]) -> None:
        """This board's duties onto its cables; the others' stay as their boards set them."""
        for k, cable in enumerate(self._cable_of):
            if cable is not None:
                self._duties[cable] = motor_duty[k]
        self._plant.apply(self._duties)

    def read(self, oversample: int) -> tuple[int, ...]:
        """This board's channels' readings (every SoftPot is sampled now), raw; a spare
        input's divider hangs on the SoftPots' supply, so the hardware e-stop (which opens
        it) reads 0 there too."""
        raw = self._plant.read(oversample)
        spare = 0 if self._plant.sensors.supply_open else SPARE_INPUT_RAW
        return tuple(spare if c is None else raw[c] for c in self._cable_of)


class _LinkCounters:
    __slots__ = ("corrupted", "dropped", "garbage", "ignored", "passed")

    def __init__(self) -> None:
        self.passed = 0
        self.dropped = 0
        self.corrupted = 0
        self.garbage = 0
        self.ignored = 0

    def as_dict(self) -> dict[str, int]:
        return {
            "bytes": self.passed,
            "dropped": self.dropped,
            "corrupted": self.corrupted,
            "garbage": self.garbage,
            "ignored": self.ignored,
        }


class BoardModel:
    """The emulated Uno with its actuators and sensors; see the module docstring."""

    #: For a board that is costly to advance (the firmware in simavr): the longest stretch of
    #: emulated time a real-time runner lets it fall behind; beyond that emulated time slows
    #: down instead of one long, blocking catch-up. None: always caught up (the model).
    max_catchup_s: float | None = None

    def __init__(
        self,
        params: EmulatorParams | None = None,
        now: float = 0.0,
        *,
        powered: bool = True,
        plant: Plant | None = None,
        pins: ChannelPins | None = None,
        plant_clock: PlantClock | None = None,
    ) -> None:
        self.params = params or EmulatorParams()
        #: The robot's actuators and SoftPots, one per cable (shared by a robot's boards).
        self.plant = plant if plant is not None else Plant(self.params)
        #: What this board's firmware drives and reads: the plant, or its channels' view.
        self.pins: Plant | ChannelPins = pins if pins is not None else self.plant
        #: This board's channel count (the plant's: one per cable, without ``pins``).
        self.board_channels = pins.channels if pins is not None else self.plant.channels
        self.firmware: Firmware | None = None
        self._now = now
        self._plant_clock = plant_clock if plant_clock is not None else PlantClock(now)
        self._boot_done_at: float | None = None
        self._reset_cause = int(ResetCause.POWER_ON)
        self._sketch_start = now
        self._hang_until: float | None = None
        self._hang_started = now
        self._hang_rx = bytearray()
        self._hang_rx_lost = 0
        self.silent = False
        """USB bridge hung: nothing is sent and input is ignored, the sketch runs on."""
        self._noise = {LinkDirection.TO_BOARD: LinkNoise(), LinkDirection.TO_HOST: LinkNoise()}
        self._rng = random.Random(f"link-{self.params.seed}")
        self._out = bytearray()
        self._rx = _LinkCounters()
        self._tx = _LinkCounters()
        self.boots = 0
        self.resets = {"power_on": 0, "external": 0, "watchdog": 0}
        if powered:
            self.reset(now, ResetCause.POWER_ON)

    # ------------------------------------------------------------------ power and time

    @property
    def now(self) -> float:
        """The latest time the model was advanced to."""
        return self._now

    @property
    def power(self) -> PowerState:
        """Off, in the bootloader, or running the sketch."""
        if self.firmware is not None:
            return PowerState.RUNNING
        return PowerState.BOOTLOADER if self._boot_done_at is not None else PowerState.OFF

    @property
    def state(self) -> BoardState | None:
        """The sketch's protocol state, or None while it is not running."""
        return self.firmware.state if self.firmware is not None else None

    def reset(self, now: float, cause: ResetCause = ResetCause.EXTERNAL) -> None:
        """Reset the MCU at ``now`` (power-on, DTR from a port open, or the hardware dog)."""
        self._run_to(now)
        self._do_reset(now, cause)

    def power_off(self, now: float) -> None:
        """Cut the board's power (USB unplugged): outputs float to 0, nothing runs."""
        self._run_to(now)
        self._sync_plant()
        self.firmware = None
        self._boot_done_at = None
        self._hang_until = None
        self.pins.apply((0,) * self.board_channels)

    def _do_reset(self, at: float, cause: ResetCause) -> None:
        self._step_plant(at)
        self.firmware = None
        self._hang_until = None
        self.pins.apply((0,) * self.board_channels)
        self._reset_cause = int(cause)
        self._boot_done_at = at + self.params.board.boot_delay_s
        key = {
            ResetCause.POWER_ON: "power_on",
            ResetCause.EXTERNAL: "external",
            ResetCause.WATCHDOG: "watchdog",
        }.get(cause, "external")
        self.resets[key] += 1

    def _board_us(self, t: float) -> int:
        b = self.params.board
        elapsed = (t - self._sketch_start) * 1e6 * (1.0 + b.clock_ppm * 1e-6)
        return b.clock_start_us + int(elapsed + 1e-6)

    def _true_time(self, board_us: int) -> float:
        b = self.params.board
        elapsed_us = (board_us - b.clock_start_us) / (1.0 + b.clock_ppm * 1e-6)
        return self._sketch_start + elapsed_us * 1e-6

    def board_time_at(self, t: float) -> int | None:
        """This board's clock (µs, unwrapped) at true time ``t``; None while no sketch runs."""
        return None if self.firmware is None else self._board_us(t)

    @property
    def _plant_time(self) -> float:
        return self._plant_clock.t

    def _step_plant(self, t: float) -> None:
        clock = self._plant_clock
        if t > clock.t:
            self.plant.step(t - clock.t)
            clock.t = t

    def _sync_plant(self) -> None:
        self._step_plant(self._now)

    def set_positions_mm(self, positions_mm: Sequence[float], now: float) -> None:
        """Teleport the actuators to ``positions_mm`` (at rest) at ``now``: test set-up."""
        self._run_to(now)
        self._sync_plant()
        self.plant.set_positions_mm(positions_mm)

    @property
    def positions_mm(self) -> tuple[float, ...]:
        """The true actuator positions at :attr:`now`."""
        self._sync_plant()
        return self.plant.actuators.positions_mm

    def next_event_time(self) -> float | None:
        """True time of the next internal event (boot, sample, watchdog, hang end), if any."""
        if self.firmware is None:
            return self._boot_done_at
        if self._hang_until is not None:
            return min(self._hang_until, self._hang_started + HW_WATCHDOG_S)
        return max(self._true_time(self.firmware.next_event_us()), self._now)

    def _run_to(self, now: float) -> None:
        now = max(now, self._now)
        while True:
            fw = self.firmware
            if fw is None:
                boot_at = self._boot_done_at
                if boot_at is None or boot_at > now:
                    break
                self._step_plant(boot_at)
                self._start_sketch(boot_at)
                continue
            if self._hang_until is not None:
                dog_at = self._hang_started + HW_WATCHDOG_S
                if dog_at <= now and dog_at <= self._hang_until:
                    self._step_plant(dog_at)
                    self._do_reset(dog_at, ResetCause.WATCHDOG)
                    continue
                if self._hang_until > now:
                    break
                self._step_plant(self._hang_until)
                self._resume(self._hang_until)
                continue
            due_us = fw.next_event_us()
            if due_us > self._board_us(now):
                break
            self._step_plant(min(max(self._true_time(due_us), self._plant_time), now))
            fw.run_until(due_us)
            self._collect()
        # the plant is integrated lazily: up to the next event, input or query (_sync_plant)
        if self.firmware is not None and self._hang_until is None:
            self.firmware.run_until(self._board_us(now))
            self._collect()
        self._now = now

    def _start_sketch(self, at: float) -> None:
        self._boot_done_at = None
        self._sketch_start = at
        self.boots += 1
        self.firmware = Firmware(
            self.pins,
            build_id=self.params.board.build_id,
            reset_cause=self._reset_cause,
            start_us=self.params.board.clock_start_us,
            channels=self.board_channels,
        )
        self.firmware.start()
        self._collect()

    def advance(self, now: float) -> bytes:
        """Run the board up to ``now``; return the bytes it sent meanwhile."""
        self._run_to(now)
        return self._take()

    def receive(self, data: bytes, now: float) -> bytes:
        """Bytes from the host arrive at ``now``; return the bytes the board sent up to then."""
        self._run_to(now)
        data = self._through(data, LinkDirection.TO_BOARD, self._rx)
        fw = self.firmware
        if not data:
            pass
        elif self.silent or fw is None:
            self._rx.ignored += len(data)
        elif self._hang_until is not None:
            room = RX_BUFFER_BYTES - len(self._hang_rx)
            self._hang_rx += data[: max(room, 0)]
            self._hang_rx_lost += max(len(data) - max(room, 0), 0)
        else:
            self._sync_plant()
            fw.receive(data)
            self._collect()
        return self._take()

    # ------------------------------------------------------------------ the wire

    def _through(self, data: bytes, direction: LinkDirection, counters: _LinkCounters) -> bytes:
        noise = self._noise[direction]
        if not data or (noise.drop_rate == 0 and noise.corrupt_rate == 0):
            counters.passed += len(data)
            return data
        rnd = self._rng.random
        out = bytearray()
        for byte in data:
            if noise.drop_rate and rnd() < noise.drop_rate:
                counters.dropped += 1
                continue
            if noise.corrupt_rate and rnd() < noise.corrupt_rate:
                byte ^= 1 << self._rng.randrange(8)
                counters.corrupted += 1
            out.append(byte)
        counters.passed += len(out)
        return bytes(out)

    def _collect(self) -> None:
        if self.firmware is None:
            return
        data = self.firmware.take_output()
        if not data:
            return
        if self.silent:
            self._tx.ignored += len(data)
            return
        self._out += self._through(data, LinkDirection.TO_HOST, self._tx)

    def _take(self) -> bytes:
        data = bytes(self._out)
        self._out.clear()
        return data

    # ------------------------------------------------------------------ fault injection

    def set_link_noise(
        self, direction: LinkDirection, *, drop_rate: float = 0.0, corrupt_rate: float = 0.0
    ) -> None:
        """Lose and/or corrupt (one random bit flipped) bytes at these per-byte rates."""
        noise = LinkNoise(drop_rate=drop_rate, corrupt_rate=corrupt_rate)
        targets = (
            [LinkDirection.TO_BOARD, LinkDirection.TO_HOST]
            if direction is LinkDirection.BOTH
            else [direction]
        )
        for target in targets:
            self._noise[target] = noise

    def link_noise(self, direction: LinkDirection) -> LinkNoise:
        """The present noise of one direction."""
        return self._noise[direction]

    def inject_garbage(self, count: int, direction: LinkDirection, now: float) -> bytes:
        """Put ``count`` random bytes on the wire; return board→host output due by ``now``."""
        if count < 0:
            raise UsageError("garbage count must be >= 0")
        self._run_to(now)
        garbage = bytes(self._rng.randrange(256) for _ in range(count))
        if direction in (LinkDirection.TO_HOST, LinkDirection.BOTH):
            self._out += garbage
            self._tx.garbage += count
        if direction in (LinkDirection.TO_BOARD, LinkDirection.BOTH):
            self._rx.garbage += count
            fw = self.firmware
            if fw is not None and not self.silent and self._hang_until is None:
                self._sync_plant()
                fw.receive(garbage)
                self._collect()
        return self._take()

    def set_sensor_mode(self, channel: int, mode: SensorMode) -> None:
        """Open (wiper loss, reads 0) or short (reads full scale) a SoftPot, or repair it."""
        self.plant.sensors.modes[_channel(channel, self.plant.channels)] = SensorMode(mode)

    def set_stall(self, channel: int, stalled: bool = True) -> None:
        """Block (or free) an actuator: it does not move whatever the duty."""
        ch = _channel(channel, self.plant.channels)
        self._sync_plant()
        if stalled:
            self.plant.actuators.stalled.add(ch)
        else:
            self.plant.actuators.stalled.discard(ch)

    def set_slip(self, channel: int, slip: SlipFault | None) -> None:
        """Make an actuator slip (moves less than commanded, may creep), or stop it slipping."""
        ch = _channel(channel, self.plant.channels)
        self._sync_plant()
        if slip is None:
            self.plant.actuators.slips.pop(ch, None)
        else:
            self.plant.actuators.slips[ch] = slip

    def hang(self, duration_s: float, now: float) -> None:
        """Stall the sketch's main loop for ``duration_s`` from ``now``.

        Outputs stay as they were; at most 64 received bytes are buffered (the
        rest are lost: RX_OVERFLOW); a stall reaching the hardware watchdog's
        0.5 s resets the board, which then reports HW_RESET.
        """
        if duration_s <= 0:
            raise UsageError("hang duration must be > 0")
        self._run_to(now)
        if self.firmware is None:
            return
        self._hang_started = now
        self._hang_until = now + duration_s
        self._hang_rx.clear()
        self._hang_rx_lost = 0

    def _resume(self, at: float) -> None:
        fw = self.firmware
        self._hang_until = None
        if fw is None:
            return
        # the loop's timers first: a passed watchdog deadline trips, an overdue sample is taken
        fw.run_until(self._board_us(at))
        if self._hang_rx_lost:
            fw.note_rx_overflow()
        data = bytes(self._hang_rx)
        self._hang_rx.clear()
        self._hang_rx_lost = 0
        if data:
            fw.receive(data)
        self._collect()

    def close(self) -> None:
        """Release what the board holds (nothing for the model; a simulator process for others)."""

    def clear_faults(self) -> None:
        """Repair every injected fault (sensors, actuators, link, silence, hang)."""
        self.plant.sensors.modes[:] = [SensorMode.OK] * self.plant.channels
        self.plant.sensors.supply_open = False  # the hardware e-stop button released
        self.plant.actuators.stalled.clear()
        self.plant.actuators.slips.clear()
        self.plant.motor_from_pin = list(range(self.plant.channels))
        self.plant.reversed_wiring_mask = 0
        self.set_link_noise(LinkDirection.BOTH)
        self.silent = False

    def active_faults(self) -> dict[str, Any]:
        """What is injected right now, JSON-ready."""
        sensors = {
            str(ch): m.value
            for ch, m in enumerate(self.plant.sensors.modes)
            if m is not SensorMode.OK
        }
        return {
            "sensors": sensors,
            "estop_button": self.plant.sensors.supply_open,
            "stalled": sorted(self.plant.actuators.stalled),
            "slipping": {
                str(ch): {"loss_fraction": s.loss_fraction, "drift_mm_s": s.drift_mm_s}
                for ch, s in sorted(self.plant.actuators.slips.items())
            },
            "link": {
                d.value: {"drop_rate": n.drop_rate, "corrupt_rate": n.corrupt_rate}
                for d, n in self._noise.items()
            },
            "silent": self.silent,
            "hung": self._hang_until is not None,
            "motor_from_pin": list(self.plant.motor_from_pin),
            "reversed_motors": [
                ch for ch in range(self.plant.channels) if self.plant.reversed_wiring_mask >> ch & 1
            ],
        }

    # ------------------------------------------------------------------ observation

    def truth(self) -> Truth:
        """The true state of the robot now: positions, cable lengths, tip pose."""
        fw = self.firmware
        self._sync_plant()
        return self.plant.truth(
            board_time_us=fw.board_time_us if fw is not None else None, time_s=self._now
        )

    def stats(self) -> dict[str, Any]:
        """Counters of the board and the link, JSON-ready."""
        fw = self.firmware
        decoder = fw.decoder_counters if fw is not None else None
        return {
            "power": self.power.value,
            "state": fw.state.value if fw is not None else None,
            "board_time_us": fw.board_time_us if fw is not None else None,
            "boots": self.boots,
            "resets": dict(self.resets),
            "decoder": {
                "frames": decoder.frames,
                "crc_errors": decoder.crc_errors,
                "malformed": decoder.malformed,
                "bytes_skipped": decoder.bytes_skipped,
                "resyncs": decoder.resyncs,
            }
            if decoder is not None
            else None,
            "sent": fw.counters.as_dict() if fw is not None else None,
            "flags": int(fw.state_flags) if fw is not None else None,
            "rail_mask": fw.rail_mask if fw is not None else None,
            "limit_mask": fw.limit_mask if fw is not None else None,
            "applied_duty": list(fw.applied) if fw is not None else None,
            "link_in": self._rx.as_dict(),
            "link_out": self._tx.as_dict(),
        }


def _channel(channel: int, count: int) -> int:
    if not 0 <= channel < count:
        raise UsageError(f"channel must be 0…{count - 1}, got {channel}")
    return channel
