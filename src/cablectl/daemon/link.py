"""The board link: one task owns the port, handshakes, pumps frames and reconnects.

:class:`BoardLink` drives a :class:`~cablectl.daemon.session.HostSession` over a
:class:`~cablectl.transport.ByteStream` in the real-time process. Each fresh telemetry
sample is handed to the :class:`LinkHandler` synchronously and the motor command it returns
is written before the next read: the latency from frame in to command out is one call, not
a task hop.

Time discipline (protocol.md §2.6):

- Every sample's instant is placed on the host clock through the board's own timestamps
  (:class:`~cablectl.daemon.clock.BoardClock`); its *age* is measured from that instant.
- Only the newest sample of what is buffered is acted on: a backlog (after a host stall) is
  drained and answered with at most one MOTOR, and a sample older than ``max_sample_age_s``
  is never acted on. A cycle whose command is written more than one sample period after the
  sample instant is *late*; the sample-to-command age is recorded for every cycle.
- A host stall (the process not scheduled, e.g. SIGSTOP or a VM preempted) is detected from
  the host clock's jump between ticks and reported as such; the link is dropped only when
  the board is silent for ``telemetry_timeout_s`` of time the host was actually running.
- Every way out of a connection that was driving (link loss, shutdown, task failure) first
  writes an all-zero MOTOR while the port is open.

The connection has one state machine, :class:`~cablectl.daemon.session.LinkState`, kept by
the sans-I/O session with its handshake deadline (this module adds only ``disconnected`` and
``connecting`` between ports). One rule decides when the port is closed (protocol.md §2.6):
only when it fails (I/O error, unplug) or when a handshake does not complete within
``handshake_timeout_s`` of opening it or of the board's latest silence or reboot; then the link
backs off exponentially and opens it again. A board that falls silent, reboots (an
unsolicited IDENTIFY, a CONFIG refused NOT_ARMED) or is refused (another protocol version, our
CONFIG rejected) is awaited on the open port, at any age of the connection: reopening resets
an Uno and loses its reset cause. ``refused`` (with the reason) sticks until a board answers
that it can be driven.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import structlog

from cablectl.daemon.clock import BoardClock
from cablectl.daemon.session import (
    BoardFault,
    BoardIdentified,
    BoardRefused,
    CommandRejected,
    HostSession,
    LinkEvent,
    LinkReady,
    LinkState,
    TelemetrySample,
)
from cablectl.daemon.stats import LatencyRecorder
from cablectl.daemon.wiring import CableConfig
from cablectl.errors import CablectlError, LinkTimeoutError
from cablectl.protocol import FRAME_OVERHEAD, BoardConfig, Identify, Telemetry
from cablectl.transport import ByteStream

Opener = Callable[[], Awaitable[ByteStream]]

_log = structlog.get_logger("cablectl.link")

#: A gap this much longer than the tick between two ticks of the link is a host stall, s.
HOST_STALL_THRESHOLD_S = 0.05

#: A read longer than two telemetry frames is a backlog: drain the port before acting.
_BACKLOG_FRAMES = 2
#: At most this many event-loop passes to drain a backlog.
_DRAIN_PASSES = 8


__all__ = [
    "HELD",
    "BoardLink",
    "CycleTiming",
    "LinkHandler",
    "LinkState",
    "LinkTiming",
    "Opener",
]

HELD: tuple[int, ...] = ()
"""What :meth:`LinkHandler.on_sample` returns for "no command from this sample, and the last
one stands" (it is repeated on a lossy link as usual): a board whose MOTOR the board set
writes itself, or a cycle that another board's stale sample keeps from being acted on."""


class LinkHandler(Protocol):
    """What the link reports to (the real-time loop driver)."""

    def on_link_ready(self, identify: Identify) -> None:
        """The board is armed and configured; motor commands may flow."""

    def on_sample(self, sample: TelemetrySample) -> Sequence[int] | None:
        """Handle one fresh telemetry sample; return the duties to send, None (send none,
        repeat none), or :data:`HELD`."""

    def on_cycle_done(self) -> None:
        """The cycle's MOTOR (if any) is written: time for work off the latency path."""

    def on_cycle_skipped(self, board_time_us: int) -> None:
        """A sample was not acted on (too old, or :data:`HELD`): watch the move anyway."""

    def on_link_event(self, event: LinkEvent) -> None:
        """Any other event: faults, acks, nacks, pongs."""

    def on_link_down(self, reason: str) -> None:
        """The link was lost; the board's watchdog stops the motors."""


