"""Calibration of a robot description from motion capture: actuator positions -> tracked tip.

A recording (CSV: ``timestamp``, ``pattern_label``, one column per actuator in mm, ``tip_x``,
``tip_y``, ``tip_z`` in mm; the actuator columns named in the description's
``actuator.column``) is fitted by :func:`scipy.optimize.least_squares` with one of these
models, from the simplest to the one that explains the data best:

``cc``
    Kinematic constant curvature: every cable's length follows its actuator (times a gain
    per segment), the shape is solved from the lengths (:func:`lengths_to_arcs`). Parameters:
    base pose (6), marker offset, per segment gain, angle offset and length scale.
``cc-inextensible``
    As ``cc``, but the backbone keeps its length: what all cables of a segment share (a
    common pull, i.e. pretension) is ignored and only their differences bend it.
``cc-cable``, ``cc-cable+hysteresis``
    ``cc-inextensible`` with a hole angle and a gain per cable instead of per segment; the
    second with the play operator described under ``statics+hysteresis``.
``cc-cable+coupling`` (``+hysteresis``)
    ``cc-cable`` plus a fitted coupling of the segments: the tension of the cables that run
    on through a segment bends it along with the segments above, ``k_i += sum_{j>i} a_ij
    k_j`` (curvature vectors in the no-twist frames, so their components compare).
``linear``, ``linear+hysteresis``
    Every cable constrains every segment it passes: the bends minimise
    ``sum_c (dl_c(k) - a_c)^2 + sum_j lambda_j |k_j|^2`` with ``dl_c(k) = -sum_j s_j k_j . r_cj``
    (the length change of cable ``c`` on a continuous backbone, exact there, the straight-shape
    tangent for discs) and ``a_c`` the change its actuator commands: the stiff-cable limit of
    ``statics`` without slack, one (2N, C) matrix for all samples. A common pull of the cables
    of a segment (pretension) does not bend it; a segment is bent by the cables that end
    above it too. Parameters: as ``cc-cable`` plus per segment ``log10 lambda_j`` (relative).
``+routing``
    The radius of the holes a cable passes below its own segment, scaled per (segment passed,
    segment ended on): the coupling of the segments through the routing, as ``d2_in_1``.
``+friction``
    The bend of segment ``j >= 2`` is attenuated by ``exp(-mu_j theta_below)``, ``theta_below``
    the bend of the segments below: friction in their holes (capstan) takes part of the pull
    of the cables passing them.
``+twist``
    The frame after segment ``j`` (below the last) turns about its axis by ``t_j`` times the
    segment's bend: a backbone of little torsional stiffness twists under the cables.
``linear+gravity`` (the option needs ``linear``)
    Adds the weight of a lumped mass at every segment tip (a vector in the tracker frame, over
    the cable stiffness): the robot is compliant in ``linear``, so it sags.
``statics``
    Gravity-free statics on the same kinematics: the shape minimises the backbone's bending
    energy ``sum_j EI_j s_j |k_j|^2 / 2`` plus the cables' elastic energy
    ``sum_c k_t stretch_c^2 / 2`` (``stretch_c`` = path length in the shape minus the length
    the actuator leaves, only when positive: a cable cannot push). So a cable that the
    kinematic model would have to lengthen goes slack instead, the cables of an upper segment
    bend the segments below them by their tension, and each segment's stiffness weights how
    the bend is split. Parameters: as ``cc-cable`` plus per cable a slack length (negative:
    pretension, stored as a length offset), per segment the stiffness ratio ``k_t / EI_j``.
``statics+hysteresis``
    ``statics`` with each actuator's displacement passed through a play (backlash) operator
    of fitted width before it reaches the cable: the motion direction decides which side of
    the play the cable is on, so the same actuator positions reach different tips on a pull
    and on a release.

Options whose code is this module's (:data:`CALIBRATION_OPTIONS`; ``measured`` bounds the
fit, the others are part of the forward model and the fitted ``[mechanics]`` carries their
parameters):

``+measured``
    The geometry stays near the description's: segment lengths within 10 %, the marker
    within 4 mm, straight links of at most 5 mm.
``+release``
    Per cable a gain on the paid-out (positive) part of its displacement, apart from the
    pull: a released tendon goes partly slack.
``+slack`` (``linear`` only)
    Tendons that cannot push: per cable a slack length and a stiffness, the bends the
    convex elastic equilibrium of the taut ones (:func:`_slack_arcs`).
``+bendplay``
    A friction deadband of fitted radius around every segment's bend (:func:`bend_play`).
``+residual``
    A linear bend correction per segment on :func:`residual_features` (a constant, each
    actuator's displacement, its paid-out part, its direction memory), fitted by
    ridge-regularised Gauss-Newton with the physics model fixed (:func:`fit_residual`).
    Its feature groups (``RESIDUAL_GROUPS``, each needs ``residual``): ``+memory`` direction
    memories of several widths (:data:`MEMORY_PLAY_MM`: a Prandtl-Ishlinskii sum of plays
    per actuator, its weights fitted), ``+loadrelease`` a release under the load of the
    other tendons, ``+creep`` each actuator less its first-order lags (:func:`lag_features`,
    :data:`CREEP_LAG_S`: a robot that creeps after its cables), ``+bendmemory`` per segment
    the memory of its bend (:data:`BEND_MEMORY_RAD`) and ``+capstan`` the products
    ``b_j |b_i|`` of the bends of segments ``i <= j`` (:func:`bend_features`).

The fitted description carries the geometry (hole angles, length offsets) and everything
else the forward model needs in ``[mechanics]``; :func:`predict_with_description` evaluates
a fitted description (a file) on a recording, :func:`predict_tips_m` a model with explicit
parameters.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from cablectl.errors import ConfigError, KinematicsError
from cablectl.robot.description import RESIDUAL_GROUPS, RobotDescription, parse_model
from cablectl.robot.kinematics import (
    RoutedModel,
    arcs_to_u,
    cable_lengths,
    cable_lengths_jacobian_u,
    lengths_to_arcs,
    routed_model,
    segment_frames,
    tip_jacobian_u,
    u_to_arcs,
)

__all__ = [
    "BENCHMARK_MODELS",
    "CALIBRATION_OPTIONS",
    "DEFAULT_MODEL",
    "DEFAULT_RESIDUAL_RIDGE",
    "FIT_ONLY_OPTIONS",
    "MODELS",
    "ErrorStats",
    "MocapFit",
    "Recording",
    "bend_features",
    "bend_play",
    "description_model",
    "error_stats",
    "fit_recording",
    "fit_residual",
    "initial_parameters",
    "lag_features",
    "parse_mocap_model",
    "physics_model",
    "play_operator",
    "predict_tips_m",
    "predict_with_description",
    "read_recording",
    "residual_features",
    "rotation_from_vector",
    "select_samples",
    "split_by_time",
]

FloatArray = NDArray[np.float64]
MODELS = (
    "cc",
    "cc-inextensible",
    "cc-cable",
    "cc-cable+hysteresis",
    "cc-cable+coupling+hysteresis",
    "cc-cable+coupling+links+hysteresis",
    "cc-cable+routing+hysteresis",
    "cc-cable+friction+hysteresis",
    "cc-cable+coupling+twist+hysteresis",
    "linear+hysteresis",
    "linear+links+hysteresis",
    "linear+gravity+links+hysteresis",
    "statics",
    "statics+hysteresis",
    "cc-cable+coupling+links+hysteresis+measured+release",
    "cc-cable+coupling+links+hysteresis+bendplay",
    "cc-cable+coupling+links+hysteresis+measured+release+residual",
    "linear+measured+slack",
    "linear+links+hysteresis+measured+release+residual",
    "linear+links+hysteresis+release+bendplay+residual+memory+loadrelease+bendmemory+capstan+creep",
)
"""The models the tests try; any ``base+options`` of :func:`parse_mocap_model` is accepted."""
BENCHMARK_MODELS = (
    "cc",
    "cc-cable+coupling+links+hysteresis",
    "cc-cable+coupling+links+hysteresis+release",
    "cc-cable+coupling+links+hysteresis+residual",
    "cc-cable+coupling+links+hysteresis+measured",
    "cc-cable+coupling+links+hysteresis+measured+release",
    "cc-cable+coupling+links+hysteresis+measured+residual",
    "cc-cable+coupling+links+hysteresis+measured+release+residual",
    "linear+links+hysteresis+measured",
    "linear+links+hysteresis+measured+slack",
    "linear+links+hysteresis+measured+release",
    "linear+links+hysteresis+measured+release+residual",
    "linear+links+hysteresis+measured+release+residual+memory",
    "linear+links+hysteresis+measured+release+residual+loadrelease",
    "linear+links+hysteresis+measured+release+residual+creep",
    "linear+links+hysteresis+measured+release+residual+bendmemory",
    "linear+links+hysteresis+measured+release+residual+capstan",
    "linear+links+hysteresis+measured+release+residual+bendmemory+capstan",
    "linear+links+hysteresis+measured+release+residual+bendmemory+loadrelease+capstan",
)
"""The models ``benchmarks/bench_mocap.py`` compares (the slow ``statics`` ones were tried
before and left out: see the README)."""
DEFAULT_MODEL = "linear+links+hysteresis+measured+release+residual+bendmemory+capstan"
"""The model ``calibrate model --robot-file`` fits unless told: the best on the holdout."""
DEFAULT_RESIDUAL_RIDGE = 1e-3
"""The ``+residual`` stage's ridge (relative to the normal matrix's mean diagonal): the best
for :data:`DEFAULT_MODEL` on the holdout among 1e-6 ... 1e-2."""
_PER_SEGMENT = ("cc", "cc-inextensible")
CALIBRATION_OPTIONS = (
    "measured",
    "slack",
    "release",
    "bendplay",
    "residual",
    *RESIDUAL_GROUPS,
)
"""Options whose code is the calibration's (this module): ``measured`` only bounds the fit;
the others are part of the forward model, and the fitted description's ``[mechanics]``
carries their parameters (``bendplay`` is the friction deadband of every segment's bend,
see :func:`bend_play`)."""
FIT_ONLY_OPTIONS = ("measured",)
"""Options that shape the fit (bounds) and not the forward model: not in a fitted file."""

_CALIBRATION_BLOCKS = frozenset(
    {"release_gain", "bend_play_mrad", "residual_w", "release_slack_mm", "log_cable_stiffness"}
)


def parse_mocap_model(name: str) -> tuple[str, frozenset[str], frozenset[str]]:
    """Split ``base+options`` into the base, the description's options and the calibration's.

    Raises :class:`ConfigError` for an unknown base or option (via :func:`parse_model`).
    """
    parts = name.split("+")
    extras = [o for o in parts[1:] if o in CALIBRATION_OPTIONS]
    if len(set(extras)) != len(extras):
        raise ConfigError(f"model options must be distinct, got {parts[1:]}")
    kept = "+".join(p for p in parts if p not in CALIBRATION_OPTIONS)
    try:
        base, options = parse_model(kept)
        parse_model(description_model(name))
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    return base, options, frozenset(extras)


def description_model(name: str) -> str:
    """The part of a model name that a description's ``[mechanics] model`` holds: all but
    :data:`FIT_ONLY_OPTIONS`."""
    return "+".join(p for p in name.split("+") if p not in FIT_ONLY_OPTIONS)


def physics_model(name: str) -> str:
    """The model without its residual stage (``residual`` and its feature groups)."""
    stage = {"residual", *RESIDUAL_GROUPS}
    return "+".join(p for p in name.split("+") if p not in stage)


@dataclass(frozen=True, slots=True)
class Recording:
    """A motion-capture recording in the description's cable order."""

    timestamps_s: FloatArray
    labels: tuple[str, ...]
    positions_mm: FloatArray
    """(T, C) actuator positions, the description's cables in order."""
    tips_m: FloatArray
    """(T, 3) tracked marker positions, tracker frame."""


