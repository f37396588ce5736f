"""Sans-I/O core of the visualisation: robot shapes and telemetry messages from daemon samples.

Everything here is pure (numpy and the kinematics; no clock, no sockets, no foxglove): the
bridge and the recorder feed it the daemon's ``telemetry`` notifications (protocol.md §2.5)
and the latest ``get_status`` answer, and turn what it returns into Foxglove messages.
Shapes are computed client-side from the cable lengths with :mod:`cablectl.robot.kinematics`
on the daemon's robot description (any number of segments and cables; today's
``RobotGeometry`` is accepted and converted), so the daemon does no work for the viewers.
Lengths arrive in millimetres (the API's unit) and are converted to SI here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cablectl.errors import KinematicsError
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.legacy import Robot, as_description

FloatArray = NDArray[np.float64]

__all__ = [
    "AXES",
    "LINK_COUNTERS",
    "Decimator",
    "Shape",
    "TelemetryBuilder",
    "TelemetryView",
    "arcs_from_lengths_mm",
    "duty_rgba",
    "relative_transforms",
    "rotation_to_quaternion",
    "segment_of_cable",
    "shape_from_arcs",
    "shape_from_lengths_mm",
    "telemetry_message",
]

AXES = 6
"""Today's robot's cable count (a described robot has its own)."""
_DISC_OVER_HOLES = 1.25  # a disc drawn without a diameter: this much larger than its holes
DUTY_FULL_SCALE_PERMILLE = 1000.0
#: Link counters copied from ``get_status`` into every telemetry message.
LINK_COUNTERS = (
    "connects",
    "disconnects",
    "crc_errors",
    "malformed",
    "seq_gaps",
    "frames_lost",
    "nacks",
    "retransmits",
    "faults",
    "reboots",
    "rtt_last_ms",
)


def segment_of_cable(index: int, robot: Robot | None = None) -> int:
    """Segment (1-based) that cable ``index`` (0-based) ends on (today's: 1-3 on 1, 4-6 on 2)."""
    if robot is None:
        return 1 if index < 3 else 2
    return as_description(robot).cables[index].ends_on_segment


@dataclass(frozen=True, slots=True, eq=False)
class Shape:
    """One configuration of the robot, everything the 3-D view draws, in metres.

    ``frames`` (D, 4, 4) are the disc poses in the base frame (base disc first, D = 15 for
    7 + 7 sections); ``cables`` is a tuple of one (P, 3) polyline per cable through its
    holes; ``tip`` is the tip pose (the last disc). ``disc_segment`` (D,) is the 0-based
    segment of every disc (a segment's first disc is the previous one's last), and
    ``disc_radius_m`` (D,) the radius it is drawn with.
    """

    arcs: FloatArray  # (N, 3) rows (s_m, kappa_per_m, phi_rad)
    frames: FloatArray
    cables: tuple[FloatArray, ...]
    disc_segment: NDArray[np.int64]
    disc_radius_m: FloatArray

    @property
    def sections1(self) -> int:
        """Discs intervals of segment 1 (its last disc's index)."""
        return int(np.count_nonzero(self.disc_segment == 0)) - 1

    @property
    def segment_count(self) -> int:
        """Number of segments N."""
        return int(self.arcs.shape[0])

    @property
    def tip(self) -> FloatArray:
        """Pose (4, 4) of the tip in the base frame."""
        result: FloatArray = self.frames[-1]
        return result

    @property
    def tip_position_m(self) -> tuple[float, float, float]:
        """Tip position in the base frame, m."""
        p = self.frames[-1, :3, 3]
        return (float(p[0]), float(p[1]), float(p[2]))


def _lengths_m(lengths_mm: Sequence[float | None] | None, count: int) -> FloatArray | None:
    if lengths_mm is None or len(lengths_mm) != count:
        return None
    if any(v is None for v in lengths_mm):
        return None
    values = np.asarray(lengths_mm, dtype=np.float64) / 1e3
    if not np.all(np.isfinite(values)) or np.any(values <= 0.0):
        return None
    return values


def arcs_from_lengths_mm(
    lengths_mm: Sequence[float | None] | None, geometry: Robot
) -> FloatArray | None:
    """Arc parameters (N, 3) for one cable length per cable [mm]; ``None`` if unknown or
    impossible."""
    robot = as_description(geometry)
    lengths = _lengths_m(lengths_mm, robot.cable_count)
    if lengths is None:
        return None
    try:
        arcs: FloatArray = rk.lengths_to_arcs(lengths, robot)
    except KinematicsError:
        return None
    return arcs


def _disc_layout(robot: RobotDescription) -> tuple[NDArray[np.int64], FloatArray]:
    """Segment (D,) and drawn radius (D,) of every disc of :func:`rk.disc_frames`."""
    segment = [0]
    for j, seg in enumerate(robot.segments):
        k = rk.CONTINUOUS_DRAW_INTERVALS if seg.sections is None else seg.sections
        segment.extend([j] * k)
    radius = []
    for j, seg in enumerate(robot.segments):
        holes = [c.route[j].radius_m for c in robot.cables if len(c.route) > j]
        radius.append(
            seg.diameter_m / 2 if seg.diameter_m is not None else _DISC_OVER_HOLES * max(holes)
        )
    seg_index = np.array(segment, dtype=np.int64)
    return seg_index, np.array(radius)[seg_index]


def shape_from_arcs(arcs: FloatArray, geometry: Robot) -> Shape:
    """Disc frames and cable polylines of one configuration (N, 3)."""
    robot = as_description(geometry)
    return shape_from_frames(rk.disc_frames(arcs, rk.routed_model(robot)), arcs, geometry)


def shape_from_truth(truth: Mapping[str, Any], geometry: Robot) -> Shape | None:
    """The :class:`Shape` of an emulator ``get_truth`` answer (its true disc frames).

    ``None`` when it has no frames or not one per disc of the robot's layout.
    """
    frames = truth.get("section_frames_m")
    arcs = truth.get("arcs")
    if not isinstance(frames, list) or not isinstance(arcs, list):
        return None
    f = np.asarray(frames, dtype=np.float64)
    robot = as_description(geometry)
    disc_segment, _ = _disc_layout(robot)
    if f.shape != (disc_segment.size, 4, 4) or not np.all(np.isfinite(f)):
        return None
    return shape_from_frames(f, np.asarray(arcs, dtype=np.float64), geometry)


def shape_from_frames(frames: FloatArray, arcs: FloatArray, geometry: Robot) -> Shape:
    """Cable polylines through the holes of given disc frames (D, 4, 4), as a :class:`Shape`.

    ``frames`` are one per disc of :func:`cablectl.robot.kinematics.disc_frames`'s layout
    (from the kinematics, or the emulator's true frames); ``arcs`` (N, 3) go with them.
    """
    robot = as_description(geometry)
    m = rk.routed_model(robot)
    disc_segment, disc_radius = _disc_layout(robot)
    cables = []
    for c in range(m.cable_count):
        # the cable runs up to the last disc of the segment it ends on; at each disc it
        # passes the hole of that disc's segment (a shared disc counts as the lower one's)
        last = int(np.flatnonzero(disc_segment <= m.ends_on[c])[-1])
        seg = disc_segment[: last + 1]
        holes = np.stack(
            [m.hole_x_m[c, seg], m.hole_y_m[c, seg], np.zeros(seg.size), np.ones(seg.size)],
            axis=-1,
        )
        cables.append(np.einsum("dij,dj->di", frames[: last + 1], holes)[:, :3])
    return Shape(
        arcs=np.asarray(arcs, dtype=np.float64),
        frames=frames,
        cables=tuple(cables),
        disc_segment=disc_segment,
        disc_radius_m=disc_radius,
    )


def shape_from_lengths_mm(
    lengths_mm: Sequence[float | None] | None, geometry: Robot
) -> Shape | None:
    """The :class:`Shape` for one cable length per cable [mm]; ``None`` if unknown or
    impossible."""
    arcs = arcs_from_lengths_mm(lengths_mm, geometry)
    return None if arcs is None else shape_from_arcs(arcs, geometry)


def relative_transforms(frames: FloatArray) -> FloatArray:
    """Each frame relative to the one before it (the first relative to the base), (D, 4, 4)."""
    out = np.empty_like(frames)
    out[0] = frames[0]
    r_prev = frames[:-1, :3, :3]
    p_prev = frames[:-1, :3, 3]
    r_t = np.swapaxes(r_prev, -1, -2)
    out[1:, :3, :3] = r_t @ frames[1:, :3, :3]
    out[1:, :3, 3] = np.einsum("dij,dj->di", r_t, frames[1:, :3, 3] - p_prev)
    out[1:, 3, :] = (0.0, 0.0, 0.0, 1.0)
    return out


def rotation_to_quaternion(r: FloatArray) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)`` of a rotation matrix (3, 3), ``w >= 0``.

    Branches on the largest of the trace and the diagonal entries so the square root is
    always of a number of at least 1 (well conditioned for every rotation).
    """
    m00, m01, m02 = float(r[0, 0]), float(r[0, 1]), float(r[0, 2])
    m10, m11, m12 = float(r[1, 0]), float(r[1, 1]), float(r[1, 2])
    m20, m21, m22 = float(r[2, 0]), float(r[2, 1]), float(r[2, 2])
    trace = m00 + m11 + m22
    if trace >= max(m00, m11, m22):
        s = 2.0 * math.sqrt(1.0 + trace)
        q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
    elif m11 >= m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)
    norm = math.sqrt(sum(v * v for v in q))
    x, y, z, w = (v / norm for v in q)
    return (-x, -y, -z, -w) if w < 0.0 else (x, y, z, w)


def duty_rgba(duty_permille: float | None) -> tuple[float, float, float, float]:
    """Cable colour for a duty [‰]: grey at rest, towards red (pulling, > 0) or blue (< 0)."""
    if duty_permille is None or not math.isfinite(duty_permille):
        return (0.6, 0.6, 0.6, 1.0)
    f = max(-1.0, min(1.0, duty_permille / DUTY_FULL_SCALE_PERMILLE))
    grey = 0.55
    if f >= 0.0:
        return (
            grey + (0.9 - grey) * f,
            grey * (1.0 - f) + 0.1 * f,
            grey * (1.0 - f) + 0.1 * f,
            1.0,
        )
    a = -f
    return (grey * (1.0 - a) + 0.1 * a, grey * (1.0 - a) + 0.35 * a, grey + (0.95 - grey) * a, 1.0)


class Decimator:
    """Lets through at most one event per ``period_s`` of the caller's clock (``now`` in s)."""

    __slots__ = ("_next", "period_s")

    def __init__(self, rate_hz: float) -> None:
        if not rate_hz > 0.0 or not math.isfinite(rate_hz):
            raise ValueError("rate_hz must be positive and finite")
        self.period_s = 1.0 / rate_hz
        self._next: float | None = None

    def due(self, now: float) -> bool:
        """Whether an event at ``now`` should pass; if so, the next one is one period later."""
        if self._next is not None and now < self._next:
            return False
        # Schedule from the previous slot (keeps the mean rate) unless far behind.
        nxt = now + self.period_s if self._next is None else self._next + self.period_s
        self._next = nxt if nxt > now else now + self.period_s
        return True