@dataclass(frozen=True, slots=True)
class LinkTiming:
    """Timeouts and back-off of the link, in seconds."""

    handshake_timeout_s: float = 5.0
    telemetry_timeout_s: float = 0.5
    tick_s: float = 0.005
    ping_interval_s: float = 1.0
    backoff_min_s: float = 0.2
    backoff_max_s: float = 5.0
    max_sample_age_s: float = 0.01
    """A sample older than this (from its instant on the board) is never acted on."""
    repeat_command_s: float = 0.005
    """Re-send the last MOTOR when none went out for this long (a lossy link)."""
    repeat_hold_s: float = 0.15
    """...unchanged while the sample it was computed from is younger than this,"""
    repeat_fade_s: float = 0.4
    """...then fading linearly to zero duty at this sample age (zero after it)."""
    clock_window_s: float = 1.0


@dataclass(slots=True)
class CycleTiming:
    """Counters of the control cycles' timing on the board's clock."""

    cycles: int = 0
    late_cycles: int = 0
    stale_samples: int = 0
    backlog_samples: int = 0
    host_stalls: int = 0
    host_stall_max_s: float = 0.0
    host_stalls_past_watchdog: int = 0
    """Host stalls at least as long as the board's command watchdog (each trips it)."""
    last_host_stall_s: float | None = None


