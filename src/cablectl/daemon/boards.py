"""Several boards per robot: one :class:`BoardLink` each, one time base for the loops.

:class:`BoardSet` sits between the boards' links and the loop driver
(:class:`~cablectl.daemon.rtcore.LoopDriver`), to which it is the one link it knows:

* **Each board its own link**: port, session, handshake, board clock
  (:class:`~cablectl.daemon.clock.BoardClock`: the board's offset and rate against the host's
  monotonic clock, from the lower envelope of its sample stamps), reconnects, counters.
* **One time base**: the host's monotonic clock, onto which every board's clock is mapped;
  the loops step on the *primary* board's (board 0's) samples, on its clock as with one
  board. Each other board's newest sample is placed on the host clock through its own
  mapping; if it was taken more than ``link.max_sample_age_ms`` before the primary's sample
  (a board fell behind, a frame was lost), the primary's sample is not acted on either: a
  stale cycle, as a stale sample is with one board (the last commands repeat on every board
  as on a lossy link). Otherwise one cable-order sample is made of them
  (:meth:`~cablectl.daemon.wiring.Wiring.merge`) and stepped; the duties go out to every
  board in the same call, the other boards' first, the primary's last.
* **Alignment, measured**: per other board, its clock's offset and rate against the
  primary's (µs, ppm), the RMS of each mapping's fit, and the *skew* of every acted-on cycle:
  the primary's sample instant minus the other board's, both on the host clock (µs,
  p50/p99/max): ``boards_summary`` (``get_status.boards``, protocol.md §2.9).
* **Together**: the loops run only while every board is ready (``state`` is the least
  advanced board's); a board whose command watchdog tripped has every other board zeroed at
  once (the loops go on at the next sample, every board together, as one board's do after
  its watchdog); a board lost, rebooted (``HW_RESET``) or silent, or one from which no sample
  came for ``safety.repeat_hold_ms`` of the primary's clock (a command
  is repeated unchanged that long on a lossy link; a board that reset is silent in its
  bootloader) stops every axis on every board at once (zero duty, the move cancelled);
  e-stop, stop, clear and a new CONFIG go to every board.

Nothing here blocks or allocates much: the merge is one pass over the cables.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import structlog

from cablectl.daemon.link import HELD, BoardLink, LinkTiming, Opener
from cablectl.daemon.session import BoardFault, LinkEvent, LinkState, TelemetrySample
from cablectl.daemon.stats import LatencyRecorder
from cablectl.daemon.wiring import CableConfig, Wiring
from cablectl.protocol import BoardConfig, Fault, FaultCode, Identify, StateFlag

__all__ = ["QUIET_CONFIRM_CYCLES", "BoardSet", "DriverSide"]

_log = structlog.get_logger("cablectl.boards")

#: Board faults after which the move cannot go on: every axis on every board stops.
_STOPS_THE_BOARD = (FaultCode.HW_RESET,)

#: A board found quiet at this many primary samples in a row (after the first) stops all.
QUIET_CONFIRM_CYCLES = 2

_ORDER = (
    LinkState.DISCONNECTED,
    LinkState.CONNECTING,
    LinkState.HANDSHAKING,
    LinkState.CONFIGURING,
    LinkState.READY,
)


class DriverSide(Protocol):
    """What the board set reports to: the loop driver, in cable order."""

    def on_link_ready(self, identify: Identify) -> None:
        """Every board is ready (``identify``: the primary's)."""

    def on_sample(self, sample: TelemetrySample) -> Sequence[int] | None:
        """One cable-order sample; return the duties (cable order) or None."""

    def on_cycle_done(self) -> None:
        """The cycle's commands are written."""

    def on_cycle_skipped(self, board_time_us: int) -> None:
        """A primary sample (``board_time_us``) was not acted on: watch the move anyway."""

    def on_link_event(self, event: LinkEvent) -> None:
        """Any other event of a board (faults come through :meth:`on_board_fault`)."""

    def on_board_fault(self, fault: Fault, where: str) -> None:
        """A FAULT of a board; ``where`` names board, channel and axis."""

    def on_link_down(self, reason: str) -> None:
        """A board was lost: every axis is stopped."""

    def stop_all(self, reason: str) -> None:
        """Stop every axis on every board now (one board stopped by itself)."""


class _Port:
    """The :class:`~cablectl.daemon.link.LinkHandler` of one board's link."""

    def __init__(self, boards: BoardSet, index: int) -> None:
        self._boards = boards
        self._index = index

    def on_link_ready(self, identify: Identify) -> None:
        """This board is ready."""
        self._boards._ready(self._index, identify)

    def on_sample(self, sample: TelemetrySample) -> Sequence[int] | None:
        """A fresh sample of this board."""
        return self._boards._sample(self._index, sample)

    def on_cycle_done(self) -> None:
        """This board's cycle is written (the primary's: the loops' cycle)."""
        if self._index == 0:
            self._boards._cycle_done()

    def on_cycle_skipped(self, board_time_us: int) -> None:
        """A sample of this board was not acted on (the primary's: a skipped loops' cycle)."""
        if self._index == 0:
            self._boards._driver.on_cycle_skipped(board_time_us)

    def on_link_event(self, event: LinkEvent) -> None:
        """Another event of this board."""
        self._boards._event(self._index, event)

    def on_link_down(self, reason: str) -> None:
        """This board's link was lost."""
        self._boards._down(self._index, reason)


class BoardSet:
    """Every board of the robot behind one link-like face for the loop driver."""

    def __init__(
        self,
        wiring: Wiring,
        openers: Sequence[Opener],
        driver: DriverSide,
        *,
        board_config: CableConfig | BoardConfig,
        timing: LinkTiming | None = None,
        baudrate: int = 250000,
        clock: Callable[[], float] = time.monotonic,
        names: Sequence[str] | None = None,
    ) -> None:
        if len(openers) != wiring.boards:
            raise ValueError(f"{wiring.boards} boards need {wiring.boards} openers")
        self.wiring = wiring
        self._driver = driver
        self.names = (
            list(names) if names is not None else [f"board {b}" for b in range(len(openers))]
        )
        self._timing = timing or LinkTiming()
        self._clock = clock
        self.links = [
            BoardLink(
                opener,
                _Port(self, b),
                board_config=wiring.board_config(board_config, b),
                timing=timing,
                baudrate=baudrate,
                clock=clock,
            )
            for b, opener in enumerate(openers)
        ]
        n = wiring.boards
        self._ready_boards = [False] * n
        self._newest: list[TelemetrySample | None] = [None] * n
        self._newest_host_s = [0.0] * n
        self._driving = False
        self._stepped = False
        #: Per board: the primary's clock (µs) when its latest sample came (None: none yet).
        self._heard_at_us: list[int | None] = [None] * n
        self._quiet_stopped = [False] * n
        #: Per board: primary cycles in a row it has been found quiet (a confirmation: after a
        #: host stall the primary's backlog can be read before this board's).
        self._quiet_cycles = [0] * n
        self._primary_us: int | None = None
        #: Per board: the primary's clock (µs) since when its flags show a tripped watchdog.
        self._tripped_since_us: list[int | None] = [None] * n
        self._trip_stopped = [False] * n
        #: Cycles every board was held at zero for a board's tripped command watchdog.
        self.watchdog_holds = 0
        """Board time of the primary's newest sample the loops' cycle looked at."""
        #: Per board (the primary's unused): primary instant − this board's, per acted cycle.
        self.skew = [LatencyRecorder(8192) for _ in range(n)]
        #: Cycles not acted on because another board's newest sample was too old.
        self.stale_cycles = 0
        self._estop_sent = False
        self._zero = [(0,) * c for c in wiring.channels_used]
        self._cables = [wiring.cables_on(b) for b in range(n)]
        self._single = n == 1 and all(ch == i for i, (_, ch) in enumerate(wiring.where))

    # -- what the loop driver sees (the link interface) -----------------------------------

    @property
    def single(self) -> bool:
        """One board whose channel k is cable k: exactly today's link."""
        return self._single

    @property
    def state(self) -> LinkState:
        """``refused`` if any board is; else the least advanced board's state (``ready``
        only when every board is ready and the loops have been told so)."""
        states = [link.state for link in self.links]
        if LinkState.REFUSED in states:
            return LinkState.REFUSED
        least = min(states, key=_ORDER.index)
        if least is LinkState.READY and not self._driving:
            return LinkState.CONFIGURING
        return least

    @property
    def build_ids(self) -> tuple[int | None, ...]:
        """Every board's build id, board 0 first (None: not identified on its open port)."""
        return tuple(None if (i := link.identify) is None else i.build_id for link in self.links)

    @property
    def last_error(self) -> str | None:
        """The first board's last error that there is (named by board when several)."""
        for b, link in enumerate(self.links):
            if link.last_error is not None:
                return (
                    link.last_error
                    if self.wiring.boards == 1
                    else f"board {b}: " + (link.last_error)
                )
        return None

    def estop(self) -> bool:
        """Latch every board's emergency stop (and again on every reconnect until cleared)."""
        self._estop_sent = True
        sent = [link.estop() for link in self.links]
        return all(sent)

    def clear(self) -> bool:
        """Release every board's latches; False if any could not be sent now."""
        self._estop_sent = False
        sent = [link.clear() for link in self.links]
        return all(sent)

    def send_zero(self) -> bool:
        """An all-zero MOTOR to every ready board now; False if any is not ready."""
        sent = [link.send_zero() for link in self.links]
        return all(sent)

    def set_board_config(self, config: CableConfig | BoardConfig) -> None:
        """A new cable-order CONFIG: each board its channels' part, now and on connect."""
        for b, link in enumerate(self.links):
            link.set_board_config(self.wiring.board_config(config, b))

    async def run(self) -> None:
        """Serve every board's link until cancelled (a failure of one ends them all)."""
        if len(self.links) == 1:
            await self.links[0].run()
            return
        async with asyncio.TaskGroup() as tg:
            for b, link in enumerate(self.links):
                tg.create_task(link.run(), name=f"cablectl-link-{b}")

    def stats(self) -> dict[str, object]:
        """Counters summed over the boards, the set's state and last error."""
        if len(self.links) == 1:
            out = self.links[0].stats()
            out["state"] = self.state.value
            return out
        total: dict[str, object] = {}
        every = [link.stats() for link in self.links]
        for stats in every:
            for key, value in stats.items():
                if isinstance(value, int) and not isinstance(value, bool):
                    before = total.get(key, 0)
                    assert isinstance(before, int)
                    total[key] = before + value
                else:
                    total.setdefault(key, value)
        total["state"] = self.state.value
        total["last_error"] = self.last_error
        rtts = [stats.get("rtt_max_ms") for stats in every]
        known = [r for r in rtts if isinstance(r, float | int)]
        total["rtt_max_ms"] = max(known) if known else None
        return total

    def timing_summary(self) -> dict[str, object]:
        """The loops' timing: the primary board's cycles (stale cycles included)."""
        return self.links[0].timing_summary()

    def boards_summary(self) -> list[dict[str, Any]]:
        """Per board: link state and counters, identity, cables, clock alignment."""
        primary = self.links[0].board_clock
        primary_offset = primary.offset_s
        primary_ppm = primary.drift_ppm
        out: list[dict[str, Any]] = []
        for b, link in enumerate(self.links):
            ident = link.identify
            clock = link.board_clock
            offset = clock.offset_s
            ppm = clock.drift_ppm
            newest = self._newest[b]
            align: dict[str, Any] = {
                "offset_us": None
                if offset is None or primary_offset is None
                else (primary_offset - offset) * 1e6,
                "rate_ppm": None if ppm is None or primary_ppm is None else ppm - primary_ppm,
                "rate_stderr_ppm": _stderr(clock.drift_stderr_ppm, primary.drift_stderr_ppm)
                if b
                else 0.0,
                "rate_vs_host_ppm": ppm,
                "fit_residual_us": clock.fit_residual_us,
                "skew": None if b == 0 else self.skew[b].summary_us(),
            }
            stats = link.stats()
            out.append(
                {
                    "board": b,
                    "name": self.names[b],
                    "state": link.state.value,
                    "channel_count": None if ident is None else ident.channel_count,
                    "channels_used": self.wiring.channels_used[b],
                    "build_id": None if ident is None else f"{ident.build_id:08x}",
                    "axes": [cable for cable, _ in self._cables[b]],
                    "board_time_us": None if newest is None else newest.board_time_us,
                    "last_error": link.last_error,
                    "link": stats,
                    "clock": align,
                    "stale_cycles": self.stale_cycles if b == 0 else None,
                }
            )
        return out

    # -- the boards' links report here ------------------------------------------------------

    def _forget_samples(self) -> None:
        """A connection began or ended somewhere: no sample from before counts."""
        self._newest = [None] * len(self.links)
        self._heard_at_us = [None] * len(self.links)
        self._primary_us = None
        self._quiet_stopped = [False] * len(self.links)
        self._quiet_cycles = [0] * len(self.links)

    def _ready(self, b: int, identify: Identify) -> None:
        self._ready_boards[b] = True
        self._forget_samples()
        if all(self._ready_boards) and not self._driving:
            primary = self.links[0].identify or identify
            self._driving = True
            self._driver.on_link_ready(primary)

    def _down(self, b: int, reason: str) -> None:
        self._ready_boards[b] = False
        self._forget_samples()
        if not self._driving:
            return
        self._driving = False
        for other, link in enumerate(self.links):
            if other != b:
                link.send_zero()  # every axis stops together: the robot keeps a shape it can
        where = "" if len(self.links) == 1 else f"board {b} ({self.names[b]}): "
        self._driver.on_link_down(where + reason)

    def _sample(self, b: int, sample: TelemetrySample) -> Sequence[int] | None:
        link = self.links[b]
        host = link.board_clock.host_time_of(sample.board_time_us)
        self._newest[b] = sample
        if b != 0:
            primary = self._newest[0]
            self._heard_at_us[b] = None if primary is None else primary.board_time_us
            self._quiet_stopped[b] = False
            self._quiet_cycles[b] = 0
        self._newest_host_s[b] = self._clock() if host is None else host
        if not self._driving:
            return self._zero[b]  # not every board is ready: nothing moves
        if b != 0:
            return HELD  # its MOTOR goes out with the primary's cycle
        return self._step(sample)

    def _step(self, sample: TelemetrySample) -> Sequence[int] | None:
        wiring = self.wiring
        n = wiring.boards
        self._stepped = False
        if n == 1:
            if self.single and len(sample.telemetry.raw) == wiring.cables:
                duty = self._driver.on_sample(sample)  # as it is: no copy on the loops' path
            else:
                merged = wiring.merge((sample.telemetry,), sample.board_time_us)
                duty = self._driver.on_sample(
                    TelemetrySample(
                        sample.board_time_us, merged, sample.seq, sample.frames_lost_before
                    )
                )
                if duty is not None:
                    duty = wiring.board_duty(duty, 0, wiring.channels_used[0])
            self._stepped = True
            return duty
        at = self._newest_host_s[0]
        max_age = self.links[0].max_sample_age_s
        hold_us = self._timing.repeat_hold_s * 1e6
        now_us = sample.board_time_us
        self._primary_us = now_us
        samples = [sample.telemetry]
        waiting = stale = False
        # every board is checked for silence, whatever another board's sample is like
        for b in range(1, n):
            other = self._newest[b]
            heard = self._heard_at_us[b]
            if heard is None:
                heard = self._heard_at_us[b] = now_us
            quiet_us = now_us - heard
            if quiet_us > hold_us:
                self._quiet_cycles[b] += 1
            if self._quiet_cycles[b] > QUIET_CONFIRM_CYCLES and not self._quiet_stopped[b]:
                # counted on the primary's clock (meaningful on any emulator clock) and
                # confirmed over a few more of its samples (by then a backlog of this board's
                # after a host stall has been read): a board unheard for longer than a command
                # is repeated unchanged stops all of them
                self._quiet_stopped[b] = True
                self.send_zero()
                self._driver.stop_all(
                    f"no sample from board {b} ({self.names[b]}) for {quiet_us / 1e3:.0f} ms"
                )
            if other is None:
                waiting = True  # no sample of it since it became ready: hold still
                continue
            skew = at - self._newest_host_s[b]
            if skew > max_age:
                stale = True
                continue
            self.skew[b].record(skew)
            samples.append(other.telemetry)
        if waiting:
            return self._zero[0]
        if stale:
            self.stale_cycles += 1
            self.links[0].timing.stale_samples += 1
            return HELD  # the link watches the move on (on_cycle_skipped)
        if self._watchdog_held(now_us, hold_us):
            return HELD
        merged = wiring.merge(samples, sample.board_time_us)
        duty = self._driver.on_sample(
            TelemetrySample(sample.board_time_us, merged, sample.seq, sample.frames_lost_before)
        )
        self._stepped = True
        if duty is None:  # nothing to command (the emergency stop holds): repeat nothing
            for b in range(1, n):
                self.links[b].forget_command()
            return None
        for b in range(1, n):
            self.links[b].write_motor(wiring.board_duty(duty, b, wiring.channels_used[b]), at)
        return wiring.board_duty(duty, 0, wiring.channels_used[0])

    def _watchdog_held(self, now_us: int, hold_us: float) -> bool:
        """Whether a board's command watchdog is tripped now: then every board is held at 0.

        Read from every board's own flags each cycle, not only from its one FAULT (which a
        lossy link can lose): a tripped board's outputs are 0 until a MOTOR reaches it, so every
        other board's are too, and an all-zero MOTOR goes to each (which re-arms a board that
        hears it). A board still tripped after ``hold_us`` of the primary's clock does not hear
        its commands: every axis is stopped, naming it.
        """
        if self._estop_sent:
            return False  # nothing is commanded while the emergency stop holds
        tripped = False
        for b, newest in enumerate(self._newest):
            if newest is None or not newest.telemetry.state_flags & StateFlag.WATCHDOG:
                self._tripped_since_us[b] = None
                continue
            tripped = True
            since = self._tripped_since_us[b]
            if since is None:
                self._tripped_since_us[b] = now_us
            elif now_us - since > hold_us and not self._trip_stopped[b]:
                self._trip_stopped[b] = True
                self._driver.stop_all(
                    f"the command watchdog of board {b} ({self.names[b]}) stays tripped for "
                    f"{(now_us - since) / 1e3:.0f} ms: its commands do not reach it"
                )
        if not tripped:
            self._trip_stopped = [False] * len(self.links)
            return False
        self.send_zero()
        self.watchdog_holds += 1
        return True

    def _cycle_done(self) -> None:
        if self._stepped:
            self._stepped = False
            self._driver.on_cycle_done()
        elif self._driving and self._primary_us is not None:
            # a cycle that held still for another board: the move is watched all the same
            self._driver.on_cycle_skipped(self._primary_us)

    def _event(self, b: int, event: LinkEvent) -> None:
        if not isinstance(event, BoardFault):
            if self.state is LinkState.REFUSED and self.links[b].state is not LinkState.REFUSED:
                return  # another board's refusal was reported; this board's chatter is not
            self._driver.on_link_event(event)
            return
        fault = event.fault
        channel = fault.channel
        several = len(self.links) > 1
        if channel == Fault.BOARD_CHANNEL:
            where = f"board {b} ({self.names[b]})" if several else "board"
            axis = None
        else:
            axis = self.wiring.cable_at(b, channel)
            if axis is None:
                # a channel no cable uses (a Mega's free inputs): not monitored
                _log.debug("unused_channel_fault", board=b, channel=channel, code=str(fault.code))
                return
            if self.single:
                where = f"channel {channel}"
            elif several:
                where = f"board {b} ({self.names[b]}) channel {channel} (axis {axis})"
            else:
                where = f"channel {channel} (axis {axis})"
        if several and self._driving and fault.code == FaultCode.WATCHDOG:
            # Its outputs are at zero until its next MOTOR: so are every other board's, now.
            # The loops go on at the next sample, every board together, as one board's do
            # after its watchdog (a host stall trips every board's at once).
            self.send_zero()
            where += " (every board zeroed)"
        self._driver.on_board_fault(fault, where)
        if several and self._driving:
            if fault.code in (FaultCode.ESTOP, FaultCode.ESTOP_BUTTON):
                if not self._estop_sent:
                    self.estop()  # one board's emergency stop holds them all
            elif fault.code in _STOPS_THE_BOARD:
                self._driver.stop_all(f"fault {_name(fault.code)} on {where}")


def _name(code: int) -> str:
    return code.name if isinstance(code, FaultCode) else str(code)


def _stderr(a: float | None, b: float | None) -> float | None:
    """The standard error of a difference of two independent estimates (None if either is)."""
    return None if a is None or b is None else (a * a + b * b) ** 0.5
