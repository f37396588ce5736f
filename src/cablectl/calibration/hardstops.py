"""SoftPot calibration without a gauge: the rods' end stops (``--reference hardstops``).

The only lengths known without an instrument are the stroke ends: every rod stops
mechanically at both ends of its travel (``min_mm`` and ``min_mm + stroke_mm`` of its
actuator map; 0 and 150 mm on today's robot). The procedure drives each rod into both of its
stops, reads the SoftPot there, and fits the straight line through the two points per axis
(mounting offset and gain). It takes the robot the daemon drives (``get_robot``): any number
of segments, cables and boards. How it stays safe:

* every target is a valid shape of the inextensible robot (``set_arcs``, checked by the
  daemon), chosen so that *one* rod is driven past its stop while the others stay at
  least 16 mm inside their strokes (:func:`end_shape`: the segments the cable passes bent
  toward its hole, or away from it, its own segment first and then the ones below, as far
  as it takes); the daemon's coordinated profile slows every axis
  together as soon as one lags (``slowdown_error_mm`` 0.5 mm, stalled at ``stall_error_mm``
  2 mm), so at a stop the shape is at most ~2 mm off a valid one, for the fraction of a
  second the reading takes; the next target follows at once;
* to reach past the stops, a temporary calibration that reads every rod 10 % nearer its
  straight-shape position (``zero_mm``) is put in force for the run: a target at the end of
  the usable travel (the actuator map's end-stop margin inside the stroke) then lies
  :data:`MIN_OVERSHOOT_MM` or more past the stop (8 mm with no margin, 6 mm with 2 mm, on
  today's stroke; checked); the board's soft limits must leave room: the daemon must run
  with ``board.soft_limit_margin_mm`` ≤ −8, i.e. the soft limits outside the stroke
  (checked).

Accuracy: the two points fix offset and gain to about the stop's repeatability (here 0.02
mm); the track's nonlinearity stays in the map (up to ±1.5 mm in the emulator, the
SoftPot's datasheet linearity on the real strip). The constant-duty sweep that would map
the nonlinearity by timing needs an open-loop duty mode the daemon does not offer, so it is
not done; use a gauge (``emulator:``/``manual``/``csv:``) where sub-millimetre matters.
"""

from __future__ import annotations

import asyncio
import math
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cablectl.calibration.files import atomic_write_text
from cablectl.calibration.procedures import (
    CalibrationError,
    Robot,
    Shape,
    ensure_ready,
    shape_positions_mm,
    straight,
    utc_now,
)
from cablectl.client import CablectlClient
from cablectl.control.calibration import AxisCalibration, Calibration, CalibrationMetadata
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.legacy import Robot as RobotSpec
from cablectl.robot.legacy import as_description

__all__ = [
    "MIN_OVERSHOOT_MM",
    "MIN_SOFT_LIMIT_MARGIN_MM",
    "HardstopRun",
    "calibrate_hardstops",
    "end_shape",
    "hardstops_to_file",
    "overshoot_mm",
    "shrunk",
]

MIN_SOFT_LIMIT_MARGIN_MM = 8.0
SHRINK = 0.9
"""The temporary map reads positions this factor nearer their straight-shape position (reach
past the stops)."""
MIN_OVERSHOOT_MM = 4.0
"""How far past its stop a target at the end of the usable travel must lie on the temporary
map (the stop must be met well before the target: the stall there is what is detected)."""
_OTHERS_INSIDE_MM = 16.0
_BEND_FRACTION = 0.95
"""Of its bend limit, the most an end shape bends a segment."""
_TRAVEL_RAW = 2500.0  # ~30 mm
_STILL_RAW = 40.0  # ~0.5 mm: the SoftPot noise (sigma ~4 raw at oversample 4) stays below


