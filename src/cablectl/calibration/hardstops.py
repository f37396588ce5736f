"""SoftPot calibration without a gauge: the rods' end stops (``--reference hardstops``).

The only lengths known without an instrument are the stroke ends: every rod stops
mechanically at 0 and at 150 mm. The procedure drives each rod into both of its stops, reads
the SoftPot there, and fits the straight line through the two points per axis (mounting
offset and gain). How it stays safe:

* every target is a valid shape of the inextensible robot (``set_arcs``, checked by the
  daemon), chosen so that *one* rod is driven 8 mm past its stop while the others stay at
  least 16 mm inside their strokes; the daemon's coordinated profile slows every axis
  together as soon as one lags (``slowdown_error_mm`` 0.5 mm, stalled at ``stall_error_mm``
  2 mm), so at a stop the shape is at most ~2 mm off a valid one, for the fraction of a
  second the reading takes; the next target follows at once;
* to reach past the stops, a temporary calibration that reads every rod 10 % nearer
  mid-stroke is put in force for the run (the daemon's targets stay within 0…150 mm of it);
  the board's soft limits must leave room: the daemon must run with
  ``board.soft_limit_margin_mm`` ≤ −8, i.e. the soft limits outside the stroke (checked).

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
from dataclasses import dataclass
from pathlib import Path

from cablectl.calibration.files import atomic_write_text
from cablectl.calibration.procedures import (
    CalibrationError,
    Robot,
    ensure_ready,
    shape_positions_mm,
    utc_now,
)
from cablectl.client import CablectlClient
from cablectl.control.calibration import AxisCalibration, Calibration, CalibrationMetadata
from cablectl.kinematics import RobotGeometry

__all__ = [
    "MIN_SOFT_LIMIT_MARGIN_MM",
    "HardstopRun",
    "calibrate_hardstops",
    "end_shape",
    "hardstops_to_file",
    "shrunk",
]

MIN_SOFT_LIMIT_MARGIN_MM = 8.0
SHRINK = 0.9
"""The temporary map reads positions this factor nearer mid-stroke (reach past the stops)."""
_OTHERS_INSIDE_MM = 16.0
_TRAVEL_RAW = 2500.0  # ~30 mm
_STILL_RAW = 40.0  # ~0.5 mm: the SoftPot noise (sigma ~4 raw at oversample 4) stays below

Shape = tuple[tuple[float, float], tuple[float, float]]


def end_shape(geometry: RobotGeometry, axis: int, pull: bool) -> Shape:
    """A valid shape putting ``axis`` at a stroke end (pull: 150 mm) and the rest inside."""
    g1, g2 = geometry.segments
    sigma = (g1.cable_angles_rad if axis < 3 else g2.cable_angles_rad)[axis % 3]
    phi = sigma if pull else sigma + math.pi
    stroke = geometry.stroke_m * 1e3
    goal = stroke if pull else 0.0
    # segment-2 cables: segment 2 near its limit and segment 1 as much as needed
    theta2_max = 0.9 * g2.max_bend_rad

    def shape(scale: float) -> Shape:
        if axis < 3:
            return ((scale * g1.max_bend_rad / g1.rest_length_m, phi), (0.0, 0.0))
        theta2 = min(scale * 2.0, 1.0) * theta2_max
        theta1 = max(0.0, scale * 2.0 - 1.0) * g1.max_bend_rad
        return ((theta1 / g1.rest_length_m, phi), (theta2 / g2.rest_length_m, phi))

    def reach(scale: float) -> float:
        s = shape(scale)
        return float(shape_positions_mm(geometry, [s[0], s[1]])[0][axis])

    lo, hi = 0.0, 1.0
    if (reach(hi) - goal) * (1 if pull else -1) < 0:
        raise CalibrationError(f"axis {axis}: no valid shape reaches its stroke end")
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if (reach(mid) - goal) * (1 if pull else -1) >= 0 else (mid, hi)
    result = shape(hi)
    p = shape_positions_mm(geometry, [result[0], result[1]])[0]
    others = [v for i, v in enumerate(p) if i != axis]
    if min(others) < _OTHERS_INSIDE_MM or max(others) > stroke - _OTHERS_INSIDE_MM:
        raise CalibrationError(f"axis {axis}: its end shape would push other rods near theirs")
    return result


def shrunk(calibration: Calibration, mid_mm: float) -> Calibration:
    """``calibration`` reading every position ``SHRINK`` times as far from ``mid_mm``."""
    axes = tuple(
        AxisCalibration(raw=a.raw, mm=tuple(mid_mm + SHRINK * (m - mid_mm) for m in a.mm))
        for a in calibration.axes
    )
    return Calibration(axes=axes, note="temporary: hardstops calibration in progress")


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
    """Drive every rod into both stops; fit the line through (raw at 0, 0), (raw at 150, 150).

    The robot ends straight, on the *nominal* map until the caller loads the result.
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
            "It also needs safety.end_stop_margin_mm = 0 and a stall monitor that lets a rod "
            "rest on its stop (safety.monitor.stall_window_s long); set them for the "
            "calibration run and restart"
        )
    geometry = await robot.geometry()
    board_id = await robot.board_id()
    stroke = geometry.stroke_m * 1e3
    temp = shrunk(Calibration.nominal(), geometry.zero_position_m * 1e3)
    fd, temp_path = tempfile.mkstemp(prefix="cablectl-hardstops-", suffix=".toml")
    os.close(fd)
    atomic_write_text(temp_path, temp.to_toml())
    low: list[float] = []
    high: list[float] = []
    try:
        await client.rpc.call("load_calibration", {"path": temp_path})
        for axis in range(6):
            for pull, into in ((True, high), (False, low)):
                into.append(await _into_stop(robot, end_shape(geometry, axis, pull), axis))
                if callable(progress):
                    progress(len(low) + len(high), 12)
            await robot.move([(0.0, 0.0), (0.0, 0.0)])
    except BaseException:
        # never leave the temporary (shrunk) map in force: back to the nominal one
        atomic_write_text(temp_path, Calibration.nominal().to_toml())
        await client.stop()
        await client.rpc.call("load_calibration", {"path": temp_path})
        raise
    finally:
        os.unlink(temp_path)
    axes = []
    for axis in range(6):
        lo_raw, hi_raw = low[axis], high[axis]
        if not hi_raw - lo_raw > 1000:
            raise CalibrationError(f"axis {axis}: the stops read {lo_raw} and {hi_raw}: wiring?")
        axes.append(AxisCalibration(raw=(lo_raw, hi_raw), mm=(0.0, stroke)))
    meta = CalibrationMetadata(
        board_id=board_id,
        created_utc=utc_now(),
        method="hardstops: two points per axis (both end stops); nonlinearity not corrected",
        reference="hardstops",
        points=12,
        residual_rms_mm=(0.0,) * 6,
        residual_max_mm=(0.0,) * 6,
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
