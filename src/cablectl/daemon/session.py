"""Host side of the wire protocol as a sans-I/O state machine.

:class:`HostSession` consumes the bytes the board sends and produces the bytes to
send back, plus :class:`LinkEvent` objects for the layer above. It is the connection's
one state machine (:class:`LinkState`): it owns the handshake (HELLO until IDENTIFY,
version check, CONFIG until ACK) and its deadline (from the port's opening, a silence or
a reboot: :meth:`HostSession.handshake_expired`), a reboot while ready (an unsolicited
IDENTIFY, or CONFIG refused NOT_ARMED) handshaken again on the same port, a refused board
awaited until it announces a version we speak, the retransmission of ESTOP and CLEAR until
acknowledged, the unwrapping of the board's 32-bit microsecond clock and the link
statistics (a reboot is never counted as a silence). Time is passed in as ``now`` (host
monotonic seconds); it is used only for deadlines and round-trip times, never as the
control clock.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from cablectl.daemon.wiring import pad_config, pad_duty
from cablectl.errors import ChannelCountMismatchError, LocalProtocolError, VersionMismatchError
from cablectl.protocol import (
    PROTOCOL_VERSION,
    Ack,
    BoardConfig,
    Clear,
    Direction,
    EStop,
    Fault,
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
    ResetCause,
    SeqTracker,
    Telemetry,
)

#: Re-send HELLO this often until the board identifies (it may still be in its bootloader).
HELLO_INTERVAL_S = 0.25
#: Re-send CONFIG, ESTOP and CLEAR this often until acknowledged (protocol.md §1.4).
RETRANSMIT_INTERVAL_S = 0.02

_WRAP_US = 1 << 32

#: ESTOP goes out behind this many 0x00 bytes. A receiver stalled on a garbage byte that
#: looked like a LEN (protocol.md §1.2) needs at most 63 more bytes to reject it; 0x00 is
#: never a LEN, so the preamble flushes any stall and the ESTOP frame is seen at once.
ESTOP_PREAMBLE = bytes(63)


class LinkState(enum.StrEnum):
    """The one state machine of the connection to the board (``link.state``, protocol.md §2.4).

    :class:`HostSession` moves between the last four while a port is open;
    :class:`~cablectl.daemon.link.BoardLink` reports the first two when none is.
    """

    DISCONNECTED = "disconnected"
    """No port open (between connections)."""
    CONNECTING = "connecting"
    """Opening the port."""
    HANDSHAKING = "handshaking"
    """HELLO until a supported IDENTIFY (after opening, a silence or a reboot)."""
    CONFIGURING = "configuring"
    """CONFIG until its ACK."""
    READY = "ready"
    """Configured: telemetry is acted on, MOTOR commands flow."""
    REFUSED = "refused"
    """Another protocol version, or our CONFIG refused: never driven, awaited on the port."""


#: States in which the handshake deadline runs.
_HANDSHAKE_STATES = (LinkState.HANDSHAKING, LinkState.CONFIGURING)


@dataclass(frozen=True, slots=True)
class BoardIdentified:
    """The board answered HELLO (or rebooted) with a supported protocol version."""

    identify: Identify
    rebooted: bool


@dataclass(frozen=True, slots=True)
class LinkReady:
    """Handshake and configuration are complete: motor commands may flow."""

    identify: Identify


@dataclass(frozen=True, slots=True)
class TelemetrySample:
    """One telemetry frame, with the board clock unwrapped and losses counted."""

    board_time_us: int
    telemetry: Telemetry
    seq: int
    frames_lost_before: int


@dataclass(frozen=True, slots=True)
class CommandAcked:
    """The board acknowledged a state-changing command."""

    msg_type: MsgType | int
    seq: int


@dataclass(frozen=True, slots=True)
class CommandRejected:
    """The board refused a command with a NACK."""

    msg_type: MsgType | int
    seq: int
    code: NackCode | int


@dataclass(frozen=True, slots=True)
class BoardFault:
    """The board reported a fault."""

    fault: Fault


@dataclass(frozen=True, slots=True)
class BoardRefused:
    """The board speaks a protocol version this host does not: the session is over."""

    identify: Identify
    error: VersionMismatchError | ChannelCountMismatchError


@dataclass(frozen=True, slots=True)
class PongReceived:
    """A PING came back; ``rtt_s`` is its host-side round-trip time."""

    token: int
    rtt_s: float
    board_time_us: int


LinkEvent = (
    BoardIdentified
    | LinkReady
    | TelemetrySample
    | CommandAcked
    | CommandRejected
    | BoardFault
    | BoardRefused
    | PongReceived
)


@dataclass(slots=True)
class LinkStats:
    """Counters of one session; :meth:`HostSession.stats_dict` adds the decoder's."""

    frames_sent: int = 0
    telemetry_frames: int = 0
    seq_gaps: int = 0
    frames_lost: int = 0
    nacks: int = 0
    faults: int = 0
    reboots: int = 0
    silences: int = 0
    last_reset_cause: int | None = None
    retransmits: int = 0
    rtt_last_s: float | None = None
    rtt_min_s: float | None = None
    rtt_max_s: float | None = None


