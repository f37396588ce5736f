"""The asyncio shell around :class:`~cablectl.emulator.board.BoardModel`.

:class:`Emulator` owns a board model, a *port* (an in-memory pair or a pty,
through which the host reaches the board) and a clock, and shuttles bytes
between them. Three clocks:

* ``realtime`` (default): emulated time = wall time since start.
* ``paced``: emulated time = ``speed`` × wall time.
* ``fast``: emulated time advances by ``tick_s`` per event-loop pass, as fast as
  the loop runs (deterministic with a seed: every byte is stamped with the
  emulated time at which the emulator saw it).

Usage in-process (the daemon's tests)::

    emu = Emulator.memory(EmulatorParams(seed=1, board=BoardParams(boot_delay_s=0)),
                          clock=ClockMode.FAST)
    async with emu:
        host = emu.host            # a MemoryStream: the daemon's end of the cable
        ...
        emu.truth().tip_position_m
        await emu.inject_fault("sensor_open", channel=2)
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import enum
import os
from collections.abc import Callable, Sequence
from typing import Any, Generic, Protocol, Self, TypeVar, runtime_checkable

import structlog

from cablectl.emulator.board import BoardModel
from cablectl.emulator.faults import FaultKind, FaultSpec, apply_board_fault, fault_from_kwargs
from cablectl.emulator.group import build_boards
from cablectl.emulator.params import EmulatorParams
from cablectl.emulator.truth import Truth
from cablectl.errors import LinkError, UsageError
from cablectl.protocol import ResetCause
from cablectl.transport import ByteStream
from cablectl.transport.memory import MemoryStream, memory_pair
from cablectl.transport.pty import TIOCPKT_FLUSHREAD, PtyMasterStream, PtyPort

__all__ = [
    "ClockMode",
    "Emulator",
    "FixedStreamPort",
    "FreeRunningBoard",
    "LagReportingBoard",
    "MemoryPortFactory",
    "PortFactory",
    "PtyPortFactory",
    "RealtimeMeter",
]

_SILENT_WAIT_S = 0.002
"""Lockstep wait for a host that left the last frame unanswered, s."""

HostT = TypeVar("HostT")
_log = structlog.get_logger("cablectl.emulator")
REALTIME_WINDOW_S = 1.0
"""Wall-time window over which the board's real-time factor is measured and reported."""
REALTIME_LAG_BOUND_S = 0.002
"""The most a board may be behind the wall clock and still count as keeping real time: one
period at 500 Hz, the highest telemetry rate (each sample still leaves before the next is
due); a window in which it was further behind is reported as behind."""


class ClockMode(enum.StrEnum):
    """How emulated time relates to wall time."""

    REALTIME = "realtime"
    PACED = "paced"
    FAST = "fast"


@runtime_checkable
class FreeRunningBoard(Protocol):
    """A board that can keep real time by itself (the firmware in simavr's own thread)."""

    def run_free(self) -> int:
        """Run in real time from the next sketch start on; return a file descriptor that is
        readable when the board has news (read it to clear it, then advance the board)."""
        ...


@runtime_checkable
class LagReportingBoard(Protocol):
    """A free-running board that measures how far behind the wall clock it was."""

    def take_peak_lag_s(self) -> float:
        """The most the board was behind the wall clock since the last call, s."""
        ...


class PortFactory(Generic[HostT]):
    """Creates the board's port on every plug-in; the host handle is what the host opens."""

    def open(self) -> tuple[ByteStream, HostT]:
        """Plug in: return the board's stream and the host's handle to it."""
        raise NotImplementedError

    async def unplug(self, board_stream: ByteStream) -> None:
        """Pull the cable: the port goes away."""
        await board_stream.close()

    def cleanup(self) -> None:
        """Remove whatever the factory left behind (symlinks)."""


class MemoryPortFactory(PortFactory[MemoryStream]):
    """Ports are in-memory pairs; the host handle is the host's :class:`MemoryStream`."""

    def __init__(self, pair: Callable[[], tuple[MemoryStream, MemoryStream]] = memory_pair) -> None:
        self._pair = pair

    def open(self) -> tuple[ByteStream, MemoryStream]:
        """A fresh pair: ``(board end, host end)``."""
        host, board = self._pair()
        host.name, board.name = "host", "board"
        return board, host