def _columns(description: RobotDescription) -> list[str]:
    cols = [c.actuator.column for c in description.cables]
    missing = [c.name for c, col in zip(description.cables, cols, strict=True) if col is None]
    if missing:
        raise ConfigError(f"robot file: no actuator.column for cables {missing}")
    return [str(c) for c in cols]


def read_recording(path: str | Path, description: RobotDescription) -> Recording:
    """Read a recording CSV; raise :class:`ConfigError` on a missing file, column or value."""
    cols = _columns(description)
    try:
        with Path(path).open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ConfigError(f"cannot read recording {path}: {exc}") from exc
    if not rows:
        raise ConfigError(f"recording {path} has no rows")
    need = ["timestamp", "tip_x", "tip_y", "tip_z", *cols]
    absent = [c for c in need if c not in rows[0]]
    if absent:
        raise ConfigError(f"recording {path} lacks the columns {absent}")
    try:
        ts = np.array([float(r["timestamp"]) for r in rows])
        pos = np.array([[float(r[c]) for c in cols] for r in rows])
        tips = np.array([[float(r[k]) for k in ("tip_x", "tip_y", "tip_z")] for r in rows])
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"recording {path}: a value is not a number ({exc})") from exc
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(tips)) and np.all(np.isfinite(ts))):
        raise ConfigError(f"recording {path}: values must be finite")
    order = np.argsort(ts, kind="stable")
    labels = tuple(str(rows[i].get("pattern_label", "")) for i in order)
    return Recording(ts[order], labels, pos[order], tips[order] * 1e-3)


def select_samples(recording: Recording, *, exclude_labels: tuple[str, ...] = ()) -> Recording:
    """The samples whose ``pattern_label`` contains none of ``exclude_labels``.

    Raises :class:`ConfigError` if none are left.
    """
    keep = np.array([not any(x in lab for x in exclude_labels) for lab in recording.labels])
    if not keep.any():
        raise ConfigError(f"no samples left without the labels {list(exclude_labels)}")
    return Recording(
        recording.timestamps_s[keep],
        tuple(lab for lab, k in zip(recording.labels, keep, strict=True) if k),
        recording.positions_mm[keep],
        recording.tips_m[keep],
    )


def split_by_time(recording: Recording, fraction: float) -> tuple[Recording, Recording]:
    """The first ``1 - fraction`` of a recording (by time) and the last ``fraction``.

    For model selection without the validation file: fit the first part, score the last.
    Raises :class:`ConfigError` unless ``0 < fraction < 1`` leaves samples on both sides.
    """
    count = recording.timestamps_s.shape[0]
    cut = round(count * (1.0 - fraction))
    if not 0.0 < fraction < 1.0 or not 0 < cut < count:
        raise ConfigError(f"cannot hold out {fraction} of {count} samples")

    def part(sl: slice) -> Recording:
        return Recording(
            recording.timestamps_s[sl],
            recording.labels[sl],
            recording.positions_mm[sl],
            recording.tips_m[sl],
        )

    return part(slice(0, cut)), part(slice(cut, count))


def rotation_from_vector(v: ArrayLike) -> FloatArray:
    """Rotation matrix (3, 3) of an axis-angle vector (rad), Rodrigues' formula."""
    w = np.asarray(v, dtype=np.float64)
    angle = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    # sin(a)/a and (1 - cos a)/a^2 stay exact at a = 0
    a = math.sin(angle) / angle if angle > 1e-12 else 1.0
    b = (1.0 - math.cos(angle)) / angle**2 if angle > 1e-6 else 0.5
    out: FloatArray = np.eye(3) + a * k + b * (k @ k)
    return out


def bend_play(bend_rad: ArrayLike, radius_rad: ArrayLike) -> FloatArray:
    """Vector play (stop) operator along axis 0: a friction deadband around each bend.

    Parameters
    ----------
    bend_rad : array-like, shape (T, N, 2)
        The bend vectors (``s * (kx, ky)``, rad) the model without friction predicts, in time
        order.
    radius_rad : array-like, shape (N,)
        Per segment the deadband radius, rad.

    Returns
    -------
    ndarray, shape (T, N, 2)
        The bends with friction: the output starts at the input and keeps its value while
        the input stays within ``radius`` of it; beyond, it is dragged along at that
        distance (the segment stays where it was until the cables' pull beats friction).
    """
    xs = np.asarray(bend_rad, dtype=np.float64)
    r = np.asarray(radius_rad, dtype=np.float64)
    out = np.empty_like(xs)
    y = xs[0].copy()
    for t in range(xs.shape[0]):
        gap = y - xs[t]
        norm = np.sqrt(np.sum(gap * gap, axis=-1))
        shrink = np.minimum(1.0, r / np.maximum(norm, 1e-300))
        y = xs[t] + gap * shrink[..., None]
        out[t] = y
    return out


