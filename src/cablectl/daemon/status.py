"""Typed models of what ``get_status`` and the ``telemetry`` notification report.

Units are in the field names; ``None`` means "not known now" (no board, no sample yet, a
lost sensor). protocol.md §2.4 and §2.5 document every field.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict

_MODEL = ConfigDict(frozen=True, extra="forbid")


class LatencySummary(BaseModel):
    """Percentiles over the recent window and the all-time maximum, µs."""

    model_config = _MODEL
    count: int
    p50_us: float | None
    p99_us: float | None
    p999_us: float | None
    max_us: float | None


class LinkStatus(BaseModel):
    """The board link: state and counters summed over every connection."""

    model_config = _MODEL
    state: str
    connects: int = 0
    disconnects: int = 0
    last_error: str | None = None
    frames_received: int = 0
    crc_errors: int = 0
    malformed: int = 0
    bytes_skipped: int = 0
    resyncs: int = 0
    frames_sent: int = 0
    telemetry_frames: int = 0
    seq_gaps: int = 0
    frames_lost: int = 0
    nacks: int = 0
    faults: int = 0
    reboots: int = 0
    """Board resets seen while connected (an IDENTIFY while ready, a clock gone back)."""
    last_reset_cause: str | None = None
    """The board's reset cause at its last boot (POWER_ON, EXTERNAL, BROWN_OUT, WATCHDOG)."""
    command_repeats: int = 0
    """MOTOR frames re-sent because no fresh sample came in time (a lossy link)."""
    board_silences: int = 0
    """Times the board fell silent while ready (the link then waits for it on the open port)."""
    retransmits: int = 0
    rtt_last_ms: float | None = None
    rtt_min_ms: float | None = None
    rtt_max_ms: float | None = None


class TimingStatus(BaseModel):
    """Control-cycle timing measured from each sample's instant on the board clock."""

    model_config = _MODEL
    cycles: int = 0
    late_cycles: int = 0
    """Cycles whose MOTOR was written more than one sample period after the sample instant."""
    stale_samples: int = 0
    """Samples not acted on because they were older than ``max_sample_age_ms``."""
    backlog_samples: int = 0
    """Samples superseded by a newer one read at the same time (drained, not acted on)."""
    host_stalls: int = 0
    host_stall_max_ms: float = 0.0
    host_stalls_past_watchdog: int = 0
    """Host stalls at least the board's ``watchdog_ms`` long: each trips its watchdog."""
    last_host_stall_ms: float | None = None
    period_ms: float | None = None
    max_sample_age_ms: float | None = None
    clock_offset_s: float | None = None
    command_age: LatencySummary | None = None
    """Sample instant → MOTOR written, per cycle: the loop's latency figure."""
    cycle_latency: LatencySummary | None = None
    """Telemetry read → MOTOR written, host time."""
    compute_time_max_us: float = 0.0
    ipc_states_dropped: int = 0


class BoardClockStatus(BaseModel):
    """One board's clock against the primary's (board 0) on the common time base."""

    model_config = _MODEL
    offset_us: float | None
    """This board's clock minus the primary's at the same instant, as estimated, µs."""
    rate_ppm: float | None
    """This board's clock rate minus the primary's, ppm (None until both are fitted)."""
    rate_stderr_ppm: float | None
    """Standard error of ``rate_ppm`` from both fits' scatter, ppm (None until fitted)."""
    rate_vs_host_ppm: float | None
    """This board's clock rate against the host's monotonic clock, ppm."""
    fit_residual_us: float | None
    """RMS of the fastest deliveries about the fitted mapping, µs."""
    skew: LatencySummary | None
    """Per acted-on cycle: the primary's sample instant minus this board's newest (µs)."""


class BoardEntry(BaseModel):
    """One board of the robot: its own link, identity, cables and clock (get_status boards)."""

    model_config = _MODEL
    board: int
    name: str
    state: str
    channel_count: int | None
    channels_used: int
    build_id: str | None
    axes: list[int]
    board_time_us: int | None
    last_error: str | None
    link: LinkStatus
    clock: BoardClockStatus
    stale_cycles: int | None = None
    """The primary only: cycles not acted on because another board's sample was too old."""


class BoardStatus(BaseModel):
    """The board of the current connection."""

    model_config = _MODEL
    protocol_version: int
    build_id: str
    channel_count: int
    adc_max: int
    sample_rate_hz: int
    reset_cause: int
    board_time_us: int | None
    flags: list[str]


class AxisStatus(BaseModel):
    """One axis: cable length (mm), actuator position (mm), raw reading, duty (‰), fault."""

    model_config = _MODEL
    index: int
    measured_mm: float | None
    target_mm: float | None
    position_mm: float | None
    target_position_mm: float | None
    raw: int | None
    duty: int | None
    fault: str | None


class ArcStatus(BaseModel):
    """One segment's arc parameters."""

    model_config = _MODEL
    s_m: float
    kappa_per_m: float
    phi_rad: float


