"""``cablectl plot``: the paper's Fig. 10 for any recording, from its ``/telemetry`` channel.

:func:`read_recording` reads an MCAP file written by ``cablectl record`` with a streaming
reader, so a file whose recorder was killed (no summary section, a torn last chunk) reads up
to its last complete chunk; :func:`save_run_png` draws cable lengths over time (target dashed,
measured solid, one panel per segment), s, κ and φ of both segments over time, the cable
tracking error, and the tip path in 3-D with the robot's final shape, units on every axis.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from numpy.typing import NDArray

from cablectl.errors import UsageError
from cablectl.kinematics import RobotGeometry
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.legacy import as_description

FloatArray = NDArray[np.float64]

__all__ = ["Recording", "read_recording", "save_run_png"]

TELEMETRY_TOPIC = "/telemetry"
_CABLE_COLOURS = (
    "tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
    "tab:gray", "tab:olive", "tab:cyan", "navy", "maroon", "darkgreen", "gold", "black",
)  # fmt: skip
_SEGMENT_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:red")
#: φ is undefined for a straight segment; it is drawn only where the bend exceeds this.
_PHI_MIN_BEND_DEG = 1.0
# A torn tail fails in whichever decoder meets it first.
_TRUNCATION_ERRORS = (McapError, struct.error, EOFError, ValueError, zstandard.ZstdError)


@dataclass(frozen=True, slots=True, eq=False)
class Recording:
    """The telemetry of one recording as arrays over samples (NaN where a value was unknown)."""

    path: str
    time_s: FloatArray  # (N,) host receive time since the first sample
    measured_mm: FloatArray  # (N, C) one column per cable
    target_mm: FloatArray  # (N, C)
    duty_permille: FloatArray  # (N, C)
    arcs: FloatArray  # (N, S, 3) measured (s_m, kappa_per_m, phi_rad) per segment
    target_arcs: FloatArray  # (N, S, 3)
    tip_m: FloatArray  # (N, 3) measured
    target_tip_m: FloatArray  # (N, 3)
    estopped: NDArray[np.bool_]  # (N,)
    channels: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    counts: dict[str, int] = field(default_factory=dict)  # topic -> messages
    log_times_ns: dict[str, list[int]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False

    @property
    def samples(self) -> int:
        """Number of telemetry samples."""
        return int(self.time_s.shape[0])

    def geometry(self) -> RobotGeometry:
        """The two-segment geometry stored in the recording (the default one if absent)."""
        return _geometry_of(self.metadata)

    def robot(self) -> RobotDescription:
        """The robot description stored in the recording (older files: their geometry's)."""
        return _robot_of(self.metadata)


def _geometry_of(metadata: dict[str, dict[str, str]]) -> RobotGeometry:
    raw = metadata.get("cablectl", {}).get("geometry")
    return RobotGeometry() if raw is None else RobotGeometry.model_validate(json.loads(raw))


def _robot_of(metadata: dict[str, dict[str, str]]) -> RobotDescription:
    raw = metadata.get("cablectl", {}).get("robot")
    if raw is None:
        return as_description(_geometry_of(metadata))
    return RobotDescription.model_validate(json.loads(raw))


def _f(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    return float(value)


def _arcs(value: Any, segments: int) -> list[list[float]]:
    if not isinstance(value, list) or len(value) != segments:
        return [[math.nan] * 3] * segments
    return [[_f(a.get("s_m")), _f(a.get("kappa_per_m")), _f(a.get("phi_rad"))] for a in value]


def _vec3(value: Any) -> list[float]:
    if not isinstance(value, list) or len(value) != 3:
        return [math.nan] * 3
    return [_f(v) for v in value]


def _iter_records(stream: IO[bytes]) -> tuple[list[Any], bool]:
    records: list[Any] = []
    try:
        for record in StreamReader(stream, record_size_limit=256 * 2**20).records:
            records.append(record)
    except _TRUNCATION_ERRORS:
        return records, True
    return records, False


def read_recording(path: str | Path) -> Recording:
    """Read a ``cablectl record`` MCAP file; a file cut short reads up to its last chunk."""
    p = Path(path)
    try:
        stream = p.open("rb")
    except OSError as exc:
        raise UsageError(f"cannot read {p}: {exc.strerror or exc}") from None
    with stream:
        try:
            records, truncated = _iter_records(stream)
        except Exception as exc:  # not MCAP at all (bad magic) or unreadable
            raise UsageError(f"{p} is not a readable MCAP file: {exc}") from None
    if not records:
        raise UsageError(f"{p} is not an MCAP file (or is empty)")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: dict[str, int] = {}
    log_times: dict[str, list[int]] = {}
    metadata: dict[str, dict[str, str]] = {}
    telemetry: list[tuple[int, dict[str, Any]]] = []
    for record in records:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                continue
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            log_times.setdefault(channel.topic, []).append(record.log_time)
            if channel.topic == TELEMETRY_TOPIC:
                try:
                    telemetry.append((record.log_time, json.loads(record.data)))
                except ValueError:
                    continue
        elif type(record).__name__ == "Metadata":
            metadata[record.name] = dict(record.metadata)
    telemetry.sort(key=lambda item: item[0])
    n = len(telemetry)
    t0 = telemetry[0][0] if telemetry else 0
    robot = _robot_of(metadata)
    cables, segments = robot.cable_count, robot.segment_count
    measured = np.full((n, cables), math.nan)
    target = np.full((n, cables), math.nan)
    duty = np.full((n, cables), math.nan)
    arcs = np.full((n, segments, 3), math.nan)
    target_arcs = np.full((n, segments, 3), math.nan)
    tip = np.full((n, 3), math.nan)
    target_tip = np.full((n, 3), math.nan)
    estopped = np.zeros(n, dtype=bool)
    times = np.empty(n)
    for i, (t_ns, msg) in enumerate(telemetry):
        times[i] = (t_ns - t0) * 1e-9
        for j, axis in enumerate((msg.get("axes") or [])[:cables]):
            measured[i, j] = _f(axis.get("measured_mm"))
            target[i, j] = _f(axis.get("target_mm"))
            duty[i, j] = _f(axis.get("duty_permille"))
        arcs[i] = _arcs(msg.get("arcs"), segments)
        target_arcs[i] = _arcs(msg.get("target_arcs"), segments)
        tip[i] = _vec3(msg.get("tip_position_m"))
        target_tip[i] = _vec3(msg.get("target_tip_position_m"))
        estopped[i] = bool(msg.get("estopped"))
    return Recording(
        path=str(p),
        time_s=times,
        measured_mm=measured,
        target_mm=target,
        duty_permille=duty,
        arcs=arcs,
        target_arcs=target_arcs,
        tip_m=tip,
        target_tip_m=target_tip,
        estopped=estopped,
        channels={
            c.topic: (schemas[c.schema_id].name if c.schema_id in schemas else "")
            for c in channels.values()
        },
        counts=counts,
        log_times_ns=log_times,
        metadata=metadata,
        truncated=truncated,
    )


def _plot_backbone(ax: Any, arcs: FloatArray, robot: RobotDescription) -> None:
    """The backbone of a shape (N, 3) through its discs, one colour per segment, mm."""
    frames = rk.disc_frames(arcs, robot)
    at = 0
    for j, seg in enumerate(robot.segments):
        k = rk.CONTINUOUS_DRAW_INTERVALS if seg.sections is None else seg.sections
        pts = frames[at : at + k + 1, :3, 3] * 1e3
        ax.plot(*pts.T, color=_SEGMENT_COLOURS[j % len(_SEGMENT_COLOURS)], lw=2.5, alpha=0.5)
        ax.scatter(*pts.T, color=_SEGMENT_COLOURS[j % len(_SEGMENT_COLOURS)], s=8, alpha=0.5)
        at += k


def _shade_estops(ax: Any, rec: Recording) -> None:
    if not rec.estopped.any():
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], rec.estopped.astype(int), [0]])))
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        t1 = rec.time_s[stop - 1] if stop - 1 < rec.samples else rec.time_s[-1]
        ax.axvspan(rec.time_s[start], t1, color="tab:red", alpha=0.12, lw=0)


