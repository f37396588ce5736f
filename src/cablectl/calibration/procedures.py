"""The calibration procedures, run against the daemon's socket API (asyncio).

The procedures take the robot the daemon drives (``get_robot``): today's two-segment robot
(its ``[geometry]`` table) or a robot description of any number of segments (``robot_file``).

Sensor sweep (``calibrate sensors``)
    All axes move together through *valid shapes only*: every segment bends the same way
    by a fixed angle while the bending direction steps round a full turn (a cone). Every
    target is a constant-curvature shape of the inextensible robot that the daemon itself
    checks (``set_arcs``), so the cables of a segment never pull against each other;
    between two points the daemon's coordinated profile moves all axes together. The bend is
    chosen so that every rod passes through nearly its whole stroke (6.5 mm from each end as
    the daemon measures: more than an uncalibrated SoftPot can be off). At each point the
    robot settles, then the raw readings (the mean of many telemetry samples) and the
    reference's rod positions are recorded.

Model poses (``calibrate model``)
    Seeded random shapes spread over the workspace (every segment up to 70 % of its bend
    limit, every rod at least 3 mm inside its stroke), visited in a nearest-neighbour order to
    keep the travel short. At each pose the measured actuator positions and the reference tip.

Correction poses (``calibrate model --full``, after the model poses)
    The full calibration's second stage, through the consistent model fit the daemon then
    drives: seeded tip targets spread over the workspace (tips of random valid shapes, as
    ``set_tip`` targets are, but bent further: :data:`CORRECTION_BEND_FRACTION`), each
    solved by the IK the daemon inverts the correction through
    (:func:`cablectl.calibration.correction.ik_configurations`, a function of the target
    alone), visited in a nearest-neighbour order by ``set_arcs``; at each the
    commanded configuration and the reference tip after :data:`CORRECTION_SETTLE_S` more.

Stroke ends (``--reference hardstops``)
    See :func:`calibrate_hardstops`.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cablectl.calibration.correction import (
    CorrectionFit,
    curvature_scale_per_m,
    fit_correction,
    ik_configurations,
    model_tips_m,
)
from cablectl.calibration.model_fit import (
    DescriptionFit,
    ModelFit,
    fit_description,
    fit_model,
    parameter_count,
)
from cablectl.calibration.progress import Progress
from cablectl.calibration.references import Reference
from cablectl.calibration.sensor_fit import AxisFit, fit_sensors
from cablectl.client import CablectlClient
from cablectl.control.calibration import Calibration
from cablectl.errors import CablectlError, ConfigError
from cablectl.kinematics import RobotGeometry
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.legacy import Robot as RobotSpec
from cablectl.robot.legacy import as_description

__all__ = [
    "CORRECTION_BEND_FRACTION",
    "CalibrationError",
    "FullRun",
    "ModelRun",
    "SensorRun",
    "calibrate_correction",
    "calibrate_model",
    "calibrate_sensors",
    "correction_plan",
    "correction_targets",
    "default_poses",
    "kappa_phi_of",
    "model_poses",
    "shape_positions_mm",
    "straight",
    "sweep_plan",
    "sweep_ratios",
]

FloatArray = NDArray[np.float64]
SETTLE_S = 0.05
"""Board time to wait after a move has arrived before reading (the loop keeps converging)."""
SAMPLES = 20
"""Telemetry samples averaged per point (SoftPot noise ~0.05 mm per sample at oversample 4)."""
CORRECTION_SETTLE_S = 0.25
"""Further board time at a correction pose before the tip is read (as set_tip is judged)."""
CORRECTION_BEND_FRACTION = 0.8
"""The correction poses' targets: tips of shapes bent up to this fraction of the limits.

