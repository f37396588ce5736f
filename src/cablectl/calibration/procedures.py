"""The calibration procedures, run against the daemon's socket API (asyncio).

Sensor sweep (``calibrate sensors``)
    All six axes move together through *valid shapes only*: both segments bend the same way
    by a fixed angle while the bending direction steps round a full turn (a cone). Every
    target is a constant-curvature shape of the inextensible robot that the daemon itself
    checks (``set_arcs``), so the three cables of a segment never pull against each other;
    between two points the daemon's coordinated profile moves all axes together. The bend is
    chosen so that every rod passes through nearly its whole stroke (6.5 mm from each end as
    the daemon measures: more than an uncalibrated SoftPot can be off). At each point the
    robot settles, then the raw readings (the mean of many telemetry samples) and the
    reference's rod positions are recorded.

Model poses (``calibrate model``)
    Seeded random shapes spread over the workspace (both segments up to 70 % of their bend
    limit, every rod at least 3 mm inside its stroke), visited in a nearest-neighbour order to
    keep the travel short. At each pose the measured actuator positions and the reference tip.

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

from cablectl.calibration.model_fit import ModelFit, fit_model
from cablectl.calibration.progress import Progress
from cablectl.calibration.references import Reference
from cablectl.calibration.sensor_fit import AxisFit, fit_sensors
from cablectl.client import CablectlClient
from cablectl.control.calibration import Calibration
from cablectl.errors import CablectlError
from cablectl.kinematics import RobotGeometry, arcs_to_actuator_lengths, lengths_to_positions

__all__ = [
    "CalibrationError",
    "ModelRun",
    "SensorRun",
    "calibrate_model",
    "calibrate_sensors",
    "model_poses",
    "shape_positions_mm",
    "sweep_plan",
]

FloatArray = NDArray[np.float64]
SETTLE_S = 0.05
"""Board time to wait after a move has arrived before reading (the loop keeps converging)."""
SAMPLES = 20
"""Telemetry samples averaged per point (SoftPot noise ~0.05 mm per sample at oversample 4)."""


class CalibrationError(CablectlError):
    """A calibration run could not complete (a move failed, the robot is not ready, …)."""


def utc_now() -> str:
    """The current time, ISO 8601 UTC, seconds."""
    return dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


# -- talking to the daemon ------------------------------------------------------------------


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

    async def geometry(self) -> RobotGeometry:
        """The geometry in force in the daemon; :class:`CalibrationError` unless the daemon
        drives today's robot (its ``[geometry]`` table: the procedures' shapes and fits are
        the two-segment, six-cable robot's)."""
        config = await self.client.rpc.call("get_config")
        if config.get("robot_file") is not None:
            raise CalibrationError(
                f"the daemon drives the robot description {config['robot_file']}; the "
                "sensors, model and hardstops procedures over the daemon are written for "
                "today's two-segment robot (its [geometry] table) so far"
            )
        return RobotGeometry.model_validate(config["geometry"])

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


