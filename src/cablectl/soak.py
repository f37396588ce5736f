"""Soak runs: random targets of every kind on an emulated rig, and how each move ended.

Used by ``benchmarks/bench_soak.py`` (many seeds, real-time clock, under load) and by the
quick test tier (a few seeds). Kinds: cable lengths, arcs (random, with a straight segment,
with φ on a cable's axis), tips, and timed trajectories; all are shapes the robot can take
(:func:`cablectl.calibration.procedures.model_poses`, within 60 % of the bend limits), of
today's robot or of a robot file (``soak_seed(..., robot_file=...)``).
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import numpy as np

from cablectl.calibration.emulated import EmulatedRig, emulated_rig
from cablectl.calibration.procedures import model_poses
from cablectl.control.calibration import Calibration
from cablectl.emulator import ClockMode, EmulatorParams
from cablectl.emulator.plant import Plant
from cablectl.errors import ApiError, LinkTimeoutError
from cablectl.kinematics import RobotGeometry
from cablectl.motion.simulate import bench_calibration as track_calibration
from cablectl.robot import checks
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.legacy import Robot, as_description

__all__ = [
    "KINDS",
    "bench_calibration",
    "random_shape",
    "send_random_target",
    "shape_arcs",
    "soak_seed",
]

KINDS = ("lengths", "arcs", "arcs_straight", "arcs_on_axis", "tip", "trajectory")
ON_AXIS = (0.0, math.pi / 3, 2 * math.pi / 3, math.pi, -math.pi / 3, -2 * math.pi / 3)
WAIT_EXTRA_S = 30.0


def bench_calibration(seed: int, robot: RobotDescription | None = None) -> Calibration:
    """Each SoftPot track of the seed's built robot, fitted noise-free (a bench calibration)."""
    params = EmulatorParams(seed=seed, robot=robot)
    return track_calibration(Plant(params).sensors, params.channels)


def random_shape(rng: np.random.Generator, geometry: Robot, kind: str) -> list[tuple[float, float]]:
    """A random valid shape (per segment κ 1/m, φ rad) for ``kind``."""
    seed = int(rng.integers(1 << 30))
    shape = list(model_poses(geometry, 1, seed=seed, bend_fraction=0.6, margin_mm=6.0)[0])
    if kind == "arcs_straight":
        shape[int(rng.integers(len(shape)))] = (0.0, float(rng.uniform(-math.pi, math.pi)))
    elif kind == "arcs_on_axis":
        shape = [(k, float(ON_AXIS[int(rng.integers(len(ON_AXIS)))])) for k, _ in shape]
    return shape


def shape_arcs(geometry: Robot, shape: list[tuple[float, float]]) -> np.ndarray:
    """Arcs (N, 3) ``(s, κ, φ)`` of the inextensible robot for a shape."""
    return checks.arcs_from_kappa_phi(shape, as_description(geometry))


async def send_random_target(
    rig: EmulatedRig, kind: str, rng: np.random.Generator, geometry: Robot
) -> dict[str, Any]:
    """Send one random target of ``kind``; return the daemon's reply."""
    client = rig.client
    if kind == "trajectory":
        # Three shapes near each other, 5 s apart: a slow cubic through them (at most
        # ~2.5 mm/s on any cable, under the trajectory speed limit).
        base = random_shape(rng, geometry, "arcs")
        points = []
        for i in range(3):
            k = [(kp[0] * (1.0 - 0.12 * i), kp[1] + 0.15 * i) for kp in base]
            points.append({"t_s": 5.0 * i, "arcs": [list(kp) for kp in k]})
        return await client.follow_trajectory({"points": points, "interpolation": "cubic"})
    shape = random_shape(rng, geometry, kind)
    if kind == "lengths":
        lengths = rk.cable_lengths(shape_arcs(geometry, shape), as_description(geometry)) * 1e3
        return await client.set_cable_lengths([float(v) for v in lengths])
    if kind == "tip":
        tip = rk.tip_transform(shape_arcs(geometry, shape))[:3, 3]
        return await client.set_tip([float(v) for v in tip])
    return await client.set_arcs(shape)


