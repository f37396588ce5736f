"""The real-time side of the daemon: samples in, motor commands out, commands from the API.

:class:`LoopDriver` is the :class:`~cablectl.daemon.link.LinkHandler` of the board link in
the real-time process. Each fresh sample is calibrated (raw → actuator mm), stepped through
the six-axis :class:`~cablectl.control.ControlLoop` on the board's clock and answered with a
MOTOR command. Commands arrive from the API process already checked against the kinematics
(:mod:`cablectl.daemon.ipc`); this side checks only what it owns (stroke, link, latches).
After each cycle it hands a :class:`~cablectl.daemon.ipc.LoopState` to ``publish``, which the
process sends on after the MOTOR frame is written.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import structlog

from cablectl.control import Calibration, ControlLoop, ControlStatus, TargetOutOfRangeError
from cablectl.control.monitor import AxisFinding, ChatterDetector, FaultMonitor, MoveSupervisor
from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.ipc import (
    Command,
    ErrorInfo,
    EStop,
    Event,
    FaultInfo,
    Follow,
    LoadCalibration,
    LoopState,
    MoveAlong,
    MoveInfo,
    MoveTo,
    Pulse,
    Reset,
    Stop,
    TuneAxis,
)
from cablectl.daemon.link import LinkState
from cablectl.daemon.refusals import motion_refusal
from cablectl.daemon.session import BoardFault, LinkEvent, TelemetrySample
from cablectl.daemon.wiring import CableConfig
from cablectl.errors import UsageError
from cablectl.protocol import BoardConfig, Fault, FaultCode, Identify, StateFlag, Telemetry
from cablectl.rpc import NOT_READY, OUT_OF_RANGE, REJECTED

_log = structlog.get_logger("cablectl.rt")

#: After ``reset``, a sensor-rail bit within this much board time is the old latch, µs.
RAIL_CLEAR_GRACE_US = 100_000
#: A trajectory starts this long after the cycle that finds the axes at its first point, µs.
TRAJECTORY_LEAD_US = 50_000


class DriverLink(Protocol):
    """What the loop driver commands: one board's link, or every board's (a board set)."""

    @property
    def state(self) -> LinkState:
        """The link's state (``ready``: the loops may drive)."""
        ...

    @property
    def last_error(self) -> str | None:
        """Why the link last failed or was refused."""
        ...

    def estop(self) -> bool:
        """Latch the emergency stop on the board(s)."""
        ...

    def clear(self) -> bool:
        """Release the board(s)' latches."""
        ...

    def send_zero(self) -> bool:
        """An all-zero MOTOR now."""
        ...

    def set_board_config(self, config: CableConfig | BoardConfig) -> None:
        """A new CONFIG (cable order), now and on every connect."""
        ...

    @property
    def build_ids(self) -> tuple[int | None, ...]:
        """Every board's build id, board 0 first (None: not identified on the open port)."""
        ...


class CommandRefusedError(UsageError):
    """A command the real-time side refuses; carries the JSON-RPC error for the client."""

    def __init__(self, code: int, message: str, data: Any = None) -> None:
        super().__init__(message)
        self.info = ErrorInfo(int(code), message, data)