def _phi_deg(arcs: FloatArray, seg: int) -> FloatArray:
    bend_deg = np.degrees(arcs[:, seg, 0] * arcs[:, seg, 1])
    phi = np.degrees(np.angle(np.exp(1j * arcs[:, seg, 2])))
    result: FloatArray = np.where(bend_deg >= _PHI_MIN_BEND_DEG, phi, np.nan)
    return result


def _set_equal_3d(ax: Any, pts_mm: FloatArray) -> None:
    pts = pts_mm[np.all(np.isfinite(pts_mm), axis=1)]
    if pts.shape[0] == 0:
        return
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = 0.5 * (lo + hi)
    half = max(0.5 * float(np.max(hi - lo)), 10.0) * 1.1
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0), zoom=0.9)


def _legend(ax: Any, handles: list[Any], ncols: int) -> None:
    """A compact legend in headroom added above the data (it never hides a curve)."""
    ax.margins(y=0.28)
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi + 0.12 * (hi - lo))
    ax.legend(
        handles=handles, fontsize=7.5, ncols=ncols, loc="upper center", framealpha=0.85,
        handlelength=1.8, columnspacing=1.0,
    )  # fmt: skip


def _distinct_targets(target_mm: FloatArray) -> FloatArray:
    ok = target_mm[np.all(np.isfinite(target_mm), axis=1)]
    if ok.shape[0] == 0:
        return ok
    keep = np.concatenate([[True], np.any(np.abs(np.diff(ok, axis=0)) > 1e-6, axis=1)])
    result: FloatArray = ok[keep]
    return result


