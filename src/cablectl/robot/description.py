"""The robot and hardware description: N segments, routed cables, actuator maps (pydantic).

One frozen model, loaded from TOML, says everything about a robot that the software needs:

* ``[[segments]]``, base first (1 to 5): rest length, sections (``"continuous"`` for a
  continuous backbone), bend limit, and as metadata the material and diameter;
* ``[[cables]]``: which segment the cable ends on (``ends_on_segment``, 1-based; it passes
  through every segment below it), its hole in each segment's discs (``route``: one
  ``{radius_m, angle_rad | angle_deg}`` per segment from the base up to the one it ends on,
  the angle measured in that segment's no-twist frame), an optional length offset, and its
  ``[cables.actuator]``: board, channel, sign, zero, stroke and end-stop margin (mm);
* optional ``[[boards]]``, board 0 first: the hardware the actuators are wired to (``model``
  ``"uno"``, 6 channels; ``"mega2560"``, 12; ``"model"``, the emulator's model board of
  ``channels`` channels) and, for the emulator, its clock's offset and drift; omitted: one
  model board per ``board`` number the cables name, with as many channels as they use;
* optional ``[mechanics]``: what a calibration from motion capture adds beyond the geometry
  (base pose of the tracker frame, the marker offset, the model and every parameter its
  forward model needs: per-cable gain, hysteresis, release gain, slack; per-segment terms;
  the residual bend correction's weights), so that a fitted file alone reproduces the fit.

Actuator convention: position ``p = zero_mm + sign * 1000 * (L_zero - L)`` with ``L_zero`` the
cable's actuator-side length at the straight shape (rest length plus ``length_offset_m``): with
``sign = +1`` a higher position pulls the cable in (today's robot), with ``sign = -1`` a pull is
negative (the FTDCR recordings).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cablectl.errors import ConfigError

__all__ = [
    "BOARD_MODELS",
    "MAX_SEGMENTS",
    "MODEL_BASES",
    "MODEL_OPTIONS",
    "RESIDUAL_GROUPS",
    "ActuatorMap",
    "BoardSpec",
    "CableHole",
    "CableMechanics",
    "CableSpec",
    "Mechanics",
    "RobotDescription",
    "SegmentSpec",
    "parse_model",
]

MAX_SEGMENTS = 5
_DEG = math.pi / 180.0
_FROZEN = ConfigDict(frozen=True, extra="forbid")


def _deg_to_rad(data: Any, deg_key: str, rad_key: str) -> Any:
    """Replace ``deg_key`` by ``rad_key`` in a dict (refusing both); anything else unchanged."""
    if not isinstance(data, dict) or deg_key not in data:
        return data
    data = dict(data)
    if rad_key in data:
        raise ValueError(f"give {deg_key} or {rad_key}, not both")
    value = data.pop(deg_key)
    if isinstance(value, list | tuple):
        data[rad_key] = [float(v) * _DEG for v in value]
    else:
        data[rad_key] = float(value) * _DEG
    return data


class SegmentSpec(BaseModel):
    """One segment: rest length, sections, bend limit; material and diameter as metadata."""

    model_config = _FROZEN

    rest_length_m: float = Field(gt=0.0, le=10.0, description="backbone arc length")
    sections: int | None = Field(
        default=None, ge=1, le=1000, description="n sections (n + 1 discs); None = continuous"
    )
    max_bend_rad: float = Field(default=120.0 * _DEG, gt=0.0, le=2.0 * math.pi)
    material: str = Field(default="", description="metadata only")
    diameter_m: float | None = Field(default=None, gt=0.0, description="metadata only")

    @model_validator(mode="before")
    @classmethod
    def _accept_degrees(cls, data: Any) -> Any:
        data = _deg_to_rad(data, "max_bend_deg", "max_bend_rad")
        if isinstance(data, dict) and data.get("sections") == "continuous":
            data = {**data, "sections": None}
        return data


class CableHole(BaseModel):
    """Where a cable passes the discs of one segment: radius and angle in its frame."""

    model_config = _FROZEN

    radius_m: float = Field(ge=0.0, le=1.0, description="0 = a central channel")
    angle_rad: float = Field(default=0.0, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _accept_degrees(cls, data: Any) -> Any:
        return _deg_to_rad(data, "angle_deg", "angle_rad")

    @property
    def xy_m(self) -> tuple[float, float]:
        """Hole position ``(x, y)`` in the segment's disc frame, m."""
        return self.radius_m * math.cos(self.angle_rad), self.radius_m * math.sin(self.angle_rad)


