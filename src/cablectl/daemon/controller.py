"""The API process's controller: target checks, IK, status; the loops run elsewhere.

:class:`Controller` turns the API's targets (cable lengths, arc parameters, a tip position)
into actuator positions, checks each (stroke, inextensible backbone, bend limit,
reachability) before anything moves, and sends the result to the real-time process
(:mod:`cablectl.daemon.rtproc`), which owns the board link and the six loops. It mirrors the
real-time side's newest state for ``get_status``, ``wait_until_arrived`` and subscribers;
nothing here runs on the loops' path.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import structlog

from cablectl.calibration.correction import (
    TipCorrection,
    ik_configurations,
    model_tips_m,
    solve_corrected,
)
from cablectl.calibration.files import (
    GeometryCalibrationInfo,
    check_boards,
    load_calibration_file,
    load_model_file,
    recorded_board_ids,
)
from cablectl.control import Calibration, StrokeLimitError
from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.ipc import (
    Command,
    EStop,
    Event,
    Follow,
    LoadCalibration,
    LoopState,
    MoveAlong,
    MoveTo,
    Reset,
    Stop,
)
from cablectl.daemon.refusals import motion_refusal
from cablectl.daemon.rtclient import RealtimeProcess
from cablectl.daemon.status import (
    ArcStatus,
    AxisStatus,
    BoardClockStatus,
    BoardEntry,
    BoardStatus,
    ErrorEntry,
    FaultStatus,
    LatencySummary,
    LinkStatus,
    LoopStatus,
    ModelInForce,
    MotionStatus,
    MoveStatus,
    RealtimeStatus,
    SensorCalibrationInForce,
    Status,
    TelemetrySnapshot,
    TimingStatus,
)
from cablectl.errors import (
    ConfigError,
    InvalidLengthsError,
    KinematicsError,
    RpcError,
    UnreachableError,
    UsageError,
)
from cablectl.kinematics import RobotGeometry
from cablectl.kinematics.ik import solve_ik
from cablectl.motion.paths import arc_space_path, measured_curvatures
from cablectl.motion.trajectory import FollowTrajectoryParams, TrajectoryError, build_trajectory
from cablectl.protocol import StateFlag
from cablectl.robot import checks
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.ik import solve_tip_position
from cablectl.rpc import INVALID_PARAMS, NOT_READY, OUT_OF_RANGE, REJECTED, TIMEOUT, UNREACHABLE

_log = structlog.get_logger("cablectl.controller")

#: How many recent errors get_status reports.
ERROR_HISTORY = 20
_IN_FLIGHT = 1 << 62
#: How long a target waits for the first sample of a link just ready, s.
FIRST_SAMPLE_WAIT_S = 1.0
#: How long get_status waits for the real-time process's state to show what it replied, s.
STATE_CATCH_UP_S = 0.5
#: How long past its lead-in a trajectory may take to start before follow_trajectory answers
#: TIMEOUT (and stops it), s.
TRAJECTORY_START_SLACK_S = 30.0
CORRECTED_EDGE_M = 2e-3
"""How far outside the model's workspace a corrected target may lie and still be answered by
its nearest model shape (m): the real robot reaches where the model cannot (it sags, it
stretches), so near the workspace's edge the shifted target ``target − r(q)`` can leave the
model's workspace while the corrected tip still lands within a fraction of a millimetre."""


#: Where a model file put in force came from (get_status ``model.source``).
ModelSource = Literal["model_file", "load_geometry"]


@dataclass(frozen=True, slots=True, eq=False)
class CheckedModel:
    """A model file checked against the robot driven (:meth:`Controller.checked_model`)."""

    path: str
    model: RobotGeometry | RobotDescription
    """Today's robot: its geometry; a robot file's: its fitted description."""
    info: GeometryCalibrationInfo | None
    correction: TipCorrection | None


@dataclass(frozen=True, slots=True, eq=False)
class TipSolution:
    """A shape for a tip target (:meth:`Controller.solve_tip`)."""

    arcs: np.ndarray
    """(N, 3) the shape's arcs (s [m], kappa [1/m], phi [rad])."""
    tip_error_m: float
    """Distance from the target of the tip the model in force predicts for it, m."""
    correction_applied: bool
    """Whether the full calibration's tip correction solved it (False: the model alone)."""


@dataclass(frozen=True, slots=True)
class ErrorRecord:
    """One entry of the recent-errors list."""

    time_unix_s: float
    source: str
    message: str