@dataclass(slots=True)
class _Pending:
    """A command that is re-sent until acknowledged."""

    message: Message
    next_send: float
    seqs: set[int] = field(default_factory=set)


@dataclass(slots=True)
class HostSession:
    """The host's end of one connection to the board (one port open)."""

    board_config: BoardConfig = field(default_factory=BoardConfig)
    handshake_timeout_s: float = 5.0
    """A handshake (from opening, a silence or a reboot) must complete within this, s."""
    state: LinkState = LinkState.HANDSHAKING
    identify: Identify | None = None
    stats: LinkStats = field(default_factory=LinkStats)
    _decoder: FrameDecoder = field(
        init=False, default_factory=lambda: FrameDecoder(Direction.BOARD_TO_HOST)
    )
    _encoder: FrameEncoder = field(init=False, default_factory=FrameEncoder)
    _rx_seq: SeqTracker = field(init=False, default_factory=SeqTracker)
    _next_hello: float = field(init=False, default=float("-inf"))
    _pending: dict[MsgType, _Pending] = field(init=False, default_factory=dict)
    _pings: dict[int, float] = field(init=False, default_factory=dict)
    _next_token: int = field(init=False, default=1)
    _last_time_raw: int | None = field(init=False, default=None)
    _time_offset_us: int = field(init=False, default=0)
    _time_before_silence: int | None = field(init=False, default=None)
    _silence_pending: bool = field(init=False, default=False)
    _handshake_since: float | None = field(init=False, default=None)
    channels: int = field(init=False, default=0)
    """The board's channel count (``IDENTIFY.channel_count``; until one came, the config's):
    CONFIG and MOTOR are padded to it, TELEMETRY decoded with it (protocol.md R-CHANNELS)."""

    # -- outgoing -------------------------------------------------------------------------

    def __post_init__(self) -> None:
        self.channels = self.board_config.channels()
        self._decoder.channels = self.channels

    def _send(self, message: Message) -> bytes:
        self.stats.frames_sent += 1
        return self._encoder.encode(message)

    def poll(self, now: float) -> bytes:
        """Return what must be (re)sent at ``now``: HELLO while handshaking, unacked commands."""
        out = bytearray()
        if self.state in _HANDSHAKE_STATES and self._handshake_since is None:
            self._handshake_since = now  # the first poll of a new connection
        if self.state is LinkState.HANDSHAKING and now >= self._next_hello:
            self._next_hello = now + HELLO_INTERVAL_S
            out += self._send(Hello(PROTOCOL_VERSION))
        for pending in self._pending.values():
            if now >= pending.next_send:
                if pending.seqs:
                    self.stats.retransmits += 1
                pending.seqs.add(self._encoder.next_seq)
                pending.next_send = now + RETRANSMIT_INTERVAL_S
                if isinstance(pending.message, EStop):
                    out += ESTOP_PREAMBLE
                out += self._send(pending.message)
        return bytes(out)

    def handshake_expired(self, now: float, not_before: float = float("-inf")) -> bool:
        """Whether a handshake has been running for longer than ``handshake_timeout_s``.

        Counted from the connection's first :meth:`poll`, or from the latest silence or
        reboot, whichever is later, and not before ``not_before`` (the end of a host stall).
        Never while ready or refused.
        """
        since = self._handshake_since
        if self.state not in _HANDSHAKE_STATES or since is None:
            return False
        return now - max(since, not_before) > self.handshake_timeout_s

    def reconfigure(self, config: BoardConfig, now: float) -> bytes:
        """Send a new CONFIG (e.g. soft limits of a new calibration) until acknowledged.

        While READY the board takes it at once; otherwise it goes out with the next handshake.
        """
        self.board_config = config
        if self.state is not LinkState.READY:
            return b""
        self._pending[MsgType.CONFIG] = _Pending(pad_config(config, self.channels), now)
        return self.poll(now)

    def restart(self, now: float) -> bytes:
        """The board fell silent: handshake again on the same port; return what to send.

        If the board's clock is found to have gone back when telemetry resumes, it
        rebooted meanwhile (a hang ended by its hardware watchdog) and ``reboots`` counts it;
        otherwise ``silences`` does (a reboot is not counted as a silence).
        """
        if self._last_time_raw is not None:
            self._time_before_silence = self._last_time_raw
            self._silence_pending = True
        else:
            self.stats.silences += 1
        return self._start_over(now)

    def _start_over(self, now: float) -> bytes:
        """Handshake again from HELLO: new sequence and time base, no CONFIG pending."""
        self.state = LinkState.HANDSHAKING
        self._handshake_since = now
        self._rx_seq.reset()
        self._last_time_raw = None
        self._time_offset_us = 0
        self._pending.pop(MsgType.CONFIG, None)
        self._next_hello = float("-inf")
        return self.poll(now)

    def motor(self, duty: tuple[int, ...] | list[int]) -> bytes:
        """Encode one MOTOR command (zeros appended up to the board's channel count); only
        allowed once the session is READY."""
        if self.state is not LinkState.READY:
            raise LocalProtocolError(f"cannot send MOTOR while the link is {self.state.value}")
        if len(duty) > self.channels:
            raise LocalProtocolError(
                f"a MOTOR of {len(duty)} duties for a board of {self.channels} channels"
            )
        if len(duty) < self.channels:
            duty = pad_duty(duty, self.channels)
        return self._send(MotorCommand(tuple(duty)))

    def estop(self, now: float) -> bytes:
        """Send ESTOP now and keep re-sending it until the board acknowledges it."""
        self._pending.pop(MsgType.CLEAR, None)
        self._pending[MsgType.ESTOP] = _Pending(EStop(), now)
        return self.poll(now)

    def clear(self, now: float) -> bytes:
        """Send CLEAR (release the board's latches) until acknowledged."""
        self._pending.pop(MsgType.ESTOP, None)
        self._pending[MsgType.CLEAR] = _Pending(Clear(), now)
        return self.poll(now)

    def ping(self, now: float) -> bytes:
        """Send a PING whose PONG yields a round-trip time."""
        token = self._next_token
        self._next_token = (self._next_token + 1) & 0xFFFF_FFFF or 1
        if len(self._pings) > 16:  # forget pings that never came back
            self._pings.pop(next(iter(self._pings)))
        self._pings[token] = now
        return self._send(Ping(token))

    # -- incoming -------------------------------------------------------------------------

    def receive(self, data: bytes, now: float) -> tuple[list[LinkEvent], bytes]:
        """Consume bytes from the board; return the events and any bytes to send in reply.

        Never raises for what the board sent: a board that speaks another protocol version
        yields a :class:`BoardRefused` event (every event decoded before it is returned
        too), the session is then ``REFUSED`` and ignores the rest.
        """
        events: list[LinkEvent] = []
        reply = bytearray()
        for frame in self._decoder.feed(data):
            msg = frame.message
            if self.state is LinkState.REFUSED:
                # Refused boards are never driven; only one announcing (after a reboot, a
                # reflash) a version we speak is handshaken again, on the same port.
                if isinstance(msg, Identify) and msg.protocol_version == PROTOCOL_VERSION:
                    reply += self._start_over(now)
                else:
                    continue
            lost = self._rx_seq.observe(frame.seq)
            if lost:
                self.stats.seq_gaps += 1
                self.stats.frames_lost += lost
            if isinstance(msg, Telemetry):
                sample = self._telemetry(frame.seq, msg, lost)
                # protocol.md R-EARLY-TELEMETRY: the board streams from the HELLO on, so
                # samples can come before the CONFIG ACK; the control loop starts with READY
                if self.state is LinkState.READY:
                    events.append(sample)
            elif isinstance(msg, Identify):
                if msg.protocol_version != PROTOCOL_VERSION:
                    self.state = LinkState.REFUSED
                    self._pending.clear()
                    self.identify = msg
                    error = VersionMismatchError(PROTOCOL_VERSION, msg.protocol_version)
                    events.append(BoardRefused(msg, error))
                    continue
                expected = self.board_config.channels()
                if msg.channel_count < expected:
                    # a channel the robot needs is not there: never drive such a board
                    self.state = LinkState.REFUSED
                    self._pending.clear()
                    self.identify = msg
                    events.append(
                        BoardRefused(msg, ChannelCountMismatchError(expected, msg.channel_count))
                    )
                    continue
                # the frames' LEN follows the board's channel count; the channels no cable
                # uses are padded (CONFIG: widest soft window; MOTOR: duty 0)
                self.channels = msg.channel_count
                self._decoder.channels = msg.channel_count
                events.extend(self._identified(msg, now, reply))
            elif isinstance(msg, Ack):
                events.extend(self._acked(msg, now, reply))
            elif isinstance(msg, Nack):
                events.extend(self._nacked(msg, now, reply))
            elif isinstance(msg, Fault):
                self.stats.faults += 1
                events.append(BoardFault(msg))
            elif isinstance(msg, Pong):
                sent = self._pings.pop(msg.token, None)
                if sent is not None:
                    events.append(PongReceived(msg.token, self._rtt(now - sent), msg.board_time_us))
        return events, bytes(reply)

    def _rtt(self, rtt: float) -> float:
        s = self.stats
        s.rtt_last_s = rtt
        s.rtt_min_s = rtt if s.rtt_min_s is None else min(s.rtt_min_s, rtt)
        s.rtt_max_s = rtt if s.rtt_max_s is None else max(s.rtt_max_s, rtt)
        return rtt

    def _telemetry(self, seq: int, msg: Telemetry, lost: int) -> TelemetrySample:
        self.stats.telemetry_frames += 1
        raw = msg.board_time_us
        before = self._time_before_silence
        if before is not None:
            self._time_before_silence = None
            self._silence_pending = False
            if raw < before:
                self.stats.reboots += 1  # its clock restarted while it was silent
            else:
                self.stats.silences += 1  # it was only quiet
        last = self._last_time_raw
        if last is not None and raw < last:
            if last - raw > _WRAP_US // 2:
                self._time_offset_us += _WRAP_US  # the u32 clock wrapped (every 71.6 min)
            else:
                # A stamp older than the last one is no wrap (that would be a jump of an
                # hour): report it as it is; the control loop refuses time going backwards.
                return TelemetrySample(raw + self._time_offset_us, msg, seq, lost)
        self._last_time_raw = raw
        return TelemetrySample(raw + self._time_offset_us, msg, seq, lost)

    def _identified(self, msg: Identify, now: float, reply: bytearray) -> list[LinkEvent]:
        self.stats.last_reset_cause = int(msg.reset_cause)
        if self.state is LinkState.READY:
            # We send no HELLO once READY: an IDENTIFY now is a board that reset. Start over.
            self.stats.reboots += 1
            reply += self._start_over(now)
            self.identify = msg
            return [BoardIdentified(msg, rebooted=True)]
        self.identify = msg
        if self.state is LinkState.HANDSHAKING:
            # This IDENTIFY may be the unsolicited boot announcement, sent before our HELLO
            # reached a board still in its bootloader: say HELLO again right before CONFIG,
            # so the board is armed when CONFIG arrives whichever IDENTIFY this was.
            self.state = LinkState.CONFIGURING
            reply += self._send(Hello(PROTOCOL_VERSION))
            config = pad_config(self.board_config, self.channels)
            self._pending[MsgType.CONFIG] = _Pending(config, now)
            reply += self.poll(now)
        return [BoardIdentified(msg, rebooted=False)]

    def _acked(self, msg: Ack, now: float, reply: bytearray) -> list[LinkEvent]:
        kind = msg.acked_type
        pending = self._take_pending(kind, msg.acked_seq)
        events: list[LinkEvent] = [CommandAcked(kind, msg.acked_seq)]
        if kind == MsgType.CONFIG and self.state is LinkState.CONFIGURING and pending:
            self.state = LinkState.READY
            assert self.identify is not None
            events.append(LinkReady(self.identify))
        return events

    def _take_pending(self, kind: MsgType | int, seq: int) -> _Pending | None:
        """Remove and return the pending command this ACK/NACK answers, if any."""
        pending = self._pending.get(kind) if isinstance(kind, MsgType) else None
        if pending is None or seq not in pending.seqs:
            return None
        del self._pending[kind]  # type: ignore[arg-type]
        return pending

    def _nacked(self, msg: Nack, now: float, reply: bytearray) -> list[LinkEvent]:
        self.stats.nacks += 1
        pending = self._take_pending(msg.acked_type, msg.acked_seq)
        events: list[LinkEvent] = [CommandRejected(msg.acked_type, msg.acked_seq, msg.code)]
        if pending is not None and msg.acked_type == MsgType.CONFIG:
            if msg.code == NackCode.NOT_ARMED:
                # The board was not (or no longer) armed: handshake again, on this port. While
                # ready that is a board that reset (its IDENTIFY lost): a reboot.
                rebooted = self.state is LinkState.READY
                reply += self._start_over(now)
                if rebooted and self.identify is not None:
                    self.stats.reboots += 1
                    events.append(BoardIdentified(self.identify, rebooted=True))
            else:
                # The board refuses our configuration: never drive it with one it rejected.
                self.state = LinkState.REFUSED
                self._pending.clear()
        return events

    # -- statistics -----------------------------------------------------------------------

    def stats_dict(self) -> dict[str, object]:
        """All link counters as plain JSON-ready values."""
        c = self._decoder.counters
        s = self.stats
        return {
            "frames_received": c.frames,
            "crc_errors": c.crc_errors,
            "malformed": c.malformed,
            "bytes_skipped": c.bytes_skipped,
            "resyncs": c.resyncs,
            "frames_sent": s.frames_sent,
            "telemetry_frames": s.telemetry_frames,
            "seq_gaps": s.seq_gaps,
            "frames_lost": s.frames_lost,
            "nacks": s.nacks,
            "faults": s.faults,
            "reboots": s.reboots,
            "board_silences": s.silences + int(self._silence_pending),
            "last_reset_cause": None
            if s.last_reset_cause is None
            else "|".join(c.name or "" for c in ResetCause if c & s.last_reset_cause) or "none",
            "retransmits": s.retransmits,
            "rtt_last_ms": None if s.rtt_last_s is None else s.rtt_last_s * 1e3,
            "rtt_min_ms": None if s.rtt_min_s is None else s.rtt_min_s * 1e3,
            "rtt_max_ms": None if s.rtt_max_s is None else s.rtt_max_s * 1e3,
        }