Beyond the 70 % of the benchmark's ``set_tip`` targets: the IK's configuration of such a
target can bend a segment further than the shape the tip was drawn from, and an interpolant
is least accurate at its data's boundary, so the poses reach past the targets' region.
"""


class CalibrationError(CablectlError):
    """A calibration run could not complete (a move failed, the robot is not ready, …)."""


def utc_now() -> str:
    """The current time, ISO 8601 UTC, seconds."""
    return dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


# -- talking to the daemon ------------------------------------------------------------------


#: How often, and how far apart (s), :meth:`Robot.board_ids` asks for every board's id.
BOARD_IDS_TRIES = 20
BOARD_IDS_WAIT_S = 0.1


@dataclass(slots=True)
class Robot:
    """The daemon seen by a calibration: moves, waits on the board's clock, averages samples."""

    client: CablectlClient
    board_s: float = 0.0
    moves: int = 0
    started_board_s: float | None = None

    async def status(self) -> dict[str, Any]:
        """get_status, remembering the board time."""
        st = await self.client.get_status()
        board = st.get("board") or {}
        t = board.get("board_time_us")
        if t is not None:
            self.board_s = t * 1e-6
            if self.started_board_s is None:
                self.started_board_s = self.board_s
        return st

    async def board_id(self) -> str | None:
        """The connected board's build id (hex), None if unknown."""
        board = (await self.status()).get("board")
        return None if board is None else str(board["build_id"])

    async def board_ids(self) -> tuple[str, ...] | None:
        """Every board's build id (hex), board 0 first: for a robot of several boards, all
        identified (None otherwise: a calibration of one board records ``board_id`` alone).

        ``get_status.boards`` follows the link a few times a second: just after the link is
        ready it may not show every board yet, so it is asked again for up to 2 s.
        """
        ids: list[object] = []
        for _ in range(BOARD_IDS_TRIES):
            ids = [b.get("build_id") for b in (await self.status()).get("boards") or ()]
            if ids and all(i is not None for i in ids):
                break
            await asyncio.sleep(BOARD_IDS_WAIT_S)
        if len(ids) < 2 or any(i is None for i in ids):
            return None
        return tuple(str(i) for i in ids)

    async def geometry(self) -> RobotGeometry:
        """The geometry in force in the daemon; :class:`CalibrationError` unless the daemon
        drives today's robot (its ``[geometry]`` table)."""
        config = await self.client.rpc.call("get_config")
        if config.get("robot_file") is not None:
            raise CalibrationError(
                f"the daemon drives the robot description {config['robot_file']}; this "
                "procedure is written for today's two-segment robot (its [geometry] table)"
            )
        return RobotGeometry.model_validate(config["geometry"])

    async def robot(self) -> RobotSpec:
        """The robot in force: today's geometry, or the daemon's robot description."""
        config = await self.client.rpc.call("get_config")
        if config.get("robot_file") is None:
            return RobotGeometry.model_validate(config["geometry"])
        return RobotDescription.model_validate(await self.client.rpc.call("get_robot"))

    async def drawing(self) -> RobotSpec:
        """What a model fit starts from: the robot as drawn, not a fit loaded since.

        Today's geometry without its as-built fields; a description as its robot file says
        (the one in force if the file cannot be read here).
        """
        config = await self.client.rpc.call("get_config")
        path = config.get("robot_file")
        if path is None:
            return _drawing_of(RobotGeometry.model_validate(config["geometry"]))
        try:
            return RobotDescription.from_toml(path)
        except ConfigError:
            return RobotDescription.model_validate(await self.client.rpc.call("get_robot"))

    async def wait_board_s(self, seconds: float) -> None:
        """Let ``seconds`` of board time pass (works with the emulator's fast clock too)."""
        await self.status()
        end = self.board_s + seconds
        while self.board_s < end:
            await asyncio.sleep(0.005)
            await self.status()

    async def move(self, kappa_phi: Sequence[tuple[float, float]], timeout_s: float = 120) -> None:
        """Bend to per-segment (kappa, phi); wait until arrived and settled."""
        await self.client.set_arcs(list(kappa_phi))
        done = await self.client.wait_until_arrived(timeout_s)
        if not done["arrived"]:
            status = done.get("status") or {}
            fault = status.get("fault")
            why = (
                f"{fault['cause']} fault: {fault['message']}"
                if fault
                else "; ".join(e["message"] for e in (status.get("errors") or [])[-3:])
                or ("still moving" if status.get("moving") else "cancelled")
            )
            raise CalibrationError(f"the move to {list(kappa_phi)} did not arrive ({why})")
        self.moves += 1
        await self.wait_board_s(SETTLE_S)

    async def samples(self, count: int = SAMPLES) -> tuple[FloatArray, FloatArray]:
        """Mean raw readings and mean measured positions (mm) over ``count`` distinct samples."""
        raws: list[list[float]] = []
        positions: list[list[float]] = []
        seen: set[int] = set()
        deadline = time.monotonic() + 10.0
        while len(raws) < count:
            st = await self.status()
            t = (st.get("board") or {}).get("board_time_us")
            axes = st["axes"]
            if t is not None and t not in seen and all(a["raw"] is not None for a in axes):
                seen.add(t)
                raws.append([float(a["raw"]) for a in axes])
                positions.append(
                    [math.nan if a["position_mm"] is None else a["position_mm"] for a in axes]
                )
            elif time.monotonic() > deadline:
                raise CalibrationError("no telemetry from the daemon")
            else:
                await asyncio.sleep(0.002)
        return np.mean(raws, axis=0), np.mean(positions, axis=0)

    @property
    def elapsed_board_s(self) -> float:
        """Board time since the first status of this run."""
        return 0.0 if self.started_board_s is None else self.board_s - self.started_board_s