class ActuatorMap(BaseModel):
    """How a cable's actuator is wired and where its travel lies (mm at the edge)."""

    model_config = _FROZEN

    board: int = Field(default=0, ge=0, le=15)
    channel: int = Field(ge=0, le=63)
    sign: Literal[-1, 1] = 1
    zero_mm: float = Field(default=0.0, allow_inf_nan=False, description="straight shape")
    min_mm: float = Field(default=0.0, allow_inf_nan=False, description="travel start")
    stroke_mm: float = Field(gt=0.0, le=10_000.0, description="travel from min_mm")
    end_stop_margin_mm: float = Field(default=0.0, ge=0.0)
    column: str | None = Field(
        default=None, description="this actuator's column in a recording (e.g. servo_4_mm)"
    )

    @model_validator(mode="after")
    def _zero_inside_travel(self) -> ActuatorMap:
        low = self.min_mm + self.end_stop_margin_mm
        high = self.min_mm + self.stroke_mm - self.end_stop_margin_mm
        if not low <= self.zero_mm <= high:
            raise ValueError(
                f"zero_mm {self.zero_mm} is outside the usable travel [{low}, {high}] mm "
                "(min_mm + end_stop_margin_mm ... min_mm + stroke_mm - end_stop_margin_mm)"
            )
        return self

    @property
    def usable_mm(self) -> tuple[float, float]:
        """Lowest and highest position a target may ask for, mm."""
        return (
            self.min_mm + self.end_stop_margin_mm,
            self.min_mm + self.stroke_mm - self.end_stop_margin_mm,
        )


BOARD_MODELS: dict[str, int | None] = {"uno": 6, "mega2560": 12, "model": None}
"""Board models and their channel counts (None: as many as ``channels`` says)."""


class BoardSpec(BaseModel):
    """One board of the robot: its model, channel count and (emulator) clock error."""

    model_config = _FROZEN

    model: Literal["uno", "mega2560", "model"] = "model"
    channels: int | None = Field(
        default=None, ge=1, le=16, description="the model's count if omitted (uno 6, mega 12)"
    )
    name: str = Field(default="", description="metadata: e.g. the board's udev name")
    clock_offset_us: int = Field(
        default=0, ge=0, lt=2**32, description="emulator only: micros() at its sketch start"
    )
    clock_ppm: float = Field(
        default=0.0, gt=-1e4, lt=1e4, description="emulator only: its clock's rate error, ppm"
    )

    @model_validator(mode="after")
    def _channels_of_model(self) -> BoardSpec:
        fixed = BOARD_MODELS[self.model]
        if fixed is None and self.channels is None:
            raise ValueError('a "model" board needs its channel count (channels = N)')
        if fixed is not None and self.channels not in (None, fixed):
            raise ValueError(f"an {self.model} has {fixed} channels, not {self.channels}")
        return self

    @property
    def channel_count(self) -> int:
        """How many channels the board has."""
        count = BOARD_MODELS[self.model] if self.channels is None else self.channels
        assert count is not None  # checked by the validator
        return count


class CableSpec(BaseModel):
    """One cable: the segment it ends on, its holes in every segment it passes, its actuator."""

    model_config = _FROZEN

    name: str = Field(min_length=1)
    ends_on_segment: int = Field(ge=1, le=MAX_SEGMENTS, description="1-based, base = 1")
    route: tuple[CableHole, ...] = Field(
        min_length=1, description="one hole per segment, base first, up to ends_on_segment"
    )
    length_offset_m: float = Field(
        default=0.0, ge=-0.05, le=0.05, description="length at the zero position minus nominal"
    )
    actuator: ActuatorMap

    @model_validator(mode="after")
    def _route_matches_end(self) -> CableSpec:
        if len(self.route) != self.ends_on_segment:
            raise ValueError(
                f"cable {self.name!r} ends on segment {self.ends_on_segment} and so needs "
                f"{self.ends_on_segment} route entries (one per segment it passes), got "
                f"{len(self.route)}"
            )
        return self