def save_run_png(rec: Recording, out: str | Path, *, title: str | None = None) -> Path:
    """Write the Fig. 10-style figure of a recording to ``out`` (PNG); return the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    if rec.samples < 2:
        raise UsageError(f"{rec.path} holds {rec.samples} telemetry samples; nothing to plot")
    robot = rec.robot()
    n_seg, n_cab = robot.segment_count, robot.cable_count
    own = [
        [c for c, cab in enumerate(robot.cables) if cab.ends_on_segment == j + 1]
        for j in range(n_seg)
    ]
    extra_rows = max(0, math.ceil((n_seg - 2) / 2))  # segments 3… below, two per row
    t = rec.time_s
    fig = Figure(figsize=(17, 11 + 3.5 * extra_rows), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(3 + extra_rows, 3, width_ratios=(1.0, 1.0, 1.1))
    style = [
        Line2D([], [], color="0.2", lw=1.6, label="measured"),
        Line2D([], [], color="0.2", lw=1.3, ls="--", label="target"),
    ]

    def time_axes(row: int, col: int, name: str, ylabel: str) -> Any:
        ax = fig.add_subplot(grid[row, col])
        ax.set_title(name)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        return ax

    def colour(j: int) -> str:
        return _CABLE_COLOURS[j % len(_CABLE_COLOURS)]

    for seg in range(n_seg):
        row, col = (0, seg) if seg < 2 else (3 + (seg - 2) // 2, (seg - 2) % 2)
        names = ", ".join(str(j + 1) for j in own[seg])
        ax = time_axes(row, col, f"Segment {seg + 1}: cables {names}", "cable length [mm]")
        for j in own[seg]:
            ax.plot(t, rec.measured_mm[:, j], color=colour(j), lw=1.6)
            ax.plot(t, rec.target_mm[:, j], color=colour(j), lw=1.3, ls="--")
        _shade_estops(ax, rec)
        cables = [Line2D([], [], color=colour(j), lw=2, label=f"cable {j + 1}") for j in own[seg]]
        _legend(ax, cables + style, 5)

    segments = [
        Line2D([], [], color=_SEGMENT_COLOURS[s], lw=2, label=f"segment {s + 1}")
        for s in range(n_seg)
    ]
    for col, name, ylabel, index, scale in (
        (0, "Arc length s", "arc length s [mm]", 0, 1e3),
        (1, "Curvature κ", "curvature κ [1/m]", 1, 1.0),
    ):
        ax = time_axes(1, col, name, ylabel)
        for s in range(n_seg):
            ax.plot(t, rec.arcs[:, s, index] * scale, color=_SEGMENT_COLOURS[s], lw=1.6)
            ax.plot(
                t, rec.target_arcs[:, s, index] * scale, color=_SEGMENT_COLOURS[s], lw=1.3, ls="--"
            )
        _shade_estops(ax, rec)
        _legend(ax, segments + style, 4)

    ax = time_axes(
        2, 0, f"Bending direction φ (where the bend > {_PHI_MIN_BEND_DEG:g}°)", "direction φ [deg]"
    )
    for s in range(n_seg):
        # Points, not lines: φ near ±180° wraps, and a line would jump across the panel.
        ax.plot(t, _phi_deg(rec.arcs, s), ".", color=_SEGMENT_COLOURS[s], ms=2.0)
        ax.plot(t, _phi_deg(rec.target_arcs, s), ".", color=_SEGMENT_COLOURS[s], ms=0.8, alpha=0.5)
    _shade_estops(ax, rec)
    ax.set_ylim(-200, 200)
    ax.set_yticks(range(-180, 181, 90))
    phi_style = [
        Line2D([], [], color="0.2", marker=".", ls="", ms=6, label="measured"),
        Line2D([], [], color="0.2", marker=".", ls="", ms=3, alpha=0.5, label="target"),
    ]
    _legend(ax, segments + phi_style, 4)

    ax = time_axes(2, 1, "Motor duty (applied by the board)", "duty [‰ of full scale]")
    for j in range(n_cab):
        ax.plot(t, rec.duty_permille[:, j], color=colour(j), lw=1.1)
    _shade_estops(ax, rec)
    ax.axhline(0.0, color="0.3", lw=0.8)
    cables = [Line2D([], [], color=colour(j), lw=2, label=f"cable {j + 1}") for j in range(n_cab)]
    _legend(ax, cables, 6)

    tip_mm = rec.tip_m * 1e3
    targets_mm = _distinct_targets(rec.target_tip_m * 1e3)
    ok = np.flatnonzero(np.all(np.isfinite(tip_mm), axis=1))
    ax3 = fig.add_subplot(grid[0:2, 2], projection="3d")
    finite = np.flatnonzero(np.all(np.isfinite(rec.arcs.reshape(rec.samples, -1)), axis=1))
    if finite.size:
        _plot_backbone(ax3, rec.arcs[int(finite[-1])], robot)
    ax3.plot(*tip_mm.T, color="tab:green", lw=2.0)
    if targets_mm.size:
        ax3.scatter(*targets_mm.T, color="black", marker="x", s=40, depthshade=False)
    if ok.size:
        ax3.scatter(*tip_mm[ok[0]], color="black", marker="o", s=30, depthshade=False)
        ax3.scatter(*tip_mm[ok[-1]], color="tab:green", marker="s", s=36, depthshade=False)
    _set_equal_3d(ax3, np.concatenate([tip_mm, targets_mm, np.zeros((1, 3))]))
    ax3.set_xlabel("x [mm]")
    ax3.set_ylabel("y [mm]")
    ax3.set_zlabel("z [mm]")
    ax3.set_title("Tip path in 3-D (base frame), final shape")
    markers = [
        Line2D([], [], color="tab:green", lw=2, label="tip, measured"),
        Line2D([], [], color="black", marker="x", ls="", label="tip targets"),
        Line2D([], [], color="black", marker="o", ls="", label="start"),
        Line2D([], [], color="tab:green", marker="s", ls="", label="end"),
    ]
    ax3.legend(
        handles=[
            *markers,
            *(
                Line2D(
                    [],
                    [],
                    color=_SEGMENT_COLOURS[s],
                    lw=2,
                    alpha=0.5,
                    label=f"final shape, segment {s + 1}",
                )
                for s in range(n_seg)
            ),
        ],
        fontsize=7.5,
        loc="upper left",
    )

    top = fig.add_subplot(grid[2, 2])
    top.plot(tip_mm[:, 0], tip_mm[:, 1], color="tab:green", lw=1.8)
    if targets_mm.size:
        top.scatter(targets_mm[:, 0], targets_mm[:, 1], color="black", marker="x", s=40, zorder=3)
    if ok.size:
        x0, y0 = tip_mm[ok[0], :2]
        x1, y1 = tip_mm[ok[-1], :2]
        top.scatter([x0], [y0], color="black", marker="o", s=30, zorder=3)
        top.scatter([x1], [y1], color="tab:green", marker="s", s=36, zorder=3)
    top.set_aspect("equal", adjustable="datalim")
    top.set_title("Tip path, top view")
    top.set_xlabel("x [mm]")
    top.set_ylabel("y [mm]")
    top.grid(alpha=0.3)
    top.legend(handles=markers, fontsize=7.5, loc="best", framealpha=0.85)

    duration = float(t[-1] - t[0])
    rate = (rec.samples - 1) / duration if duration > 0 else math.nan
    heading = title or f"{Path(rec.path).name}: {duration:.1f} s, {rec.samples} samples"
    heading += f" (telemetry at {rate:.0f} Hz)"
    if rec.estopped.any():
        heading += "; red: emergency stop"
    if rec.truncated:
        heading += "; recording cut short, read to its last complete chunk"
    fig.suptitle(heading, fontsize=13)
    path = Path(out)
    try:
        fig.savefig(path, format="png")
    except OSError as exc:
        raise UsageError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path
