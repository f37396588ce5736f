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

The robot is either ``robot_file`` (a robot description, ``examples/robots/*.toml``: any
number of segments and cables, each cable's actuator map) or, without it, today's
two-segment, six-cable robot of the ``[geometry]`` table with ``[axes]`` and
``safety.end_stop_margin_mm`` (converted by :func:`cablectl.robot.description_from_geometry`;
old files keep working). :meth:`DaemonConfig.robot` is that one description: the axis
count, the actuator map, the board's channels and the target checks all come from it.
``model_file`` (beside ``robot_file``; relative paths of both are the config file's) names a
model calibration the daemon puts in force at start, through the checks of ``load_geometry``
(:meth:`cablectl.daemon.controller.Controller.checked_model`).
"""

from __future__ import annotations

import math
import os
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
from cablectl.daemon.wiring import CableConfig, Wiring
from cablectl.errors import ConfigError
from cablectl.kinematics import DEFAULT_ARC_LENGTH_TOLERANCE_M, RobotGeometry
from cablectl.protocol import ADC_MAX, DEFAULT_BAUD
from cablectl.robot.description import RobotDescription
from cablectl.robot.kinematics import routed_model
from cablectl.robot.legacy import description_from_geometry

_FROZEN = ConfigDict(frozen=True, extra="forbid")
AXES = 6


class LinkConfig(BaseModel):
    """The serial link to the board."""

    model_config = _FROZEN

    port: str | None = Field(
        default=None,
        description="Serial device path (e.g. /dev/ttyACM0 or a udev symlink) of board 0; "
        "omitted: find the one board by USB VID/PID.",
    )
    ports: tuple[str, ...] | None = Field(
        default=None,
        min_length=1,
        max_length=16,
        description="One serial device path per board, board 0 first (the robot "
        "description's actuator.board numbers them); omitted: port is board 0's, and a robot "
        "of one board needs nothing more.",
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
        "acted on, ms; omitted: two sample periods. With several boards also the most another "
        "board's newest sample may precede the primary's (board 0's) on the common time base.",
    )

    @model_validator(mode="after")
    def _one_board_0(self) -> LinkConfig:
        if self.port is not None and self.ports is not None and self.ports[0] != self.port:
            raise ValueError(
                f"port ({self.port}) and ports[0] ({self.ports[0]}) both name board 0: give one"
            )
        if self.ports is not None:
            twice = sorted({p for p in self.ports if self.ports.count(p) > 1})
            if twice:
                raise ValueError(f"ports names {', '.join(twice)} for more than one board")
        return self

    def port_of(self, board: int) -> str | None:
        """Board ``board``'s device path (None: board 0 found by USB VID/PID)."""
        if self.ports is not None:
            return self.ports[board] if board < len(self.ports) else None
        return self.port if board == 0 else None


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

    robot_file: str | None = Field(
        default=None,
        description="Robot description (TOML, examples/robots/): segments, cables and their "
        "actuator maps; omitted: today's two-segment robot from [geometry] and [axes].",
    )
    model_file: str | None = Field(
        default=None,
        description="Model calibration put in force at start (the file `cablectl calibrate "
        "model` writes, with --full its tip correction: a geometry TOML for today's "
        "two-segment robot, a robot description TOML with a robot_file), checked as "
        "load_geometry checks it: a bad or mismatching file stops the daemon from starting; "
        "omitted: the config's own geometry table or robot_file as written. A relative path "
        "is the config file's directory's.",
    )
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
        if config.robot_file is not None:
            clash = [k for k in ("geometry",) if k in data] + [
                f"axes.{k}" for k in ("zero_mm", "sign") if k in data.get("axes", {})
            ]
            if clash:
                raise ConfigError(
                    f"{source}: robot_file describes the robot; {', '.join(clash)} would "
                    "describe it a second time: move them into the robot file (its segments "
                    "and its cables' actuator maps) and leave them out here"
                )
        base = Path(source).parent if source != "<string>" else Path.cwd()
        for key in ("robot_file", "model_file"):  # relative to the config file
            name = getattr(config, key)
            if name and not Path(name).is_absolute():
                config = config.model_copy(update={key: str(base / name)})
        return config.synced()

    def synced(self) -> DaemonConfig:
        """Make the loop's rate match the board's, its axes the robot's cables, and its target
        range the actuators' usable travel."""
        robot = self.robot()
        boards = robot.board_count
        if self.link.ports is not None and len(self.link.ports) != boards:
            raise ConfigError(
                f"link.ports names {len(self.link.ports)} ports but robot {robot.name!r} is "
                f"wired to {boards} board(s)"
            )
        Wiring.of(robot)  # its limits, at load (not in the real-time process at start-up)
        usable = [c.actuator.usable_mm for c in robot.cables]
        update: dict[str, Any] = {
            "sample_rate_hz": float(self.board.sample_rate_hz),
            "position_min_mm": min(lo for lo, _ in usable),
            "position_max_mm": max(hi for _, hi in usable),
        }
        if len(self.control.duty_sign) != robot.cable_count:
            if "duty_sign" in self.control.model_fields_set:
                raise ConfigError(
                    f"control.duty_sign has {len(self.control.duty_sign)} entries but the robot "
                    f"{robot.name!r} has {robot.cable_count} cables: give one per cable"
                )
            update["duty_sign"] = (1,) * robot.cable_count
        if all(getattr(self.control, k) == v for k, v in update.items()):
            return self
        control = ControlConfig.model_validate({**self.control.model_dump(), **update})
        return self.model_copy(update={"control": control})

    def require_ports(self) -> DaemonConfig:
        """Check that every board of the robot has a port (a daemon about to start); return
        the config. (Not checked at load: ``cablectl daemon --port A --port B`` comes later.)"""
        robot = self.robot()
        boards = robot.board_count
        missing = [b for b in range(boards) if self.link.port_of(b) is None]
        if boards > 1 and missing:
            raise ConfigError(
                f"robot {robot.name!r} is wired to {boards} boards: link.ports needs one "
                f"serial device per board (board 0 first); none for board(s) {missing}"
            )
        # two names (a udev symlink and its tty) for one device would have two links drive it
        seen: dict[str, int] = {}
        for b in range(boards):
            port = self.link.port_of(b)
            if port is None:
                continue
            device = os.path.realpath(port)
            if device in seen:
                raise ConfigError(
                    f"boards {seen[device]} and {b} are both on {device} "
                    f"({self.link.port_of(seen[device])}, {port}): one device per board"
                )
            seen[device] = b
        return self

    def robot(self) -> RobotDescription:
        """The robot this daemon drives: ``robot_file``, or the legacy tables converted.

        The legacy conversion takes the ``[geometry]`` table's segments, holes and offsets,
        ``axes.zero_mm``/``axes.sign`` per cable, the geometry's stroke and
        ``safety.end_stop_margin_mm`` as every actuator's end-stop margin.
        """
        if self.robot_file is not None:
            return RobotDescription.from_toml(self.robot_file)
        return _legacy_robot(
            self.geometry, self.axes.zero_mm, self.axes.sign, self.safety.end_stop_margin_mm
        )

    @property
    def axis_count(self) -> int:
        """How many axes (cables, actuators) the loops drive."""
        return len(self.control.duty_sign)

    def to_toml(self) -> str:
        """Serialise; an unset (None) field, which TOML cannot hold, as a commented-out line.

        ``cablectl daemon --print-config`` prints this: every setting appears, the unset ones
        (``link.port``, ``link.max_sample_age_ms``, ``axes.calibration_file``, …) as
        ``# name = …`` with what leaving them unset means, in their own table.
        """
        data = self.model_dump(mode="json", exclude_none=True)
        if self.robot_file is not None:
            # the robot file describes the robot: these tables would describe it again
            data.pop("geometry", None)
            for key in ("zero_mm", "sign"):
                data.get("axes", {}).pop(key, None)
        text = tomli_w.dumps(data)
        unset: dict[str, list[str]] = {}
        _unset_fields(self, "", unset)
        if self.robot_file is not None:
            unset = {k: v for k, v in unset.items() if not k.startswith("geometry")}
            unset["axes"] = [
                line for line in unset.get("axes", []) if not line.startswith("# zero_mm")
            ]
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
        """The longest actuator travel's end, mm (from the robot's actuator maps)."""
        return max(c.actuator.min_mm + c.actuator.stroke_mm for c in self.robot().cables)

    def axis_map(self, robot: RobotDescription | None = None) -> AxisMap:
        """Cable length ↔ actuator position per axis, from the robot's actuator maps."""
        return axis_map_of(robot or self.robot())

    def calibration(self) -> Calibration:
        """The SoftPot calibration: from the file if configured, else nominal."""
        if self.axes.calibration_file is None:
            return Calibration.nominal(self.axis_count)
        calibration = Calibration.load(self.axes.calibration_file)
        if len(calibration.axes) != self.axis_count:
            raise ConfigError(
                f"{self.axes.calibration_file}: a calibration of {len(calibration.axes)} axes, "
                f"but the robot has {self.axis_count}"
            )
        return calibration

    def board_config(self, calibration: Calibration) -> CableConfig:
        """The boards' CONFIG in cable order, soft limits converted to raw units (each
        board's message: :meth:`~cablectl.daemon.wiring.Wiring.board_config`)."""
        b = self.board
        soft_min: list[int] = []
        soft_max: list[int] = []
        cables = self.robot().cables
        for axis, cable in zip(calibration.axes, cables, strict=True):
            travel = cable.actuator
            lo_mm = travel.min_mm + b.soft_limit_margin_mm
            hi_mm = travel.min_mm + travel.stroke_mm - b.soft_limit_margin_mm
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
        return CableConfig(
            sample_rate_hz=b.sample_rate_hz,
            oversample=b.oversample,
            watchdog_ms=b.watchdog_ms,
            rail_low=b.rail_low,
            rail_high=b.rail_high,
            soft_min=tuple(soft_min),
            soft_max=tuple(soft_max),
            invert_mask=invert,
        )


def axis_map_of(robot: RobotDescription) -> AxisMap:
    """The control core's :class:`AxisMap` of a robot: its actuator maps, nothing else."""
    zero_lengths_mm = (routed_model(robot).zero_lengths_m * 1e3).tolist()
    axes = []
    for cable, rest_mm in zip(robot.cables, zero_lengths_mm, strict=True):
        a = cable.actuator
        lo, hi = a.usable_mm
        axes.append(
            AxisGeometry(
                rest_length_mm=rest_mm,
                zero_mm=a.zero_mm,
                sign=a.sign,
                stroke_min_mm=lo,
                stroke_max_mm=hi,
            )
        )
    return AxisMap(axes=tuple(axes))


def _legacy_robot(
    geometry: RobotGeometry,
    zero_mm: tuple[float, ...] | None,
    sign: tuple[Literal[1, -1], ...],
    end_stop_margin_mm: float,
) -> RobotDescription:
    """Today's robot from the ``[geometry]``/``[axes]`` tables (old configs keep working)."""
    robot = description_from_geometry(geometry, end_stop_margin_mm=end_stop_margin_mm)
    if zero_mm is None and all(s == 1 for s in sign):
        return robot
    data = robot.model_dump()
    for i, cable in enumerate(data["cables"]):
        if zero_mm is not None:
            cable["actuator"]["zero_mm"] = zero_mm[i]
        cable["actuator"]["sign"] = sign[i]
    try:
        return RobotDescription.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"[axes] does not fit the geometry's stroke: {exc}") from exc


def _unset_fields(model: BaseModel, table: str, out: dict[str, list[str]]) -> None:
    """Collect ``# name = ...  # description`` lines of the None fields, by TOML table."""
    for name, info in type(model).model_fields.items():
        value = getattr(model, name)
        path = f"{table}.{name}" if table else name
        if isinstance(value, BaseModel):
            _unset_fields(value, path, out)
        elif value is None:
            about = " ".join((info.description or "").split())
            out.setdefault(table, []).append(f"# {name} = ...  # unset: {about}")