MODEL_BASES = ("cc", "cc-inextensible", "cc-cable", "linear", "statics")
"""How a calibrated description turns actuator positions into a shape (calibration/mocap.py)."""
MODEL_OPTIONS = (
    "routing",
    "coupling",
    "friction",
    "gravity",
    "twist",
    "links",
    "hysteresis",
    "slack",
    "release",
    "bendplay",
    "residual",
    "memory",
    "bendmemory",
    "capstan",
    "loadrelease",
    "creep",
)
"""What may be added to a model base, joined by ``+`` (``cc-cable+hysteresis``); from
``slack`` on the options of the motion-capture calibration, whose run-time parameters are
the ``[mechanics]`` fields named after them (calibration/mocap.py)."""
RESIDUAL_GROUPS = ("memory", "bendmemory", "capstan", "loadrelease", "creep")
"""Options that add features to the ``residual`` bend correction (they need ``residual``)."""


def parse_model(name: str) -> tuple[str, frozenset[str]]:
    """Split ``base+option+...`` into the base and the options; ``ValueError`` if unknown."""
    base, *options = name.split("+")
    if base not in MODEL_BASES:
        raise ValueError(f"unknown model base {base!r}; one of {', '.join(MODEL_BASES)}")
    unknown = [o for o in options if o not in MODEL_OPTIONS]
    if unknown or len(set(options)) != len(options):
        raise ValueError(
            f"model options must be distinct, from {', '.join(MODEL_OPTIONS)}; got {options}"
        )
    if any(o in RESIDUAL_GROUPS for o in options) and "residual" not in options:
        raise ValueError(f"the options {', '.join(RESIDUAL_GROUPS)} need the residual option")
    return base, frozenset(options)


class CableMechanics(BaseModel):
    """Per cable, what motion capture adds: slack taken up before a pull bites, hysteresis."""

    model_config = _FROZEN

    slack_mm: float = Field(default=0.0, ge=0.0, le=50.0)
    hysteresis_mm: float = Field(default=0.0, ge=0.0, le=50.0, description="play width")
    gain: float = Field(default=1.0, gt=0.0, le=5.0, description="effective / commanded")
    release_gain: float = Field(
        default=1.0, ge=0.0, le=5.0, description="+release: on the paid-out part, over gain"
    )
    slack_length_mm: float = Field(
        default=0.0,
        ge=-50.0,
        le=50.0,
        description="linear+slack: path beyond the actuator's length before it pulls",
    )
    log10_stiffness: float = Field(
        default=0.0, ge=-10.0, le=10.0, description="linear+slack: relative tendon stiffness"
    )