@dataclass(slots=True)
class MoveRecord:
    """Timing and overshoot of the latest move, on the board's clock."""

    move_id: int
    start_board_time_us: int
    start_mm: tuple[float, ...]
    goal_mm: tuple[float, ...]
    arrived_board_time_us: int | None = None
    overshoot_mm: list[float] = field(default_factory=list)
    cancelled: bool = False
    """Ended by stop, estop, a fault or a link loss before it arrived."""
    planned_duration_s: float | None = None
    """What the plan predicted at the start (command to arrival), s."""

    def observe(self, board_time_us: int, positions_mm: Sequence[float], moving: bool) -> bool:
        """Update with one sample; return True when this sample completes the move."""
        if not self.overshoot_mm:
            self.overshoot_mm = [0.0] * len(self.goal_mm)
        for i in range(len(self.goal_mm)):
            travel = self.goal_mm[i] - self.start_mm[i]
            if -0.5 < travel < 0.5:
                continue  # an axis that barely moves has no direction to overshoot in
            over = (positions_mm[i] - self.goal_mm[i]) * (1.0 if travel > 0 else -1.0)
            if over > self.overshoot_mm[i]:
                self.overshoot_mm[i] = over
        if not moving and self.arrived_board_time_us is None and not self.cancelled:
            self.arrived_board_time_us = board_time_us
            return True
        return False

    def frozen(self) -> MoveInfo:
        """An immutable copy for the API process."""
        return MoveInfo(
            move_id=self.move_id,
            start_board_time_us=self.start_board_time_us,
            start_mm=self.start_mm,
            goal_mm=self.goal_mm,
            arrived_board_time_us=self.arrived_board_time_us,
            overshoot_mm=tuple(self.overshoot_mm),
            cancelled=self.cancelled,
            planned_duration_s=self.planned_duration_s,
        )


