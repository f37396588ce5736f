"""The daemon's configuration: one TOML file, validated by pydantic, every field documented.

Example (every table and field is optional; omitted ones take the defaults shown by
``cablectl daemon --print-config``)::

    [link]
    port = "/dev/cablectl-board"    # omit to find the board by USB VID/PID

    [api]
    socket = "/run/cablectl/cablectl.sock"

    [control.gains]
    kp = 600.0

    [axes]
    zero_mm = [75.0, 75.0, 75.0, 75.0, 75.0, 75.0]
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import tomli_w
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    ValidationError,
    model_validator,
)

from cablectl.control import AxisGeometry, AxisMap, Calibration, ControlConfig
from cablectl.control.monitor import MonitorConfig
from cablectl.errors import ConfigError
from cablectl.kinematics import DEFAULT_ARC_LENGTH_TOLERANCE_M, RobotGeometry
from cablectl.protocol import ADC_MAX, DEFAULT_BAUD, BoardConfig

_FROZEN = ConfigDict(frozen=True, extra="forbid")
AXES = 6


class LinkConfig(BaseModel):
    """The serial link to the board."""

    model_config = _FROZEN

    port: str | None = Field(
        default=None,
        description="Serial device path (e.g. /dev/ttyACM0 or a udev symlink); "
        "omitted: find the one board by USB VID/PID.",
    )
    baudrate: int = Field(default=DEFAULT_BAUD, gt=0, description="Baud rate (protocol.md §1.1).")
    handshake_timeout_s: float = Field(
        default=5.0, gt=0, description="Give up a connection attempt after this long, s."
    )
    telemetry_timeout_s: float = Field(
        default=0.5, gt=0, description="No telemetry for this long means the link is lost, s."
    )
    backoff_min_s: float = Field(default=0.2, gt=0, description="First reconnect delay, s.")
    backoff_max_s: float = Field(default=5.0, gt=0, description="Longest reconnect delay, s.")
    max_sample_age_ms: float | None = Field(
        default=None,
        gt=0,
        description="A sample older than this (from its instant on the board clock) is never "
        "acted on, ms; omitted: two sample periods.",
    )


class RealtimeConfig(BaseModel):
    """The real-time process (board link and loops) and its priority over the API process."""

    model_config = _FROZEN

    nice: int | None = Field(
        default=None,
        ge=-20,
        le=19,
        description="Niceness of the real-time process; omitted: inherit the service's "
        "(the unit runs it at Nice=-10).",
    )
    sched_fifo_priority: int | None = Field(
        default=None,
        ge=1,
        le=99,
        description="Run the real-time process SCHED_FIFO at this priority (needs "
        "CAP_SYS_NICE); omitted: the normal scheduler.",
    )
    cpu: int | None = Field(
        default=None, ge=0, description="Pin the real-time process to this CPU; omitted: any."
    )
    api_nice_offset: int = Field(
        default=10,
        ge=0,
        le=39,
        description="Once the real-time process runs, the API process lowers its own "
        "priority by this many nice levels, so that clients never take CPU from the loops.",
    )
    start_timeout_s: float = Field(
        default=30.0, gt=0, description="The real-time process must be up within this, s."
    )


class BoardSettings(BaseModel):
    """What the daemon configures on the board at every connect (CONFIG, protocol.md §1.4)."""

    model_config = _FROZEN

    sample_rate_hz: int = Field(
        default=200, ge=10, le=500, description="Telemetry rate = control rate, Hz."
    )
    oversample: int = Field(default=4, ge=1, le=16, description="ADC conversions per reading.")
    watchdog_ms: int = Field(
        default=100, ge=20, le=2000, description="Board stops the motors after this silence, ms."
    )
    rail_low: int = Field(default=64, ge=0, description="Raw reading at/below = sensor fault.")
    rail_high: int = Field(
        default=16304, le=ADC_MAX, description="Raw reading at/above = sensor fault."
    )
    soft_limit_margin_mm: float = Field(
        default=1.0,
        ge=-20,
        description="The board's soft limits sit this far inside each end of the (calibrated) "
        "actuator stroke, mm: the board refuses drive past them before an end stop is hit "
        "(negative: outside the stroke, only for the hardstops calibration).",
    )


def _parse_file_mode(value: Any) -> Any:
    """A file mode as people write it: the string "0660" (octal, as chmod takes it) or an int."""
    if isinstance(value, str):
        text = value.strip().lower().removeprefix("0o")
        if not text or any(c not in "01234567" for c in text):
            raise ValueError(f'file mode {value!r} is not an octal number like "0660"')
        return int(text, 8)
    return value


#: A permission mode: read from "0660" (octal string) or an int (TOML 0o660), written "0660".
FileMode = Annotated[
    int,
    BeforeValidator(_parse_file_mode),
    Field(ge=0, le=0o7777),
    PlainSerializer(lambda mode: f"{mode:04o}", return_type=str, when_used="json"),
]


class ApiConfig(BaseModel):
    """The local socket API."""

    model_config = _FROZEN

    socket: str = Field(
        default="/run/cablectl/cablectl.sock",
        description="Unix socket path of the API; the real-time process's stop socket is "
        "beside it, named with .stop before the suffix (cablectl.stop.sock).",
    )
    socket_mode: FileMode = Field(
        default=0o660,
        description='File mode of the socket, octal as for chmod: "0660" (or the TOML int 0o660).',
    )
    max_line_bytes: int = Field(
        default=65536, ge=256, description="Longest request line accepted, bytes."
    )
    max_subscribe_hz: float = Field(
        default=100.0, gt=0, description="Highest telemetry rate one subscriber may ask for, Hz."
    )


class AxesConfig(BaseModel):
    """How each actuator relates to its cable (L = L_rest − sign·(p − zero))."""

    model_config = _FROZEN

    zero_mm: tuple[float, ...] | None = Field(
        default=None,
        min_length=AXES,
        max_length=AXES,
        description="Actuator position at the straight rest shape, per axis, mm; "
        "omitted: geometry.zero_position_m (mid-stroke) for every axis.",
    )
    sign: tuple[Literal[1, -1], ...] = Field(
        default=(1, 1, 1, 1, 1, 1),
        min_length=AXES,
        max_length=AXES,
        description="+1: a higher position pulls the cable in; -1: mounted the other way round.",
    )
    calibration_file: str | None = Field(
        default=None,
        description="SoftPot calibration (TOML, see cablectl.control.calibration); "
        "omitted: the nominal linear mapping.",
    )


class LimitsConfig(BaseModel):
    """Checks applied to every target before the robot moves."""

    model_config = _FROZEN

    arc_length_tolerance_mm: float = Field(
        default=DEFAULT_ARC_LENGTH_TOLERANCE_M * 1e3,
        gt=0,
        description="Cable lengths whose implied backbone length differs from the rest length "
        "by more than this are refused: the backbone is inextensible, mm.",
    )


class SafetyConfig(BaseModel):
    """What a fault stops, and the bands of the per-axis monitor."""

    model_config = _FROZEN

    end_stop_margin_mm: float = Field(
        default=2.0,
        ge=0,
        description="Targets closer than this to either end of an actuator's stroke are "
        "refused (OUT_OF_RANGE), mm; at least the board's soft-limit margin plus its "
        "hysteresis, so that a target never sits on a soft limit.",
    )
    monitor: MonitorConfig = Field(
        default_factory=MonitorConfig, description="Stall, slip, tracking and effort bands."
    )
    repeat_command_ms: float | None = Field(
        default=None,
        gt=0,
        description="On a lossy link, re-send the last MOTOR when none went out for this long, "
        "ms, so that lost frames do not trip the board's 100 ms watchdog (a silent host still "
        "stops in 100 ms: it sends nothing); omitted: 1.5 sample periods.",
    )
    repeat_hold_ms: float = Field(
        default=150.0,
        gt=0,
        description="Re-send the last command unchanged while the sample it came from is "
        "younger than this, ms.",
    )
    repeat_fade_ms: float = Field(
        default=400.0,
        gt=0,
        description="Past repeat_hold_ms the re-sent duties fade linearly to zero at this "
        "sample age, ms, then zero is sent until a fresh sample arrives. Blind travel is "
        "bounded: at most 1.6 mm at 5.7 mm/s with the defaults.",
    )

    @model_validator(mode="after")
    def _check_repeat(self) -> SafetyConfig:
        if not self.repeat_hold_ms < self.repeat_fade_ms:
            raise ValueError("repeat_hold_ms must be below repeat_fade_ms")
        return self


class LoggingConfig(BaseModel):
    """Log output (structlog)."""

    model_config = _FROZEN

    json_output: bool | None = Field(
        default=None, description="JSON lines (journald); omitted: JSON unless on a terminal."
    )
    level: Literal["debug", "info", "warning", "error"] = Field(
        default="info", description="Lowest level logged."
    )


class DaemonConfig(BaseModel):
    """The whole daemon configuration (``cablectl daemon --config FILE``)."""

    model_config = _FROZEN

    link: LinkConfig = Field(default_factory=LinkConfig, description="Serial link.")
    realtime: RealtimeConfig = Field(
        default_factory=RealtimeConfig, description="The real-time process."
    )
    board: BoardSettings = Field(default_factory=BoardSettings, description="Board CONFIG.")
    api: ApiConfig = Field(default_factory=ApiConfig, description="Socket API.")
    control: ControlConfig = Field(
        # A gap in the samples is bridged by repeated commands (safety.repeat_*): re-plan
        # only after a gap the board's watchdog has certainly stopped the motors in.
        default_factory=lambda: ControlConfig(replan_gap_s=0.25),
        description="Position loops.",
    )
    axes: AxesConfig = Field(default_factory=AxesConfig, description="Actuators and sensors.")
    geometry: RobotGeometry = Field(default_factory=RobotGeometry, description="Robot geometry.")
    limits: LimitsConfig = Field(default_factory=LimitsConfig, description="Target checks.")
    safety: SafetyConfig = Field(
        default_factory=SafetyConfig, description="Fault detection and what it stops."
    )
    logging: LoggingConfig = Field(default_factory=LoggingConfig, description="Logging.")

    @classmethod
    def load(cls, path: str | Path) -> DaemonConfig:
        """Read and validate a TOML file; raise ``ConfigError`` naming the bad fields."""
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read config {path}: {exc}") from exc
        return cls.from_toml(text, source=str(path))

    @classmethod
    def from_toml(cls, text: str, *, source: str = "<string>") -> DaemonConfig:
        """Parse and validate TOML text."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{source}: not valid TOML: {exc}") from exc
        try:
            config = cls.model_validate(data)
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
            )
            raise ConfigError(f"{source}: invalid config: {problems}") from exc
        return config.synced()

    def synced(self) -> DaemonConfig:
        """Make the loop's rate match the board's, and its target range the stroke's margins."""
        rate = float(self.board.sample_rate_hz)
        margin = self.safety.end_stop_margin_mm
        update = {
            "sample_rate_hz": rate,
            "position_min_mm": margin,
            "position_max_mm": self.stroke_mm - margin,
        }
        if all(getattr(self.control, k) == v for k, v in update.items()):
            return self
        control = self.control.model_copy(update=update)
        return self.model_copy(update={"control": control})

    def to_toml(self) -> str:
        """Serialise; an unset (None) field, which TOML cannot hold, as a commented-out line.

        ``cablectl daemon --print-config`` prints this: every setting appears, the unset ones
        (``link.port``, ``link.max_sample_age_ms``, ``axes.calibration_file``, …) as
        ``# name = …`` with what leaving them unset means, in their own table.
        """
        text = tomli_w.dumps(self.model_dump(mode="json", exclude_none=True))
        unset: dict[str, list[str]] = {}
        _unset_fields(self, "", unset)
        lines = [
            "# The configuration in force. A line '# name = ...' is a setting left unset (TOML",
            "# has no null): what that means follows it; set it by writing the line without '#'.",
            "",
        ]
        table = ""
        for line in text.splitlines():
            header = line.startswith("[") and not line.startswith("[[")
            if header:
                at = len(lines) - 1 if lines and not lines[-1] else len(lines)
                lines[at:at] = unset.pop(table, [])  # before the blank line that ends it
                table = line.strip("[]")
            lines.append(line)
        lines.extend(unset.pop(table, []))
        for name, comments in unset.items():  # tables with nothing set at all
            lines.extend(["", f"[{name}]", *comments])
        return "\n".join(lines) + "\n"

    # -- derived objects -------------------------------------------------------------------

    @property
    def repeat_command_s(self) -> float:
        """When to re-send the last command, s (default: 1.5 sample periods)."""
        if self.safety.repeat_command_ms is not None:
            return self.safety.repeat_command_ms * 1e-3
        return 1.5 / self.board.sample_rate_hz

    @property
    def max_sample_age_s(self) -> float:
        """Oldest sample the loops act on, s (default: two sample periods)."""
        if self.link.max_sample_age_ms is not None:
            return self.link.max_sample_age_ms * 1e-3
        return 2.0 / self.board.sample_rate_hz

    @property
    def stroke_mm(self) -> float:
        """Actuator stroke, mm (from the geometry)."""
        return self.geometry.stroke_m * 1e3

    def axis_map(self) -> AxisMap:
        """Cable length ↔ actuator position per axis, rest lengths from the geometry."""
        ga = self.geometry.arrays
        rest_mm = ((ga.rest_lengths_m + ga.length_offsets_m) * 1e3).tolist()
        zero_mm = self.axes.zero_mm or (self.geometry.zero_position_m * 1e3,) * AXES
        margin = self.safety.end_stop_margin_mm
        return AxisMap(
            axes=tuple(
                AxisGeometry(
                    rest_length_mm=rest_mm[i],
                    zero_mm=zero_mm[i],
                    sign=self.axes.sign[i],
                    stroke_min_mm=margin,
                    stroke_max_mm=self.stroke_mm - margin,
                )
                for i in range(AXES)
            )
        )

    def calibration(self) -> Calibration:
        """The SoftPot calibration: from the file if configured, else nominal."""
        if self.axes.calibration_file is None:
            return Calibration.nominal()
        return Calibration.load(self.axes.calibration_file)

    def board_config(self, calibration: Calibration) -> BoardConfig:
        """The CONFIG message for the board, soft limits converted to raw units."""
        b = self.board
        lo_mm = b.soft_limit_margin_mm
        hi_mm = self.stroke_mm - b.soft_limit_margin_mm
        soft_min: list[int] = []
        soft_max: list[int] = []
        for axis in calibration.axes:
            a, z = axis.mm_to_raw(lo_mm), axis.mm_to_raw(hi_mm)
            low, high = sorted((a, z))
            soft_min.append(max(0, min(ADC_MAX - 1, math.floor(low))))
            soft_max.append(max(1, min(ADC_MAX, math.ceil(high))))
        invert = 0
        for i, axis in enumerate(calibration.axes):
            # Positive duty raises the position when duty_sign is +1; the reading rises with
            # the position when the calibration is increasing. Tell the board where they differ.
            raises_reading = (self.control.duty_sign[i] > 0) == axis.increasing
            if not raises_reading:
                invert |= 1 << i
        return BoardConfig(
            sample_rate_hz=b.sample_rate_hz,
            oversample=b.oversample,
            watchdog_ms=b.watchdog_ms,
            rail_low=b.rail_low,
            rail_high=b.rail_high,
            soft_min=tuple(soft_min),
            soft_max=tuple(soft_max),
            invert_mask=invert,
        )


def _unset_fields(model: BaseModel, table: str, out: dict[str, list[str]]) -> None:
    """Collect ``# name = ...  # description`` lines of the None fields, by TOML table."""
    for name, info in type(model).model_fields.items():
        value = getattr(model, name)
        path = f"{table}.{name}" if table else name
        if isinstance(value, BaseModel):
            _unset_fields(value, path, out)
        elif value is None and table:
            about = " ".join((info.description or "").split())
            out.setdefault(table, []).append(f"# {name} = ...  # unset: {about}")