def shape_positions_mm(
    geometry: RobotGeometry, kappa_phi: Sequence[tuple[float, float]]
) -> FloatArray:
    """Actuator positions (N, 6) mm of shapes given as (kappa, phi) pairs, two per shape."""
    arcs = np.zeros((len(kappa_phi) // 2, 2, 3))
    arcs[:, :, 0] = geometry.arrays.rest_length_m
    flat = np.asarray(kappa_phi, dtype=np.float64).reshape(-1, 2, 2)
    arcs[:, :, 1:] = flat
    positions: FloatArray = (
        lengths_to_positions(arcs_to_actuator_lengths(arcs, geometry), geometry) * 1e3
    )
    return positions


def sweep_plan(
    geometry: RobotGeometry, points: int, *, radial: int = 2, margin_mm: float = 6.5
) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """The sensor sweep: ``points`` shapes ``((kappa1, phi), (kappa2, phi))`` on the cone.

    Plus ``radial`` shapes on the way out to the cone and ``radial`` on the way back.

    Both segments bend toward ``phi = 2 pi k / points``; segment 2's bend is chosen so its
    cables (which also run through segment 1) swing as far as segment 1's; the common scale is
    the largest that keeps every rod ``margin_mm`` inside the stroke and both bends within
    their limits. The margin covers what an uncalibrated SoftPot may misread (2 mm mounting,
    3 % gain, 1.5 mm nonlinearity: up to 5.8 mm), so no rod is sent into its end stop; the
    fitted table extends its end slopes over the last few millimetres.
    """
    if points < 8:
        raise CalibrationError("a sweep needs at least 8 points")
    g1, g2 = geometry.segments
    ratio = max(0.0, (g1.cable_radius_m - geometry.d2_in_1_m) / g2.cable_radius_m)
    phis = 2 * math.pi * np.arange(720) / 720
    stroke = geometry.stroke_m * 1e3

    def fits(theta1: float) -> bool:
        theta2 = theta1 * ratio
        if theta1 > g1.max_bend_rad or theta2 > g2.max_bend_rad:
            return False
        k1, k2 = theta1 / g1.rest_length_m, theta2 / g2.rest_length_m
        shapes = [v for phi in phis for v in ((k1, phi), (k2, phi))]
        p = shape_positions_mm(geometry, shapes)
        return bool(p.min() >= margin_mm and p.max() <= stroke - margin_mm)

    lo, hi = 0.0, g1.max_bend_rad
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    k1, k2 = lo / g1.rest_length_m, lo * ratio / g2.rest_length_m
    cone = [((k1, 2 * math.pi * k / points), (k2, 2 * math.pi * k / points)) for k in range(points)]
    # on the way out and back, points at fractions of the bend: the cone's points crowd the
    # stroke ends (positions go as a cosine), these fill the middle at no extra travel
    fractions = [(i + 1) / (radial + 1) for i in range(radial)]
    phi_in, phi_out = cone[0][0][1], cone[-1][0][1]
    out = [((f * k1, phi_in), (f * k2, phi_in)) for f in fractions]
    out += cone
    out += [((f * k1, phi_out), (f * k2, phi_out)) for f in reversed(fractions)]
    return out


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
    plan = sweep_plan(await robot.geometry(), points)
    raws: list[FloatArray] = []
    refs: list[list[float]] = []
    try:
        for index, shape in enumerate(plan):
            await robot.move(shape)
            raw, _ = await robot.samples()
            ref = await reference.rod_positions_mm(index)
            if ref is not None:
                raws.append(raw)
                refs.append(list(ref))
            if progress is not None:
                progress(index + 1, len(plan))
    finally:
        await robot.move([(0.0, 0.0), (0.0, 0.0)])
    if len(raws) < 8:
        raise CalibrationError(f"only {len(raws)} points had a reference reading; need 8")
    r, m = np.array(raws), np.array(refs)
    cal, fits = fit_sensors(
        r,
        m,
        board_id=board_id,
        created_utc=utc_now(),
        method=f"coordinated cone sweep through valid shapes, {len(plan)} points",
        reference=reference.name,
    )
    return SensorRun(cal, fits, r, m, robot.elapsed_board_s, time.monotonic() - wall0, board_id)


# -- the model poses ----------------------------------------------------------------------------


def model_poses(
    geometry: RobotGeometry,
    count: int,
    *,
    seed: int = 0,
    bend_fraction: float = 0.7,
    margin_mm: float = 3.0,
) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """``count`` seeded shapes spread over the workspace, in a short visiting order."""
    rng = np.random.default_rng([seed, 0x4D4F])
    g1, g2 = geometry.segments
    kmax = np.array([g1.max_bend_rad / g1.rest_length_m, g2.max_bend_rad / g2.rest_length_m])
    stroke = geometry.stroke_m * 1e3
    shapes: list[tuple[tuple[float, float], tuple[float, float]]] = []
    positions: list[FloatArray] = []
    while len(shapes) < count:
        k = np.sqrt(rng.uniform(0, 1, 2)) * bend_fraction * kmax  # uniform over the disc
        phi = rng.uniform(-math.pi, math.pi, 2)
        shape = ((float(k[0]), float(phi[0])), (float(k[1]), float(phi[1])))
        p = shape_positions_mm(geometry, [shape[0], shape[1]])[0]
        if p.min() >= margin_mm and p.max() <= stroke - margin_mm:
            shapes.append(shape)
            positions.append(p)
    # nearest neighbour from the straight shape; distance = the slowest axis' travel
    here = np.full(6, geometry.zero_position_m * 1e3)
    left = list(range(count))
    order: list[int] = []
    while left:
        nearest = min(left, key=lambda i: float(np.max(np.abs(positions[i] - here))))
        order.append(nearest)
        left.remove(nearest)
        here = positions[nearest]
    return [shapes[i] for i in order]


@dataclass(slots=True)
class ModelRun:
    """The result of a model calibration run."""

    fit: ModelFit
    drawing: RobotGeometry
    positions_mm: FloatArray  # (N, 6)
    tips_m: FloatArray  # (N, 3)
    board_s: float
    wall_s: float
    board_id: str | None
    holdout_every: int = field(default=4)


async def calibrate_model(
    client: CablectlClient,
    reference: Reference,
    *,
    poses: int = 40,
    seed: int = 0,
    holdout_every: int = 4,
    progress: Callable[[int, int], None] | None = None,
) -> ModelRun:
    """Visit the poses, record measured positions and the reference tip, fit the geometry.

    The fit starts from the geometry in force in the daemon, with its as-built fields reset
    to the drawing (a previous fit is not compounded). The robot ends straight.
    """
    wall0 = time.monotonic()
    robot = Robot(client)
    await ensure_ready(robot)
    board_id = await robot.board_id()
    in_force = await robot.geometry()
    drawing = _drawing_of(in_force)
    plan = model_poses(in_force, poses, seed=seed)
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
        await robot.move([(0.0, 0.0), (0.0, 0.0)])
    p, t = np.array(rows), np.array(tips)
    fit = await asyncio.to_thread(fit_model, drawing, p, t, holdout_every=holdout_every)
    return ModelRun(
        fit,
        drawing,
        p,
        t,
        robot.elapsed_board_s,
        time.monotonic() - wall0,
        board_id,
        holdout_every,
    )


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