class ErrorEntry(BaseModel):
    """One recent error; ``active`` is false once a ``reset`` came after it."""

    model_config = _MODEL
    time_unix_s: float
    age_s: float
    source: str
    message: str
    active: bool


class LoopStatus(BaseModel):
    """The six loops' counters."""

    model_config = _MODEL
    samples: int
    missed_samples: int
    overruns: int
    refused_samples: int
    replans: int
    max_abs_error_mm: list[float]
    rms_error_mm: list[float]
    compute_time_max_us: float


class MoveStatus(BaseModel):
    """Timing and overshoot of the latest move, on the board's clock."""

    model_config = _MODEL
    move_id: int
    start_board_time_us: int
    arrived_board_time_us: int | None
    duration_s: float | None
    overshoot_mm: list[float]
    cancelled: bool
    planned_duration_s: float | None = None
    """The plan's duration at the start of the move, s (``duration_s`` over it: how late)."""


class ChatterStatus(BaseModel):
    """Sign flips of each axis's commanded duty at the loop rate (protocol.md §2.4)."""

    model_config = _MODEL
    sign_flips: list[int]
    events: list[int]
    last_event_board_time_us: int | None
    last_event_axis: int | None


class MotionStatus(BaseModel):
    """How the loops drive: chatter."""

    model_config = _MODEL
    chatter: ChatterStatus


class FaultStatus(BaseModel):
    """The latched safety fault: every axis is stopped until ``reset``."""

    model_config = _MODEL
    axis: int
    cause: str
    message: str
    board_time_us: int | None


class RealtimeStatus(BaseModel):
    """The real-time process."""

    model_config = _MODEL
    pid: int | None
    nice: int | None
    sched_policy: str | None
    alive: bool


class ModelInForce(BaseModel):
    """The robot model the checks, the IK and the views use (get_status ``model``)."""

    model_config = _MODEL
    kind: Literal["cc", "cc+correction"]
    """cc: constant curvature alone; cc+correction: with a full calibration's tip correction."""
    path: str | None
    """The model file it came from (null: the config's [geometry] or robot_file as written)."""
    source: Literal["config", "model_file", "load_geometry"]
    """config: no model file; model_file: the config's, put in force at start; load_geometry:
    the API's."""
    board_ids: list[str] | None
    """The boards the file was measured on, board 0 first (null: it records none)."""


class SensorCalibrationInForce(BaseModel):
    """The SoftPot calibration the loops measure with (get_status ``sensor_calibration``)."""

    model_config = _MODEL
    path: str | None
    """The calibration file (null: the nominal linear mapping)."""
    source: Literal["nominal", "calibration_file", "load_calibration"]
    """nominal: no file; calibration_file: the config's axes.calibration_file; load_calibration:
    the API's."""
    board_ids: list[str] | None
    """The boards the file was measured on, board 0 first (null: it records none)."""


class Status(BaseModel):
    """Everything ``get_status`` reports."""

    model_config = _MODEL
    link: LinkStatus
    board: BoardStatus | None
    axes: list[AxisStatus]
    moving: bool
    mode: str
    estopped: bool
    estop_button: bool = False
    """The board's hardware e-stop button is pressed now (protocol.md §1.5 rule 6)."""
    fault: FaultStatus | None
    arcs: list[ArcStatus] | None
    tip_position_m: list[float] | None
    errors: list[ErrorEntry]
    loop: LoopStatus
    timing: TimingStatus
    last_move: MoveStatus | None
    realtime: RealtimeStatus
    subscribers: int
    trajectory: dict[str, Any] | None = None
    """Progress of the running (or last) trajectory: point index, tracking error per axis."""
    motion: MotionStatus | None = None
    """Chatter counters of the loops."""
    boards: list[BoardEntry] | None = None
    """Every board of the robot, board 0 (the primary) first (protocol.md §2.9)."""
    model: ModelInForce | None = None
    """The robot model in force and the file it came from."""
    sensor_calibration: SensorCalibrationInForce | None = None
    """The SoftPot calibration in force and the file it came from."""
    calibration_mismatch: str | None = None
    """Why a calibration in force is not the connected boards' (motion is REJECTED until it
    is replaced), or null."""


class TelemetrySnapshot(BaseModel):
    """The compact view streamed to subscribers (``telemetry`` notification)."""

    model_config = _MODEL
    board_time_us: int | None
    moving: bool
    estopped: bool
    link_state: str
    estop_button: bool = False
    """The board's hardware e-stop button is pressed now."""
    measured_mm: list[float | None]
    target_mm: list[float | None]
    duty: list[int | None]
    tip_position_m: list[float] | None
    fault: str | None = None
    """Cause of the latched safety fault (all axes stopped until reset), if any."""
    fault_axis: int | None = None
    trajectory: dict[str, Any] | None = None
    """Progress of the running trajectory, if any."""