class Controller:
    """Target checks of the API and the mirror of the real-time process's state."""

    def __init__(self, config: DaemonConfig) -> None:
        """Take the config's robot, and its ``model_file`` through :meth:`checked_model`.

        A ``model_file`` that fails a check is a :class:`ConfigError` naming it and why: the
        daemon does not start on a model it would mis-drive the robot with. The boards it
        records are compared when they connect (:meth:`calibration_mismatch`).
        """
        self.config = config
        self.geometry = config.geometry
        #: The full calibration's tip correction in force (None: the model alone).
        self.correction: TipCorrection | None = None
        self._use_robot(config.robot())
        #: The model in force and where it came from (get_status ``model``).
        self.model = ModelInForce(kind="cc", path=None, source="config", board_ids=None)
        #: The SoftPot calibration in force (get_status ``sensor_calibration``).
        self.sensor_calibration = _config_sensors(config)
        if config.model_file is not None:
            path = config.model_file
            try:
                checked = self.checked_model(path, (None,) * self.robot.board_count)
            except ConfigError as exc:
                text = str(exc)
                raise ConfigError(
                    f"model_file: {text}" if path in text else f"model_file {path}: {text}"
                ) from None
            self._use_model(checked, "model_file")
        self._seen_board_ids: tuple[int | None, ...] = ()
        self.rt = RealtimeProcess(config, on_state=self._on_state, on_event=self._on_event)
        self.errors: deque[ErrorRecord] = deque(maxlen=ERROR_HISTORY)
        self.errors_total = 0
        """Errors noted so far (the history keeps the last ERROR_HISTORY)."""
        self._last_reset_unix_s = 0.0
        self._awaited_command = 0
        self._awaited_move: int | None = None
        #: Set whenever no move is in progress: arrived, stopped, cancelled or never started
        #: (wait_until_arrived waits on it, then asks :meth:`move_arrived`).
        self.idle = asyncio.Event()
        self.idle.set()
        #: Set once telemetry flows on a ready link (cleared when the link goes down).
        self.sampling = asyncio.Event()
        self._event_waiters: dict[str, list[asyncio.Future[Event]]] = {}
        #: The oldest state seq that shows every event received so far (see :meth:`caught_up`).
        self._needed_seq = 0
        self._current = asyncio.Event()
        self._current.set()

    def _use_robot(self, robot: RobotDescription) -> None:
        """Take ``robot`` as the one description every check, path, IK and view uses."""
        self.robot = robot
        self.axes = robot.cable_count
        self.segments = robot.segment_count
        self.axis_map = self.config.axis_map(robot)
        self._ik_geometry = _legacy_ik_geometry(self.config, robot)

    # -- the real-time side's reports -------------------------------------------------------

    @property
    def state(self) -> LoopState | None:
        """The newest state of the real-time process."""
        return self.rt.state

    def _on_state(self, state: LoopState) -> None:
        if state.link_state == "ready" and state.board_time_us is not None:
            self.sampling.set()
        else:
            self.sampling.clear()
        if state.command_id >= self._awaited_command and not state.moving:
            self.idle.set()
        if self._shows_everything(state):
            self._current.set()
        self._note_board_change(state)

    def _shows_everything(self, state: LoopState) -> bool:
        # _IN_FLIGHT: a command's reply is still to come, and then counts only from its id on
        awaited = self._awaited_command
        return state.seq >= self._needed_seq and (
            awaited == _IN_FLIGHT or state.command_id >= awaited
        )

    async def caught_up(self, timeout_s: float = STATE_CATCH_UP_S) -> None:
        """Wait (at most ``timeout_s``) for a state that shows every reply and event seen.

        A client that had a command's reply (or ``follow_trajectory``'s start) then reads a
        status that includes it. The state carrying it follows within a loop period, and
        one dropped for a busy API process is replaced by the next; a real-time process
        that went away (its seq starts again) costs the timeout once.
        """
        state = self.rt.state
        if state is not None and self._shows_everything(state):
            return
        self._current.clear()
        try:
            async with asyncio.timeout(timeout_s):
                await self._current.wait()
        except TimeoutError:
            self._needed_seq = 0

    def _on_event(self, event: Event) -> None:
        self._needed_seq = max(self._needed_seq, event.after_seq + 1)
        for waiter in self._event_waiters.pop(event.kind, []):
            if not waiter.done():
                waiter.set_result(event)
        if event.kind == "error":
            self.note_error(event.source, event.message, event.time_unix_s)

    def note_error(self, source: str, message: str, when: float | None = None) -> None:
        """Remember an error for get_status and log it."""
        self.errors.append(ErrorRecord(time.time() if when is None else when, source, message))
        self.errors_total += 1
        _log.warning("error", source=source, message=message)

    @property
    def link_ready(self) -> bool:
        """Whether motor commands can flow."""
        state = self.rt.state
        return state is not None and state.link_state == "ready"

    @property
    def positions_mm(self) -> tuple[float, ...] | None:
        """Measured actuator positions (mm; NaN where a sensor is lost)."""
        state = self.rt.state
        return None if state is None else state.positions_mm

    def move_arrived(self) -> bool:
        """Whether the latest move reached its target and settled (not cancelled, not running)."""
        state = self.rt.state
        move = state.move if state is not None else None
        return (
            state is not None
            and move is not None
            and move.move_id == self._awaited_move
            and not move.cancelled
            and move.arrived_board_time_us is not None
            and not state.moving
            and state.mode == "holding"
        )

    # -- targets ---------------------------------------------------------------------------

    def expect_event(self, kind: str) -> asyncio.Future[Event]:
        """A future for the next event of ``kind`` from the real-time process."""
        future: asyncio.Future[Event] = asyncio.get_running_loop().create_future()
        self._event_waiters.setdefault(kind, []).append(future)
        return future

    def forget_event(self, future: asyncio.Future[Event]) -> None:
        """Drop a future of :meth:`expect_event` (in ``finally``)."""
        for waiters in self._event_waiters.values():
            if future in waiters:
                waiters.remove(future)
        if not future.done():
            future.cancel()

    async def _first_sample(self, timeout_s: float = FIRST_SAMPLE_WAIT_S) -> None:
        """On a link just ready, wait (at most ``timeout_s``) for the first telemetry.

        ``link.state`` turns ``ready`` one state before the first sample's positions: a
        client that saw "ready" and sent a target at once was refused NOT_READY (seen on a
        busy machine); the first sample follows within a period.
        """
        if self.link_ready and self.positions_mm is None:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(timeout_s):
                    await self.sampling.wait()

    def require_link(self) -> None:
        """Refuse (RpcError) unless the board link is up, nothing latched, telemetry flowing.

        For the diagnostics (raw duty, relay experiments): they do not go through the
        calibrations, so a calibration of other boards does not refuse them.
        """
        self._require_link(calibrated=False)

    def _require_link(self, *, calibrated: bool = True) -> None:
        state = self.rt.state
        refusal = motion_refusal(
            estopped=state is not None and state.estopped,
            fault=state.fault if state is not None else None,
            link_ready=self.link_ready and self.positions_mm is not None,
            link_state=(state.link_state if state else "starting")
            + (", no telemetry yet" if self.link_ready and self.positions_mm is None else ""),
            rail_mask=state.rail_mask if state is not None else 0,
            axes=self.axes,
        )
        if refusal is not None:
            raise RpcError(refusal.code, refusal.message, refusal.data)
        if calibrated:
            mismatch = self.calibration_mismatch()
            if mismatch is not None:
                raise RpcError(REJECTED, mismatch, {"rule": "calibration_board"})

    def check_lengths(self, lengths_mm: Sequence[float]) -> tuple[float, ...]:
        """Validate one length per cable; return the actuator positions (mm) they need.

        The stroke is checked through the robot's actuator maps (OUT_OF_RANGE), then the
        shape by :func:`cablectl.robot.checks.check_lengths`, the one definition of a valid
        shape: lengths no n-section arc fits and a stretched backbone are UNREACHABLE, the
        bend limit is OUT_OF_RANGE.
        """
        if len(lengths_mm) != self.axes:
            raise RpcError(
                INVALID_PARAMS,
                f"the robot {self.robot.name!r} has {self.axes} cables: give {self.axes} "
                f"lengths, not {len(lengths_mm)}",
                {"expected": self.axes, "got": len(lengths_mm)},
            )
        try:
            positions = self.axis_map.lengths_to_positions(lengths_mm)
        except StrokeLimitError as exc:
            raise RpcError(
                OUT_OF_RANGE,
                str(exc),
                {
                    "axis": exc.axis,
                    "position_mm": exc.position_mm,
                    "stroke_mm": [exc.stroke_min_mm, exc.stroke_max_mm],
                },
            ) from None
        try:
            checks.check_lengths(
                np.asarray(lengths_mm, dtype=float) * 1e-3,
                self.robot,
                self.config.limits.arc_length_tolerance_mm * 1e-3,
            )
        except InvalidLengthsError as exc:
            code = OUT_OF_RANGE if exc.kind == "bend" else UNREACHABLE
            raise RpcError(code, str(exc), _invalid_lengths_data(exc)) from None
        return positions

    async def _request(self, command: Command) -> dict[str, Any]:
        """Run a command in the real-time process; later states count from its reply on."""
        result = await self.rt.request(command)
        self._awaited_command = int(result.pop("command_id"))
        return result

    async def _command_move(self, command: MoveTo | MoveAlong | Follow) -> dict[str, Any]:
        self.idle.clear()
        previous = self._awaited_command
        # Until the reply names the command, no state may count as "its move has ended".
        self._awaited_command = _IN_FLIGHT
        try:
            result = await self._request(command)
        except BaseException:
            self._awaited_command = previous
            self._idle_unless_moving()
            raise
        self._awaited_move = int(result.pop("move_id"))
        return result

    async def _move_along_arcs(self, goal_arcs: np.ndarray) -> dict[str, Any]:
        """A path-true move: every intermediate shape is a constant-curvature shape."""
        positions = self.positions_mm
        assert positions is not None  # _require_link
        if not all(math.isfinite(p) for p in positions):
            raise RpcError(NOT_READY, "an axis has no valid measurement")
        try:
            start = measured_curvatures(positions, self.robot, self.axis_map)
        except KinematicsError as exc:
            raise RpcError(NOT_READY, f"the measured lengths are no shape: {exc}") from None
        try:
            path = arc_space_path(start, goal_arcs, self.robot, self.axis_map)
        except UsageError as exc:
            raise RpcError(OUT_OF_RANGE, str(exc)) from None
        goal = [float(v) for v in path[-1]]
        result = await self._command_move(MoveAlong(tuple(tuple(map(float, r)) for r in path)))
        lengths = self.axis_map.positions_to_lengths(goal)
        _log.info("move_along", lengths_mm=[round(v, 3) for v in lengths], samples=len(path))
        return {
            "lengths_mm": list(lengths),
            "positions_mm": goal,
            "duration_s": result["duration_s"],
            "start_board_time_us": result["start_board_time_us"],
        }

    async def _move_to_positions(self, positions_mm: Sequence[float]) -> dict[str, Any]:
        result = await self._command_move(MoveTo(tuple(float(p) for p in positions_mm)))
        lengths = self.axis_map.positions_to_lengths(positions_mm)
        _log.info(
            "move", lengths_mm=[round(v, 3) for v in lengths], duration_s=result["duration_s"]
        )
        return {
            "lengths_mm": list(lengths),
            "positions_mm": list(positions_mm),
            "duration_s": result["duration_s"],
            "start_board_time_us": result["start_board_time_us"],
        }

    def _idle_unless_moving(self) -> None:
        state = self.rt.state
        if state is None or not state.moving:
            self.idle.set()

    async def set_cable_lengths(self, lengths_mm: Sequence[float]) -> dict[str, Any]:
        """Move to one actuator-side cable length (mm) per cable."""
        await self._first_sample()
        self._require_link()
        positions = self.check_lengths(lengths_mm)
        return await self._move_to_positions(positions)

    def arcs_for(self, kappa_phi: Sequence[tuple[float, float]]) -> np.ndarray:
        """Arcs (N, 3) of the inextensible robot bent to per-segment (kappa, phi), checked.

        Wrong count: INVALID_PARAMS; a bend over its segment's limit: OUT_OF_RANGE.
        """
        if len(kappa_phi) != self.segments:
            raise RpcError(
                INVALID_PARAMS,
                f"the robot {self.robot.name!r} has {self.segments} segments: give "
                f"{self.segments} (kappa, phi), not {len(kappa_phi)}",
                {"expected": self.segments, "got": len(kappa_phi)},
            )
        arcs = checks.arcs_from_kappa_phi(kappa_phi, self.robot)
        limits = rk.bend_limits_rad(self.robot)
        bends = rk.bend_angles(arcs)
        for seg in np.flatnonzero(~rk.segments_within_bend_limits(arcs, self.robot)).tolist():
            raise RpcError(
                OUT_OF_RANGE,
                f"segment {seg + 1}: kappa {kappa_phi[seg][0]:g} 1/m bends it "
                f"{math.degrees(bends[seg]):.1f}°, over the limit "
                f"{math.degrees(limits[seg]):.1f}°",
                {"segment": seg + 1},
            )
        return arcs

    def lengths_for_arcs(self, kappa_phi: Sequence[tuple[float, float]]) -> list[float]:
        """Cable lengths (mm) of the inextensible robot bent to per-segment (kappa, phi)."""
        arcs = self.arcs_for(kappa_phi)
        return (rk.cable_lengths(arcs, self.robot) * 1e3).tolist()  # type: ignore[no-any-return]

    async def set_arcs(self, kappa_phi: Sequence[tuple[float, float]]) -> dict[str, Any]:
        """Bend every segment to (kappa [1/m], phi [rad]), along constant-curvature shapes."""
        await self._first_sample()
        self._require_link()
        goal = self.arcs_for(kappa_phi)
        self.check_lengths((rk.cable_lengths(goal, self.robot) * 1e3).tolist())
        return await self._move_along_arcs(goal)

    def measured_arcs(self) -> np.ndarray | None:
        """Arc parameters of the measured cable lengths (None without a full measurement)."""
        positions = self.positions_mm
        if positions is None or not all(math.isfinite(p) for p in positions):
            return None
        lengths = np.asarray(self.axis_map.positions_to_lengths(positions)) * 1e-3
        try:
            return rk.lengths_to_arcs(lengths, self.robot)
        except KinematicsError:
            return None

    def tip_of(self, arcs: np.ndarray) -> list[float]:
        """Tip position (m) of a shape (N, 3)."""
        return [float(v) for v in rk.tip_transform(arcs)[:3, 3]]

    def solve_tip(
        self,
        position_m: Sequence[float],
        direction: Sequence[float] | None,
        initial_arcs: np.ndarray | None,
    ) -> TipSolution:
        """A shape whose tip reaches ``position_m``, within the actuators' usable travel.

        Today's robot (the ``[geometry]`` table) uses the two-segment IK with its limits set
        to the actuator maps' usable travel, so that an answer is never refused by
        :meth:`check_lengths`; any other robot the N-segment IK (tip position only).

        With a full calibration in force (:attr:`correction`) the corrected tip
        ``FK(q) + r(q)`` reaches the target (:func:`~cablectl.calibration.correction.
        solve_corrected`, a fixed point), each round the IK for the shifted target: for a
        position the N-segment IK from the straight shape, the one the calibration poses
        were visited through (:func:`~cablectl.calibration.correction.ik_configurations`);
        with a direction the two-segment IK, its direction constraint kept (the correction
        moves the position; the direction is the model's, which the correction says nothing
        of). ``r`` is a function of the commanded configuration alone, whichever IK chose
        it, so this is the same model; what differs is where it was measured. The poses lie
        on the position IK's answers (one configuration per tip position, a 3-D family of
        the two-segment robot's 4-D configurations), spread over the workspace: a position's
        answer lies on that family, which the held-out poses judge. A direction moves the
        answer along the redundancy, off that family, where ``r`` is the interpolant's
        extrapolation, judged by nothing. So with a direction the correction is applied only
        where it covers the answer (:meth:`~cablectl.calibration.correction.TipCorrection.
        covers`: within the poses' widest gap of a fitted pose); elsewhere the model alone
        answers, the direction kept, and :attr:`TipSolution.correction_applied` says so
        (``set_tip``'s reply, protocol.md §2.3).
        Raises :class:`UnreachableError` with the nearest tip found.
        """
        target = np.asarray(position_m, dtype=float)
        correction = self.correction
        if correction is None:
            arcs, error_m = self._solve_model_tip(target, direction, initial_arcs)
            return TipSolution(arcs, error_m, correction_applied=False)
        robot = self.robot

        edge: np.ndarray | None = None  # the nearest shape of the last round beyond the edge

        def solve(shifted: np.ndarray) -> np.ndarray:
            nonlocal edge
            if direction is not None:
                arcs, _ = self._solve_model_tip(shifted, direction, None)
                return rk.arcs_to_curvatures(arcs)
            if edge is not None:
                # beyond the edge already: the nearest shape moves little from round to
                # round, so refine the last one (~7 ms) instead of a full search, whose
                # seeded restarts all fail there (~0.8 s a round)
                solved = solve_tip_position(
                    shifted[None, :],
                    robot,
                    initial_arcs=edge[None],
                    restarts=0,
                    tolerance_m=1e-6,
                    within_travel=True,
                )
                q = rk.arcs_to_curvatures(solved.arcs)
                ok = solved.converged
            else:
                q, ok = ik_configurations(shifted[None, :], robot)
            arcs = rk.u_to_arcs(rk.curvatures_to_u(q[0], robot))
            near = np.asarray(self.tip_of(arcs))
            if not ok[0]:
                if not (
                    np.linalg.norm(near - shifted) <= CORRECTED_EDGE_M
                    and bool(checks.within_travel(arcs, rk.routed_model(robot)))
                ):
                    raise UnreachableError(
                        "no shape within the bend limits and the actuators' travel reaches "
                        "the corrected target",
                        nearest_position_m=near.tolist(),
                    )
                edge = arcs
            found: np.ndarray = q[0]
            return found

        q, _ = solve_corrected(target, solve, correction)
        if direction is not None and not bool(correction.covers(q)):
            arcs, error_m = self._solve_model_tip(target, direction, initial_arcs)
            return TipSolution(arcs, error_m, correction_applied=False)
        # the corrected tip's miss, the direction IK's own included (it trades position for
        # nothing, but may not reach a shifted target exactly)
        tip = model_tips_m(q, robot) + correction.residual_m(q)
        error_m = float(np.linalg.norm(tip - target))
        return TipSolution(rk.u_to_arcs(rk.curvatures_to_u(q, robot)), error_m, True)

    def _solve_model_tip(
        self,
        target: np.ndarray,
        direction: Sequence[float] | None,
        initial_arcs: np.ndarray | None,
    ) -> tuple[np.ndarray, float]:
        """:meth:`solve_tip` on the model alone (no correction)."""
        if self._ik_geometry is not None:
            result = solve_ik(
                target,
                self._ik_geometry,
                initial_arcs=initial_arcs,
                target_direction=None if direction is None else np.asarray(direction, float),
                tolerance_m=1e-6,
            )
            return np.asarray(result.arcs, dtype=float), float(result.tip_error_m)
        if direction is not None:
            raise RpcError(
                OUT_OF_RANGE,
                f"set_tip with a direction needs the two-segment robot; {self.robot.name!r} "
                "takes a position only",
            )
        solved = solve_tip_position(
            target[None, :],
            self.robot,
            initial_arcs=None if initial_arcs is None else initial_arcs[None],
            tolerance_m=1e-6,
            within_travel=True,
        )
        arcs = solved.arcs[0]
        if not solved.converged[0]:
            raise UnreachableError(
                "no shape within the bend limits and the actuators' travel reaches the target "
                f"(nearest found {solved.error_m[0] * 1e3:.3f} mm away)",
                nearest_position_m=self.tip_of(arcs),
            )
        return arcs, float(solved.error_m[0])

    async def set_tip(
        self, position_m: Sequence[float], direction: Sequence[float] | None
    ) -> dict[str, Any]:
        """Move the tip to a position (m), optionally pointing along ``direction``.

        The inverse kinematics runs in a worker thread of this (the API) process: the loops
        run in the real-time process and never wait for it.
        """
        await self._first_sample()
        self._require_link()
        current = self.measured_arcs()
        try:
            solution = await asyncio.to_thread(self.solve_tip, position_m, direction, current)
        except UnreachableError as exc:
            raise RpcError(
                UNREACHABLE,
                str(exc),
                {"nearest_position_m": list(exc.nearest_position_m or ())},
            ) from None
        self._require_link()  # the state may have changed while solving
        arcs = solution.arcs
        self.check_lengths((rk.cable_lengths(arcs, self.robot) * 1e3).tolist())
        reply = await self._move_along_arcs(arcs)
        reply["tip_error_m"] = solution.tip_error_m
        reply["arcs"] = _arcs_json(arcs)
        reply["correction_applied"] = solution.correction_applied
        return reply

    def _solve_tip_shape(self, position_m: Any, initial_arcs: np.ndarray | None) -> np.ndarray:
        """:meth:`solve_tip` for a trajectory's tip point (position only)."""
        target = np.asarray(position_m, dtype=float).tolist()
        return self.solve_tip(target, None, initial_arcs).arcs

    # -- calibration in force (load_calibration / load_geometry / the config's files) -------

    def _connected_board_ids(self) -> tuple[str | None, ...]:
        """Every board's build id (hex) at the last link-ready, board 0 first (None: unknown)."""
        state = self.rt.state
        boards = self.robot.board_count
        ids: tuple[int | None, ...] = () if state is None else state.board_ids
        if len(ids) != boards:
            ident = state.identify if state is not None else None
            ids = (None if ident is None else ident.build_id,) + (None,) * (boards - 1)
        return tuple(None if i is None else f"{i:08x}" for i in ids)

    def _require_still(self, what: str) -> tuple[str | None, ...]:
        """Refuse a swap while a move runs; return the connected boards' ids (hex) if known."""
        state = self.rt.state
        if (state is not None and state.moving) or not self.idle.is_set():
            raise RpcError(REJECTED, f"cannot load a {what} while the robot moves; stop first")
        return self._connected_board_ids()

    def calibration_mismatch(self) -> str | None:
        """Why a calibration in force is not the connected boards' (None: both are theirs).

        A file is checked against the boards when it is put in force (``load_calibration``,
        ``load_geometry``), but the config's files are read before any board is connected,
        and a board may be swapped while the daemon runs: this compares again with the ids
        of the last link-ready, and motion is refused while it answers a reason.
        """
        connected = self._connected_board_ids()
        if all(b is None for b in connected):
            return None
        checks = (
            (
                self.sensor_calibration.path,
                self.sensor_calibration.board_ids,
                "the SoftPot calibration",
                "load_calibration one measured on these boards, or leave axes.calibration_file "
                "out and restart",
            ),
            (
                self.model.path,
                self.model.board_ids,
                "the model calibration",
                "load_geometry one measured on these boards (or the drawing), or leave "
                "model_file out and restart",
            ),
        )
        for path, recorded, what, remedy in checks:
            if path is None or not recorded:
                continue
            try:
                check_boards(recorded, connected, f"{what} {path}")
            except ConfigError as exc:
                return f"{exc}: motion is refused; {remedy}"
        return None

    def _note_board_change(self, state: LoopState) -> None:
        """On a new set of connected boards, log (once) a calibration that is not theirs."""
        if state.board_ids == self._seen_board_ids:
            return
        self._seen_board_ids = state.board_ids
        mismatch = self.calibration_mismatch()
        if mismatch is not None:
            self.note_error("calibration", mismatch)

    async def load_calibration(self, path: str) -> dict[str, Any]:
        """Check a SoftPot calibration file and make the real-time process use it at once.

        Refused (the one in force stays) when the file is corrupt, non-monotone, from other
        boards (every board whose id it records: ``board_ids``, or board 0's ``board_id``)
        or fits badly, when the robot moves, or when it would put a rod outside its stroke by
        more than 10 mm. On success the loops go idle (a held target in the old mapping would
        be another place in the new one) and the next move starts from the new measurement.
        The board's soft limits follow at the next connect.
        """
        boards = self._require_still("calibration")
        try:
            calibration = await asyncio.to_thread(load_calibration_file, path, board_ids=boards)
        except ConfigError as exc:
            raise RpcError(REJECTED, str(exc), {"path": path}) from None
        if len(calibration.axes) != self.axes:
            raise RpcError(
                REJECTED,
                f"{path}: a calibration of {len(calibration.axes)} axes; the robot "
                f"{self.robot.name!r} has {self.axes}",
                {"path": path},
            )
        state = self.rt.state
        if state is not None and state.raw is not None:
            positions = calibration.raw_to_mm(state.raw)
            stroke = self.config.stroke_mm
            bad = [i for i, p in enumerate(positions) if not -10.0 <= p <= stroke + 10.0]
            if bad:
                raise RpcError(
                    REJECTED,
                    f"{path}: the calibration puts axes {bad} far outside the stroke "
                    f"({[round(positions[i], 1) for i in bad]} mm); not this robot's",
                    {"path": path},
                )
        await self._request(LoadCalibration(calibration))
        self.idle.set()
        self.sensor_calibration = _sensors_in_force(path, "load_calibration", calibration)
        _log.info("calibration_loaded", path=path)
        meta = calibration.metadata
        return {
            "loaded": True,
            "path": path,
            "metadata": None if meta is None else meta.model_dump(mode="json"),
        }

    async def load_geometry(self, path: str) -> dict[str, Any]:
        """Check a model file (e.g. from ``cablectl calibrate model``) and use it at once.

        Refused (the one in force stays) for every reason :meth:`checked_model` gives, or
        while the robot moves. Cable lengths, checks, IK and status use the new model from
        now on (the actuators keep their positions).
        """
        what = "geometry" if self.config.robot_file is None else "robot description"
        boards = self._require_still(what)
        try:
            checked = await asyncio.to_thread(self.checked_model, path, boards)
        except ConfigError as exc:
            raise RpcError(REJECTED, str(exc), {"path": path}) from None
        self._use_model(checked, "load_geometry")
        _log.info(
            "geometry_loaded" if self.config.robot_file is None else "robot_loaded", path=path
        )
        info = checked.info
        return {
            "loaded": True,
            "path": path,
            "calibration": None if info is None else info.model_dump(mode="json"),
        }

    def checked_model(self, path: str, boards: Sequence[str | None]) -> CheckedModel:
        """Read a model file and check it can drive this robot; :class:`ConfigError` why not.

        The one check of a model file, for ``model_file`` at start and for ``load_geometry``:
        :func:`~cablectl.calibration.files.load_model_file`'s (corrupt or invalid, measured
        on other boards than ``boards``' ids, board 0 first, None unknown; held-out tip RMS
        over the limit), a correction for as many segments as the robot's, and what the
        real-time process drives unchanged: today's robot (``[geometry]``, the file a geometry
        TOML) keeps its stroke; a robot file's (the file a robot description, e.g. what
        ``cablectl calibrate model`` writes for it, with its ``[calibration]``) may change
        the segments' lengths, the holes and the cables' length offsets, but not the segment
        and cable count, nor any cable's name or actuator map.
        """
        if self.config.robot_file is None:
            geometry, info, correction = load_model_file(path, board_ids=boards, kind="geometry")
            assert isinstance(geometry, RobotGeometry)
            if geometry.stroke_m != self.geometry.stroke_m:
                raise ConfigError(
                    f"{path}: the stroke ({geometry.stroke_m * 1e3:g} mm) differs from the "
                    f"robot's ({self.geometry.stroke_m * 1e3:g} mm)"
                )
            model: RobotGeometry | RobotDescription = geometry
        else:
            described, info, correction = load_model_file(path, board_ids=boards, kind="robot")
            assert isinstance(described, RobotDescription)
            same = (
                described.segment_count == self.robot.segment_count
                and described.cable_count == self.robot.cable_count
                and all(
                    (a.name, a.actuator) == (b.name, b.actuator)
                    for a, b in zip(described.cables, self.robot.cables, strict=True)
                )
            )
            if not same:
                raise ConfigError(
                    f"{path}: not a calibration of {self.robot.name!r}: it needs the same "
                    f"{self.robot.segment_count} segments and {self.robot.cable_count} cables "
                    "with their names and actuator maps"
                )
            model = described
        if correction is not None and correction.dof != 2 * self.segments:
            raise ConfigError(
                f"{path}: its correction is for {correction.dof // 2} segments; the robot "
                f"{self.robot.name!r} has {self.segments}"
            )
        return CheckedModel(path, model, info, correction)

    def _use_model(self, checked: CheckedModel, source: ModelSource) -> None:
        """Put a checked model in force: lengths, checks, IK, correction and views use it."""
        if isinstance(checked.model, RobotGeometry):
            self.config = self.config.model_copy(update={"geometry": checked.model})
            self.geometry = checked.model
            self._use_robot(self.config.robot())
        else:
            self._use_robot(checked.model)
        self.correction = checked.correction
        info = checked.info
        self.model = ModelInForce(
            kind="cc" if info is None else info.model,
            path=checked.path,
            source=source,
            board_ids=None
            if info is None
            else list(recorded_board_ids(info.board_id, info.board_ids)) or None,
        )

    async def follow_trajectory(self, params: FollowTrajectoryParams) -> dict[str, Any]:
        """Check a whole trajectory, move to its first point, then run it on the board clock.

        Returns once it has started: ``start_board_time_us`` is its t_s = 0.
        """
        await self._first_sample()
        self._require_link()
        current = self.measured_arcs()
        try:
            trajectory = await asyncio.to_thread(
                build_trajectory,
                params,
                geometry=self.robot,
                axis_map=self.axis_map,
                solve_tip=self._solve_tip_shape,
                max_speed_mm_s=self.config.control.profile.max_speed_mm_s,
                initial_arcs=current,
                arc_length_tolerance_m=self.config.limits.arc_length_tolerance_mm * 1e-3,
            )
        except TrajectoryError as exc:
            raise RpcError(
                OUT_OF_RANGE, str(exc), {"point_index": exc.point_index, "reason": exc.reason}
            ) from None
        self._require_link()
        # registered before the command goes out: the events may come before its reply
        started = self.expect_event("trajectory_started")
        ended = self.expect_event("move_ended")
        scope: asyncio.Timeout | None = None
        try:
            result = await self._command_move(Follow(trajectory))
            move_id = self._awaited_move
            timeout = max(0.0, float(result.get("lead_in_s", 0.0)) + TRAJECTORY_START_SLACK_S)
            async with asyncio.timeout(timeout) as scope:
                while True:
                    await asyncio.wait((started, ended), return_when=asyncio.FIRST_COMPLETED)
                    if started.done():
                        event = started.result()
                        if event.fields["move_id"] == move_id:
                            start_us = int(event.fields["start_board_time_us"])
                            break
                        started = self.expect_event("trajectory_started")
                    if ended.done():
                        event = ended.result()
                        if event.fields["move_id"] == move_id and not event.fields["arrived"]:
                            raise RpcError(
                                REJECTED, "the trajectory was cancelled before it started"
                            )
                        ended = self.expect_event("move_ended")
        except TimeoutError:
            if scope is None or not scope.expired():
                raise
            # The real-time process took the trajectory and never said it started (starved of
            # the CPU, or the board went away meanwhile). The client hears an error: nothing
            # may start moving after it, so the trajectory is stopped first.
            raise await self.stop_after_timeout(
                f"the trajectory did not start within {timeout:.1f} s", {"move_id": move_id}
            ) from None
        finally:
            self.forget_event(started)
            self.forget_event(ended)
        return {
            "start_board_time_us": start_us,
            "duration_s": trajectory.duration_s,
            "points": len(params.points),
        }

    async def stop(self) -> dict[str, Any]:
        """Controlled stop: decelerate together and hold where it ends."""
        return await self._request(Stop())

    async def stop_after_timeout(self, what: str, data: dict[str, Any]) -> RpcError:
        """Stop every axis after ``what`` (an operation) did not end in time; the TIMEOUT.

        Nothing may move after an error reply: the stop comes first, and the error's
        ``data`` (``data`` plus ``stopped``) says whether it was confirmed.
        """
        stopped = True
        try:
            await self._request(Stop())
        except (RpcError, TimeoutError) as exc:  # said in the reply, not hidden
            stopped = False
            _log.warning("stop_after_timeout_failed", what=what, error=str(exc))
        return RpcError(
            TIMEOUT,
            f"{what}; "
            + ("it was stopped" if stopped else "stopping it failed too: send stop or estop"),
            {**data, "stopped": stopped},
        )

    async def estop(self) -> dict[str, Any]:
        """Emergency stop: the board zeroes every output at once and latches."""
        result = await self._request(EStop())
        self.idle.set()
        return result

    async def reset(self) -> dict[str, Any]:
        """Release the emergency stop and the board's latched sensor faults; stay idle."""
        result = await self._request(Reset())
        self._last_reset_unix_s = time.time()
        self.idle.set()
        return result

    # -- views ------------------------------------------------------------------------------

    def snapshot(self) -> TelemetrySnapshot:
        """The compact view streamed to subscribers (the broadcaster builds it once per state)."""
        state = self.rt.state
        positions = state.positions_mm if state else None
        lengths = self.axis_map.positions_to_lengths(positions) if positions else None
        targets = (
            self.axis_map.positions_to_lengths(state.targets_mm)
            if state is not None and state.targets_mm
            else None
        )
        arcs = self.measured_arcs()
        return TelemetrySnapshot(
            board_time_us=state.board_time_us if state else None,
            moving=bool(state and state.moving),
            estopped=bool(state and state.estopped),
            estop_button=bool(state and state.state_flags & StateFlag.ESTOP_BUTTON),
            link_state=state.link_state if state else "starting",
            measured_mm=[_finite(v) for v in lengths] if lengths else [None] * self.axes,
            target_mm=list(targets) if targets else [None] * self.axes,
            duty=list(state.duty) if state and state.duty else [None] * self.axes,
            tip_position_m=None if arcs is None else self.tip_of(arcs),
            fault=None if state is None or state.fault is None else state.fault.cause,
            fault_axis=None if state is None or state.fault is None else state.fault.axis,
            trajectory=state.trajectory if state is not None else None,
        )

    def status_inputs(self, subscribers: int) -> tuple[object, ...]:
        """What :meth:`status` depends on besides the clock: equal inputs, equal status."""
        rt = self.rt
        return (
            rt.state,
            rt.slow,
            rt.started,
            rt.alive,
            self.errors_total,
            self._last_reset_unix_s,
            self.geometry,
            self.model,
            self.sensor_calibration,
            subscribers,
        )

    def status(self, *, subscribers: int = 0) -> Status:
        """Everything get_status reports."""
        state = self.rt.state
        slow = self.rt.slow
        positions = state.positions_mm if state else None
        targets = state.targets_mm if state else None
        lengths = self.axis_map.positions_to_lengths(positions) if positions else None
        target_lengths = self.axis_map.positions_to_lengths(targets) if targets else None
        axes = []
        for i in range(self.axes):
            fault = None
            if state is not None:
                if state.fault is not None and state.fault.axis == i:
                    fault = state.fault.cause
                elif state.rail_mask & (1 << i):
                    fault = "sensor_rail"
                elif state.limit_mask & (1 << i):
                    fault = "soft_limit"
            axes.append(
                AxisStatus(
                    index=i,
                    measured_mm=_finite(lengths[i]) if lengths else None,
                    target_mm=target_lengths[i] if target_lengths else None,
                    position_mm=_finite(positions[i]) if positions else None,
                    target_position_mm=targets[i] if targets else None,
                    raw=state.raw[i] if state and state.raw else None,
                    duty=state.duty[i] if state and state.duty else None,
                    fault=fault,
                )
            )
        arcs = self.measured_arcs()
        tip = None if arcs is None else self.tip_of(arcs)
        ident = state.identify if state else None
        flags = StateFlag(state.state_flags) if state else StateFlag(0)
        link_stats: dict[str, Any] = dict(slow.link) if slow else {}
        if state is not None:
            link_stats["state"] = state.link_state
        elif "state" not in link_stats:  # nothing from the real-time process yet
            link_stats["state"] = "starting" if self.rt.pid is not None else "none"
        timing: dict[str, Any] = dict(slow.timing) if slow else {}
        for key in ("command_age", "cycle_latency"):
            if timing.get(key) is not None:
                timing[key] = LatencySummary(**timing[key])
        s = state.loop_stats if state else None
        now = time.time()
        move = state.move if state else None
        started = self.rt.started
        return Status(
            link=LinkStatus(**link_stats),
            board=None
            if ident is None
            else BoardStatus(
                protocol_version=ident.protocol_version,
                build_id=f"{ident.build_id:08x}",
                channel_count=ident.channel_count,
                adc_max=ident.adc_max,
                sample_rate_hz=self.config.board.sample_rate_hz,
                reset_cause=int(ident.reset_cause),
                board_time_us=state.board_time_us if state else None,
                flags=[f.name or "" for f in StateFlag if f in flags],
            ),
            axes=axes,
            moving=bool(state and state.moving),
            mode=state.mode if state else "idle",
            estopped=bool(state and state.estopped),
            estop_button=StateFlag.ESTOP_BUTTON in flags,
            fault=None
            if state is None or state.fault is None
            else FaultStatus(
                axis=state.fault.axis,
                cause=state.fault.cause,
                message=state.fault.message,
                board_time_us=state.fault.board_time_us,
            ),
            arcs=None if arcs is None else [ArcStatus(**a) for a in _arcs_json(arcs)],
            tip_position_m=tip,
            errors=[
                ErrorEntry(
                    time_unix_s=e.time_unix_s,
                    age_s=max(0.0, now - e.time_unix_s),
                    source=e.source,
                    message=e.message,
                    active=e.time_unix_s >= self._last_reset_unix_s,
                )
                for e in self.errors
            ],
            loop=LoopStatus(
                samples=s.samples if s else 0,
                missed_samples=s.missed_samples if s else 0,
                overruns=s.overruns if s else 0,
                refused_samples=s.refused_samples if s else 0,
                replans=s.replans if s else 0,
                max_abs_error_mm=list(s.max_abs_error_mm) if s else [0.0] * self.axes,
                rms_error_mm=list(s.rms_error_mm) if s else [0.0] * self.axes,
                compute_time_max_us=float(timing.get("compute_time_max_us", 0.0)),
            ),
            timing=TimingStatus(**timing),
            last_move=None
            if move is None
            else MoveStatus(
                move_id=move.move_id,
                start_board_time_us=move.start_board_time_us,
                arrived_board_time_us=move.arrived_board_time_us,
                duration_s=None
                if move.arrived_board_time_us is None
                else (move.arrived_board_time_us - move.start_board_time_us) * 1e-6,
                overshoot_mm=list(move.overshoot_mm),
                cancelled=move.cancelled,
                planned_duration_s=move.planned_duration_s,
            ),
            realtime=RealtimeStatus(
                pid=self.rt.pid,
                nice=started.nice if started else None,
                sched_policy=started.sched_policy if started else None,
                alive=self.rt.alive,
            ),
            subscribers=subscribers,
            motion=MotionStatus(**slow.motion) if slow is not None and slow.motion else None,
            trajectory=state.trajectory if state is not None else None,
            boards=None
            if slow is None or not slow.boards
            else [_board_entry(b) for b in slow.boards],
            model=self.model,
            sensor_calibration=self.sensor_calibration,
            calibration_mismatch=self.calibration_mismatch(),
        )