class LoopDriver:
    """The loops (one per axis) on the board's clock, and the commands that steer them."""

    def __init__(
        self,
        config: DaemonConfig,
        *,
        publish: Callable[[LoopState], object] | None = None,
        emit: Callable[[Event], object] | None = None,
    ) -> None:
        self.config = config
        self.axes = config.axis_count
        self.loop = ControlLoop(config.control)
        self.calibration = config.calibration()
        self.link: DriverLink | None = None
        self.estopped = False
        self.identify: Identify | None = None
        #: Every board's build id at the last link-ready (the calibrations' board checks).
        self.board_ids: tuple[int | None, ...] = ()
        self.last_sample: TelemetrySample | None = None
        self.positions_mm: tuple[float, ...] | None = None
        self.last_move: MoveRecord | None = None
        self._publish = publish
        self._emit_to = emit
        self._emit = None if emit is None else self._emit_stamped
        self._period_s = 1.0 / config.board.sample_rate_hz
        self._seq = 0
        self._command_id = 0
        self._move_id = 0
        self.compute_time_max_s = 0.0
        #: Set when the process is shutting down: closing the link then is no error.
        self.stopping = False
        self.monitor = FaultMonitor(config.safety.monitor, self.axes)
        self.supervisor = MoveSupervisor(config.safety.monitor, self.axes)
        self.chatter = ChatterDetector(config.safety.monitor, self.axes)
        self._chatter_reported_s = -math.inf
        #: The latched safety fault: every axis stays at zero duty until ``reset``.
        self.fault: FaultInfo | None = None
        self._last_duty: Sequence[int] = (0,) * self.axes
        self._pending_trajectory: tuple[int, Any] | None = None
        self._pulse: dict[str, Any] | None = None
        self._tune: tuple[int, Any] | None = None
        # After a reset, samples taken before the board can have seen its CLEAR still carry
        # the old rail latch: they do not latch the fault again (a lasting one still does).
        self._rail_grace_until_us = 0

    def attach(self, link: DriverLink) -> None:
        """Use ``link`` for the commands that go straight to the board (estop, clear, zero)."""
        self.link = link

    # -- reporting -----------------------------------------------------------------------------

    def note_error(self, source: str, message: str, **fields: Any) -> None:
        """Report an error to the API process (its history and log)."""
        if self._emit is not None:
            self._emit(Event("error", time.time(), source, message, fields))
        else:
            _log.warning("error", source=source, message=message, **fields)

    def state(self, status: ControlStatus | None = None) -> LoopState:
        """The state after the last cycle, for the API process; ``status``: the loop's if known."""
        self._seq += 1
        st = self.loop.status() if status is None else status
        sample = self.last_sample
        tel = sample.telemetry if sample else None
        link = self.link
        return LoopState(
            seq=self._seq,
            link_state=link.state.value if link is not None else "none",
            board_time_us=sample.board_time_us if sample else None,
            raw=tel.raw if tel else None,
            positions_mm=self.positions_mm,
            duty=tel.duty if tel else None,
            state_flags=tel.state_flags if tel else 0,
            rail_mask=tel.rail_mask if tel else 0,
            limit_mask=tel.limit_mask if tel else 0,
            mode=st.mode,
            moving=st.moving,
            targets_mm=st.targets_mm,
            estopped=self.estopped,
            command_id=self._command_id,
            move=None if self.last_move is None else self.last_move.frozen(),
            loop_stats=st.stats,
            identify=self.identify,
            fault=self.fault,
            trajectory=None if st.trajectory is None else _progress_json(st.trajectory),
            board_ids=self.board_ids,
        )

    def _emit_stamped(self, event: Event) -> None:
        if self._emit_to is not None:
            self._emit_to(replace(event, after_seq=self._seq))

    def _published(self, status: ControlStatus | None = None) -> None:
        if self._publish is not None:
            self._publish(self.state(status))

    # -- LinkHandler ---------------------------------------------------------------------------

    def on_link_ready(self, identify: Identify) -> None:
        """A (re)connected, configured board: start idle, measuring but not driving."""
        self.identify = identify
        link = self.link
        self.board_ids = (identify.build_id,) if link is None else link.build_ids
        self._forget_link()
        self.loop.restart_clock()
        _log.info("controller_ready", estopped=self.estopped)
        self._published()

    def on_sample(self, sample: TelemetrySample) -> Sequence[int] | None:
        """One control cycle: calibrate, step the loop, return the duties (None: send none)."""
        started = time.perf_counter()
        tel = sample.telemetry
        if tel.state_flags & StateFlag.ESTOP_BUTTON:
            # the hardware e-stop's contact feeds the SoftPots: while it is pressed they read 0
            # and mean nothing (the positions keep their last value); the board has latched
            self.last_sample = sample
            self._button_estop()
            return None
        rail = tel.rail_mask
        self.positions_mm = positions = _measured_mm(self.calibration, tel)
        self.last_sample = sample
        if rail and self.fault is None and sample.board_time_us >= self._rail_grace_until_us:
            bad = [i for i in range(self.axes) if rail & (1 << i)]
            self._latch(
                AxisFinding(
                    bad[0],
                    "sensor_rail",
                    "fault",
                    f"sensor of axis {bad[0]} at its rail (lost wiper or broken wire)"
                    + (f"; also axes {bad[1:]}" if len(bad) > 1 else ""),
                ),
                sample.board_time_us,
            )
        duty = self.loop.step(
            sample.board_time_us * 1e-6, positions, lost_samples=sample.frames_lost_before
        )
        if self._pulse is not None:
            duty = self._pulse_duty(sample)
        elif self._tune is not None:
            duty = self._tune_duty(sample)  # a relay experiment flips its duty on purpose
        elif self.loop.mode != "idle":
            self._watch_chatter(sample.board_time_us * 1e-6, duty)
        self._last_duty = duty
        move = self.last_move
        waiting = self._pending_trajectory is not None
        if (
            move is not None
            and not waiting
            and move.observe(sample.board_time_us, positions, self.loop.moving)
        ):
            self._move_ended(move, arrived=True)
        elapsed = time.perf_counter() - started
        if elapsed > self.compute_time_max_s:
            self.compute_time_max_s = elapsed
        if elapsed > self._period_s:
            self.loop.note_overrun()
        if self.estopped:
            return None  # the board's latch holds the outputs at 0; nothing to command
        return duty

    def on_cycle_done(self) -> None:
        """After the cycle's MOTOR is written: watch the axes, publish the state."""
        self._start_pending_trajectory()
        sample = self.last_sample
        positions = self.positions_mm
        st = self.loop.status()  # once per cycle, for the monitor and the published state
        if sample is not None and positions is not None and self.fault is None:
            loop = self.loop
            mode = loop.mode
            setpoints = st.setpoints_mm if mode == "moving" else None
            findings = self.monitor.step(
                sample.board_time_us * 1e-6,
                positions,
                sample.telemetry.duty,
                self._last_duty,
                limit_mask=sample.telemetry.limit_mask,
                setpoints_mm=setpoints,
                moving=mode == "moving",
                holding=mode == "holding" and not loop.moving,
            )
            for finding in findings:
                if finding.severity == "fault":
                    self._latch(finding, sample.board_time_us)
                    break
                self.note_error("monitor", f"warning: {finding.message}", axis=finding.axis)
            if self.fault is None:
                self._supervise(sample.board_time_us, st, positions)
        self._published(None if self.fault is not None else st)

    def _supervise(self, board_time_us: int, st: ControlStatus, positions: Sequence[float]) -> None:
        """The move supervisor's cycle: latch ``no_progress`` when the move does not arrive."""
        ended = self.supervisor.step(
            board_time_us * 1e-6,
            moving=st.moving and self._pulse is None and self._tune is None,
            move_start_s=st.move_start_s,
            move_end_s=st.move_end_s,
            positions_mm=positions,
            targets_mm=st.targets_mm,
            tolerance_mm=self.config.control.settle_tolerance_mm,
        )
        if ended is not None:
            self._latch(ended, board_time_us)

    def on_cycle_skipped(self, board_time_us: int) -> None:
        """A sample not acted on (too old, or another board's is): the move is watched on.

        The loops do not step, so the axes' positions stand still here: a move whose samples
        stay unusable ends as ``no_progress`` like any other that does not arrive.
        """
        positions = self.positions_mm
        if positions is None or self.fault is not None:
            return
        self._supervise(board_time_us, self.loop.status(), positions)
        if self.fault is not None:
            self._published(None)

    def _watch_chatter(self, now: float, duty: Sequence[int]) -> None:
        """Count duty sign flips; say so (at most every warning interval) when they burst."""
        hits = self.chatter.step(now, duty)
        if hits and now - self._chatter_reported_s >= self.config.safety.monitor.warning_interval_s:
            self._chatter_reported_s = now
            axes = ", ".join(str(i) for i in hits)
            self.note_error(
                "monitor",
                f"warning: axis {axes}: duty chatter ({self.config.safety.monitor.chatter_flips}"
                f" sign flips within {self.config.safety.monitor.chatter_window_s:g} s)",
                axis=hits[0],
            )

    def motion_summary(self) -> dict[str, Any]:
        """Chatter counters for the slow state (get_status ``motion``)."""
        return {"chatter": self.chatter.summary()}

    def _latch(self, finding: AxisFinding, board_time_us: int | None) -> None:
        """Stop every axis together, now, and hold the fault until ``reset``."""
        self.fault = FaultInfo(finding.axis, finding.cause, finding.message, board_time_us)
        self._idle()
        if self.link is not None:
            self.link.send_zero()
        self.note_error(
            "safety",
            f"{finding.cause} on axis {finding.axis}: all axes stopped; send reset "
            f"({finding.message})",
            axis=finding.axis,
            cause=finding.cause,
        )

    def on_link_event(self, event: LinkEvent) -> None:
        """Record board faults; publish a refused link (no sample will follow to say so)."""
        link = self.link
        if link is not None and link.state is LinkState.REFUSED:
            # The one event of a refusal (the session ignores the board from then on).
            self.note_error("link", f"board refused: {link.last_error}")
            self._published()
            return
        if isinstance(event, BoardFault):
            f = event.fault
            self.on_board_fault(f, "board" if f.channel == 255 else f"channel {f.channel}")

    def on_board_fault(self, fault: Fault, where: str) -> None:
        """A FAULT from a board (``where``: the board, channel and axis it names)."""
        name = fault.code.name if isinstance(fault.code, FaultCode) else str(fault.code)
        if fault.code == FaultCode.ESTOP_BUTTON:
            self._button_estop()
            return
        if self.estopped and fault.code in (FaultCode.WATCHDOG, FaultCode.ESTOP):
            return  # expected while the emergency stop holds the outputs at zero
        self.note_error("board", f"fault {name} on {where} (detail {fault.detail})")

    def stop_all(self, reason: str) -> None:
        """One board stopped its outputs by itself: stop every axis on every board now."""
        if self.estopped:
            return
        driving = self.loop.mode != "idle" or self._pulse is not None or self._tune is not None
        self._idle()
        if self.link is not None:
            self.link.send_zero()
        if driving:
            self.note_error("safety", f"{reason}: all axes on all boards stopped")
        self._published()

    def _button_estop(self) -> None:
        """The board's hardware e-stop is pressed: hold the emergency stop here too."""
        if self.estopped:
            return
        self.estopped = True
        self._idle()
        if self.link is not None:
            # every board latches it (R-BOARDS-FANOUT), whether or not its FAULT came through
            self.link.estop()
        self.note_error(
            "board",
            "hardware e-stop button pressed: the board stopped every axis; release it, then reset",
        )

    def on_link_down(self, reason: str) -> None:
        """The link is gone: the board's watchdog has stopped the motors; cancel any move."""
        if self._pulse is not None:
            self._end_pulse("link_lost")
        if self._tune is not None:
            self._end_tune("link_lost")
        if self.stopping:
            _log.info("link_closed", reason="daemon stopping")
        elif self.loop.moving:
            self.note_error("link", f"link lost during a move ({reason}); the move is cancelled")
        else:
            self.note_error("link", f"link lost: {reason}")
        self._forget_link()
        self._published()

    def _forget_link(self) -> None:
        """A connection began or ended: no move survives it, no sample from before counts."""
        self._idle()
        self.monitor.reset()
        self.supervisor.reset()
        self.last_sample = None
        self.positions_mm = None

    def _move_ended(self, move: MoveRecord, *, arrived: bool) -> None:
        if self._emit is not None:
            self._emit(
                Event(
                    "move_ended",
                    time.time(),
                    "loop",
                    "arrived" if arrived else "cancelled",
                    {"move_id": move.move_id, "arrived": arrived},
                )
            )

    def _cancel_move(self) -> None:
        move = self.last_move
        if move is not None and move.arrived_board_time_us is None and not move.cancelled:
            move.cancelled = True
            self._move_ended(move, arrived=False)

    def _idle(self) -> None:
        self._cancel_move()
        self._pending_trajectory = None
        self.loop.disable()
        if self._pulse is not None:
            self._end_pulse("estop" if self.estopped else "stopped")
        if self._tune is not None:
            self._end_tune("estop" if self.estopped else "stopped")

    # -- commands ------------------------------------------------------------------------------

    def execute(self, command: Command) -> dict[str, Any]:
        """Run one command from the API process; raise :class:`CommandRefusedError` to refuse it."""
        self._command_id += 1
        try:
            if isinstance(command, MoveTo):
                result = self._move_to(command.positions_mm)
            elif isinstance(command, MoveAlong):
                result = self._move_along(command.path_mm)
            elif isinstance(command, Follow):
                result = self._follow(command.trajectory)
            elif isinstance(command, Pulse):
                result = self._start_pulse(command)
            elif isinstance(command, TuneAxis):
                result = self._start_tune(command.params, command.axis)
            elif isinstance(command, LoadCalibration):
                result = self._load_calibration(command.calibration)
            elif isinstance(command, Stop):
                result = self._stop()
            elif isinstance(command, EStop):
                result = self._estop()
            elif isinstance(command, Reset):
                result = self._reset()
            else:
                raise CommandRefusedError(REJECTED, f"unknown command {type(command).__name__}")
        finally:
            self._published()
        result["command_id"] = self._command_id
        return result

    def _require_motion_allowed(self) -> TelemetrySample:
        link = self.link
        sample = self.last_sample
        ready = link is not None and link.state is LinkState.READY and sample is not None
        refusal = motion_refusal(
            estopped=self.estopped,
            fault=self.fault,
            link_ready=ready,
            link_state=link.state.value if link is not None else "none",
            rail_mask=sample.telemetry.rail_mask if sample is not None else 0,
            axes=self.axes,
        )
        if refusal is not None:
            raise CommandRefusedError(refusal.code, refusal.message, refusal.data)
        assert sample is not None
        return sample

    def _move_to(self, positions_mm: Sequence[float]) -> dict[str, Any]:
        sample = self._require_motion_allowed()
        now = sample.board_time_us * 1e-6
        self._pending_trajectory = None
        try:
            plan = self.loop.set_target(positions_mm, now)
        except TargetOutOfRangeError as exc:
            raise CommandRefusedError(OUT_OF_RANGE, str(exc)) from None
        except UsageError as exc:
            raise CommandRefusedError(NOT_READY, str(exc)) from None
        return self._start_move(positions_mm, plan.duration)

    def _start_move(self, goal_mm: Sequence[float], plan_duration_s: float) -> dict[str, Any]:
        if self._pulse is not None:
            self._end_pulse("move")
        if self._tune is not None:
            self._end_tune("move")
        sample = self.last_sample
        measured = self.positions_mm
        assert sample is not None  # checked by _require_motion_allowed
        assert measured is not None
        self._cancel_move()
        self._move_id += 1
        self.last_move = MoveRecord(
            self._move_id,
            sample.board_time_us,
            measured,
            tuple(float(g) for g in goal_mm),
            planned_duration_s=plan_duration_s,
        )
        return {
            "move_id": self._move_id,
            "duration_s": plan_duration_s,
            "start_board_time_us": sample.board_time_us,
        }

    def _move_along(self, path_mm: Sequence[Sequence[float]]) -> dict[str, Any]:
        sample = self._require_motion_allowed()
        self._pending_trajectory = None
        try:
            plan = self.loop.move_along(path_mm, sample.board_time_us * 1e-6)
        except TargetOutOfRangeError as exc:
            raise CommandRefusedError(OUT_OF_RANGE, str(exc)) from None
        except UsageError as exc:
            raise CommandRefusedError(OUT_OF_RANGE, str(exc)) from None
        return self._start_move(path_mm[-1], plan.duration)

    def _follow(self, trajectory: Any) -> dict[str, Any]:
        """Go to the first point (a move), then start the trajectory once there."""
        sample = self._require_motion_allowed()
        first = [float(v) for v in trajectory.positions_mm[0]]
        try:
            plan = self.loop.set_target(first, sample.board_time_us * 1e-6)
        except (TargetOutOfRangeError, UsageError) as exc:
            raise CommandRefusedError(OUT_OF_RANGE, str(exc)) from None
        result = self._start_move(trajectory.positions_mm[-1], plan.duration)
        assert self.last_move is not None
        self.last_move.planned_duration_s = plan.duration + trajectory.duration_s
        self._pending_trajectory = (self._move_id, trajectory)
        result["lead_in_s"] = plan.duration
        result["duration_s"] = plan.duration + trajectory.duration_s
        return result

    def _start_pending_trajectory(self) -> None:
        """Called each cycle: once at the first point, run the waiting trajectory."""
        pending = self._pending_trajectory
        sample = self.last_sample
        if pending is None or sample is None or self.loop.moving:
            return
        move_id, trajectory = pending
        self._pending_trajectory = None
        move = self.last_move
        if move is None or move.move_id != move_id or move.cancelled:
            return
        start_us = sample.board_time_us + TRAJECTORY_LEAD_US
        try:
            self.loop.follow(trajectory, start_us * 1e-6)
        except UsageError as exc:
            self._cancel_move()
            self.note_error("trajectory", f"trajectory not started: {exc}")
            return
        move.arrived_board_time_us = None
        if self._emit is not None:
            self._emit(
                Event(
                    "trajectory_started",
                    time.time(),
                    "loop",
                    "trajectory started",
                    {"move_id": move_id, "start_board_time_us": start_us},
                )
            )

    # -- diagnostic pulse ---------------------------------------------------------------

    def _reading(self) -> dict[str, Any]:
        sample, positions = self.last_sample, self.positions_mm
        return {
            "board_time_us": None if sample is None else sample.board_time_us,
            "positions_mm": None
            if positions is None
            else [p if math.isfinite(p) else None for p in positions],
            "raw": None if sample is None else list(sample.telemetry.raw),
        }

    def _start_pulse(self, command: Pulse) -> dict[str, Any]:
        self._require_motion_allowed()
        if self.loop.moving:
            raise CommandRefusedError(
                REJECTED, "a move is in progress; stop it before a diagnostic pulse"
            )
        if self._pulse is not None:
            raise CommandRefusedError(REJECTED, "another diagnostic pulse is running")
        if not 0 <= command.axis < self.axes:
            raise CommandRefusedError(
                OUT_OF_RANGE, f"no axis {command.axis}: the robot has {self.axes}"
            )
        self._idle()  # a holding loop would fight the pulse
        self._pulse = {
            "command": command,
            "start_us": None,
            "before": None,
            "duty_us": round(command.duration_s * 1e6),
            "end_us": round((command.duration_s + command.settle_s) * 1e6),
        }
        return {"started": True}

    def _pulse_duty(self, sample: TelemetrySample) -> tuple[int, ...]:
        pulse = self._pulse
        assert pulse is not None
        command: Pulse = pulse["command"]
        if pulse["start_us"] is None:
            pulse["start_us"] = sample.board_time_us
            pulse["before"] = self._reading()
        elapsed = sample.board_time_us - pulse["start_us"]
        if elapsed >= pulse["end_us"]:
            self._end_pulse("completed")
            return (0,) * self.axes
        if elapsed >= pulse["duty_us"]:
            return (0,) * self.axes
        return tuple(command.duty_permille if i == command.axis else 0 for i in range(self.axes))

    def _end_pulse(self, why: str) -> None:
        pulse, self._pulse = self._pulse, None
        if pulse is None:
            return
        command: Pulse = pulse["command"]
        after = self._reading()
        before = pulse["before"] or after

        def delta(key: str) -> list[Any]:
            a, b = before[key], after[key]
            if a is None or b is None:
                return [None] * self.axes
            return [None if x is None or y is None else y - x for x, y in zip(a, b, strict=True)]

        result = {
            "axis": command.axis,
            "duty_permille": command.duty_permille,
            "duration_s": command.duration_s,
            "ended": why,
            "before": before,
            "after": after,
            "delta_mm": delta("positions_mm"),
            "delta_raw": delta("raw"),
        }
        if self._emit is not None:
            self._emit(Event("pulse_done", time.time(), "diagnostics", why, result))

    def _load_calibration(self, calibration: Any) -> dict[str, Any]:
        if self.loop.moving:
            raise CommandRefusedError(
                REJECTED, "cannot load a calibration while the robot moves; stop first"
            )
        self._idle()
        self.calibration = calibration
        sample = self.last_sample
        if sample is not None:
            self.positions_mm = _measured_mm(calibration, sample.telemetry)
        # The next sample is a new measurement in the new mapping; until it comes, a move
        # starts from the last sample seen through the new one.
        self.loop.restart_clock(self.positions_mm if sample is not None else None)
        if self.link is not None:
            self.link.set_board_config(self.config.board_config(calibration))
        return {"loaded": True}

    # -- relay auto-tune -------------------------------------------------------------------

    def _start_tune(self, params: Any, axis: int) -> dict[str, Any]:
        self._require_motion_allowed()
        if self.loop.moving or self._pulse is not None or self._tune is not None:
            raise CommandRefusedError(REJECTED, "the robot is busy; stop it before tuning")
        if not 0 <= axis < self.axes:
            raise CommandRefusedError(OUT_OF_RANGE, f"no axis {axis}: the robot has {self.axes}")
        positions = self.positions_mm
        assert positions is not None  # with last_sample
        self._idle()
        self._tune = (axis, params.experiment(positions[axis]))
        return {"started": True}

    def _tune_duty(self, sample: TelemetrySample) -> tuple[int, ...]:
        assert self._tune is not None
        axis, experiment = self._tune
        position = self.positions_mm[axis] if self.positions_mm else math.nan
        if not math.isfinite(position):
            self._end_tune("sensor")
            return (0,) * self.axes
        duty = experiment.step(sample.board_time_us * 1e-6, position)
        if experiment.done:
            self._end_tune("completed")
            return (0,) * self.axes
        signed = round(duty * self.config.control.duty_sign[axis])
        return tuple(signed if i == axis else 0 for i in range(self.axes))

    def _end_tune(self, why: str) -> None:
        tune, self._tune = self._tune, None
        if tune is None or self._emit is None:
            return
        axis, experiment = tune
        trace = dict(experiment.trace())
        trace.update(axis=axis, ended=why)
        self._emit(Event("tune_done", time.time(), "diagnostics", why, trace))

    def _stop(self) -> dict[str, Any]:
        sample = self.last_sample
        if self._pulse is not None or self._tune is not None:
            # a diagnostic drives one axis raw, outside the loops: stop ends it, all at zero
            self._idle()
            return {"stopping": False, "idle": True}
        self._cancel_move()
        self._pending_trajectory = None
        if sample is None or self.positions_mm is None:
            self.loop.disable()
            return {"stopping": False, "idle": True}
        if not all(math.isfinite(p) for p in self.positions_mm):
            # An axis without a valid reading cannot be held: no axis is driven.
            self.loop.disable()
            return {"stopping": False, "idle": True}
        try:
            self.loop.stop(sample.board_time_us * 1e-6)
        except UsageError:
            self.loop.disable()
            return {"stopping": False, "idle": True}
        return {"stopping": True, "idle": False}

    def _estop(self) -> dict[str, Any]:
        self.estopped = True
        self._idle()
        sent = self.link.estop() if self.link is not None else False
        self.note_error("api", "emergency stop requested")
        return {"estopped": True, "sent_to_board": sent}

    def _reset(self) -> dict[str, Any]:
        sample = self.last_sample
        if sample is not None and sample.telemetry.state_flags & StateFlag.ESTOP_BUTTON:
            raise CommandRefusedError(
                REJECTED, "the hardware e-stop button is pressed: release it, then reset"
            )
        self.estopped = False
        cleared = self.fault
        self.fault = None
        self.monitor.reset()
        self.supervisor.reset()
        if self.last_sample is not None:
            self._rail_grace_until_us = self.last_sample.board_time_us + RAIL_CLEAR_GRACE_US
        self._idle()
        if cleared is not None:
            _log.info("fault_cleared", axis=cleared.axis, cause=cleared.cause)
        sent = self.link.clear() if self.link is not None else False
        return {"estopped": False, "sent_to_board": sent}

    def stop_driving(self) -> None:
        """Go idle and send one all-zero command now (shutdown and failure paths)."""
        self._idle()
        if self.link is not None:
            self.link.send_zero()

    def board_confirms_zero(self) -> bool:
        """Whether the last telemetry shows every duty at zero (or there is no link)."""
        link = self.link
        if link is None or link.state is not LinkState.READY:
            return True
        sample = self.last_sample
        return sample is not None and not any(sample.telemetry.duty)


def _progress_json(progress: Any) -> dict[str, Any]:
    """A trajectory's progress as plain data for the API process."""
    return {
        "start_board_time_us": round(progress.start_time_s * 1e6),
        "duration_s": progress.duration_s,
        "elapsed_s": progress.elapsed_s,
        "point_index": progress.point_index,
        "point_count": progress.point_count,
        "tracking_error_mm": list(progress.tracking_error_mm),
        "max_abs_error_mm": list(progress.max_abs_error_mm),
        "rms_error_mm": list(progress.rms_error_mm),
        "done": progress.done,
        "cancelled": progress.cancelled,
    }


def _measured_mm(calibration: Calibration, telemetry: Telemetry) -> tuple[float, ...]:
    """Calibrated positions (mm) of a sample; NaN on a channel whose sensor is at its rail.

    NaN: the loop does not drive a channel whose sensor is lost.
    """
    positions = list(calibration.raw_to_mm(telemetry.raw))
    rail = telemetry.rail_mask
    if rail:
        for i in range(len(positions)):
            if rail & (1 << i):
                positions[i] = math.nan
    return tuple(positions)
