"""Messages and channel between the API process and the real-time process.

The daemon runs as two processes (README, "Real time"): the real-time process owns the board
link and the six loops; the API process serves clients. They talk over one
``AF_UNIX``/``SOCK_SEQPACKET`` socket pair: reliable, ordered, one message per datagram.

- API → real time: :class:`Request` carrying one command; each gets exactly one
  :class:`Reply` (same ``id``).
- Real time → API: :class:`Reply`, :class:`Event` (errors, log records, move ends; never
  dropped) and :class:`LoopState` / :class:`SlowState` (the latest state, sent after the
  motor command of each cycle; *droppable*: when the API process does not keep up, newer
  states replace older ones and the loop never waits for it).

Messages are frozen, slotted dataclasses, pickled (both ends are this program; the socket is
a private socket pair, never a path anyone else can open). A message larger than one datagram
(:data:`MAX_DATAGRAM_BYTES`: a long trajectory's table, 9.6 kB per second of it) crosses as
consecutive fragments, reassembled by the receiving channel: no message is too large for the
socket's buffers, and the loops read it a datagram at a time.
"""

from __future__ import annotations

import asyncio
import contextlib
import pickle
import socket
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from cablectl.control import LoopStats
from cablectl.errors import LinkError
from cablectl.protocol import Identify

#: Payload bytes per datagram; a larger pickled message is sent as fragments of this size.
MAX_DATAGRAM_BYTES = 60_000
#: First byte of each datagram: a whole message, a fragment with more to come, the last one.
_WHOLE, _MORE, _LAST = b"\x00", b"\x01", b"\x02"

# -- API → real time ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Init:
    """First message to a new real-time process: the whole daemon configuration (JSON)."""

    config_json: str


@dataclass(frozen=True, slots=True)
class MoveTo:
    """Move to six actuator positions (mm), already checked by the API process."""

    positions_mm: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class MoveAlong:
    """Move along a path of actuator positions (N, 6) mm sampled at even progress."""

    path_mm: tuple[tuple[float, ...], ...]


@dataclass(frozen=True, slots=True)
class Follow:
    """Move to a trajectory's first point, then run it on the board's clock."""

    trajectory: Any
    """A :class:`cablectl.motion.trajectory.Trajectory` (checked by the API process)."""


@dataclass(frozen=True, slots=True)
class Pulse:
    """Raw duty on one axis for ``duration_s`` (board time), then zero (bring-up checks)."""

    axis: int
    """The axis (cable index) whose output is pulsed: the API maps (board, channel) to it."""
    duty_permille: int
    duration_s: float
    settle_s: float


@dataclass(frozen=True, slots=True)
class TuneAxis:
    """Run a relay-feedback experiment on one axis (``cablectl tune``), the others at rest."""

    params: Any
    """A :class:`cablectl.motion.tune.TuneAxisParams`."""
    axis: int
    """The axis (cable index) wired to ``params.board``'s channel ``params.axis``."""


@dataclass(frozen=True, slots=True)
class LoadCalibration:
    """Use this SoftPot calibration (checked by the API process) from the next sample on."""

    calibration: Any
    """A :class:`cablectl.control.Calibration`."""


@dataclass(frozen=True, slots=True)
class Stop:
    """Controlled stop of every axis together; axes that do not follow lose their duty."""


@dataclass(frozen=True, slots=True)
class EStop:
    """Emergency stop: latch the board's stop."""


@dataclass(frozen=True, slots=True)
class Reset:
    """Release the emergency stop and latched faults; stay idle."""


@dataclass(frozen=True, slots=True)
class Shutdown:
    """Stop driving (zero duties confirmed by the board, bounded) and exit."""


Command = (
    MoveTo
    | MoveAlong
    | Follow
    | Pulse
    | TuneAxis
    | LoadCalibration
    | Stop
    | EStop
    | Reset
    | Shutdown
)


@dataclass(frozen=True, slots=True)
class Request:
    """One command with the id its :class:`Reply` carries."""

    id: int
    command: Command


# -- real time → API ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ErrorInfo:
    """A refused command: JSON-RPC error code, message and data."""

    code: int
    message: str
    data: Any = None