async def ensure_ready(robot: Robot) -> None:
    """Refuse to start on an estopped robot or a link that is not ready."""
    st = await robot.status()
    if st["estopped"]:
        raise CalibrationError("the emergency stop is latched: release it (cablectl reset)")
    if st["link"].get("state") != "ready":
        raise CalibrationError(f"the board link is not ready ({st['link'].get('state')})")


# -- the sensor sweep --------------------------------------------------------------------------


Shape = tuple[tuple[float, float], ...]
"""One ``(kappa [1/m], phi [rad])`` per segment, base first (what ``set_arcs`` takes)."""


def _travel_mm(robot: RobotDescription) -> tuple[FloatArray, FloatArray]:
    """Each actuator's travel ends (C,) and (C,), mm (its stroke, not the end-stop margin)."""
    lo = np.array([c.actuator.min_mm for c in robot.cables])
    return lo, lo + np.array([c.actuator.stroke_mm for c in robot.cables])


def shape_positions_mm(robot: RobotSpec, kappa_phi: Sequence[tuple[float, float]]) -> FloatArray:
    """Actuator positions (M, C) mm of shapes given as (kappa, phi) pairs, N per shape."""
    d = as_description(robot)
    m = rk.routed_model(d)
    n = m.segment_count
    flat = np.asarray(kappa_phi, dtype=np.float64).reshape(-1, n, 2)
    arcs = np.zeros((flat.shape[0], n, 3))
    arcs[:, :, 0] = m.rest_length_m
    arcs[:, :, 1:] = flat
    positions: FloatArray = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, m), m)
    return positions


def sweep_ratios(robot: RobotSpec) -> FloatArray:
    """Per segment its bend in the sweep over segment 1's (N,), segment 1's being 1.

    Chosen so the cables ending on every segment swing as far as segment 1's own: a cable's
    length change is about ``sum_i r_i theta_i`` over the segments it passes (``r_i`` its
    hole radius there), so segment ``j``'s bend makes up what the segments below leave of
    segment 1's swing (mean radii of the cables ending on ``j``; none below 0). For today's
    robot ``theta_2 = theta_1 (d1 - d2_in_1) / d2``.
    """
    m = rk.routed_model(as_description(robot))
    radius = np.hypot(m.hole_x_m, m.hole_y_m)  # (C, N)
    ratios = np.zeros(m.segment_count)
    ratios[0] = 1.0
    swing = float(np.mean(radius[m.own_cables[0], 0]))
    for j in range(1, m.segment_count):
        own = m.own_cables[j]
        below = float(np.mean(radius[own, :j] @ ratios[:j]))
        r_j = float(np.mean(radius[own, j]))
        ratios[j] = max(0.0, (swing - below) / r_j) if r_j > 0 else 0.0
    return ratios