class Mechanics(BaseModel):
    """Calibrated extras beyond the geometry: tracker base pose, marker offset, per-cable terms."""

    model_config = _FROZEN

    base_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_rotation_vector_rad: tuple[float, float, float] = Field(
        default=(0.0, 0.0, 0.0), description="axis * angle: robot base frame in tracker frame"
    )
    marker_offset_m: float = Field(default=0.0, ge=-0.5, le=0.5, description="along tip z")
    cables: tuple[CableMechanics, ...] = Field(
        default=(), description="empty or one per cable, in the cables' order"
    )
    model: str = Field(
        default="cc", description="how actuator positions become a shape (calibration/mocap.py)"
    )
    friction_per_rad: tuple[float, ...] = Field(
        default=(), description="+friction: per segment above the base, bend attenuation"
    )
    gravity_m: tuple[float, ...] = Field(
        default=(), description="+gravity: lumped tip weight over cable stiffness, tracker frame"
    )
    twist_per_rad: tuple[float, ...] = Field(
        default=(), description="+twist: per segment below the last, twist over bend"
    )
    links_m: tuple[float, ...] = Field(
        default=(), description="+links: per segment a straight piece after its arc, m"
    )
    coupling: tuple[float, ...] = Field(
        default=(), description="cc-cable+coupling: a_ij for i < j, row by row"
    )
    log10_bend_weight: tuple[float, ...] = Field(
        default=(), description="linear: per segment log10 of the bend regularisation"
    )
    log10_stiffness_ratio: tuple[float, ...] = Field(
        default=(), description="statics: per segment log10(k_cable / EI) [1/m^2]"
    )
    bend_play_rad: tuple[float, ...] = Field(
        default=(), description="+bendplay: per segment the deadband radius of its bend"
    )
    residual_play_mm: tuple[float, ...] = Field(
        default=(), description="+residual: widths of the actuators' direction memories"
    )
    residual_bend_memory_rad: tuple[float, ...] = Field(
        default=(), description="+bendmemory: radii of the segments' bend memories"
    )
    residual_lag_s: tuple[float, ...] = Field(
        default=(), description="+creep: time constants of the actuators' lags"
    )
    residual_bend_rad: tuple[tuple[float, ...], ...] = Field(
        default=(),
        description="+residual: per feature a row of 2N bends (x, y per segment), rad per unit",
    )

    @field_validator("model")
    @classmethod
    def _known_model(cls, value: str) -> str:
        parse_model(value)
        return value

    @field_validator(
        "bend_play_rad", "residual_play_mm", "residual_bend_memory_rad", "residual_lag_s"
    )
    @classmethod
    def _positive_finite(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if not all(math.isfinite(v) and v >= 0.0 for v in value):
            raise ValueError("must be finite and >= 0")
        return value

    @field_validator("residual_play_mm", "residual_bend_memory_rad", "residual_lag_s")
    @classmethod
    def _nonzero_width(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if any(v == 0.0 for v in value):
            raise ValueError("a memory width must be > 0")
        return value

    @field_validator("residual_bend_rad")
    @classmethod
    def _finite_rows(cls, value: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
        if not all(math.isfinite(v) for row in value for v in row):
            raise ValueError("must be finite")
        if len({len(row) for row in value}) > 1:
            raise ValueError("every row needs the same length (2 per segment)")
        return value


class RobotDescription(BaseModel):
    """The whole robot: segments (base first), cables with routing and actuators, mechanics."""

    model_config = _FROZEN

    name: str = Field(default="robot", min_length=1)
    segments: tuple[SegmentSpec, ...] = Field(min_length=1, max_length=MAX_SEGMENTS)
    cables: tuple[CableSpec, ...] = Field(min_length=3)
    boards: tuple[BoardSpec, ...] = Field(
        default=(), max_length=16, description="board 0 first; omitted: implied by the cables"
    )
    mechanics: Mechanics = Mechanics()

    @field_validator("cables")
    @classmethod
    def _unique_cables(cls, cables: tuple[CableSpec, ...]) -> tuple[CableSpec, ...]:
        names = [c.name for c in cables]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"cable names must be unique, repeated: {dup}")
        wires = [(c.actuator.board, c.actuator.channel) for c in cables]
        clash = sorted({w for w in wires if wires.count(w) > 1})
        if clash:
            raise ValueError(f"two cables on one (board, channel): {clash}")
        cols = [c.actuator.column for c in cables if c.actuator.column is not None]
        if len(set(cols)) != len(cols):
            raise ValueError("two cables read the same recording column")
        return cables

    @model_validator(mode="after")
    def _every_segment_actuated(self) -> RobotDescription:
        n = len(self.segments)
        for c in self.cables:
            if c.ends_on_segment > n:
                raise ValueError(
                    f"cable {c.name!r} ends on segment {c.ends_on_segment}, "
                    f"but the robot has {n} segments"
                )
        for j in range(1, n + 1):
            ending = [c for c in self.cables if c.ends_on_segment == j]
            if len(ending) < 3:
                raise ValueError(
                    f"segment {j} has {len(ending)} cables ending on it; bending it in any "
                    "direction needs at least 3"
                )
            xy = [c.route[j - 1].xy_m for c in ending]
            # the holes must span the plane around the backbone: not all on one line
            x0, y0 = xy[0]
            spread = max(
                abs((x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0))
                for (x1, y1) in xy[1:]
                for (x2, y2) in xy[1:]
            )
            if spread < 1e-12:
                raise ValueError(
                    f"the holes of the cables ending on segment {j} lie on one line: "
                    "their lengths cannot tell every bend apart"
                )
        used = sorted({c.actuator.board for c in self.cables})
        if used != list(range(len(used))):
            raise ValueError(
                f"the cables name boards {used}: number the boards 0, 1, ... without a gap "
                "(every board drives at least one cable)"
            )
        if self.boards:
            if len(self.boards) != len(used):
                raise ValueError(
                    f"[[boards]] lists {len(self.boards)} boards but the cables use {len(used)}"
                )
            for b, spec in enumerate(self.boards):
                need = self.channels_used(b)
                if need > spec.channel_count:
                    raise ValueError(
                        f"board {b} ({spec.model}, {spec.channel_count} channels): its cables "
                        f"use channel {need - 1}"
                    )
        ratio = self.mechanics.log10_stiffness_ratio
        if ratio and len(ratio) != n:
            raise ValueError(
                f"mechanics.log10_stiffness_ratio needs one value per segment ({n}), "
                f"got {len(ratio)}"
            )
        mech = self.mechanics
        if mech.bend_play_rad and len(mech.bend_play_rad) != n:
            raise ValueError(
                f"mechanics.bend_play_rad needs one value per segment ({n}), "
                f"got {len(mech.bend_play_rad)}"
            )
        if mech.residual_bend_rad and len(mech.residual_bend_rad[0]) != 2 * n:
            raise ValueError(
                f"mechanics.residual_bend_rad needs rows of 2 per segment ({2 * n}), "
                f"got {len(mech.residual_bend_rad[0])}"
            )
        _, options = parse_model(mech.model)
        if "residual" in options and not mech.residual_bend_rad:
            raise ValueError(f"mechanics.model {mech.model!r} needs mechanics.residual_bend_rad")
        if "bendplay" in options and not mech.bend_play_rad:
            raise ValueError(f"mechanics.model {mech.model!r} needs mechanics.bend_play_rad")
        m = self.mechanics.cables
        if m and len(m) != len(self.cables):
            raise ValueError(
                f"mechanics.cables needs one entry per cable ({len(self.cables)}), got {len(m)}"
            )
        return self

    @property
    def segment_count(self) -> int:
        """Number of segments N."""
        return len(self.segments)

    @property
    def cable_count(self) -> int:
        """Number of cables C."""
        return len(self.cables)

    @property
    def board_count(self) -> int:
        """Number of boards the actuators are wired to."""
        return 1 + max(c.actuator.board for c in self.cables)

    def channels_used(self, board: int) -> int:
        """How many channels of ``board`` the cables need: its highest channel + 1."""
        return 1 + max(
            (c.actuator.channel for c in self.cables if c.actuator.board == board), default=-1
        )

    def board_spec(self, board: int) -> BoardSpec:
        """The ``[[boards]]`` entry of ``board``, or a model board of the channels used."""
        if self.boards:
            return self.boards[board]
        return BoardSpec(model="model", channels=self.channels_used(board))

    def cable_mechanics(self) -> tuple[CableMechanics, ...]:
        """Per cable its mechanics (defaults when the file gives none)."""
        return self.mechanics.cables or tuple(CableMechanics() for _ in self.cables)

    # -- TOML --------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RobotDescription:
        """Validate a parsed TOML table; raise :class:`ConfigError` naming what is wrong."""
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            lines = [
                f"  {'.'.join(str(p) for p in e['loc']) or '(robot)'}: {e['msg']}"
                for e in exc.errors()
            ]
            raise ConfigError("invalid robot description:\n" + "\n".join(lines)) from exc

    @classmethod
    def from_toml_str(cls, text: str) -> RobotDescription:
        """Parse a description from TOML text; raise :class:`ConfigError` when invalid."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"robot description TOML is malformed: {exc}") from exc
        return cls.from_dict(data)

    @classmethod
    def from_toml(cls, path: str | Path) -> RobotDescription:
        """Load a description from a TOML file; raise :class:`ConfigError` when unreadable."""
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read robot file {path}: {exc}") from exc
        try:
            return cls.from_toml_str(text)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from exc

    def to_toml_str(self) -> str:
        """Serialise to TOML in SI/radian fields (None fields left out)."""
        data = self.model_dump(exclude_none=True)
        if not data.get("boards"):
            data.pop("boards", None)
        for seg in data["segments"]:
            if seg.get("sections") is None:
                seg["sections"] = "continuous"
        return tomli_w.dumps(_lists(data))

    def save_toml(self, path: str | Path) -> None:
        """Write :meth:`to_toml_str` to ``path``."""
        Path(path).write_text(self.to_toml_str(), encoding="utf-8")


def _lists(value: Any) -> Any:
    """Tuples to lists, recursively (tomli_w writes lists)."""
    if isinstance(value, dict):
        return {k: _lists(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_lists(v) for v in value]
    return value