async def _wait_on_board_time(rig: EmulatedRig, limit_s: float) -> dict[str, Any]:
    """``wait_until_arrived`` until the move ends or ``limit_s`` of *board* time pass.

    On the FAST clock a busy machine slows emulated time below the wall clock's: a move
    still running after its plan + 30 s of wall time need not be late on the board's clock.
    A board whose clock stands still for ``limit_s`` of wall time ends the wait too.
    """
    elapsed_us = 0
    last_us, last_wall = rig.emulator.truth().board_time_us or 0, time.monotonic()
    while True:
        done: dict[str, Any] = await rig.client.wait_until_arrived(2.0)
        if done["arrived"] or not done["status"]["moving"]:
            return done
        now_us = rig.emulator.truth().board_time_us or 0
        wall = time.monotonic()
        if now_us != last_us:
            elapsed_us += max(0, now_us - last_us)  # a rebooted board's clock starts again
            last_us, last_wall = now_us, wall
        if elapsed_us > limit_s * 1e6 or wall - last_wall > limit_s:
            return done


async def soak_seed(
    seed: int,
    targets: int,
    clock: ClockMode,
    calibrated: bool,
    rng_seed: int,
    *,
    robot_file: str | None = None,
) -> dict[str, Any]:
    """Run ``targets`` random targets on the built robot of ``seed``; every move's record.

    ``robot_file``: the robot (the emulator builds it, the daemon drives it); default today's.

    Each record: ``kind``, ``how`` (``arrived``, ``fault:CAUSE``, ``cancelled``, ``ended``,
    ``hang`` — not ended within the plan + 30 s of board time — or ``no_answer``), ``planned_s`` and
    ``duration_s`` (board clock), ``wall_s``, and ``why`` for a move that did not arrive (the
    fault's message, or the daemon's last errors). Refused targets are listed apart, and so
    are faults found latched before a target (raised after the previous move ended): those
    are reset first, so that one does not refuse every target after it.
    """
    rng = np.random.default_rng([rng_seed, seed])
    described = None if robot_file is None else RobotDescription.from_toml(robot_file)
    geometry: Robot = RobotGeometry() if described is None else described
    moves: list[dict[str, Any]] = []
    refused: list[str] = []
    params = EmulatorParams(seed=seed, robot=described)
    async with emulated_rig(params, clock=clock, robot_file=robot_file) as rig:
        if calibrated:
            path = os.path.join(rig.workdir, "softpots.toml")
            bench_calibration(seed, described).save(path)
            await rig.client.rpc.call("load_calibration", {"path": path})
        latched: list[str] = []
        for n in range(targets):
            kind = KINDS[n % len(KINDS)] if n < len(KINDS) else KINDS[int(rng.integers(6))]
            fault = (await rig.client.get_status()).get("fault")
            if fault is not None:  # latched after the last move ended (e.g. while holding)
                latched.append(f"before {kind}: {fault['cause']} on axis {fault['axis']}")
                await rig.client.reset()
            try:
                reply = await send_random_target(rig, kind, rng, geometry)
            except ApiError as exc:
                refused.append(f"{kind}: {exc}")
                continue
            except LinkTimeoutError as exc:  # no answer: the daemon itself is stuck
                moves.append(
                    {
                        "kind": kind,
                        "how": "no_answer",
                        "planned_s": None,
                        "duration_s": None,
                        "wall_s": None,
                        "error": str(exc),
                    }
                )
                continue
            planned = float(reply.get("duration_s") or 0.0)
            wall = time.monotonic()
            done = await _wait_on_board_time(rig, planned + WAIT_EXTRA_S)
            status = done["status"]
            last = status.get("last_move") or {}
            fault = status.get("fault")
            if done["arrived"]:
                how = "arrived"
            elif fault is not None:
                how = f"fault:{fault['cause']}"
            elif last.get("cancelled"):
                how = "cancelled"
            elif not status["moving"]:
                how = "ended"  # idle without arrival: counted apart, never silently
            else:
                how = "hang"
            duration = last.get("duration_s")
            planned_s = last.get("planned_duration_s") or planned
            record: dict[str, Any] = {
                "kind": kind,
                "how": how,
                "planned_s": planned_s,
                "duration_s": duration,
                "wall_s": time.monotonic() - wall,
            }
            if how != "arrived":
                active = [e["message"] for e in status.get("errors") or [] if e.get("active")]
                record["why"] = fault["message"] if fault else "; ".join(active[-3:])
            moves.append(record)
            if how != "arrived":
                await rig.client.stop()
                await rig.client.reset()
        status = await rig.client.get_status()
        motion = status.get("motion") or {}
        chatter_status = motion.get("chatter") or {}
        chatter = chatter_status.get("events", [0])
        boards = status.get("boards") or []
    return {
        "seed": seed,
        "calibrated": calibrated,
        "moves": moves,
        "refused": refused,
        "latched_between_moves": latched,
        "chatter_events": int(sum(chatter)),
        "chatter": chatter_status,
        "boards": [{"board": b["board"], "clock": b["clock"]} for b in boards],
    }