def sweep_plan(
    robot: RobotSpec, points: int, *, radial: int = 2, margin_mm: float = 6.5
) -> list[Shape]:
    """The sensor sweep: ``points`` shapes on the cone, every segment bent toward one phi.

    Plus ``radial`` shapes on the way out to the cone and ``radial`` on the way back.

    Every segment bends toward ``phi = 2 pi k / points``, by :func:`sweep_ratios` times
    segment 1's bend; the common scale is the largest that keeps every rod ``margin_mm``
    inside its stroke and every bend within its limit. The margin covers what an
    uncalibrated SoftPot may misread (2 mm mounting, 3 % gain, 1.5 mm nonlinearity: up to
    5.8 mm), so no rod is sent into its end stop; the fitted table extends its end slopes
    over the last few millimetres.
    """
    if points < 8:
        raise CalibrationError("a sweep needs at least 8 points")
    d = as_description(robot)
    m = rk.routed_model(d)
    ratios = sweep_ratios(d)
    lo_mm, hi_mm = _travel_mm(d)
    phis = 2 * math.pi * np.arange(720) / 720

    def kappas(theta1: float) -> FloatArray:
        result: FloatArray = theta1 * ratios / m.rest_length_m
        return result

    def fits(theta1: float) -> bool:
        k = kappas(theta1)
        arcs = np.zeros((1, m.segment_count, 3))
        arcs[..., 0], arcs[..., 1] = m.rest_length_m, k
        if not rk.within_bend_limits(arcs, m)[0]:
            return False
        shapes = [(float(kj), phi) for phi in phis for kj in k]
        p = shape_positions_mm(d, shapes)
        return bool(np.all(p >= lo_mm + margin_mm) and np.all(p <= hi_mm - margin_mm))

    lo, hi = 0.0, float(rk.bend_limits_rad(m)[0])
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    k = [float(v) for v in kappas(lo)]

    def shape(fraction: float, phi: float) -> Shape:
        return tuple((fraction * kj, phi) for kj in k)

    cone = [shape(1.0, 2 * math.pi * i / points) for i in range(points)]
    # on the way out and back, points at fractions of the bend: the cone's points crowd the
    # stroke ends (positions go as a cosine), these fill the middle at no extra travel
    fractions = [(i + 1) / (radial + 1) for i in range(radial)]
    phi_in, phi_out = cone[0][0][1], cone[-1][0][1]
    out = [shape(f, phi_in) for f in fractions]
    out += cone
    out += [shape(f, phi_out) for f in reversed(fractions)]
    return out


def straight(robot: RobotSpec) -> Shape:
    """The straight shape: ``(0, 0)`` for every segment."""
    return tuple((0.0, 0.0) for _ in range(as_description(robot).segment_count))


@dataclass(slots=True)
class SensorRun:
    """The result of a sensor calibration run."""

    calibration: Calibration
    fits: list[AxisFit]
    raw: FloatArray  # (N, 6)
    reference_mm: FloatArray  # (N, 6)
    board_s: float
    """Board (= robot) time the run took."""
    wall_s: float
    board_id: str | None
    board_ids: tuple[str, ...] | None = None
    """Every board's id, board 0 first (a robot of several boards)."""


async def calibrate_sensors(
    client: CablectlClient,
    reference: Reference,
    *,
    points: int = 22,
    progress: Callable[[int, int], None] | None = None,
) -> SensorRun:
    """Sweep, record the reference at every point, fit; the robot ends straight.

    Nothing is written or loaded here (see :func:`cablectl.cli.calibrate`).
    """
    wall0 = time.monotonic()
    robot = Robot(client)
    await ensure_ready(robot)
    board_id = await robot.board_id()
    board_ids = await robot.board_ids()
    spec = await robot.robot()
    plan = sweep_plan(spec, points)
    axes = as_description(spec).cable_count
    raws: list[FloatArray] = []
    refs: list[list[float]] = []
    try:
        for index, shape in enumerate(plan):
            await robot.move(shape)
            raw, _ = await robot.samples()
            ref = await reference.rod_positions_mm(index, axes)
            if ref is not None:
                raws.append(raw)
                refs.append(list(ref))
            if progress is not None:
                progress(index + 1, len(plan))
    finally:
        await robot.move(straight(spec))
    if len(raws) < 8:
        raise CalibrationError(f"only {len(raws)} points had a reference reading; need 8")
    r, m = np.array(raws), np.array(refs)
    cal, fits = fit_sensors(
        r,
        m,
        board_id=board_id,
        board_ids=board_ids,
        created_utc=utc_now(),
        method=f"coordinated cone sweep through valid shapes, {len(plan)} points",
        reference=reference.name,
    )
    wall_s = time.monotonic() - wall0
    return SensorRun(cal, fits, r, m, robot.elapsed_board_s, wall_s, board_id, board_ids)