def end_shape(robot: RobotSpec, axis: int, high: bool) -> Shape:
    """A valid shape putting ``axis``'s actuator at an end of its usable travel (``high``:
    ``min_mm + stroke_mm`` less the end-stop margin, else ``min_mm`` plus it) and every other
    actuator at least 16 mm inside its stroke.

    The segments the cable passes bend toward its hole in each (shortening it) or away from
    it, its own segment first up to :data:`_BEND_FRACTION` of its limit, then the one below,
    and so on down to the base, as far as the cable needs: the cables ending on the segments
    below move only once the upper ones cannot do it alone. Returns one ``(kappa, phi)`` per
    segment; :class:`CalibrationError` if no such shape reaches the end or one would push
    another rod near its own stop.
    """
    d = as_description(robot)
    m = rk.routed_model(d)
    n = d.segment_count
    cable = d.cables[axis]
    act = cable.actuator
    goal = act.usable_mm[1] if high else act.usable_mm[0]
    shorten = high == (act.sign > 0)
    phis = [
        (cable.route[i].angle_rad + (0.0 if shorten else math.pi)) % (2 * math.pi)
        if i < cable.ends_on_segment
        else 0.0
        for i in range(n)
    ]
    order = range(cable.ends_on_segment - 1, -1, -1)  # its own segment first, base last
    limits = rk.bend_limits_rad(m) * _BEND_FRACTION
    toward = 1.0 if high else -1.0

    def shape(scale: float) -> Shape:
        theta = [0.0] * n
        for k, seg in enumerate(order):
            theta[seg] = min(max(scale * len(order) - k, 0.0), 1.0) * float(limits[seg])
        return tuple((theta[i] / float(m.rest_length_m[i]), phis[i]) for i in range(n))

    def beyond(scale: float) -> float:
        """How far past the goal the cable's actuator is (> 0: past it), mm."""
        return toward * (float(shape_positions_mm(d, list(shape(scale)))[0][axis]) - goal)

    where = f"axis {axis} ({cable.name})"
    if beyond(1.0) < 0:
        raise CalibrationError(
            f"{where}: no shape within {_BEND_FRACTION:.0%} of the bend limits takes it to its "
            f"{'high' if high else 'low'} stroke end"
        )
    lo, hi = 0.0, 1.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if beyond(mid) >= 0 else (mid, hi)
    # the goal, not past it: the daemon refuses a target beyond the usable travel
    result = shape(lo)
    p = shape_positions_mm(d, list(result))[0]
    for i, c in enumerate(d.cables):
        if i == axis:
            continue
        low, top = c.actuator.min_mm, c.actuator.min_mm + c.actuator.stroke_mm
        if not low + _OTHERS_INSIDE_MM <= p[i] <= top - _OTHERS_INSIDE_MM:
            raise CalibrationError(
                f"{where}: its end shape would push axis {i} ({c.name}) to {p[i]:.1f} mm, "
                f"within {_OTHERS_INSIDE_MM:g} mm of its own stop"
            )
    return result


def shrunk(calibration: Calibration, mid_mm: float | Sequence[float]) -> Calibration:
    """``calibration`` reading every position ``SHRINK`` times as far from ``mid_mm`` (one
    value for every axis, or one per axis)."""
    n = len(calibration.axes)
    mids = [float(mid_mm)] * n if isinstance(mid_mm, int | float) else [float(v) for v in mid_mm]
    if len(mids) != n:
        raise CalibrationError(f"shrunk: {len(mids)} centres for {n} axes")
    axes = tuple(
        AxisCalibration(raw=a.raw, mm=tuple(c + SHRINK * (v - c) for v in a.mm))
        for a, c in zip(calibration.axes, mids, strict=True)
    )
    return Calibration(axes=axes, note="temporary: hardstops calibration in progress")


def overshoot_mm(robot: RobotDescription, axis: int, high: bool) -> float:
    """How far past its stop a target at the end of ``axis``'s usable travel lies on the
    temporary map (:func:`shrunk` about its ``zero_mm``), mm."""
    act = robot.cables[axis].actuator
    lo, hi = act.usable_mm
    stop = act.min_mm + act.stroke_mm if high else act.min_mm
    target = hi if high else lo
    true = act.zero_mm + (target - act.zero_mm) / SHRINK
    return (true - stop) if high else (stop - true)


@dataclass(slots=True)
class HardstopRun:
    """Raw readings at the stops and the fitted two-point calibration."""

    calibration: Calibration
    raw_low: tuple[float, ...]
    raw_high: tuple[float, ...]
    board_s: float
    wall_s: float


async def _into_stop(robot: Robot, shape: Shape, axis: int) -> float:
    """Move toward ``shape`` until ``axis`` stops against its end stop; its mean raw there.

    At the stop the reading stands still (within the noise, ~0.5 mm over 0.5 s) after the
    rod has travelled at least 30 mm: that excludes the start, where it stands still too.
    """
    await robot.client.set_arcs(list(shape))
    history: list[tuple[float, float]] = []
    start_raw: float | None = None
    deadline = time.monotonic() + 600.0
    while time.monotonic() < deadline:
        st = await robot.status()
        raw = st["axes"][axis]["raw"]
        if raw is not None:
            history.append((robot.board_s, float(raw)))
            start_raw = float(raw) if start_raw is None else start_raw
        recent = [r for t, r in history if t >= robot.board_s - 0.5]
        if history and history[-1][0] - history[0][0] < 0.5:
            recent = []
        travelled = start_raw is not None and abs(history[-1][1] - start_raw) > _TRAVEL_RAW
        if travelled and len(recent) >= 3 and max(recent) - min(recent) < _STILL_RAW:
            raw_mean, _ = await robot.samples()
            # no stop-and-hold against the stop: the caller's next target follows at once
            # (the daemon re-plans a running move from where it is)
            return float(raw_mean[axis])
        if not st["moving"]:
            raise CalibrationError(
                f"axis {axis} reached its target without meeting its end stop (is the daemon's "
                "calibration far from nominal?)"
            )
        await asyncio.sleep(0.002)
    raise CalibrationError(f"axis {axis}: no end stop found")