RESIDUAL_PLAY_MM = 1.0
"""The play width of the residual's direction feature, mm."""
MEMORY_PLAY_MM = (0.25, 0.5, 1.0, 2.0, 4.0)
"""``+memory``: the widths of the actuators' direction memories, mm (over the fitted plays,
0-2 mm, and beyond: a Prandtl-Ishlinskii sum of plays whose weights the residual fits)."""
CREEP_LAG_S = (1.0, 4.0, 16.0)
"""``+creep``: the time constants of the actuators' lags, s (samples are 0.55 s apart)."""
BEND_MEMORY_RAD = (0.03, 0.1, 0.3)
"""``+bendmemory``: the radii of the segments' bend memories, rad (the tip's hysteresis,
about 5 mm over 187 mm, is 0.03 rad; 0.3 rad remembers the direction of the last large
bend; chosen on the holdout over (0.03,), (0.1,), (0.03, 0.1), (0.01, 0.03, 0.1) and
(0.02, 0.05, 0.1, 0.2))."""


def residual_features(
    displacement_mm: ArrayLike,
    play_mm: tuple[float, ...] = (RESIDUAL_PLAY_MM,),
    *,
    load_release: bool = False,
) -> FloatArray:
    """The actuator features of the ``+residual`` bend correction: what the robot knows.

    Parameters
    ----------
    displacement_mm : array-like, shape (T, C)
        Every actuator's displacement from its zero, mm, in time order.
    play_mm : tuple of float, length W
        The widths of the direction memories, mm (``+memory``: several).
    load_release : bool
        ``+loadrelease``: add per actuator its released part times the pull of all the
        others (``max(d_c, 0) sum_{c' != c} max(-d_c', 0) / 25 mm^2``): a release under load.

    Returns
    -------
    ndarray, shape (T, 1 + 2 C + W C [+ C])
        A constant, the displacements, their released (positive) parts (both over 5 mm),
        for each width ``w`` each actuator's direction memory ``(d - play(d, w)) / (w / 2)``
        in [-1, 1] (+1 after a release, -1 after a pull) and, with ``load_release``, the
        load terms.
    """
    d = np.asarray(displacement_mm, dtype=np.float64)
    ones = np.ones((d.shape[0], 1))
    parts = [ones, d / 5.0, np.maximum(d, 0.0) / 5.0]
    for w in play_mm:
        parts.append((d - play_operator(d, np.full(d.shape[1], w))) / (0.5 * w))
    if load_release:
        pull = np.maximum(-d, 0.0)
        others = np.sum(pull, axis=1, keepdims=True) - pull
        parts.append(np.maximum(d, 0.0) * others / 25.0)
    out: FloatArray = np.concatenate(parts, axis=1)
    return out


def lag_features(
    displacement_mm: ArrayLike, timestamps_s: ArrayLike, lags_s: tuple[float, ...]
) -> FloatArray:
    """The ``+creep`` features: how far each actuator is ahead of a slow follower of it.

    Parameters
    ----------
    displacement_mm : array-like, shape (T, C)
        Every actuator's displacement from its zero, mm, in time order.
    timestamps_s : array-like, shape (T,)
        The samples' times, s (non-decreasing).
    lags_s : tuple of float, length K
        Time constants, s.

    Returns
    -------
    ndarray, shape (T, K C)
        Per time constant ``tau`` the displacement less its first-order lag
        ``y += (1 - exp(-dt / tau)) (d - y)`` (from ``y = d[0]``), mm: a robot that creeps
        after its cables (viscoelastic backbone and tendons) is that far behind.
    """
    d = np.asarray(displacement_mm, dtype=np.float64)
    ts = np.asarray(timestamps_s, dtype=np.float64)
    parts = [np.zeros((d.shape[0], 0))]
    dt = np.diff(ts, prepend=ts[:1])
    for tau in lags_s:
        keep = np.exp(-dt / tau)
        y = d[0].copy()
        out = np.empty_like(d)
        for t in range(d.shape[0]):
            y = keep[t] * y + (1.0 - keep[t]) * d[t]
            out[t] = y
        parts.append(d - out)
    result: FloatArray = np.concatenate(parts, axis=1)
    return result


def bend_features(
    bends_rad: ArrayLike, memory_rad: tuple[float, ...] = (), *, capstan: bool = False
) -> FloatArray:
    """The bend features of the ``+residual`` correction, from the physics model's bends.

    Parameters
    ----------
    bends_rad : array-like, shape (T, N, 2)
        Every segment's bend vector ``s (kx, ky)``, rad, in time order, before the residual.
    memory_rad : tuple of float, length R
        ``+bendmemory``: per radius ``r`` each segment's bend memory
        ``(b - bend_play(b, r)) / r`` (a unit-bounded vector: where the bend came from).
    capstan : bool
        ``+capstan``: for every pair ``i <= j`` the bend of segment ``j`` times the size of
        segment ``i``'s, ``b_j |b_i|``: for ``i < j`` friction of the bent segments below
        on the cables that pass them, growing with their bend (the same-direction bends),
        for ``i = j`` a segment that stiffens as it bends.

    Returns
    -------
    ndarray, shape (T, 2 N R [+ N (N + 1)])
    """
    b = np.asarray(bends_rad, dtype=np.float64)
    t, n, _ = b.shape
    parts = [np.zeros((t, 0))]
    for r in memory_rad:
        mem = (b - bend_play(b, np.full(n, r))) / r
        parts.append(mem.reshape(t, 2 * n))
    if capstan:
        size = np.sqrt(np.sum(b * b, axis=-1))
        for i in range(n):
            for j in range(i, n):
                parts.append(b[:, j, :] * size[:, i, None])
    out: FloatArray = np.concatenate(parts, axis=1)
    return out


def play_operator(x: ArrayLike, width: ArrayLike) -> FloatArray:
    """Backlash (play) operator along axis 0: the output follows ``x`` only beyond ``width/2``.

    ``x`` is (T, C), ``width`` (C,); the output starts at ``x[0]`` and is moved by the input
    only when the input leaves the band ``[y - width/2, y + width/2]``.
    """
    xs = np.asarray(x, dtype=np.float64)
    half = 0.5 * np.asarray(width, dtype=np.float64)
    out = np.empty_like(xs)
    y = xs[0].copy()
    for t in range(xs.shape[0]):
        y = np.minimum(np.maximum(y, xs[t] - half), xs[t] + half)
        out[t] = y
    return out


# -- parameters --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Block:
    name: str
    init: FloatArray
    lower: FloatArray
    upper: FloatArray
    scale: FloatArray


@dataclass(frozen=True, slots=True)
class _Layout:
    blocks: tuple[_Block, ...]

    def split(self, x: FloatArray) -> dict[str, FloatArray]:
        out: dict[str, FloatArray] = {}
        i = 0
        for b in self.blocks:
            out[b.name] = x[i : i + b.init.size]
            i += b.init.size
        return out

    def stack(self, attr: str) -> FloatArray:
        return np.concatenate([getattr(b, attr) for b in self.blocks])


def _block(name: str, init: ArrayLike, bound: ArrayLike, scale: ArrayLike) -> _Block:
    i = np.atleast_1d(np.asarray(init, dtype=np.float64))
    bnd = np.broadcast_to(np.asarray(bound, dtype=np.float64), i.shape)
    return _Block(
        name, i, i - bnd, i + bnd, np.broadcast_to(np.asarray(scale, dtype=np.float64), i.shape)
    )


# -- models ------------------------------------------------------------------------------