# -- the model poses ----------------------------------------------------------------------------


#: Random shapes drawn per model pose wanted before the search gives up (most are accepted).
_POSE_TRIES_PER_POSE = 1000


def model_poses(
    robot: RobotSpec,
    count: int,
    *,
    seed: int = 0,
    bend_fraction: float = 0.7,
    margin_mm: float = 3.0,
) -> list[Shape]:
    """``count`` seeded shapes spread over the workspace, in a short visiting order."""
    rng = np.random.default_rng([seed, 0x4D4F])
    d = as_description(robot)
    m = rk.routed_model(d)
    n = m.segment_count
    kmax = m.max_curvature_per_m
    lo_mm, hi_mm = _travel_mm(d)
    shapes: list[Shape] = []
    positions: list[FloatArray] = []
    tries = 0
    while len(shapes) < count:
        tries += 1
        if tries > _POSE_TRIES_PER_POSE * count:
            raise CalibrationError(
                f"only {len(shapes)} of {count} random shapes within {bend_fraction:g} of the "
                f"bend limits keep every rod {margin_mm:g} mm inside its travel: lower the bend "
                "fraction or the margin"
            )
        k = np.sqrt(rng.uniform(0, 1, n)) * bend_fraction * kmax  # uniform over the disc
        phi = rng.uniform(-math.pi, math.pi, n)
        shape = tuple((float(k[j]), float(phi[j])) for j in range(n))
        p = shape_positions_mm(d, list(shape))[0]
        if np.all(p >= lo_mm + margin_mm) and np.all(p <= hi_mm - margin_mm):
            shapes.append(shape)
            positions.append(p)
    # nearest neighbour from the straight shape; distance = the slowest axis' travel
    here = np.array([c.actuator.zero_mm for c in d.cables])
    left = list(range(count))
    order: list[int] = []
    while left:
        nearest = min(left, key=lambda i: float(np.max(np.abs(positions[i] - here))))
        order.append(nearest)
        left.remove(nearest)
        here = positions[nearest]
    return [shapes[i] for i in order]


def default_poses(robot: RobotSpec) -> int:
    """Poses of a model run: 40, or more where the fit has more parameters (1.3 per one).

    Three quarters of the poses are fitted (three residuals each), so this keeps about three
    residuals per parameter: 40 for today's 24, 60 for the three-segment robot's 45.
    """
    return max(40, math.ceil(4 * parameter_count(as_description(robot)) / 3))


@dataclass(slots=True)
class ModelRun:
    """The result of a model calibration run."""

    fit: ModelFit | DescriptionFit
    drawing: RobotSpec
    positions_mm: FloatArray  # (M, C)
    tips_m: FloatArray  # (M, 3)
    board_s: float
    wall_s: float
    board_id: str | None
    holdout_every: int = field(default=4)
    board_ids: tuple[str, ...] | None = None
    """Every board's id, board 0 first (a robot of several boards)."""


