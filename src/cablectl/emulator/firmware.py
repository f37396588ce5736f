"""The sketch's logic, sans-I/O: protocol.md Part 1 as the Uno firmware implements it.

:class:`Firmware` runs on the board's own clock, an integer count of µs since
the sketch started (plus ``clock_start_us``; reported mod 2**32 like
``micros()``). The caller advances it with :meth:`Firmware.run_until` through
the instants of its events (sample timer, command watchdog) and hands it
received bytes with :meth:`Firmware.receive`; frames to send accumulate and are
collected with :meth:`Firmware.take_output`. Its decoder is the project codec's
:class:`~cablectl.protocol.FrameDecoder`, so the counters are the protocol's.
"""

from __future__ import annotations

import enum
from collections import deque
from typing import Protocol

from cablectl.protocol import (
    ADC_MAX,
    CHANNELS,
    PROTOCOL_VERSION,
    Ack,
    BoardConfig,
    Clear,
    DecoderCounters,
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
    MsgType,
    Nack,
    NackCode,
    Ping,
    Pong,
    StateFlag,
    Telemetry,
)

__all__ = ["BoardPins", "BoardState", "Firmware", "FirmwareCounters"]

U32 = 0xFFFF_FFFF
ESTOP_NACK_INTERVAL_US = 100_000  # at most one NACK ESTOP_LATCHED per 100 ms
BOARD_CHANNEL = 255
SOFT_LIMIT_HYSTERESIS_RAW = 32  # a held soft limit releases 2 ADC counts (0.4 mm) inside
#: R-WATCHDOG: with bytes still arriving (a garbled line) the command watchdog waits this many
#: times ``watchdog_ms`` for a valid MOTOR before it trips.
WATCHDOG_HARD_FACTOR = 3


class BoardState(enum.StrEnum):
    """The board's protocol state (protocol.md §1.3)."""

    BOOT = "boot"
    WAIT_HELLO = "wait_hello"
    ARMED = "armed"


class BoardPins(Protocol):
    """What the firmware touches: the six PWM/direction outputs and the six ADC inputs."""

    def apply(self, motor_duty: tuple[int, ...]) -> None:
        """Drive the motors with these signed duties (‰)."""
        ...

    def read(self, oversample: int) -> tuple[int, ...]:
        """Read the six SoftPots (raw units)."""
        ...


class FirmwareCounters:
    """Frames the firmware sent, by kind."""

    __slots__ = ("faults", "frames", "instants_skipped", "nacks", "telemetry", "watchdog_trips")

    def __init__(self) -> None:
        self.frames = 0
        self.telemetry = 0
        self.nacks = 0
        self.faults = 0
        self.watchdog_trips = 0
        #: Sample instants passed over because the board was late (a stall): never sent.
        self.instants_skipped = 0

    def as_dict(self) -> dict[str, int]:
        """Plain-int snapshot."""
        return {
            "frames": self.frames,
            "telemetry": self.telemetry,
            "nacks": self.nacks,
            "faults": self.faults,
            "watchdog_trips": self.watchdog_trips,
            "instants_skipped": self.instants_skipped,
        }