def _arcs_json(arcs: FloatArray | None) -> list[dict[str, Any]] | None:
    if arcs is None:
        return None
    return [
        {
            "segment": i + 1,
            "s_m": float(arcs[i, 0]),
            "kappa_per_m": float(arcs[i, 1]),
            "phi_rad": float(arcs[i, 2]),
            "bend_deg": math.degrees(float(arcs[i, 0] * arcs[i, 1])),
        }
        for i in range(arcs.shape[0])
    ]


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


@dataclass(frozen=True, slots=True, eq=False)
class TelemetryView:
    """One daemon sample made ready for the viewers: its JSON message and both arc sets."""

    message: dict[str, Any]
    measured_arcs: FloatArray | None
    target_arcs: FloatArray | None


class TelemetryBuilder:
    """Builds ``/telemetry`` messages and shapes for one robot (description or geometry).

    The measured lengths change every sample; the target's only with a new move, so its arcs,
    tip and shape are kept until the target changes. Shapes (disc frames, cable paths: most of
    the work) are computed only when asked for, i.e. at the scene rate, not per sample.
    """

    def __init__(self, geometry: Robot) -> None:
        self.geometry = geometry
        self.robot = as_description(geometry)
        self._axes = self.robot.cable_count
        self._target_key: tuple[float | None, ...] | None = None
        self._target_arcs: FloatArray | None = None
        self._target_tip: list[float] | None = None
        self._target_shape: Shape | None = None

    def _target(
        self, target_mm: list[float | None]
    ) -> tuple[FloatArray | None, list[float] | None]:
        key = tuple(target_mm)
        if key != self._target_key:
            self._target_key = key
            self._target_arcs = arcs_from_lengths_mm(target_mm, self.geometry)
            self._target_tip = _tip(self._target_arcs)
            self._target_shape = None
        return self._target_arcs, self._target_tip

    def shapes(self, view: TelemetryView) -> tuple[Shape | None, Shape | None]:
        """The measured and the target :class:`Shape` of a view (``None`` where unknown)."""
        measured = (
            None
            if view.measured_arcs is None
            else shape_from_arcs(view.measured_arcs, self.geometry)
        )
        if view.target_arcs is None:
            return measured, None
        if view.target_arcs is self._target_arcs:
            if self._target_shape is None:
                self._target_shape = shape_from_arcs(view.target_arcs, self.geometry)
            return measured, self._target_shape
        return measured, shape_from_arcs(view.target_arcs, self.geometry)

    def view(
        self,
        snapshot: Mapping[str, Any],
        status: Mapping[str, Any] | None = None,
        status_age_s: float | None = None,
    ) -> TelemetryView:
        """The ``/telemetry`` message and arcs of one daemon ``telemetry`` snapshot.

        Per axis target, measured, error and duty come from ``snapshot``; faults and link
        counters from ``status``, the latest ``get_status`` answer (polled slowly), if any.
        Arcs are computed here from the cable lengths, and the target's tip; the measured tip
        is the snapshot's (the same kinematics of the same lengths) when it has one.
        """
        n = self._axes
        measured_mm = snapshot.get("measured_mm") or [None] * n
        target_mm = snapshot.get("target_mm") or [None] * n
        duty = snapshot.get("duty") or [None] * n
        faults: list[str | None] = [None] * n
        for entry in (status or {}).get("axes") or []:
            if isinstance(entry, Mapping) and isinstance(entry.get("index"), int):
                i = entry["index"]
                if 0 <= i < n:
                    faults[i] = entry.get("fault")
        axes = []
        measured_list: list[float | None] = []
        target_list: list[float | None] = []
        for i in range(n):
            m = _num(measured_mm[i]) if i < len(measured_mm) else None
            t = _num(target_mm[i]) if i < len(target_mm) else None
            d = _num(duty[i]) if i < len(duty) else None
            measured_list.append(m)
            target_list.append(t)
            axes.append(
                {
                    "cable": i + 1,
                    "segment": self.robot.cables[i].ends_on_segment,
                    "target_mm": t,
                    "measured_mm": m,
                    "error_mm": None if m is None or t is None else m - t,
                    "duty_permille": d,
                    "fault": faults[i],
                }
            )
        measured_arcs = arcs_from_lengths_mm(measured_list, self.geometry)
        # The daemon's tip is tip_transform of these same lengths: use it (saves a transform
        # per sample); compute it only if the snapshot has none.
        daemon_tip = snapshot.get("tip_position_m")
        if measured_arcs is None:
            tip = None
        elif isinstance(daemon_tip, list) and len(daemon_tip) == 3:
            tip = [float(v) for v in daemon_tip]
        else:
            tip = _tip(measured_arcs)
        target_arcs, target_tip = self._target(target_list)
        tip_error_mm = (
            None if tip is None or target_tip is None else 1e3 * math.dist(tip, target_tip)
        )
        link = (status or {}).get("link") or {}
        message: dict[str, Any] = {
            "board_time_us": snapshot.get("board_time_us"),
            "moving": bool(snapshot.get("moving")),
            "estopped": bool(snapshot.get("estopped")),
            "estop_button": bool(snapshot.get("estop_button")),
            "link_state": snapshot.get("link_state"),
            "axes": axes,
            "arcs": _arcs_json(measured_arcs),
            "target_arcs": _arcs_json(target_arcs),
            "tip_position_m": tip,
            "target_tip_position_m": target_tip,
            "tip_error_mm": tip_error_mm,
            "link": {k: link[k] for k in LINK_COUNTERS if k in link},
            "status_age_s": status_age_s,
        }
        return TelemetryView(message=message, measured_arcs=measured_arcs, target_arcs=target_arcs)


def _tip(arcs: FloatArray | None) -> list[float] | None:
    if arcs is None:
        return None
    p = rk.tip_transform(arcs)[:3, 3]
    return [float(p[0]), float(p[1]), float(p[2])]


def telemetry_message(
    snapshot: Mapping[str, Any],
    geometry: Robot,
    status: Mapping[str, Any] | None = None,
    status_age_s: float | None = None,
) -> TelemetryView:
    """One snapshot's :class:`TelemetryView` (see :meth:`TelemetryBuilder.view`)."""
    return TelemetryBuilder(geometry).view(snapshot, status, status_age_s)