async def calibrate_model(
    client: CablectlClient,
    reference: Reference,
    *,
    poses: int | None = None,
    seed: int = 0,
    holdout_every: int = 4,
    consistent: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> ModelRun:
    """Visit the poses, record measured positions and the reference tip, fit the robot.

    The fit starts from the robot as drawn (:meth:`Robot.drawing`: a previous fit is not
    compounded): today's geometry gives a :class:`ModelFit`, a robot description a
    :class:`DescriptionFit`. ``poses`` defaults to :func:`default_poses`. ``consistent``:
    every segment's common cable length stays as drawn (the full calibration's model). The
    robot ends straight.
    """
    wall0 = time.monotonic()
    robot = Robot(client)
    await ensure_ready(robot)
    board_id = await robot.board_id()
    board_ids = await robot.board_ids()
    in_force = await robot.robot()
    drawing = await robot.drawing()
    plan = model_poses(in_force, default_poses(drawing) if poses is None else poses, seed=seed)
    rows: list[FloatArray] = []
    tips: list[tuple[float, float, float]] = []
    try:
        for index, shape in enumerate(plan):
            await robot.move(shape)
            _, positions = await robot.samples()
            tip = await reference.tip_position_m(index)
            if tip is not None and bool(np.all(np.isfinite(positions))):
                rows.append(positions)
                tips.append(tip)
            if progress is not None:
                progress(index + 1, len(plan))
    finally:
        await robot.move(straight(in_force))
    p, t = np.array(rows), np.array(tips)
    fit: ModelFit | DescriptionFit
    if isinstance(drawing, RobotGeometry):
        fit = await asyncio.to_thread(
            fit_model, drawing, p, t, holdout_every=holdout_every, consistent=consistent
        )
    else:
        fit = await asyncio.to_thread(
            fit_description, drawing, p, t, holdout_every=holdout_every, consistent=consistent
        )
    return ModelRun(
        fit,
        drawing,
        p,
        t,
        robot.elapsed_board_s,
        time.monotonic() - wall0,
        board_id,
        holdout_every,
        board_ids,
    )


# -- the correction poses (the full calibration's second stage) -------------------------------


def correction_targets(
    robot: RobotSpec,
    count: int,
    *,
    seed: int = 0,
    bend_fraction: float = CORRECTION_BEND_FRACTION,
    margin_mm: float = 8.0,
) -> FloatArray:
    """``count`` seeded tip targets (count, 3) [m]: tips of random valid shapes (as set_tip's).

    The shapes of :func:`model_poses` (bends up to ``bend_fraction`` of the limits, every rod
    ``margin_mm`` inside its stroke), another seed stream than the model poses'.
    """
    d = as_description(robot)
    shapes = model_poses(
        d, count, seed=seed + 0x434F, bend_fraction=bend_fraction, margin_mm=margin_mm
    )
    arcs = np.zeros((count, d.segment_count, 3))
    arcs[..., 0] = rk.routed_model(d).rest_length_m
    arcs[..., 1:] = np.array(shapes, dtype=np.float64)
    tips: FloatArray = rk.tip_transform(arcs)[..., :3, 3]
    return tips


def correction_plan(
    robot: RobotDescription,
    count: int,
    *,
    seed: int = 0,
    bend_fraction: float = CORRECTION_BEND_FRACTION,
) -> FloatArray:
    """The correction poses (M, 2N) [1/m]: the IK's answers for seeded targets, short order.

    :func:`cablectl.calibration.correction.ik_configurations` on :func:`correction_targets`
    (the targets it cannot reach within the travel are dropped), visited in a
    nearest-neighbour order of the actuator positions from the straight shape.
    """
    goals = correction_targets(robot, count, seed=seed, bend_fraction=bend_fraction)
    q, ok = ik_configurations(goals, robot)
    q = q[ok]
    arcs = rk.u_to_arcs(rk.curvatures_to_u(q, robot))
    positions = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, robot), robot)
    here = rk.routed_model(robot).zero_mm
    left = list(range(q.shape[0]))
    order: list[int] = []
    while left:
        nearest = min(left, key=lambda i: float(np.max(np.abs(positions[i] - here))))
        order.append(nearest)
        left.remove(nearest)
        here = positions[nearest]
    result: FloatArray = q[order]
    return result


def kappa_phi_of(q: FloatArray) -> Shape:
    """``set_arcs``' per-segment ``(kappa, phi)`` of a curvature vector (2N,) [1/m]."""
    k = q.reshape(-1, 2)
    return tuple(
        (float(math.hypot(kx, ky)), float(math.atan2(ky, kx)) if math.hypot(kx, ky) > 0 else 0.0)
        for kx, ky in k
    )