def _with_geometry(
    description: RobotDescription,
    cable_angles: FloatArray,
    length_scale: FloatArray,
    through_scale: FloatArray | None = None,
) -> RobotDescription:
    """The description with each cable's holes turned by its angle (along its whole route),
    the segments' rest lengths scaled and, with ``through_scale``, the radius of the holes a
    cable passes below the segment it ends on scaled per (segment passed, segment ended on)
    pair, row by row (``i < e``)."""
    data: dict[str, Any] = description.model_dump()
    n = len(data["segments"])
    pairs = {pair: k for k, pair in enumerate((i, e) for e in range(n) for i in range(e))}
    for j, seg in enumerate(data["segments"]):
        seg["rest_length_m"] *= float(length_scale[j])
    for cab, turn in zip(data["cables"], cable_angles, strict=True):
        end = cab["ends_on_segment"] - 1
        for i, hole in enumerate(cab["route"]):
            hole["angle_rad"] = math.remainder(hole["angle_rad"] + float(turn), 2 * math.pi)
            if through_scale is not None and i < end:
                hole["radius_m"] *= float(through_scale[pairs[(i, end)]])
    return RobotDescription.model_validate(data)


def _marker(
    arcs: FloatArray,
    offset_m: float,
    links_m: FloatArray | None = None,
    twist_per_rad: FloatArray | None = None,
) -> FloatArray:
    """Marker positions: ``offset_m`` beyond the tip along its axis; with ``links_m`` a
    straight piece of that length after each segment's arc; with ``twist_per_rad`` the frame
    after segment ``j`` (below the last) turned about its axis by ``twist_j`` times its bend."""
    if links_m is None and twist_per_rad is None:
        frames = segment_frames(arcs)[..., -1, :, :]
    else:
        n = arcs.shape[-2]
        links = np.zeros(n) if links_m is None else links_m
        twist = np.zeros(n - 1) if twist_per_rad is None else twist_per_rad
        frames = np.broadcast_to(np.eye(4), (*arcs.shape[:-2], 4, 4)).copy()
        for j in range(n):
            local = segment_frames(arcs[..., j : j + 1, :])[..., 1, :, :]
            frames = frames @ local
            frames[..., :3, 3] += float(links[j]) * frames[..., :3, 2]
            if j < n - 1 and twist[j] != 0.0:
                psi = twist[j] * arcs[..., j, 0] * arcs[..., j, 1]
                rz = np.zeros((*psi.shape, 4, 4))
                rz[..., 0, 0] = rz[..., 1, 1] = np.cos(psi)
                rz[..., 0, 1] = -np.sin(psi)
                rz[..., 1, 0] = np.sin(psi)
                rz[..., 2, 2] = rz[..., 3, 3] = 1.0
                frames = frames @ rz
    result: FloatArray = frames[..., :3, 3] + offset_m * frames[..., :3, 2]
    return result


def _inextensible_arcs(change_m: FloatArray, m: RoutedModel) -> FloatArray:
    """Shapes (T, N, 3) from the cables' length changes (T, C), every segment at rest length.

    Per segment (from the base) the changes of its own cables, less the part the segments
    below explain, are fitted by ``dS - S (kx x + ky y)``; the common ``dS`` is dropped and
    ``S k`` gives the bend: ``|S k| = 2n sin(kappa s / (2n))`` (``kappa s`` if continuous).
    """
    remaining = change_m.copy()
    t = change_m.shape[0]
    u = np.zeros((t, m.segment_count, 3))
    u[..., 0] = m.rest_length_m
    for j in range(m.segment_count):
        idx = m.own_cables[j]
        _, skx, sky = m.solve_matrices[j] @ remaining[:, idx].T
        norm = np.hypot(skx, sky)
        s = float(m.rest_length_m[j])
        h = float(m.half_inv_sections[j])
        kappa = norm / s if h == 0.0 else np.arcsin(np.minimum(norm * h, 1.0)) / (h * s)
        scale = kappa / np.maximum(norm, 1e-300)
        u[:, j, 1], u[:, j, 2] = skx * scale, sky * scale
        straight = np.zeros_like(u)
        straight[..., 0] = m.rest_length_m
        only_j = straight.copy()
        only_j[:, j] = u[:, j]
        remaining -= cable_lengths(u_to_arcs(only_j), m) - cable_lengths(u_to_arcs(straight), m)
    return u_to_arcs(u)


def _bend_matrix(m: RoutedModel) -> FloatArray:
    """(C, 2N) m²: each cable's length change per unit of each segment's curvature components
    ``(u_x, u_y)`` (1/m), at rest length (the linear model's ``A``)."""
    n = m.segment_count
    a = np.zeros((m.cable_count, 2 * n))
    for j in range(n):
        s = float(m.rest_length_m[j])
        a[:, 2 * j] = -s * m.hole_x_m[:, j] * m.passes[:, j]
        a[:, 2 * j + 1] = -s * m.hole_y_m[:, j] * m.passes[:, j]
    return a


def _slack_arcs(
    change_m: FloatArray,
    m: RoutedModel,
    log_weight: FloatArray,
    log_cable_stiffness: FloatArray,
    slack_m: FloatArray,
    iterations: int = 12,
    smooth_m: float = 2e-5,
) -> FloatArray:
    """Shapes (T, N, 3) at rest length: the elastic equilibrium of tendons that go slack.

    Minimises ``sum_c w_c h(A_c k - a_c - slack_c)^2 / 2 + sum_j lambda_j |k_j|^2 / 2`` per
    sample, with ``A`` the cables' length change per bend (as in ``linear``), ``a_c`` the
    commanded change, ``w_c = 10**log_cable_stiffness_c`` (the tendon and servo's stiffness,
    relative) and ``h`` a smoothed hinge (width ``smooth_m``): a tendon pulls only when its
    path is longer than what its actuator leaves it, so a released tendon goes slack and a
    pulled one is resisted by the taut others in proportion to their stiffness. Convex: damped
    Gauss-Newton from the straight shape, a fixed number of steps (deterministic).
    """
    n = m.segment_count
    a = _bend_matrix(m)
    w = 10.0**log_cable_stiffness
    typical = float(np.mean(np.diag(a.T @ a)))
    reg = np.repeat(10.0**log_weight, 2) * typical
    target = change_m + slack_m
    k = np.zeros((change_m.shape[0], 2 * n))
    eye = np.diag(reg)
    for _ in range(iterations):
        stretch = k @ a.T - target
        root = np.sqrt(stretch * stretch + smooth_m * smooth_m)
        h = 0.5 * (stretch + root)
        dh = 0.5 * (1.0 + stretch / root)
        grad = (w * h * dh) @ a + k * reg
        hess = a.T @ ((w * dh * dh)[:, :, None] * a) + eye
        k = k - np.linalg.solve(hess, grad[..., None])[..., 0]
    u = np.empty((change_m.shape[0], n, 3))
    u[..., 0] = m.rest_length_m
    u[..., 1] = k[:, 0::2]
    u[..., 2] = k[:, 1::2]
    return u_to_arcs(u)


def _linear_arcs(
    change_m: FloatArray,
    m: RoutedModel,
    log_weight: FloatArray,
    gravity_m: FloatArray | None = None,
    iterations: int = 8,
) -> FloatArray:
    """Shapes (T, N, 3) at rest length: regularised least squares of all cables' changes.

    With ``gravity_m`` (3,), the weight of a lumped mass at every segment tip over the cable
    stiffness, in the robot base frame: its generalised force ``sum_j J_j^T g`` joins the
    right-hand side, solved by fixed-point iteration from the gravity-free shape.
    """
    n = m.segment_count
    a = _bend_matrix(m)
    ata = a.T @ a
    typical = float(np.mean(np.diag(ata)))
    reg = np.repeat(10.0**log_weight, 2) * typical
    rhs = change_m @ a
    u = np.empty((change_m.shape[0], n, 3))
    u[..., 0] = m.rest_length_m
    inverse: FloatArray = np.linalg.inv(ata + np.diag(reg)).astype(np.float64)
    k: FloatArray = rhs @ inverse
    if gravity_m is not None:
        for _ in range(iterations):
            u[..., 1], u[..., 2] = k[:, 0::2], k[:, 1::2]
            force = np.zeros_like(k)
            for j in range(1, n + 1):
                jac = tip_jacobian_u(u[:, :j, :])[:, :3, :, 1:].reshape(-1, 3, 2 * j)
                force[:, : 2 * j] += np.einsum("tij,i->tj", jac, gravity_m)
            k = (rhs + force) @ inverse
    u[..., 1] = k[:, 0::2]
    u[..., 2] = k[:, 1::2]
    return u_to_arcs(u)