class FixedStreamPort(PortFactory[ByteStream]):
    """A port that is one given stream (the board's end of a pair made by the caller).

    It can be plugged once: after an unplug there is no new cable, so a replug fails.
    """

    def __init__(self, board_stream: ByteStream) -> None:
        self._stream: ByteStream | None = board_stream

    def open(self) -> tuple[ByteStream, ByteStream]:
        """The given stream, once."""
        if self._stream is None:
            raise LinkError("a fixed stream cannot be plugged in again; use Emulator.memory()")
        stream, self._stream = self._stream, None
        return stream, stream


class PtyPortFactory(PortFactory[str]):
    """Ports are ptys; the host handle is the slave path, optionally behind a stable symlink."""

    def __init__(self, link: str | os.PathLike[str] | None = None) -> None:
        self.link = os.fspath(link) if link is not None else None
        self.port: PtyPort | None = None

    def open(self) -> tuple[ByteStream, str]:
        """A new pty; point the link at it."""
        self.port = PtyPort()
        if self.link is not None:
            tmp = f"{self.link}.tmp{os.getpid()}"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(self.port.slave_path, tmp)
            os.replace(tmp, self.link)
        return self.port.stream(), self.port.slave_path

    async def unplug(self, board_stream: ByteStream) -> None:
        """Close the master (the device node vanishes) and remove the link like udev does."""
        self._remove_link()
        await board_stream.close()

    def _remove_link(self) -> None:
        if self.link is not None and os.path.islink(self.link):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)

    def cleanup(self) -> None:
        """Remove the link and close the pty."""
        self._remove_link()
        if self.port is not None:
            self.port.close()