@dataclass(frozen=True, slots=True)
class Reply:
    """The answer to one :class:`Request`: ``result`` or ``error``."""

    id: int
    result: dict[str, Any] | None = None
    error: ErrorInfo | None = None


@dataclass(frozen=True, slots=True)
class Started:
    """The real-time process is up (sent once, after :class:`Init`)."""

    pid: int
    nice: int
    sched_policy: str


@dataclass(frozen=True, slots=True)
class Event:
    """Something the API process must record: ``kind`` is "error", "log" or "move_ended"."""

    kind: str
    time_unix_s: float
    source: str
    message: str
    fields: dict[str, Any] = field(default_factory=dict)
    #: The seq of the newest state published before it: a later state shows its effect.
    after_seq: int = 0


@dataclass(frozen=True, slots=True)
class MoveInfo:
    """Timing and overshoot of the latest move, on the board's clock."""

    move_id: int
    start_board_time_us: int
    start_mm: tuple[float, ...]
    goal_mm: tuple[float, ...]
    arrived_board_time_us: int | None
    overshoot_mm: tuple[float, ...]
    cancelled: bool
    planned_duration_s: float | None = None


@dataclass(frozen=True, slots=True)
class FaultInfo:
    """A latched safety fault: which axis, why, and when on the board's clock."""

    axis: int
    cause: str
    message: str
    board_time_us: int | None


@dataclass(frozen=True, slots=True)
class LoopState:
    """The real-time side after one control cycle (or a link change)."""

    seq: int
    link_state: str
    board_time_us: int | None
    raw: tuple[int, ...] | None
    positions_mm: tuple[float, ...] | None
    duty: tuple[int, ...] | None
    state_flags: int
    rail_mask: int
    limit_mask: int
    mode: str
    moving: bool
    targets_mm: tuple[float, ...] | None
    estopped: bool
    command_id: int
    """Id of the last motion command (move, stop, estop, reset) this state already reflects."""
    move: MoveInfo | None
    loop_stats: LoopStats
    identify: Identify | None
    fault: FaultInfo | None = None
    """The latched safety fault (every axis stopped until ``reset``), if any."""
    trajectory: dict[str, Any] | None = None
    """Progress of the running trajectory (point index, tracking error), if any."""
    board_ids: tuple[int | None, ...] = ()
    """Every board's build id at the last link-ready, board 0 first (None: not identified)."""


@dataclass(frozen=True, slots=True)
class SlowState:
    """Counters and latency summaries, a few times a second."""

    link: dict[str, Any]
    timing: dict[str, Any]
    motion: dict[str, Any] = field(default_factory=dict)
    """Chatter counters of the loops (get_status ``motion``)."""
    boards: list[dict[str, Any]] = field(default_factory=list)
    """Per board: link, identity, clock alignment (get_status ``boards``)."""


Outgoing = Reply | Started | Event | LoopState | SlowState
Incoming = Init | Request


# -- the channel -------------------------------------------------------------------------------