@dataclass(slots=True)
class FullRun:
    """The result of a full calibration: the consistent model fit, then the tip correction."""

    model: ModelRun | None
    """The consistent constant-curvature fit on the model poses, if one was made."""
    robot: RobotDescription
    """The fitted description the correction was measured through (what the daemon drives)."""
    correction: CorrectionFit
    q: FloatArray  # (M, 2N) commanded
    tips_m: FloatArray  # (M, 3) measured
    board_s: float
    """Board time of both stages."""
    wall_s: float
    board_id: str | None


async def calibrate_correction(
    client: CablectlClient,
    reference: Reference,
    *,
    poses: int = 300,
    seed: int = 0,
    holdout_every: int = 5,
    first_index: int = 0,
    progress: Callable[[int, int], None] | None = None,
    bend_fraction: float = CORRECTION_BEND_FRACTION,
) -> tuple[CorrectionFit, RobotDescription, FloatArray, FloatArray, float]:
    """Visit the correction poses through the robot in force; fit the tip correction.

    ``bend_fraction``: how far the poses' shapes bend (:func:`correction_plan`).

    The robot in force (``get_robot``) must be the one the correction will be used with
    (the consistent fit): every pose is ``set_arcs`` of the IK's answer for a target, the
    reference tip is read there (point indices from ``first_index``); a pose that does not
    arrive is left out (more than a tenth: :class:`CalibrationError`). Returns the fit, the
    robot, the commanded ``q`` (M, 2N), the tips (M, 3) and the board time taken. The robot
    ends straight.
    """
    robot = Robot(client)
    await ensure_ready(robot)
    await robot.status()
    start = robot.board_s
    spec = RobotDescription.model_validate(await client.rpc.call("get_robot"))
    plan = await asyncio.to_thread(
        correction_plan, spec, poses, seed=seed, bend_fraction=bend_fraction
    )
    rows: list[FloatArray] = []
    tips: list[tuple[float, float, float]] = []
    missed: list[str] = []
    try:
        for index, q in enumerate(plan):
            try:
                await robot.move(kappa_phi_of(q))
            except CalibrationError as exc:
                # a pose the robot does not reach (a stall) is left out, not the whole run
                missed.append(str(exc))
                if len(missed) > max(2, len(plan) // 10):
                    raise CalibrationError(
                        f"{len(missed)} correction poses did not arrive; the last: {exc}"
                    ) from None
                await client.reset()
                continue
            await robot.wait_board_s(CORRECTION_SETTLE_S)
            tip = await reference.tip_position_m(first_index + index)
            if tip is not None:
                rows.append(q)
                tips.append(tip)
            if progress is not None:
                progress(index + 1, len(plan))
    finally:
        await robot.move(straight(spec))
    qa, t = np.array(rows), np.array(tips)
    fit = await asyncio.to_thread(
        fit_correction,
        qa,
        model_tips_m(qa, spec),
        t,
        curvature_scale_per_m(spec),
        holdout_every=holdout_every,
        seed=seed,
    )
    return fit, spec, qa, t, robot.board_s - start


def _drawing_of(geometry: RobotGeometry) -> RobotGeometry:
    """``geometry`` without its as-built fields."""
    data = geometry.model_dump()
    for key in ("segment1", "segment2"):
        data[key]["hole_radii_m"] = None
        data[key]["hole_angles_rad"] = None
    data["d2_in_1_hole_radii_m"] = None
    data["d2_in_1_hole_angles_rad"] = None
    data["cable_length_offsets_m"] = (0.0,) * 6
    return RobotGeometry.model_validate(data)


def progress_callback(
    label: str, *, enabled: bool | None = None
) -> tuple[Callable[[int, int], None], Callable[[], None]]:
    """A (update, close) pair drawing a :class:`Progress` bar on stderr."""
    bar: list[Progress] = []

    def update(done: int, total: int) -> None:
        if not bar:
            bar.append(Progress(label, total, enabled=enabled))
        bar[0].update(done)

    def close() -> None:
        if bar:
            bar[0].close()

    return update, close