class BoardLink:
    """Owns the connection to the board for the daemon's lifetime."""

    def __init__(
        self,
        opener: Opener,
        handler: LinkHandler,
        *,
        board_config: BoardConfig | None = None,
        timing: LinkTiming | None = None,
        baudrate: int = 250000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._opener = opener
        self._handler = handler
        self._board_config = board_config or BoardConfig()
        self._timing = timing or LinkTiming()
        self._clock = clock
        self._stream: ByteStream | None = None
        self._session: HostSession | None = None
        self._phase = LinkState.DISCONNECTED  # while no port is open
        self._refused = False  # sticky until a board reaches READY
        self.last_error: str | None = None
        self.connects = 0
        self.disconnects = 0
        self._estop_wanted = False
        self._totals: dict[str, int] = {}
        self._reached_ready = False
        self._period_s = 1.0 / self._board_config.sample_rate_hz
        channels = self._board_config.channels()
        self._zero = (0,) * channels
        self._baudrate = baudrate
        frame_bytes = Telemetry.payload_size(channels) + FRAME_OVERHEAD
        self._backlog_bytes = _BACKLOG_FRAMES * frame_bytes
        wire_s = frame_bytes * 10 / baudrate
        self.board_clock = BoardClock(self._timing.clock_window_s, wire_s)
        self.timing = CycleTiming()
        #: Age of each acted-on sample when its MOTOR was written (board instant → write).
        self.command_age = LatencyRecorder(8192)
        #: Host time from a telemetry read to its MOTOR written, per control cycle.
        self.cycle_latency = LatencyRecorder(8192)
        self._stall_end = float("-inf")
        self._identified = False
        self._last_cmd: tuple[int, ...] | None = None
        self._last_cmd_sample_s = 0.0
        self._last_cmd_write_s = 0.0
        self.command_repeats = 0

    @property
    def identify(self) -> Identify | None:
        """The board's IDENTIFY on the open port (None: none yet, or no port open)."""
        return self._session.identify if self._session is not None else None

    @property
    def build_ids(self) -> tuple[int | None, ...]:
        """This one board's build id (None: not identified on the open port)."""
        ident = self.identify
        return (None if ident is None else ident.build_id,)

    @property
    def max_sample_age_s(self) -> float:
        """A sample older than this is never acted on, s."""
        return self._timing.max_sample_age_s

    @property
    def state(self) -> LinkState:
        """The connection's state: the session's while a port is open; ``refused`` sticks."""
        session = self._session
        current = session.state if session is not None else self._phase
        if self._refused and current is not LinkState.READY:
            return LinkState.REFUSED
        return current

    # -- commands from the layer above ---------------------------------------------------------

    def set_board_config(self, config: CableConfig | BoardConfig) -> None:
        """Configure the board with ``config`` now (while ready) and on every connect (a
        cable-order config: this board drives the robot's cables on channels 0, 1, …)."""
        if isinstance(config, CableConfig):
            config = config.as_board_config()
        self._board_config = config
        self._write_with(lambda s, now: s.reconfigure(config, now))

    def estop(self) -> bool:
        """Latch the board's emergency stop now (and on every reconnect until cleared).

        Returns whether it could be written now (else it goes out on the next connect).
        """
        self._estop_wanted = True
        self._last_cmd = None
        return self._write_with(lambda s, now: s.estop(now))

    def clear(self) -> bool:
        """Release the board's latches (emergency stop, sensor faults); False if not sent."""
        self._estop_wanted = False
        return self._write_with(lambda s, now: s.clear(now))

    def write_motor(self, duty: Sequence[int], sample_host_s: float) -> bool:
        """Write one MOTOR now (READY only), computed from a sample taken at host time
        ``sample_host_s``: repeated on a lossy link as the link's own commands are."""
        session = self._session
        if session is None or session.state is not LinkState.READY:
            return False
        command = tuple(duty)
        if not self._write_with(lambda s, _now: s.motor(command)):
            return False
        self._last_cmd = command
        self._last_cmd_write_s = self._clock()
        self._last_cmd_sample_s = sample_host_s
        self.timing.cycles += 1
        return True

    def forget_command(self) -> None:
        """Repeat no earlier command (there is nothing to command now)."""
        self._last_cmd = None

    def send_zero(self) -> bool:
        """Send one all-zero MOTOR command now; False if the link is not READY."""
        if self._session is None or self._session.state is not LinkState.READY:
            return False
        self._last_cmd = self._zero
        return self._write_with(lambda s, _now: s.motor(self._zero))

    def stats(self) -> dict[str, object]:
        """Link counters summed over every connection, plus the state."""
        current = self._session.stats_dict() if self._session else {}
        out: dict[str, object] = {}
        for key, value in current.items():
            if isinstance(value, int):
                out[key] = self._totals.get(key, 0) + value
            else:
                out[key] = value
        for key, value in self._totals.items():
            out.setdefault(key, value)
        out.update(state=self.state.value, connects=self.connects, disconnects=self.disconnects)
        out["last_error"] = self.last_error
        out["command_repeats"] = self.command_repeats
        return out

    def timing_summary(self) -> dict[str, object]:
        """Cycle timing: late cycles, stale samples, host stalls, sample-to-command age."""
        t = self.timing
        offset_s = self.board_clock.offset_s
        return {
            "cycles": t.cycles,
            "late_cycles": t.late_cycles,
            "stale_samples": t.stale_samples,
            "backlog_samples": t.backlog_samples,
            "host_stalls": t.host_stalls,
            "host_stall_max_ms": t.host_stall_max_s * 1e3,
            "host_stalls_past_watchdog": t.host_stalls_past_watchdog,
            "last_host_stall_ms": None
            if t.last_host_stall_s is None
            else t.last_host_stall_s * 1e3,
            "period_ms": self._period_s * 1e3,
            "max_sample_age_ms": self._timing.max_sample_age_s * 1e3,
            "clock_offset_s": offset_s,
            "command_age": self.command_age.summary_us(),
            "cycle_latency": self.cycle_latency.summary_us(),
        }

    def _write_with(self, make: Callable[[HostSession, float], bytes]) -> bool:
        session, stream = self._session, self._stream
        if session is None or stream is None or stream.is_closed:
            return False
        try:
            data = make(session, self._clock())
            if data:
                stream.write(data)
        except CablectlError as exc:
            _log.warning("link_write_failed", error=str(exc))
            return False
        return True

    # -- the owning task -------------------------------------------------------------------

    async def run(self) -> None:
        """Connect, serve and reconnect until cancelled.

        Errors of the link (port, board, protocol) end one connection and are retried;
        anything else is a bug and propagates, after the motors were zeroed and the port
        closed, so that the process supervisor can stop and restart the daemon.
        """
        backoff = self._timing.backoff_min_s
        while True:
            self._phase = LinkState.CONNECTING
            try:
                stream = await self._opener()
            except CablectlError as exc:
                self._note_error(f"open failed: {exc}")
            else:
                self.connects += 1
                try:
                    await self._serve(stream)
                except CablectlError as exc:
                    self._note_error(str(exc))
                finally:
                    await self._teardown(stream)
            if self._reached_ready:
                backoff = self._timing.backoff_min_s
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, self._timing.backoff_max_s)

    def _note_error(self, message: str) -> None:
        self.last_error = message
        _log.warning("link_error", error=message)

    async def _teardown(self, stream: ByteStream) -> None:
        session = self._session
        was_up = session is not None and session.state is LinkState.READY
        if was_up and not stream.is_closed:
            # Every exit from driving zeroes the duties first, while the port is still open.
            with contextlib.suppress(CablectlError, OSError):
                stream.write(session.motor(self._zero))  # type: ignore[union-attr]
        if session is not None:
            for key, value in session.stats_dict().items():
                if isinstance(value, int):
                    self._totals[key] = self._totals.get(key, 0) + value
        self._phase = LinkState.DISCONNECTED
        self._session = None
        self._stream = None
        self.disconnects += 1
        with contextlib.suppress(CablectlError, OSError):
            await stream.close()
        if was_up:
            self._handler.on_link_down(self.last_error or "closed")

    async def _serve(self, stream: ByteStream) -> None:
        session = HostSession(
            board_config=self._board_config, handshake_timeout_s=self._timing.handshake_timeout_s
        )
        self._session, self._stream = session, stream
        self._reached_ready = False
        if not self._refused:
            self.last_error = None
        self.board_clock.reset()
        self._identified = False
        started = self._clock()
        last_rx = [started]
        reader = asyncio.create_task(self._read_loop(stream, session, last_rx))
        ticker = asyncio.create_task(self._tick_loop(stream, session, last_rx))
        try:
            done, _ = await asyncio.wait({reader, ticker}, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            self.last_error = self.last_error or "link closed (daemon stopping)"
            raise
        finally:
            for task in (reader, ticker):
                task.cancel()
            await asyncio.gather(reader, ticker, return_exceptions=True)
        for task in done:
            task.result()  # re-raise why the connection ended

    async def _read_loop(
        self, stream: ByteStream, session: HostSession, last_rx: list[float]
    ) -> None:
        handler = self._handler
        perf = time.perf_counter
        clock = self.board_clock
        timing = self.timing
        max_age = self._timing.max_sample_age_s
        while True:
            data = await stream.read()
            if len(data) > self._backlog_bytes:
                # More than one frame at once: a backlog (the host was held up). Take all of
                # it, up to what the port has right now, so that only the newest counts.
                # (A pass's own wake-up runs before the port's read callback of the same
                # pass: stop only after two passes in a row bring nothing.)
                empty = 0
                for _ in range(_DRAIN_PASSES):
                    await asyncio.sleep(0)
                    more = stream.read_nowait()
                    if more:
                        data += more
                        empty = 0
                    else:
                        empty += 1
                        if empty == 2:
                            break
            t_in = perf()
            now = self._clock()
            last_rx[0] = now
            events, reply = session.receive(data, now)
            if reply:
                stream.write(reply)
            newest: TelemetrySample | None = None
            for event in events:
                if isinstance(event, TelemetrySample):
                    clock.observe(event.board_time_us, now)
                    if newest is not None:
                        timing.backlog_samples += 1  # superseded by a newer one in this read
                    newest = event
                    continue
                self._on_event(event, stream, session, now)
            if newest is None or session.state is not LinkState.READY:
                continue
            taken_at = clock.host_time_of(newest.board_time_us)  # the sample instant, host clock
            if taken_at is None:
                taken_at = now
            if now - taken_at > max_age:
                timing.stale_samples += 1  # too old to act on: wait for a fresh one
                # ... but a move must still end if fresh ones never come
                handler.on_cycle_skipped(newest.board_time_us)
                continue
            duty = handler.on_sample(newest)
            if duty is HELD:
                handler.on_cycle_skipped(newest.board_time_us)
                continue
            if duty is None:
                self._last_cmd = None
            else:
                command = tuple(duty)
                stream.write(session.motor(command))
                written = self._clock()
                self._last_cmd = command
                self._last_cmd_write_s = written
                self._last_cmd_sample_s = taken_at
                age = written - taken_at
                self.command_age.record(age)
                self.cycle_latency.record(perf() - t_in)
                timing.cycles += 1
                if age > self._period_s:
                    timing.late_cycles += 1
            handler.on_cycle_done()

    def _on_event(
        self, event: LinkEvent, stream: ByteStream, session: HostSession, now: float
    ) -> None:
        handler = self._handler
        self._log_event(event)
        if isinstance(event, BoardIdentified):
            if event.rebooted:
                self.board_clock.reset()
                self._last_cmd = None
                handler.on_link_down("board rebooted")
        elif isinstance(event, LinkReady):
            # the frames carry the board's channel count, which may exceed the robot's use
            channels = event.identify.channel_count
            frame_bytes = Telemetry.payload_size(channels) + FRAME_OVERHEAD
            self._backlog_bytes = _BACKLOG_FRAMES * frame_bytes
            self.board_clock.wire_time_s = frame_bytes * 10 / self._baudrate
            self._refused = False
            self.last_error = None
            self._reached_ready = True
            self._last_cmd = None  # a command of an earlier session (a reboot) is never repeated
            if self._estop_wanted:
                stream.write(session.estop(now))
            handler.on_link_ready(event.identify)
        if session.state is LinkState.REFUSED and not self._refused:
            # Never driven; awaited on the open port (reopening would reset an Uno) until it
            # announces, rebooted or reflashed, that it can be.
            self._refused = True
            if isinstance(event, BoardRefused):
                self._note_error(str(event.error))
            else:
                self._note_error("the board refused our configuration (NACK to CONFIG)")
        handler.on_link_event(event)

    async def _tick_loop(
        self, stream: ByteStream, session: HostSession, last_rx: list[float]
    ) -> None:
        t = self._timing
        last_tick = last_rx[0]
        next_ping = last_tick + t.ping_interval_s
        while True:
            await asyncio.sleep(t.tick_s)
            now = self._clock()
            gap = now - last_tick - t.tick_s
            last_tick = now
            if gap > HOST_STALL_THRESHOLD_S:
                self._host_stalled(gap, now)
            data = session.poll(now)
            if now >= next_ping:
                next_ping = now + t.ping_interval_s
                data += session.ping(now)
            if session.state is LinkState.READY:
                data += self._repeat_command(session, now)
            if data:
                stream.write(data)
            # Silence counts only while the host was running: after a stall, the board
            # gets a full timeout from the stall's end to be heard (its frames are buffered).
            silent_s = now - max(last_rx[0], self._stall_end)
            if session.state is LinkState.READY:
                if silent_s > t.telemetry_timeout_s:
                    self._board_silent(stream, session, now)
            elif session.handshake_expired(now, self._stall_end):
                raise LinkTimeoutError(f"no handshake with the board in {t.handshake_timeout_s} s")

    def _repeat_command(self, session: HostSession, now: float) -> bytes:
        """The last MOTOR again if none went out lately, faded by the age of its sample.

        A lossy link loses most telemetry frames (38 bytes: at 5 % byte loss six in seven);
        re-sending keeps the board's watchdog from stopping a move that is still under
        control, and the fade bounds how far the axes go on a command without fresh news.
        """
        command = self._last_cmd
        t = self._timing
        if command is None or now - self._last_cmd_write_s < t.repeat_command_s:
            return b""
        age = now - self._last_cmd_sample_s
        if age > t.repeat_hold_s:
            scale = max(0.0, (t.repeat_fade_s - age) / (t.repeat_fade_s - t.repeat_hold_s))
            command = tuple(round(d * scale) for d in command)
        self._last_cmd_write_s = now
        self.command_repeats += 1
        return session.motor(command)

    def _board_silent(self, stream: ByteStream, session: HostSession, now: float) -> None:
        """No telemetry while ready: stop driving, then wait for the board on the open port.

        Reopening the port would reset the Uno (and lose why it went quiet); waiting on the
        same port sees a board that rebooted (its watchdog ended a hang) say so.
        """
        with contextlib.suppress(CablectlError, OSError):
            stream.write(session.motor(self._zero))
        message = f"no telemetry from the board for {self._timing.telemetry_timeout_s} s"
        self._note_error(message)
        self.board_clock.reset()
        hello = session.restart(now)  # handshaking from here on: the state published says so
        self._handler.on_link_down(message)
        stream.write(hello)

    def _host_stalled(self, gap_s: float, now: float) -> None:
        timing = self.timing
        timing.host_stalls += 1
        timing.last_host_stall_s = gap_s
        timing.host_stall_max_s = max(timing.host_stall_max_s, gap_s)
        if gap_s * 1e3 >= self._board_config.watchdog_ms:
            timing.host_stalls_past_watchdog += 1
        self._stall_end = now
        self._last_cmd = None  # made before the stall: never re-sent after it
        _log.warning("host_stall", stall_ms=round(gap_s * 1e3, 1))

    def _log_event(self, event: LinkEvent) -> None:
        if isinstance(event, BoardFault):
            f = event.fault
            _log.warning("board_fault", code=str(f.code), channel=f.channel, detail=f.detail)
        elif isinstance(event, CommandRejected):
            _log.warning("board_nack", type=str(event.msg_type), code=str(event.code))
        elif isinstance(event, BoardIdentified):
            if event.rebooted or not self._identified:
                self._identified = True
                i = event.identify
                _log.info(
                    "board_identified",
                    build_id=f"{i.build_id:08x}",
                    version=i.protocol_version,
                    reset_cause=i.reset_cause,
                    rebooted=event.rebooted,
                )
        elif isinstance(event, LinkReady):
            _log.info("link_ready")