class Emulator(Generic[HostT]):
    """A running virtual board; see the module docstring."""

    def __init__(
        self,
        params: EmulatorParams | None,
        ports: PortFactory[HostT],
        *,
        clock: ClockMode | str = ClockMode.REALTIME,
        speed: float = 1.0,
        tick_s: float = 0.001,
        yields_per_tick: int = 1,
        lockstep_timeout_s: float | None = None,
        board: BoardModel | None = None,
        leader: Emulator[Any] | None = None,
    ) -> None:
        self.params = board.params if board is not None else params or EmulatorParams()
        self.clock: ClockMode = ClockMode(clock) if leader is None else leader.clock
        #: Another board of the same robot whose clock this one runs on (None: its own).
        self._leader = leader
        #: The robot's other boards, which run on this one's clock (board 1 first).
        self.followers: list[Emulator[Any]] = []
        if leader is not None:
            leader.followers.append(self)
        if speed <= 0 or tick_s <= 0 or yields_per_tick < 1:
            raise UsageError("need speed > 0, tick_s > 0 and yields_per_tick >= 1")
        self.speed = speed if self.clock is ClockMode.PACED else 1.0
        self.tick_s = tick_s
        self.yields_per_tick = yields_per_tick
        #: FAST clock only: after each telemetry frame, wait (wall time, at most this long) for
        #: the host's next bytes before time goes on, so the host's answer lands in the same
        #: emulated instant however late the OS delivers it (host-in-the-loop lockstep). A host
        #: that let one frame pass unanswered is taken to be silent (a test of the board's
        #: watchdog, an estop): until it speaks again the wait is only ``_SILENT_WAIT_S``, so a
        #: patient lockstep costs a silent host one timeout, not one per frame.
        self.lockstep_timeout_s = lockstep_timeout_s
        self._host_answering = True
        self._rx = asyncio.Event()
        #: The device: the model board, or another backend (e.g. the firmware in simavr,
        #: :class:`~cablectl.emulator.simavr.SimavrBoard`), created unpowered.
        if board is None:
            built = build_boards(self.params)
            if len(built) > 1:
                raise UsageError(
                    f"the robot is wired to {len(built)} boards: use Emulator.group (a port each)"
                )
            board = built[0]
        self.board = board
        self._ports = ports
        self._stream: ByteStream | None = None
        self._host: HostT | None = None
        self._fast_now = 0.0
        self._wall_origin = 0.0
        self.realtime = RealtimeMeter()
        self._main: asyncio.Task[None] | None = None
        self._reader: asyncio.Task[None] | None = None
        self._wake = asyncio.Event()
        self._board_fd: int | None = None
        self._running = False
        self.plugs = 0

    # ------------------------------------------------------------------ constructors

    @classmethod
    def memory(
        cls,
        params: EmulatorParams | None = None,
        *,
        pair: Callable[[], tuple[MemoryStream, MemoryStream]] = memory_pair,
        **kwargs: Any,
    ) -> Emulator[MemoryStream]:
        """An emulator reached through in-memory pairs (``pair()`` returns ``(host, board)``)."""
        return Emulator(params, MemoryPortFactory(pair), **kwargs)

    @classmethod
    def attach(
        cls, board_stream: ByteStream, params: EmulatorParams | None = None, **kwargs: Any
    ) -> Emulator[ByteStream]:
        """An emulator serving an existing stream (e.g. the ``b`` end of ``memory_pair()``).

        ``host`` is then that board-side stream itself; there is no replug.
        """
        return Emulator(params, FixedStreamPort(board_stream), **kwargs)

    @classmethod
    def pty(
        cls,
        params: EmulatorParams | None = None,
        *,
        link: str | os.PathLike[str] | None = None,
        **kwargs: Any,
    ) -> Emulator[str]:
        """An emulator on a pty; ``host`` is the slave path, ``link`` a stable symlink to it."""
        return Emulator(params, PtyPortFactory(link), **kwargs)

    @classmethod
    def group(
        cls,
        params: EmulatorParams,
        *,
        links: Sequence[str | os.PathLike[str] | None] | None = None,
        boards: Sequence[BoardModel] | None = None,
        **kwargs: Any,
    ) -> Emulator[str]:
        """Every board of ``params.robot`` on a pty each, on one plant and one clock.

        Returns board 0's emulator (the *leader*: it keeps the clock; ``followers`` are the
        others, board 1 first); ``links`` are the boards' stable symlinks. On the FAST clock
        the leader advances every board together, one tick at a time, and waits for the
        host's answer to its own (the primary's) telemetry: the host's cycle steps on the
        primary's samples and writes every board's command then. ``boards``: the boards to
        serve (default :func:`~cablectl.emulator.group.build_boards`: the model firmware).
        """
        boards = list(boards) if boards is not None else build_boards(params)
        names = list(links) if links is not None else [None] * len(boards)
        if len(names) != len(boards):
            raise UsageError(f"{len(boards)} boards need {len(boards)} links, got {len(names)}")
        leader = Emulator(None, PtyPortFactory(names[0]), board=boards[0], **kwargs)
        for board, link in zip(boards[1:], names[1:], strict=True):
            Emulator(None, PtyPortFactory(link), board=board, leader=leader, **kwargs)
        return leader

    @property
    def boards(self) -> list[Emulator[Any]]:
        """This board's emulator and its followers' (board 0 first)."""
        return [self, *self.followers]

    def board_times_us(self) -> list[int | None]:
        """Every board's clock (µs, unwrapped) at one true instant, now (board 0 first)."""
        now = self.now()
        return [e.board.board_time_at(now) for e in self.boards]

    # ------------------------------------------------------------------ lifecycle

    @property
    def host(self) -> HostT:
        """What the host uses to reach the board: a MemoryStream, or the pty path."""
        if self._host is None:
            raise LinkError("the emulator is not plugged in")
        return self._host

    @property
    def link_path(self) -> str | None:
        """The stable symlink of a pty emulator (None for memory or without --link)."""
        return self._ports.link if isinstance(self._ports, PtyPortFactory) else None

    @property
    def plugged(self) -> bool:
        """Whether the cable is in."""
        return self._stream is not None

    def now(self) -> float:
        """Emulated time in seconds since :meth:`start`."""
        if self._leader is not None:
            return self._leader.now()
        if self.clock is ClockMode.FAST:
            return self._fast_now
        loop = asyncio.get_running_loop()
        t = (loop.time() - self._wall_origin) * self.speed
        limit = self.board.max_catchup_s
        if limit is not None and t - self.board.now > limit:
            # the board cannot keep up: let emulated time slip rather than block the loop
            slip = t - self.board.now - limit
            self._wall_origin += slip / self.speed
            self.realtime.slipped_s += slip
            t = self.board.now + limit
        return t

    async def start(self) -> HostT:
        """Plug in, power the board and start serving; return the host handle."""
        if self._running:
            raise UsageError("emulator already started")
        self._running = True
        self._wall_origin = asyncio.get_running_loop().time()
        self._fast_now = 0.0
        if self.clock is ClockMode.REALTIME and isinstance(self.board, FreeRunningBoard):
            self._board_fd = self.board.run_free()
        host = self._plug()
        if self._leader is None or self.clock is not ClockMode.FAST:
            # a follower on the FAST clock is advanced by its leader, in the leader's passes
            self._main = asyncio.create_task(self._run(), name="emulator-clock")
        for follower in self.followers:
            await follower.start()
        return host

    async def stop(self) -> None:
        """Stop serving, close the port and remove any symlink (every follower's too)."""
        for follower in self.followers:
            if follower._running:
                await follower.stop()
        self._running = False
        for task in (self._main, self._reader):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        self._main = self._reader = None
        if self._stream is not None:
            await self._stream.close()
            self._stream = None
        self._ports.cleanup()
        self.board.close()

    async def __aenter__(self) -> Self:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    def _plug(self) -> HostT:
        stream, host = self._ports.open()
        self._stream = stream
        self._host = host
        self.plugs += 1
        if isinstance(stream, PtyMasterStream):
            stream.on_flush = self._on_port_flush
        self.board.reset(self.now(), ResetCause.POWER_ON)
        self._reader = asyncio.create_task(self._read(stream), name="emulator-reader")
        self._wake.set()
        return host

    def _on_port_flush(self, status: int) -> None:
        if status & TIOCPKT_FLUSHREAD and self.params.board.reset_on_open:
            self.board.reset(self.now(), ResetCause.EXTERNAL)  # the Uno's DTR auto-reset
            self._wake.set()

    async def unplug(self) -> None:
        """Pull the cable: the port goes away (host I/O fails) and the board loses power."""
        stream = self._stream
        if stream is None:
            return
        self._stream = None
        self._host = None
        if self._reader is not None:
            self._reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reader
            self._reader = None
        self.board.power_off(self.now())
        await self._ports.unplug(stream)

    async def replug(self) -> HostT:
        """Plug back in (unplugging first if needed): a new port, the board boots."""
        await self.unplug()
        return self._plug()

    # ------------------------------------------------------------------ serving

    def _send(self, data: bytes) -> None:
        if data and self._stream is not None and not self._stream.is_closed:
            with contextlib.suppress(LinkError):
                self._stream.write(data)

    async def _read(self, stream: ByteStream) -> None:
        while True:
            try:
                data = await stream.read()
            except LinkError:
                return  # the host closed its end; the board runs on, unheard
            self._send(self.board.receive(data, self.now()))
            self._rx.set()

    def _telemetry_sent(self) -> int:
        fw = self.board.firmware
        return fw.counters.telemetry if fw is not None else 0

    def _board_news(self) -> None:
        fd = self._board_fd
        if fd is not None:
            with contextlib.suppress(BlockingIOError):
                os.read(fd, 8)
        self._wake.set()

    async def _run(self) -> None:
        fd = self._board_fd
        if fd is None:
            await self._serve()
            return
        loop = asyncio.get_running_loop()
        loop.add_reader(fd, self._board_news)
        try:
            await self._serve()
        finally:
            loop.remove_reader(fd)

    async def _serve(self) -> None:
        advanced_to = self.now()
        # measured from the first pass: what ran between start() and here (the caller's own
        # set-up, in this event loop) held up the clock, not the board
        self.realtime = RealtimeMeter(asyncio.get_running_loop().time(), advanced_to)
        # not `while True`: in Python 3.11 `wait_for` swallows a cancellation that lands as its
        # inner wait completes, and a free-running board wakes this loop every few ms
        while self._running:
            now = self.now()
            sent_before = self._telemetry_sent()
            stream = self._stream
            if self.clock is not ClockMode.FAST and stream is not None and not stream.is_closed:
                # Bytes that arrived while this process was not scheduled (the machine is
                # loaded) reached the board before now: hand them over before time moves on,
                # or a preempted emulator would trip its own board's watchdog.
                with contextlib.suppress(LinkError):
                    pending = stream.read_nowait()
                    if pending:
                        self._send(self.board.receive(pending, advanced_to))
                        self._rx.set()
            lockstep = (
                self.clock is ClockMode.FAST
                and self.lockstep_timeout_s is not None
                and stream is not None
                and not stream.is_closed
            )
            if lockstep and stream is not None:
                # What the host sent while this process was off the CPU (its repeats of the
                # last command) reaches the board now, before the next frame goes out: taken
                # for the answer to that frame, it put the loop one sample behind.
                await asyncio.sleep(0)
                with contextlib.suppress(LinkError):
                    pending = stream.read_nowait()
                    if pending:
                        self._send(self.board.receive(pending, advanced_to))
                self._rx.clear()
            self._send(self.board.advance(now))
            for follower in self.followers:
                if follower._main is None:
                    follower._follow(now, advanced_to)
            advanced_to = now
            if self.clock is not ClockMode.FAST:
                # where the board is: a free-running one may be behind the emulated clock;
                # wall, emulated and board time read together (not `now`, from before the
                # advance: the time that took is no lag of the board's)
                wall = asyncio.get_running_loop().time()
                emulated = self.now()
                board_s = min(emulated, self.board.now)
                board = self.board
                lag_s = (
                    board.take_peak_lag_s()
                    if isinstance(board, LagReportingBoard)
                    else emulated - board_s
                )
                self.realtime.observe(wall, board_s, self.speed, lag_s)
            if self.clock is ClockMode.FAST:
                timeout = self.lockstep_timeout_s
                if (
                    lockstep
                    and timeout is not None
                    and self._stream is not None
                    and self._telemetry_sent() > sent_before
                ):
                    patience = timeout
                    if not self._host_answering:
                        patience = min(patience, _SILENT_WAIT_S)
                    try:
                        await asyncio.wait_for(self._rx.wait(), patience)
                        self._host_answering = True
                    except TimeoutError:
                        self._host_answering = False
                for _ in range(self.yields_per_tick):
                    await asyncio.sleep(0)
                self._fast_now = now + self.tick_s
                continue
            due = self.board.next_event_time()
            wait_s = 0.05 if due is None else min(max(due - now, 0.0), 0.05)
            self._wake.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), wait_s / self.speed)

    def _follow(self, now: float, pending_at: float) -> None:
        """A follower on the FAST clock, in its leader's pass: what the host sent reaches the
        board (at ``pending_at``, the pass before), then the board runs up to ``now``."""
        stream = self._stream
        if stream is not None and not stream.is_closed:
            with contextlib.suppress(LinkError):
                pending = stream.read_nowait()
                if pending:
                    self._send(self.board.receive(pending, pending_at))
        self._send(self.board.advance(now))

    # ------------------------------------------------------------------ control

    def truth(self) -> Truth:
        """The robot's true state now."""
        now = self.now()
        self._send(self.board.advance(now))
        for follower in self.followers:
            follower._send(follower.board.advance(now))
        return self.board.truth()

    def stats(self) -> dict[str, Any]:
        """Board and link counters."""
        self._send(self.board.advance(self.now()))
        stats = self.board.stats()
        stats["plugged"] = self.plugged
        stats["plugs"] = self.plugs
        stats["time_s"] = self.now()
        if self.clock is not ClockMode.FAST:
            stats["realtime"] = self.realtime.as_dict()
        stream = self._stream
        if isinstance(stream, PtyMasterStream):
            stats["pty_tx_dropped"] = stream.tx_dropped
        if self.followers:
            stats["boards"] = [e.stats() for e in self.followers]
        return stats

    async def inject_fault(self, spec: FaultSpec | str | FaultKind, **fields: Any) -> None:
        """Inject a fault: a :class:`FaultSpec`, or its kind and fields as keywords."""
        if not isinstance(spec, FaultSpec):
            spec = fault_from_kwargs(spec, **fields)
        elif fields:
            raise UsageError("give either a FaultSpec or a kind with fields, not both")
        if spec.board and spec.kind in _BOARD_KINDS:
            boards = self.boards
            if spec.board >= len(boards):
                raise UsageError(f"board {spec.board}: the robot has {len(boards)} board(s)")
            await boards[spec.board].inject_fault(spec.model_copy(update={"board": 0}))
            return
        if spec.kind is FaultKind.UNPLUG:
            await self.unplug()
        elif spec.kind is FaultKind.REPLUG:
            await self.replug()
        else:
            self._send(apply_board_fault(self.board, spec, self.now()))
        self._wake.set()

    def clear_faults(self) -> None:
        """Repair every injected board and link fault (a pulled cable stays pulled)."""
        self._send(self.board.advance(self.now()))  # what happened before, under the fault
        self.board.clear_faults()
        for follower in self.followers:
            follower.clear_faults()