def _sensors_in_force(
    path: str, source: Literal["calibration_file", "load_calibration"], calibration: Calibration
) -> SensorCalibrationInForce:
    """What get_status says of a SoftPot calibration file in force."""
    meta = calibration.metadata
    ids = () if meta is None else recorded_board_ids(meta.board_id, meta.board_ids)
    return SensorCalibrationInForce(path=path, source=source, board_ids=list(ids) or None)


def _config_sensors(config: DaemonConfig) -> SensorCalibrationInForce:
    """The SoftPot calibration the real-time process starts with (``axes.calibration_file``)."""
    path = config.axes.calibration_file
    if path is None:
        return SensorCalibrationInForce(path=None, source="nominal", board_ids=None)
    return _sensors_in_force(path, "calibration_file", Calibration.load(path))


def _board_entry(data: dict[str, Any]) -> BoardEntry:
    """One board's entry of the slow state as its status model."""
    clock = dict(data["clock"])
    if clock.get("skew") is not None:
        clock["skew"] = LatencySummary(**clock["skew"])
    return BoardEntry(
        **{**data, "link": LinkStatus(**data["link"]), "clock": BoardClockStatus(**clock)}
    )


def _legacy_ik_geometry(config: DaemonConfig, robot: RobotDescription) -> RobotGeometry | None:
    """The two-segment IK's geometry for today's robot, its limits the actuator maps' travel.

    None unless the robot is the ``[geometry]`` table's with one zero and sign +1 for every
    actuator (what the two-segment IK can represent): then its positions are limited to
    ``[lowest usable, highest usable]``, exactly the range :meth:`Controller.check_lengths`
    allows, so the IK never answers with a shape the check refuses.
    """
    if config.robot_file is not None:
        return None
    maps = [c.actuator for c in robot.cables]
    zero = maps[0].zero_mm
    if any(a.zero_mm != zero or a.sign != 1 or a.min_mm != 0.0 for a in maps):
        return None
    lo = max(a.usable_mm[0] for a in maps)
    hi = min(a.usable_mm[1] for a in maps)
    return config.geometry.model_copy(update={"slack_margin_m": lo * 1e-3, "stroke_m": hi * 1e-3})


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _arcs_json(arcs: np.ndarray) -> list[dict[str, float]]:
    return [{"s_m": float(a[0]), "kappa_per_m": float(a[1]), "phi_rad": float(a[2])} for a in arcs]


#: ``InvalidLengthsError.details`` (SI) → JSON-RPC error data (mm, degrees).
_DETAIL_UNITS: dict[str, tuple[str, float]] = {
    "arc_length_m": ("arc_length_mm", 1e3),
    "rest_length_m": ("rest_length_mm", 1e3),
    "tolerance_m": ("tolerance_mm", 1e3),
    "nearest_lengths_m": ("nearest_lengths_mm", 1e3),
    "bend_rad": ("bend_deg", 180.0 / math.pi),
    "max_bend_rad": ("max_bend_deg", 180.0 / math.pi),
}


def _invalid_lengths_data(exc: InvalidLengthsError) -> dict[str, Any]:
    """The error data of refused lengths: the rule broken, where, and its figures in mm/deg."""
    data: dict[str, Any] = {"rule": exc.kind}
    if exc.segment is not None:
        data["segment"] = exc.segment
    for key, value in exc.details.items():
        name, scale = _DETAIL_UNITS.get(key, (key, 1.0))
        if isinstance(value, list):
            data[name] = [float(v) * scale for v in value]
        elif isinstance(value, int | float):
            data[name] = float(value) * scale
        else:
            data[name] = value
    return data