def _attenuate(arcs: FloatArray, mu: FloatArray) -> FloatArray:
    """Segment ``j >= 2`` bends by ``exp(-mu_j * total bend below it)`` of its kinematic bend:
    friction in the holes of the segments below eats the pull of the cables that pass them
    (capstan), more the more those segments are bent."""
    out = np.asarray(arcs, dtype=np.float64).copy()
    below = np.cumsum(out[..., 0] * out[..., 1], axis=-1)
    out[..., 1:, 1] *= np.exp(-mu * below[..., :-1])
    return out


def _couple(arcs: FloatArray, a: FloatArray) -> FloatArray:
    """``k_i + sum_{j > i} a_ij k_j`` for every segment ``i`` (``a`` row by row, i < j)."""
    u = arcs_to_u(arcs)
    out = u.copy()
    n = u.shape[-2]
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    for (i, j), coef in zip(pairs, a, strict=True):
        out[..., i, 1:] += coef * u[..., j, 1:]
    return u_to_arcs(out)


class _Statics:
    """The gravity-free energy minimum, solved per sample by damped Gauss-Newton (warm start)."""

    def __init__(self) -> None:
        self.warm: dict[int, FloatArray] = {}

    def solve(
        self,
        m: RoutedModel,
        available_m: FloatArray,
        ratio_per_m2: FloatArray,
        key: int,
        iterations: int = 40,
    ) -> FloatArray:
        """Curvature vectors (T, N, 2) of the minimum; ``ratio`` = k_t / EI per segment."""
        t, n = available_m.shape[0], m.segment_count
        k = self.warm.get(key)
        k = np.zeros((t, n, 2)) if k is None or k.shape != (t, n, 2) else k.copy()
        u = np.empty((t, n, 3))
        u[..., 0] = m.rest_length_m
        bend_weight = np.repeat(m.rest_length_m / ratio_per_m2, 2)  # EI s / k_t
        for _ in range(iterations):
            u[..., 1:] = k
            path = cable_lengths(u_to_arcs(u), m)
            jac = cable_lengths_jacobian_u(u, m)[..., 1:].reshape(t, m.cable_count, 2 * n)
            stretch = path - available_m
            # a smooth hinge (width 5 um) keeps the Newton steps well defined at slack
            eps = 5e-6
            root = np.sqrt(stretch * stretch + eps * eps)
            tension = 0.5 * (stretch + root)
            dtension = 0.5 * (1.0 + stretch / root)
            q = k.reshape(t, 2 * n)
            grad = bend_weight * q + np.einsum("tc,tci->ti", tension, jac)
            hess = np.einsum("tc,tci,tcj->tij", dtension, jac, jac)
            hess += np.eye(2 * n) * bend_weight
            step = np.linalg.solve(hess, grad[..., None])[..., 0]
            limit = 0.5 * np.repeat(m.max_curvature_per_m, 2)
            step = np.clip(step, -limit, limit)
            k = (q - step).reshape(t, n, 2)
            if float(np.max(np.abs(step))) < 1e-9:
                break
        self.warm[key] = k
        return k