_BOARD_KINDS = {
    FaultKind.CORRUPT,
    FaultKind.DROP,
    FaultKind.GARBAGE,
    FaultKind.SILENT,
    FaultKind.HANG,
    FaultKind.UNPLUG,
    FaultKind.REPLUG,
}
"""Faults of one board or its link (the others are the shared plant's, by cable)."""


class RealtimeMeter:
    """How a board keeps real time: its worst lag behind the wall clock, and board time over
    wall time, per :data:`REALTIME_WINDOW_S` window; loud when behind.

    A paced board cannot run ahead of the wall clock, so over a window its factor is 1 minus
    the change of its lag over the window's length: the lag is the figure that says whether it
    kept time (at most :data:`REALTIME_LAG_BOUND_S` at every moment), the factor says by how
    much it fell behind when it did not. The emulator lets its clock slip when the board cannot
    keep up (``max_catchup_s``); this measures by how much, so a slow board is seen rather
    than silently slowing time.
    """

    def __init__(self, wall_s: float = 0.0, board_s: float = 0.0) -> None:
        self._wall0 = wall_s
        self._board0 = board_s
        self._window_lag_s = 0.0
        self.windows = 0
        self.behind_windows = 0
        self.factor_last: float | None = None
        self.factor_min: float | None = None
        self.lag_max_s = 0.0
        """The most the board was behind the wall clock since the start, s."""
        self.slipped_s = 0.0
        #: The latest windows' factors, oldest first (when it fell behind, not only by how much).
        self.recent: collections.deque[float] = collections.deque(maxlen=60)
        #: The latest windows' worst lags, ms, oldest first.
        self.recent_lag_ms: collections.deque[float] = collections.deque(maxlen=60)

    def observe(self, wall_s: float, board_s: float, speed: float, lag_s: float = 0.0) -> None:
        """Note the board's worst lag since the last call; close the window once it spans
        :data:`REALTIME_WINDOW_S` of wall time."""
        self._window_lag_s = max(self._window_lag_s, lag_s)
        self.lag_max_s = max(self.lag_max_s, lag_s)
        span = wall_s - self._wall0
        if span < REALTIME_WINDOW_S:
            return
        factor = (board_s - self._board0) / (span * speed)
        lag = self._window_lag_s
        self._wall0, self._board0, self._window_lag_s = wall_s, board_s, 0.0
        self.windows += 1
        self.factor_last = factor
        self.recent.append(round(factor, 3))
        self.recent_lag_ms.append(round(lag * 1e3, 2))
        self.factor_min = factor if self.factor_min is None else min(self.factor_min, factor)
        if factor < 0.99 or lag > REALTIME_LAG_BOUND_S:
            self.behind_windows += 1
            _log.warning(
                "board_behind_real_time",
                factor=round(factor, 3),
                worst_lag_ms=round(lag * 1e3, 2),
                lag_bound_ms=REALTIME_LAG_BOUND_S * 1e3,
                window_s=round(span, 3),
                slipped_total_s=round(self.slipped_s, 3),
                hint="the emulated board ran slower than real time: timings are not the chip's",
            )

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready figures for ``get_stats``."""
        return {
            "window_s": REALTIME_WINDOW_S,
            "windows": self.windows,
            "behind_windows": self.behind_windows,
            "factor_last": self.factor_last,
            "factor_min": self.factor_min,
            "lag_bound_ms": REALTIME_LAG_BOUND_S * 1e3,
            "lag_max_ms": round(self.lag_max_s * 1e3, 3),
            "slipped_s": self.slipped_s,
            "recent": list(self.recent),
            "recent_lag_ms": list(self.recent_lag_ms),
        }