class Firmware:
    """One run of the sketch, from its first instruction to the next reset."""

    def __init__(
        self,
        pins: BoardPins,
        *,
        build_id: int,
        reset_cause: int,
        start_us: int = 0,
        channels: int = CHANNELS,
    ) -> None:
        self._pins = pins
        self.channels = channels
        self._zero = (0,) * channels
        self._build_id = build_id
        self.reset_cause = reset_cause
        self.now_us = start_us
        self.state = BoardState.BOOT
        self.config = BoardConfig(soft_min=(0,) * channels, soft_max=(ADC_MAX,) * channels)
        self.decoder = FrameDecoder(Direction.HOST_TO_BOARD, channels)
        self._encoder = FrameEncoder()
        self._tx = bytearray()
        self.counters = FirmwareCounters()
        self.commanded: tuple[int, ...] = self._zero
        self.applied: tuple[int, ...] = self._zero
        self.raw: tuple[int, ...] = self._zero
        self.estop_latched = False
        #: The hardware e-stop is pressed: the latest sample read every channel at the low rail.
        self.estop_button = False
        self.watchdog_tripped = False
        #: A valid MOTOR came since the latest HELLO: only then can the command watchdog trip
        #: (R-WATCHDOG: nothing drives before one).
        self.watchdog_armed = False
        self.rx_overflow_seen = False
        self.rail_mask = 0
        self.limit_mask = 0
        self._at_max_mask = 0
        self._at_min_mask = 0
        self._low_seen_mask = 0  # channels at the low rail in the latest sample
        self._suspect_mask = 0  # newly at the low rail, not yet confirmed: held at 0
        self.last_motor_seq = 0
        #: Board time (µs) of every accepted MOTOR, newest last (for tests and figures).
        self.motor_log: deque[int] = deque(maxlen=16384)
        self._last_motor_us = start_us
        self._last_rx_us = start_us  # a byte last reached the decoder (R-WATCHDOG)
        self._last_estop_nack_us: int | None = None
        self._sample_origin_us = start_us
        self._sample_index = 0
        self._next_sample_us = start_us
        self._have_sample = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """The sketch's setup(): outputs 0, IDENTIFY unsolicited, HW_RESET if the dog bit."""
        self._pins.apply(self._zero)
        self._send(self._identify())
        if self.reset_cause & 0x08:
            self._fault(FaultCode.HW_RESET, BOARD_CHANNEL, self.reset_cause)
        self.state = BoardState.WAIT_HELLO
        self._restart_sampling(self.now_us)

    def take_output(self) -> bytes:
        """Return and forget the bytes queued for sending."""
        data = bytes(self._tx)
        self._tx.clear()
        return data

    @property
    def board_time_us(self) -> int:
        """The board clock as ``micros()`` reports it (wraps at 2**32)."""
        return self.now_us & U32

    @property
    def decoder_counters(self) -> DecoderCounters:
        """The board's receive counters (protocol.md §1.2)."""
        return self.decoder.counters

    @property
    def state_flags(self) -> StateFlag:
        """TELEMETRY state_flags as of now."""
        flags = StateFlag(0)
        if self.estop_latched:
            flags |= StateFlag.ESTOP
        if self.watchdog_tripped:
            flags |= StateFlag.WATCHDOG
        if self.state is BoardState.ARMED:
            flags |= StateFlag.ARMED
        if self.rx_overflow_seen:
            flags |= StateFlag.RX_OVERFLOW
        if self.estop_button:
            flags |= StateFlag.ESTOP_BUTTON
        return flags

    # ------------------------------------------------------------------ time

    def next_event_us(self) -> int:
        """The board time of the next timed event (sample instant or watchdog deadline)."""
        event = self._next_sample_us
        if self._watchdog_runs():
            event = min(event, self._watchdog_deadline_us())
        return event

    def run_until(self, t_us: int) -> None:
        """Set the clock to ``t_us`` (which must not lie past :meth:`next_event_us`).

        Handles the event due at ``t_us``, if any.
        """
        self.now_us = max(self.now_us, t_us)
        if self.state is BoardState.BOOT:
            return
        if self._watchdog_runs() and self.now_us >= self._watchdog_deadline_us():
            self._trip_watchdog()
        if self.now_us >= self._next_sample_us:
            # a stall: the latest instant due is served (stamped with its own time), the
            # older ones are skipped; the grid keeps its phase (protocol.md §1.5)
            while self._sample_time(self._sample_index + 1) <= self.now_us:
                self._sample_index += 1
                self.counters.instants_skipped += 1
            self._sample(self._sample_time(self._sample_index))
            self._sample_index += 1
            self._next_sample_us = self._sample_time(self._sample_index)

    def _sample_time(self, index: int) -> int:
        return self._sample_origin_us + index * 1_000_000 // self.config.sample_rate_hz

    def _restart_sampling(self, t_us: int) -> None:
        """Re-phase the sample timer: the next sample one period after ``t_us``."""
        self._sample_origin_us = t_us
        self._sample_index = 1
        self._next_sample_us = self._sample_time(1)

    def _watchdog_runs(self) -> bool:
        return self.state is BoardState.ARMED and self.watchdog_armed and not self.watchdog_tripped

    def _watchdog_deadline_us(self) -> int:
        # R-WATCHDOG: timeout after the later of the last MOTOR and the last byte (a silent
        # host), but at most WATCHDOG_HARD_FACTOR timeouts after the last MOTOR
        timeout_us = self.config.watchdog_ms * 1000
        last_input_us = max(self._last_motor_us, self._last_rx_us)
        return min(
            last_input_us + timeout_us, self._last_motor_us + WATCHDOG_HARD_FACTOR * timeout_us
        )

    def _trip_watchdog(self) -> None:
        self.counters.watchdog_trips += 1
        self.watchdog_tripped = True
        self.commanded = self._zero
        self._update_outputs()
        since_ms = min((self.now_us - self._last_motor_us) // 1000, 0xFFFF)
        self._fault(FaultCode.WATCHDOG, BOARD_CHANNEL, since_ms)

    # ------------------------------------------------------------------ sampling & safety

    def _sample(self, instant_us: int) -> None:
        cfg = self.config
        self.raw = self._pins.read(cfg.oversample)
        self._have_sample = True
        pressed = all(raw <= cfg.rail_low for raw in self.raw)
        if pressed and not self.estop_button:
            # R-ESTOP-BUTTON: the button's contact feeds the SoftPots; all six at the low rail
            # at once is the button, not six sensor faults: latch the emergency stop
            self.estop_latched = True
            self.commanded = self._zero
            self._update_outputs()
            self._fault(FaultCode.ESTOP_BUTTON, BOARD_CHANNEL, 0, instant_us)
        self.estop_button = pressed
        # R-RAIL-CONFIRM: a channel newly at the low rail is held at 0 but latched only when
        # the next sample confirms it (a press of the button during an acquisition reads only
        # some channels at the rail); the high rail latches at once
        low = 0 if pressed else sum(1 << ch for ch, r in enumerate(self.raw) if r <= cfg.rail_low)
        confirmed = low & self._low_seen_mask
        self._suspect_mask = low & ~self._low_seen_mask & ~self.rail_mask
        self._low_seen_mask = low
        for ch, raw in enumerate(self.raw if not pressed else ()):
            bit = 1 << ch
            if (confirmed & bit or raw >= cfg.rail_high) and not self.rail_mask & bit:
                self.rail_mask |= bit
                self._fault(FaultCode.SENSOR_RAIL, ch, raw, instant_us)
            if (self.rail_mask | self._suspect_mask) & bit:
                # a rail-latched channel's reading is not trusted for the soft limits: no
                # limit state and no SOFT_LIMIT until CLEAR (protocol.md §1.5 rule 5)
                self._at_max_mask &= ~bit
                self._at_min_mask &= ~bit
                continue
            # a limit is held from the reading reaching it until it is left by the hysteresis,
            # so that noise at the boundary neither chatters the drive nor repeats the FAULT
            if raw >= cfg.soft_max[ch]:
                self._at_max_mask |= bit
            elif raw < cfg.soft_max[ch] - SOFT_LIMIT_HYSTERESIS_RAW:
                self._at_max_mask &= ~bit
            if raw <= cfg.soft_min[ch]:
                self._at_min_mask |= bit
            elif raw > cfg.soft_min[ch] + SOFT_LIMIT_HYSTERESIS_RAW:
                self._at_min_mask &= ~bit
            if (self._at_max_mask | self._at_min_mask) & bit and not self.limit_mask & bit:
                self._fault(FaultCode.SOFT_LIMIT, ch, raw, instant_us)
        self.limit_mask = self._at_max_mask | self._at_min_mask
        self._update_outputs()
        if self.state is BoardState.ARMED:
            self._send(
                Telemetry(
                    board_time_us=instant_us & U32,
                    raw=self.raw,
                    duty=self.applied,
                    state_flags=self.state_flags,
                    rail_mask=self.rail_mask,
                    limit_mask=self.limit_mask,
                    last_motor_seq=self.last_motor_seq,
                )
            )
            self.counters.telemetry += 1
            self.rx_overflow_seen = False

    def _allowed(self, ch: int, duty: int) -> int:
        """``duty`` for channel ``ch`` after the channel's safety rules."""
        if duty == 0 or (self.rail_mask | self._suspect_mask) >> ch & 1:
            return 0
        raises = (duty > 0) != bool(self.config.invert_mask >> ch & 1)
        if raises and self._at_max_mask >> ch & 1:
            return 0
        if not raises and self._at_min_mask >> ch & 1:
            return 0
        return duty

    def _update_outputs(self) -> None:
        if (
            self.state is not BoardState.ARMED
            or self.estop_latched
            or self.watchdog_tripped
            or not self._have_sample  # the limits cannot be checked before a first reading
        ):
            applied = self._zero
        else:
            # R-TELEMETRY-DUTY: 1..3 per mille give PWM compare value 0: the pins drive nothing
            applied = tuple(
                d if abs(d) * 255 // 1000 else 0
                for d in (self._allowed(ch, d) for ch, d in enumerate(self.commanded))
            )
        self.applied = applied
        # invert_mask only tells the safety rules which way a duty moves the reading
        # (protocol.md §1.4); the firmware never changes what a duty means at the pins.
        self._pins.apply(applied)

    # ------------------------------------------------------------------ receiving

    def note_rx_overflow(self) -> None:
        """The serial RX buffer overflowed (bytes were lost before the decoder saw them)."""
        if self.state is BoardState.BOOT:
            return
        self.rx_overflow_seen = True
        self._fault(FaultCode.RX_OVERFLOW, BOARD_CHANNEL, 0)

    def receive(self, data: bytes) -> None:
        """Decode ``data`` and act on every complete frame, at the present clock."""
        if self.state is BoardState.BOOT:
            return  # the bootloader swallows whatever arrives
        if data:
            self._last_rx_us = self.now_us  # any byte, frame or garbage: the host is not silent
        for frame in self.decoder.feed(data):
            self._handle(frame.seq, frame.message)

    def _handle(self, seq: int, msg: Message) -> None:
        if isinstance(msg, MotorCommand):
            self._on_motor(seq, msg)
        elif isinstance(msg, EStop):
            self._on_estop(seq)
        elif isinstance(msg, Hello):
            self._on_hello(seq, msg)
        elif isinstance(msg, BoardConfig):
            self._on_config(seq, msg)
        elif isinstance(msg, Clear):
            if self.estop_button:  # R-ESTOP-BUTTON: released only with the button up
                self._nack(seq, MsgType.CLEAR, NackCode.ESTOP_LATCHED)
                return
            self.estop_latched = False
            self.rail_mask = 0
            self.commanded = self._zero
            self._update_outputs()
            self._send(Ack(acked_seq=seq, acked_type=MsgType.CLEAR))
        elif isinstance(msg, Ping):
            self._send(Pong(token=msg.token, board_time_us=self.board_time_us))
        else:  # a board→host type can't get past the decoder; be defensive anyway
            self._nack(seq, msg.TYPE, NackCode.UNKNOWN_TYPE)

    def _on_estop(self, seq: int) -> None:
        """ESTOP: outputs to 0 first, then ACK, then FAULT ESTOP (once per latch)."""
        already = self.estop_latched
        self.estop_latched = True
        self.commanded = self._zero
        self._update_outputs()
        self._send(Ack(acked_seq=seq, acked_type=MsgType.ESTOP))
        if not already:
            self._fault(FaultCode.ESTOP, BOARD_CHANNEL, 0)

    def _on_hello(self, seq: int, msg: Hello) -> None:
        self._send(self._identify())
        if msg.protocol_version != PROTOCOL_VERSION:
            self._nack(seq, MsgType.HELLO, NackCode.VERSION)
            self.state = BoardState.WAIT_HELLO
            self.commanded = self._zero
            self._update_outputs()
            return
        self.state = BoardState.ARMED
        self.commanded = self._zero
        self.watchdog_tripped = False
        self.watchdog_armed = False  # R-WATCHDOG: armed by the next valid MOTOR
        self._update_outputs()

    def _on_motor(self, seq: int, msg: MotorCommand) -> None:
        if self.state is not BoardState.ARMED:
            self._nack(seq, MsgType.MOTOR, NackCode.NOT_ARMED)
            return
        if self.estop_latched:
            last = self._last_estop_nack_us
            if last is None or self.now_us - last >= ESTOP_NACK_INTERVAL_US:
                self._last_estop_nack_us = self.now_us
                self._nack(seq, MsgType.MOTOR, NackCode.ESTOP_LATCHED)
            return
        if msg.validation_error() is not None:
            self._nack(seq, MsgType.MOTOR, NackCode.BAD_VALUE)
            return
        self.commanded = tuple(msg.duty)
        self.motor_log.append(self.now_us)
        self.last_motor_seq = seq
        self._last_motor_us = self.now_us
        self.watchdog_tripped = False
        self.watchdog_armed = True
        self._update_outputs()

    def _on_config(self, seq: int, msg: BoardConfig) -> None:
        if self.state is not BoardState.ARMED:
            self._nack(seq, MsgType.CONFIG, NackCode.NOT_ARMED)
            return
        if msg.validation_error() is not None:
            self._nack(seq, MsgType.CONFIG, NackCode.BAD_VALUE)
            return
        rate_changed = msg.sample_rate_hz != self.config.sample_rate_hz
        self.config = msg
        if rate_changed:
            self._restart_sampling(self.now_us)
        self._update_outputs()
        self._send(Ack(acked_seq=seq, acked_type=MsgType.CONFIG))

    # ------------------------------------------------------------------ sending

    def _identify(self) -> Identify:
        cfg = self.config
        return Identify(
            protocol_version=PROTOCOL_VERSION,
            build_id=self._build_id,
            channel_count=self.channels,
            adc_max=ADC_MAX,
            sample_rate_hz=cfg.sample_rate_hz,
            oversample=cfg.oversample,
            watchdog_ms=cfg.watchdog_ms,
            reset_cause=self.reset_cause,
        )

    def _nack(self, seq: int, acked_type: int, code: NackCode) -> None:
        self._send(Nack(acked_seq=seq, acked_type=acked_type, code=code))
        self.counters.nacks += 1

    def _fault(
        self, code: FaultCode, channel: int, detail: int, time_us: int | None = None
    ) -> None:
        self._send(
            Fault(
                code=code,
                channel=channel,
                detail=min(max(detail, 0), 0xFFFF),
                board_time_us=(self.now_us if time_us is None else time_us) & U32,
            )
        )
        self.counters.faults += 1

    def _send(self, msg: Message) -> None:
        self._tx += self._encoder.encode(msg)
        self.counters.frames += 1