@dataclass
class _Problem:
    description: RobotDescription
    model: str
    layout: _Layout = field(init=False)
    play_widths: tuple[float, ...] = field(init=False)
    bend_radii: tuple[float, ...] = field(init=False)
    lags_s: tuple[float, ...] = field(init=False)
    base: str = field(init=False)
    options: frozenset[str] = field(init=False)
    extras: frozenset[str] = field(init=False)
    statics: _Statics = field(default_factory=_Statics)

    def __post_init__(self) -> None:
        self.base, self.options, self.extras = parse_mocap_model(self.model)
        d = self.description
        n, c = d.segment_count, d.cable_count
        mech = d.mechanics
        # +measured: the geometry stays near the description's (lengths within 10 %, the
        # marker within 4 mm, straight links of at most 5 mm): the data must be explained by
        # the mechanics, not by a robot of other proportions
        held = "measured" in self.extras
        blocks = [
            _block("base_position_mm", np.array(mech.base_position_m) * 1e3, 300.0, 10.0),
            _block("base_rotation_rad", mech.base_rotation_vector_rad, math.pi, 0.1),
            _block("marker_offset_mm", mech.marker_offset_m * 1e3, 4.0 if held else 20.0, 1.0),
            _block("segment_length_scale", np.ones(n), 0.1 if held else 0.5, 0.05),
        ]
        if self.base in _PER_SEGMENT:
            # per segment: one turn of its cable set and one gain
            blocks.append(_block("set_angle_rad", np.zeros(n), 0.6, 0.1))
            blocks.append(_block("segment_gain", np.ones(n), [0.9] * n, 0.1))
        else:
            blocks.append(_block("cable_angle_rad", np.zeros(c), 0.6, 0.1))
            blocks.append(_block("cable_gain", np.ones(c), 0.9, 0.1))
        if self.base == "linear":
            blocks.append(_block("log_bend_weight", np.full(n, -2.0), 4.0, 0.3))
        if self.base == "statics":
            blocks.append(_block("cable_slack_mm", np.zeros(c), [8.0] * c, 0.3))
            # log10 of k_t / EI [1/m^2]: about 1e6 for this robot's backbone and tendons
            blocks.append(_block("log_stiffness_ratio", np.full(n, 6.0), 3.0, 0.3))
        if "coupling" in self.options:
            blocks.append(_block("coupling", np.zeros(n * (n - 1) // 2), 1.0, 0.05))
        if "routing" in self.options:
            blocks.append(_block("through_radius_scale", np.ones(n * (n - 1) // 2), 0.6, 0.05))
        if "friction" in self.options:
            blocks.append(
                _Block(
                    "friction",
                    np.full(n - 1, 0.05),
                    np.zeros(n - 1),
                    np.full(n - 1, 2.0),
                    np.full(n - 1, 0.05),
                )
            )
        if "twist" in self.options:
            blocks.append(_block("twist", np.zeros(n - 1), 2.0, 0.05))
        if "gravity" in self.options:
            if self.base != "linear":
                raise ConfigError("the gravity option needs the linear model (a compliant one)")
            blocks.append(_block("gravity_um", [0.0, 0.0, -1.0], 100.0, 1.0))
        if "links" in self.options:
            blocks.append(
                _Block(
                    "link_mm",
                    np.full(n, 2.0),
                    np.zeros(n),
                    np.full(n, 5.0 if held else 40.0),
                    np.ones(n),
                )
            )
        if "hysteresis" in self.options:
            blocks.append(
                _Block("play_mm", np.full(c, 0.5), np.zeros(c), np.full(c, 8.0), np.full(c, 0.3))
            )
        if "slack" in self.extras:
            if self.base != "linear":
                raise ConfigError("the slack option needs the linear model")
            blocks.append(_block("release_slack_mm", np.zeros(c), 5.0, 0.3))
            blocks.append(_block("log_cable_stiffness", np.zeros(c), 3.0, 0.3))
        if "release" in self.extras:
            blocks.append(
                _Block("release_gain", np.ones(c), np.zeros(c), np.full(c, 4.0), np.full(c, 0.1))
            )
        # the residual's memories: the file's when it was fitted with this model
        own = mech.model == description_model(self.model)
        self.play_widths = (
            mech.residual_play_mm
            if own and mech.residual_play_mm
            else MEMORY_PLAY_MM
            if "memory" in self.extras
            else (RESIDUAL_PLAY_MM,)
        )
        self.bend_radii = (
            mech.residual_bend_memory_rad
            if own and mech.residual_bend_memory_rad
            else BEND_MEMORY_RAD
            if "bendmemory" in self.extras
            else ()
        )
        self.lags_s = (
            mech.residual_lag_s
            if own and mech.residual_lag_s
            else CREEP_LAG_S
            if "creep" in self.extras
            else ()
        )
        if "residual" in self.extras:
            size = self.feature_count() * 2 * n
            blocks.append(
                _Block(
                    "residual_w",
                    np.zeros(size),
                    np.full(size, -np.inf),
                    np.full(size, np.inf),
                    np.ones(size),
                )
            )
        if "bendplay" in self.extras:
            blocks.append(
                _Block(
                    "bend_play_mrad",
                    np.full(n, 5.0),
                    np.zeros(n),
                    np.full(n, 300.0),
                    np.full(n, 5.0),
                )
            )
        self.layout = _Layout(tuple(blocks))

    def feature_count(self) -> int:
        """How many features the residual correction has (:meth:`features`)."""
        n, c = self.description.segment_count, self.description.cable_count
        return (
            1
            + 2 * c
            + c * len(self.play_widths)
            + (c if "loadrelease" in self.extras else 0)
            + c * len(self.lags_s)
            + 2 * n * len(self.bend_radii)
            + (n * (n + 1) if "capstan" in self.extras else 0)
        )

    def features(
        self, displacement_mm: FloatArray, timestamps_s: FloatArray, physics_arcs: FloatArray
    ) -> FloatArray:
        """The residual's features (T, F): the actuators' and the physics bends'."""
        phi = residual_features(
            displacement_mm, self.play_widths, load_release="loadrelease" in self.extras
        )
        if self.lags_s:
            phi = np.concatenate([phi, lag_features(displacement_mm, timestamps_s, self.lags_s)], 1)
        if self.bend_radii or "capstan" in self.extras:
            u = arcs_to_u(physics_arcs)
            bends = u[..., 1:] * u[..., :1]
            extra = bend_features(bends, self.bend_radii, capstan="capstan" in self.extras)
            phi = np.concatenate([phi, extra], axis=1)
        return phi

    def _angles(self, p: dict[str, FloatArray]) -> FloatArray:
        if "cable_angle_rad" in p:
            return p["cable_angle_rad"]
        ends = [cab.ends_on_segment - 1 for cab in self.description.cables]
        angles: FloatArray = p["set_angle_rad"][ends]
        return angles

    def base_pose(self, p: dict[str, FloatArray]) -> tuple[FloatArray, FloatArray]:
        return rotation_from_vector(p["base_rotation_rad"]), p["base_position_mm"] * 1e-3

    def predict(self, x: FloatArray, rec: Recording, key: int) -> FloatArray:
        """Predicted marker positions (T, 3) in the tracker frame, m."""
        p = self.layout.split(x)
        return self.to_tracker(self.arcs(p, rec, key), p)

    def arcs(self, p: dict[str, FloatArray], rec: Recording, key: int) -> FloatArray:
        """The shapes (T, N, 3) the model predicts for a recording, ``(s, kappa, phi)``."""
        d = _with_geometry(
            self.description,
            self._angles(p),
            p["segment_length_scale"],
            p.get("through_radius_scale"),
        )
        m = routed_model(d)
        gain = p["segment_gain"][m.ends_on] if "segment_gain" in p else p["cable_gain"]
        disp = rec.positions_mm - m.zero_mm
        disp_raw = disp
        if "play_mm" in p:
            disp = play_operator(disp, p["play_mm"])
        if "release_gain" in p:
            # a released cable goes (partly) slack: its pay-out moves the shape less than a pull
            disp = np.minimum(disp, 0.0) + p["release_gain"] * np.maximum(disp, 0.0)
        if self.base == "linear":
            gravity = None
            if "gravity_um" in p:
                # given in the tracker frame (where "down" is one fixed direction)
                gravity = self.base_pose(p)[0].T @ (p["gravity_um"] * 1e-6)
            change = -m.sign * 1e-3 * gain * disp
            if "release_slack_mm" in p:
                arcs = _slack_arcs(
                    change,
                    m,
                    p["log_bend_weight"],
                    p["log_cable_stiffness"],
                    1e-3 * p["release_slack_mm"],
                )
            else:
                arcs = _linear_arcs(change, m, p["log_bend_weight"], gravity)
            # as with cc: the segments' coupling and the friction of the bent ones below
            if "coupling" in p:
                arcs = _couple(arcs, p["coupling"])
            if "friction" in p:
                arcs = _attenuate(arcs, p["friction"])
        elif self.base.startswith("cc"):
            change = -m.sign * 1e-3 * gain * disp
            arcs = (
                lengths_to_arcs(m.zero_lengths_m + change, m)
                if self.base == "cc"
                else _inextensible_arcs(change, m)
            )
            if "coupling" in p:
                arcs = _couple(arcs, p["coupling"])
            if "friction" in p:
                arcs = _attenuate(arcs, p["friction"])
        else:
            available = (
                m.zero_lengths_m
                + 1e-3 * p["cable_slack_mm"]
                - m.sign * 1e-3 * p["cable_gain"] * disp
            )
            k = self.statics.solve(m, available, 10.0 ** p["log_stiffness_ratio"], key)
            u = np.empty((k.shape[0], m.segment_count, 3))
            u[..., 0] = m.rest_length_m
            u[..., 1:] = k
            arcs = u_to_arcs(u)
        if "bend_play_mrad" in p:
            u = arcs_to_u(arcs)
            s = u[..., :1]
            u[..., 1:] = bend_play(u[..., 1:] * s, 1e-3 * p["bend_play_mrad"]) / s
            arcs = u_to_arcs(u)
        if "residual_w" in p:
            u = arcs_to_u(arcs)
            s = u[..., :1]
            w = p["residual_w"].reshape(-1, 2 * m.segment_count)
            extra = self.features(disp_raw, rec.timestamps_s, arcs) @ w
            u[..., 1:] += extra.reshape(u.shape[0], m.segment_count, 2) / s
            arcs = u_to_arcs(u)
        return arcs

    def to_tracker(self, arcs: FloatArray, p: dict[str, FloatArray]) -> FloatArray:
        """Marker positions (T, 3) [m] in the tracker frame of the shapes ``arcs``."""
        links = p["link_mm"] * 1e-3 if "link_mm" in p else None
        marker = _marker(arcs, float(p["marker_offset_mm"][0]) * 1e-3, links, p.get("twist"))
        rot, pos = self.base_pose(p)
        result: FloatArray = marker @ rot.T + pos
        return result

    def fitted_description(self, x: FloatArray) -> RobotDescription:
        p = self.layout.split(x)
        d = _with_geometry(
            self.description,
            self._angles(p),
            p["segment_length_scale"],
            p.get("through_radius_scale"),
        )
        data: dict[str, Any] = d.model_dump()
        mech = data["mechanics"]
        mech["base_position_m"] = tuple(float(v) * 1e-3 for v in p["base_position_mm"])
        mech["base_rotation_vector_rad"] = tuple(float(v) for v in p["base_rotation_rad"])
        mech["marker_offset_m"] = float(p["marker_offset_mm"][0]) * 1e-3
        c = d.cable_count
        if "segment_gain" in p:
            gains = p["segment_gain"][[cab.ends_on_segment - 1 for cab in d.cables]]
        else:
            gains = p["cable_gain"]
        slack = p["cable_slack_mm"] if "cable_slack_mm" in p else np.zeros(c)
        play = p["play_mm"] if "play_mm" in p else np.zeros(c)
        mech["cables"] = [
            {"gain": float(g), "slack_mm": float(max(s, 0.0)), "hysteresis_mm": float(w)}
            for g, s, w in zip(gains, slack, play, strict=True)
        ]
        if "release_gain" in p:
            for cab_mech, g in zip(mech["cables"], p["release_gain"], strict=True):
                cab_mech["release_gain"] = float(g)
        if "release_slack_mm" in p:
            for cab_mech, s_mm, k in zip(
                mech["cables"], p["release_slack_mm"], p["log_cable_stiffness"], strict=True
            ):
                cab_mech["slack_length_mm"] = float(s_mm)
                cab_mech["log10_stiffness"] = float(k)
        if "bend_play_mrad" in p:
            mech["bend_play_rad"] = [float(v) * 1e-3 for v in p["bend_play_mrad"]]
        if "residual_w" in p:
            rows = np.asarray(p["residual_w"]).reshape(-1, 2 * d.segment_count)
            mech["residual_bend_rad"] = [[float(v) for v in row] for row in rows]
            mech["residual_play_mm"] = list(self.play_widths)
            mech["residual_bend_memory_rad"] = list(self.bend_radii)
            mech["residual_lag_s"] = list(self.lags_s)
        # negative fitted slack is a cable crimped short: an offset, not slack
        for cab, s in zip(data["cables"], slack, strict=True):
            cab["length_offset_m"] = float(min(s, 0.0)) * 1e-3 + cab["length_offset_m"]
        if "log_bend_weight" in p:
            mech["log10_bend_weight"] = [float(v) for v in p["log_bend_weight"]]
        if "coupling" in p:
            mech["coupling"] = [float(v) for v in p["coupling"]]
        if "log_stiffness_ratio" in p:
            mech["log10_stiffness_ratio"] = [float(v) for v in p["log_stiffness_ratio"]]
        if "friction" in p:
            mech["friction_per_rad"] = [float(v) for v in p["friction"]]
        if "gravity_um" in p:
            mech["gravity_m"] = [float(v) * 1e-6 for v in p["gravity_um"]]
        if "twist" in p:
            mech["twist_per_rad"] = [float(v) for v in p["twist"]]
        if "link_mm" in p:
            mech["links_m"] = [float(v) * 1e-3 for v in p["link_mm"]]
        mech["model"] = description_model(self.model)
        return RobotDescription.model_validate(data)


# -- fitting -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ErrorStats:
    """Tip error statistics of a prediction, mm."""

    rmse_mm: float
    median_mm: float
    p95_mm: float
    max_mm: float
    count: int

    def as_dict(self) -> dict[str, float | int]:
        """JSON-ready."""
        return {
            "rmse_mm": self.rmse_mm,
            "median_mm": self.median_mm,
            "p95_mm": self.p95_mm,
            "max_mm": self.max_mm,
            "count": self.count,
        }


def error_stats(predicted_m: ArrayLike, measured_m: ArrayLike) -> ErrorStats:
    """RMSE, median, 95th percentile and max of the tip distance, mm."""
    e = np.linalg.norm(np.asarray(predicted_m) - np.asarray(measured_m), axis=-1) * 1e3
    return ErrorStats(
        float(np.sqrt(np.mean(e**2))),
        float(np.median(e)),
        float(np.percentile(e, 95)),
        float(np.max(e)),
        int(e.size),
    )


@dataclass(frozen=True, slots=True)
class MocapFit:
    """A fitted description and its errors on the fitted and the held-out recording."""

    model: str
    description: RobotDescription
    parameters: dict[str, tuple[float, ...]]
    train: ErrorStats
    validation: ErrorStats | None
    evaluations: int

    def report(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "model": self.model,
            "parameters": {k: list(v) for k, v in self.parameters.items()},
            "train": self.train.as_dict(),
            "validation": None if self.validation is None else self.validation.as_dict(),
            "evaluations": self.evaluations,
        }


def _initial_base(problem: _Problem, x: FloatArray, rec: Recording) -> FloatArray:
    """Start the base pose where the straight robot's tip meets the data's rest samples."""
    x = x.copy()
    p = problem.layout.split(x)
    if np.allclose(p["base_position_mm"], 0.0) and np.allclose(p["base_rotation_rad"], 0.0):
        rest = np.linalg.norm(rec.positions_mm - np.median(rec.positions_mm, axis=0), axis=1)
        near = rest <= np.percentile(rest, 5)
        centroid = np.mean(rec.tips_m, axis=0)
        tip0 = np.mean(rec.tips_m[near], axis=0)
        axis = tip0 - centroid
        length = sum(s.rest_length_m for s in problem.description.segments)
        z = axis / max(float(np.linalg.norm(axis)), 1e-12)
        # a rotation taking +z to the rest direction, then the base below the rest tip
        cross = np.cross([0.0, 0.0, 1.0], z)
        angle = math.atan2(float(np.linalg.norm(cross)), float(z[2]))
        vec = cross / max(float(np.linalg.norm(cross)), 1e-12) * angle
        i = 0
        for b in problem.layout.blocks:
            if b.name == "base_rotation_rad":
                x[i : i + 3] = vec
            if b.name == "base_position_mm":
                x[i : i + 3] = (tip0 - z * length) * 1e3
            i += b.init.size
    return x


def fit_recording(
    description: RobotDescription,
    train: Recording,
    *,
    validation: Recording | None = None,
    model: str = "cc-cable+coupling+hysteresis",
    max_evaluations: int = 100,
    start: MocapFit | None = None,
    robust_scale_mm: float | None = None,
    residual_ridge: float = DEFAULT_RESIDUAL_RIDGE,
    progress: Callable[[int, float], None] | None = None,
) -> MocapFit:
    """Fit ``model`` (one of :data:`MODELS`) to ``train``; score it on ``validation``.

    ``robust_scale_mm``: residuals (per coordinate) beyond about this size count less than
    quadratically (``soft_l1`` loss), so that a regime the model cannot describe (the
    recordings' pretensioned single-tendon pulls) does not drag the fit; None for plain least
    squares. The reported errors are always plain RMSE over every sample.

    Raises :class:`ConfigError` for an unknown model, mismatched shapes or too little data.
    """
    _, _, extras = parse_mocap_model(model)
    if "residual" in extras:
        physics = physics_model(model)
        first = fit_recording(
            description,
            train,
            model=physics,
            max_evaluations=max_evaluations,
            start=start,
            robust_scale_mm=robust_scale_mm,
            progress=progress,
        )
        return fit_residual(description, model, first, train, validation, residual_ridge)
    if train.positions_mm.shape[1] != description.cable_count:
        raise ConfigError("the recording's columns do not match the robot's cables")
    problem = _Problem(description, model)
    layout = problem.layout
    if train.positions_mm.shape[0] * 3 < 2 * layout.stack("init").size:
        raise ConfigError(f"too few samples ({train.positions_mm.shape[0]}) for model {model}")
    x0 = _initial_base(problem, layout.stack("init"), train)
    lower, upper = layout.stack("lower"), layout.stack("upper")
    x0 = np.clip(x0, lower, upper)
    if start is None and model != "cc":
        # the richer models have more local minima (a base turned the wrong way about its
        # axis): start them where the plain constant-curvature fit ends
        start = fit_recording(
            description, train, model="cc", max_evaluations=max_evaluations, progress=progress
        )
    if start is not None:
        x0 = _carry(problem, start, x0)
    count = [0]

    def residuals(x: FloatArray) -> FloatArray:
        count[0] += 1
        try:
            out: FloatArray = (problem.predict(x, train, key=0) - train.tips_m).ravel() * 1e3
        except (KinematicsError, ValueError):
            out = np.full(train.tips_m.size, 1e3)
        if progress is not None:
            progress(count[0], float(np.sqrt(np.mean(out**2))))
        return out

    result = least_squares(
        residuals,
        x0,
        bounds=(lower, upper),
        x_scale=layout.stack("scale"),
        diff_step=1e-5,
        max_nfev=max_evaluations,
        method="trf",
        loss="linear" if robust_scale_mm is None else "soft_l1",
        f_scale=1.0 if robust_scale_mm is None else robust_scale_mm,
    )
    x = np.asarray(result.x)
    fitted = problem.fitted_description(x)
    train_stats = error_stats(problem.predict(x, train, key=0), train.tips_m)
    val_stats = None
    if validation is not None:
        val_stats = error_stats(problem.predict(x, validation, key=1), validation.tips_m)
    params = {k: tuple(float(v) for v in vals) for k, vals in layout.split(x).items()}
    return MocapFit(model, fitted, params, train_stats, val_stats, count[0])


def fit_residual(
    description: RobotDescription,
    model: str,
    physics: MocapFit,
    train: Recording,
    validation: Recording | None,
    ridge: float,
    iterations: int = 8,
    step_rad: float = 1e-6,
) -> MocapFit:
    """Fit the ``+residual`` stage of ``model`` on top of a fitted physics model.

    With the physics model's parameters (``physics``) fixed, the linear bend
    correction ``features @ W`` by Gauss-Newton (the marker's Jacobian in the bends by finite
    differences, one vectorised call per bend component) with a ridge of ``ridge`` times the
    mean diagonal of the normal matrix (features scaled to about 1)."""
    problem = _Problem(description, model)
    x = _carry(problem, physics, problem.layout.stack("init"))
    p = problem.layout.split(x)
    n = description.segment_count
    disp = train.positions_mm - routed_model(description).zero_mm
    base_arcs = problem.arcs({k: v for k, v in p.items() if k != "residual_w"}, train, key=0)
    phi = problem.features(disp, train.timestamps_s, base_arcs)
    t, f = phi.shape
    w = np.zeros((f, 2 * n))
    p["residual_w"] = w.ravel()
    u0 = arcs_to_u(base_arcs)
    s = u0[..., :1]
    b0 = u0[..., 1:] * s

    def marker_mm(bends: FloatArray) -> FloatArray:
        u = u0.copy()
        u[..., 1:] = bends / s
        out: FloatArray = problem.to_tracker(u_to_arcs(u), p) * 1e3
        return out

    lam: float | None = None
    for _ in range(iterations):
        b = b0 + (phi @ w).reshape(t, n, 2)
        at = marker_mm(b)
        jac = np.empty((t, 3, 2 * n))
        for k in range(2 * n):
            db = b.copy()
            db[:, k // 2, k % 2] += step_rad
            jac[:, :, k] = (marker_mm(db) - at) / step_rad
        r = (train.tips_m * 1e3 - at).ravel()
        a = np.einsum("tik,tf->tifk", jac, phi).reshape(3 * t, f * 2 * n)
        normal = a.T @ a
        if lam is None:
            lam = ridge * float(np.mean(np.diag(normal)))
        cost = float(r @ r) + lam * float(np.sum(w * w))
        rhs = a.T @ r - lam * w.ravel()
        step = np.linalg.solve(normal + lam * np.eye(normal.shape[0]), rhs).reshape(f, 2 * n)
        # halve the Gauss-Newton step until the penalised cost falls
        for _ in range(8):
            trial = w + step
            rt = train.tips_m * 1e3 - marker_mm(b0 + (phi @ trial).reshape(t, n, 2))
            if float(np.sum(rt * rt)) + lam * float(np.sum(trial * trial)) < cost:
                w = trial
                break
            step = 0.5 * step
        else:
            break
    p["residual_w"] = w.ravel()
    xf = np.concatenate([p[b.name] for b in problem.layout.blocks])
    train_stats = error_stats(problem.predict(xf, train, key=0), train.tips_m)
    val_stats = None
    if validation is not None:
        val_stats = error_stats(problem.predict(xf, validation, key=1), validation.tips_m)
    params = {k: tuple(float(v) for v in vals) for k, vals in problem.layout.split(xf).items()}
    return MocapFit(
        model,
        problem.fitted_description(xf),
        params,
        train_stats,
        val_stats,
        physics.evaluations + iterations * (2 * n + 1),
    )


def _carry(problem: _Problem, start: MocapFit, x0: FloatArray) -> FloatArray:
    """Start from the parameters of an earlier fit where the blocks share a name."""
    x = x0.copy()
    i = 0
    for b in problem.layout.blocks:
        if b.name in start.parameters and len(start.parameters[b.name]) == b.init.size:
            x[i : i + b.init.size] = np.clip(start.parameters[b.name], b.lower, b.upper)
        i += b.init.size
    return x


def initial_parameters(description: RobotDescription, model: str) -> dict[str, FloatArray]:
    """The parameter blocks of ``model`` at their starting values (nominal geometry)."""
    problem = _Problem(description, model)
    return problem.layout.split(problem.layout.stack("init"))


def predict_tips_m(
    description: RobotDescription,
    model: str,
    parameters: Mapping[str, ArrayLike],
    recording: Recording,
) -> FloatArray:
    """Marker positions (T, 3) [m], tracker frame, that ``model`` with ``parameters``
    (the blocks of :func:`initial_parameters`, all of them) predicts for a recording."""
    problem = _Problem(description, model)
    x = np.concatenate(
        [
            np.atleast_1d(np.asarray(parameters[b.name], dtype=np.float64))
            for b in problem.layout.blocks
        ]
    )
    return problem.predict(x, recording, key=0)


def predict_with_description(
    fitted: RobotDescription,
    recording: Recording,
    *,
    model: str | None = None,
    calibration: Mapping[str, ArrayLike] | None = None,
) -> FloatArray:
    """Marker positions (T, 3) [m], tracker frame, of a fitted description: the forward model.

    Its ``[mechanics]`` say the model and hold every parameter it needs (the geometry is
    already in its segments and routes), so ``predict_with_description(fitted, recording)``
    reproduces the fit. ``model`` may name the fitted model with :data:`FIT_ONLY_OPTIONS`;
    for a file written before ``[mechanics]`` carried the calibration's blocks (its model
    without :data:`CALIBRATION_OPTIONS`), ``model`` adds them and ``calibration`` (the fit
    report's ``parameters``) gives their blocks. Raises :class:`ConfigError` when a block is
    missing or of the wrong size.
    """
    mech = fitted.mechanics
    n, c = fitted.segment_count, fitted.cable_count
    cables = fitted.cable_mechanics()
    gains = np.array([cm.gain for cm in cables])
    first = [
        next(i for i, cab in enumerate(fitted.cables) if cab.ends_on_segment == j + 1)
        for j in range(n)
    ]
    pairs = n * (n - 1) // 2
    values: dict[str, ArrayLike] = {
        "base_position_mm": np.array(mech.base_position_m) * 1e3,
        "base_rotation_rad": mech.base_rotation_vector_rad,
        "marker_offset_mm": mech.marker_offset_m * 1e3,
        "segment_length_scale": np.ones(n),
        "set_angle_rad": np.zeros(n),
        "segment_gain": gains[first],
        "cable_angle_rad": np.zeros(c),
        "cable_gain": gains,
        "log_bend_weight": mech.log10_bend_weight,
        "cable_slack_mm": [cm.slack_mm for cm in cables],
        "log_stiffness_ratio": mech.log10_stiffness_ratio,
        "coupling": mech.coupling,
        "through_radius_scale": np.ones(pairs),
        "friction": mech.friction_per_rad,
        "gravity_um": np.array(mech.gravity_m) * 1e6,
        "link_mm": np.array(mech.links_m) * 1e3,
        "twist": mech.twist_per_rad,
        "play_mm": [cm.hysteresis_mm for cm in cables],
    }
    name = mech.model if model is None else model
    legacy = "+".join(p for p in name.split("+") if p not in CALIBRATION_OPTIONS)
    if description_model(name) == mech.model:
        values |= {
            "release_gain": [cm.release_gain for cm in cables],
            "release_slack_mm": [cm.slack_length_mm for cm in cables],
            "log_cable_stiffness": [cm.log10_stiffness for cm in cables],
            "bend_play_mrad": np.array(mech.bend_play_rad) * 1e3,
            "residual_w": np.array(mech.residual_bend_rad, dtype=np.float64).ravel(),
        }
    elif legacy != mech.model:
        raise ConfigError(f"model {name!r} is not the description's {mech.model!r}")
    values |= {k: v for k, v in (calibration or {}).items() if k in _CALIBRATION_BLOCKS}
    problem = _Problem(fitted, name)
    needed = {b.name for b in problem.layout.blocks}
    missing = needed - set(values)
    if missing:
        raise ConfigError(f"model {name!r} needs the parameters {sorted(missing)}")
    for b in problem.layout.blocks:
        size = int(np.size(values[b.name]))
        if size != b.init.size:
            raise ConfigError(
                f"model {name!r}: {b.name} has {size} values, the model needs {b.init.size}"
            )
    return predict_tips_m(fitted, name, {k: v for k, v in values.items() if k in needed}, recording)