async def calibrate_hardstops(
    client: CablectlClient, *, progress: object | None = None
) -> HardstopRun:
    """Drive every rod into both stops; fit the line through (raw at its low stop, min_mm)
    and (raw at its high stop, min_mm + stroke_mm), per axis.

    The robot (the daemon's ``get_robot``: any segments, cables, boards) ends straight, on
    the *nominal* map until the caller loads the result.
    """
    wall0 = time.monotonic()
    robot = Robot(client)
    await ensure_ready(robot)
    config = await client.rpc.call("get_config")
    margin = float(config["board"]["soft_limit_margin_mm"])
    if margin > -MIN_SOFT_LIMIT_MARGIN_MM:
        raise CalibrationError(
            f"hardstops needs the daemon's board.soft_limit_margin_mm <= "
            f"-{MIN_SOFT_LIMIT_MARGIN_MM} (it is {margin}; negative puts the board's soft "
            "limits outside the stroke): they would stop the rods before their end stops. "
            "It also needs a stall monitor that lets a rod rest on its stop "
            "(safety.monitor.stall_window_s long); set them for the calibration run and restart"
        )
    description = RobotDescription.model_validate(await client.rpc.call("get_robot"))
    n = description.cable_count
    for axis in range(n):
        for at_high in (True, False):
            short = overshoot_mm(description, axis, at_high)
            if short < MIN_OVERSHOOT_MM:
                name = description.cables[axis].name
                raise CalibrationError(
                    f"axis {axis} ({name}): a target at the end of its usable travel lies only "
                    f"{short:.1f} mm past its stop on the temporary map (need "
                    f"{MIN_OVERSHOOT_MM:g}): lower its actuator's end_stop_margin_mm (or the "
                    "daemon's safety.end_stop_margin_mm) for the calibration run"
                )
    shapes = [[end_shape(description, axis, at) for at in (True, False)] for axis in range(n)]
    board_id = await robot.board_id()
    board_ids = await robot.board_ids()
    temp = shrunk(Calibration.nominal(n), [c.actuator.zero_mm for c in description.cables])
    fd, temp_path = tempfile.mkstemp(prefix="cablectl-hardstops-", suffix=".toml")
    os.close(fd)
    atomic_write_text(temp_path, temp.to_toml())
    low: list[float] = []
    high: list[float] = []
    try:
        await client.rpc.call("load_calibration", {"path": temp_path})
        for axis in range(n):
            for shape, into in zip(shapes[axis], (high, low), strict=True):
                into.append(await _into_stop(robot, shape, axis))
                if callable(progress):
                    progress(len(low) + len(high), 2 * n)
            await robot.move(straight(description))
    except BaseException:
        # never leave the temporary (shrunk) map in force: back to the nominal one
        atomic_write_text(temp_path, Calibration.nominal(n).to_toml())
        await client.stop()
        await client.rpc.call("load_calibration", {"path": temp_path})
        raise
    finally:
        os.unlink(temp_path)
    axes = []
    for axis, cable in enumerate(description.cables):
        lo_raw, hi_raw = low[axis], high[axis]
        if not abs(hi_raw - lo_raw) > 1000:
            raise CalibrationError(
                f"axis {axis} ({cable.name}, board {cable.actuator.board} channel "
                f"{cable.actuator.channel}): the stops read {lo_raw} and {hi_raw}: wiring?"
            )
        ends = (cable.actuator.min_mm, cable.actuator.min_mm + cable.actuator.stroke_mm)
        knots = sorted(((lo_raw, ends[0]), (hi_raw, ends[1])))  # a reversed strip reads down
        axes.append(AxisCalibration(raw=tuple(r for r, _ in knots), mm=tuple(v for _, v in knots)))
    meta = CalibrationMetadata(
        board_id=board_id,
        board_ids=board_ids,
        created_utc=utc_now(),
        method="hardstops: two points per axis (both end stops); nonlinearity not corrected",
        reference="hardstops",
        points=2 * n,
        residual_rms_mm=(0.0,) * n,
        residual_max_mm=(0.0,) * n,
    )
    return HardstopRun(
        Calibration(axes=tuple(axes), metadata=meta),
        tuple(low),
        tuple(high),
        robot.elapsed_board_s,
        time.monotonic() - wall0,
    )


async def hardstops_to_file(
    client: CablectlClient, out: str | Path, *, progress: object | None = None
) -> HardstopRun:
    """:func:`calibrate_hardstops`, write ``out`` atomically and put it in force.

    Always loaded: the run replaced the daemon's calibration by its temporary one.
    """
    run = await calibrate_hardstops(client, progress=progress)
    path = _absolute(out)
    atomic_write_text(path, run.calibration.to_toml())
    await client.rpc.call("load_calibration", {"path": os.fspath(path)})
    return run


def _absolute(path: str | Path) -> Path:
    return Path(path).resolve()