class Channel:
    """One end of the socket pair on an asyncio loop: non-blocking sends, callback receives.

    ``send`` never blocks: a message that does not fit the socket now is queued (and sent as
    soon as the socket is writable) unless it is ``droppable``, in which case it is dropped
    and counted. ``on_message`` is called for each message received; ``on_eof`` once when the
    peer is gone.
    """

    def __init__(
        self,
        sock: socket.socket,
        on_message: Callable[[Any], None],
        on_eof: Callable[[], None],
        *,
        max_queued: int = 10_000,
    ) -> None:
        sock.setblocking(False)
        self._sock = sock
        self._on_message = on_message
        self._on_eof = on_eof
        self._queue: deque[bytes] = deque()
        self._max_queued = max_queued
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False
        self._assembler = _Assembler()
        self.dropped = 0
        """Droppable messages not sent because the peer was behind."""
        self.lost = 0
        """Queued messages lost because the queue was full (the peer is stuck)."""

    def start(self) -> None:
        """Start receiving (call from the loop's thread)."""
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self._sock.fileno(), self._readable)

    @property
    def closed(self) -> bool:
        """Whether the channel was closed or the peer went away."""
        return self._closed

    def send(self, message: object, *, droppable: bool = False) -> bool:
        """Send or queue one message; return False if it was dropped."""
        if self._closed:
            return False
        if self._queue and droppable:  # behind already: not even worth pickling
            self.dropped += 1
            return False
        datagrams = _datagrams(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))
        if droppable and len(datagrams) > 1:
            self.dropped += 1  # a state that large is a bug; never worth a queue
            return False
        if self._queue:
            for data in datagrams:
                self._enqueue(data)
            return True
        for k, data in enumerate(datagrams):
            try:
                self._sock.send(data)
            except BlockingIOError:
                if droppable:
                    self.dropped += 1
                    return False
                for rest in datagrams[k:]:  # the rest in order, as the socket drains
                    self._enqueue(rest)
                return True
            except OSError:
                self._gone()
                return False
        return True

    def _enqueue(self, data: bytes) -> None:
        if len(self._queue) >= self._max_queued:
            self._queue.popleft()
            self.lost += 1
        self._queue.append(data)
        if len(self._queue) == 1 and self._loop is not None:
            self._loop.add_writer(self._sock.fileno(), self._writable)

    def _writable(self) -> None:
        while self._queue:
            try:
                self._sock.send(self._queue[0])
            except BlockingIOError:
                return
            except OSError:
                self._gone()
                return
            self._queue.popleft()
        if self._loop is not None:
            self._loop.remove_writer(self._sock.fileno())

    def _readable(self) -> None:
        while not self._closed:
            try:
                data = self._sock.recv(MAX_DATAGRAM_BYTES + 1)
            except BlockingIOError:
                return
            except OSError:
                self._gone()
                return
            if not data:
                self._gone()
                return
            try:
                message = self._assembler.add(data)
            except LinkError:
                self._gone()  # a garbled stream between our own processes: a bug, stop
                return
            if message is not _INCOMPLETE:
                self._on_message(message)

    def _gone(self) -> None:
        if self._closed:
            return
        self.close()
        self._on_eof()

    def close(self) -> None:
        """Stop receiving and close the socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._sock.fileno())
            with contextlib.suppress(Exception):
                self._loop.remove_writer(self._sock.fileno())
        self._sock.close()


def _datagrams(data: bytes) -> list[bytes]:
    """One pickled message as the datagrams that carry it."""
    if len(data) <= MAX_DATAGRAM_BYTES:
        return [_WHOLE + data]
    chunks = [data[i : i + MAX_DATAGRAM_BYTES] for i in range(0, len(data), MAX_DATAGRAM_BYTES)]
    return [_MORE + c for c in chunks[:-1]] + [_LAST + chunks[-1]]


_INCOMPLETE = object()


class _Assembler:
    """Reassembles the datagrams of :func:`_datagrams` into messages."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []

    def add(self, datagram: bytes) -> object:
        """The message this datagram completes, or ``_INCOMPLETE``."""
        kind, payload = datagram[:1], datagram[1:]
        if kind == _WHOLE:
            if self._parts:
                raise LinkError("IPC: a whole message inside a fragmented one")
            return pickle.loads(payload)
        if kind not in (_MORE, _LAST):
            raise LinkError(f"IPC: unknown datagram kind {kind!r}")
        self._parts.append(payload)
        if kind == _MORE:
            return _INCOMPLETE
        data, self._parts = b"".join(self._parts), []
        return pickle.loads(data)


def read_first_message(sock: socket.socket) -> object:
    """Receive one whole message on a blocking socket (the real-time process's :class:`Init`)."""
    assembler = _Assembler()
    while True:
        data = sock.recv(MAX_DATAGRAM_BYTES + 1)
        if not data:
            raise EOFError("the peer closed the socket")
        message = assembler.add(data)
        if message is not _INCOMPLETE:
            return message


def socket_pair() -> tuple[socket.socket, socket.socket]:
    """A connected ``SOCK_SEQPACKET`` pair (API end, real-time end), with room for bursts."""
    api_end, rt_end = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    for sock in (api_end, rt_end):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    return api_end, rt_end
