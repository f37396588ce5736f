"""``cablectl demo``: the emulator and the daemon together, driven over the socket API.

The emulator serves a pty (exactly what the daemon opens on the robot) on its fast lockstep
clock; the daemon opens it with pyserial-asyncio, and a client moves the built robot of the
seed through a scripted sequence: bend each segment, an S-shape, a tip target, back to
straight, first uncalibrated, then after calibrating the SoftPots and the model against the
emulator's instruments (``cablectl calibrate``). After every calibrated move the demo prints
target vs reached per axis (the daemon's measurement and the emulator's ground truth), then
the tip error against the truth before vs after.

The robot is the mechanical one by default (``truth="mech"``, :mod:`cablectl.emulator.
mechanics`: gravity, slack and elastic cables, joint friction; ``--mount horizontal``), not
its own constant-curvature model (``--truth cc``). On it the model calibration is the full
one (``cablectl calibrate model --full`` with :data:`DEMO_CORRECTION_POSES` poses): the
drawing pretensioned and a tip correction, which acts on tip targets; so the sequence adds a
``set_tip`` to the tip of every bent shape, and the summary reports tip targets and shapes
apart (a shape asked for as arcs is the model's: the correction cannot say what shape the
segments take, protocol.md ``load_geometry``). On ``--truth cc`` it is the
constant-curvature fit, which represents that robot exactly.

With a robot description (``cablectl demo --robot-file examples/robots/cablectl-3seg.toml``)
the emulator builds that robot and its boards (``cablectl-3seg-2uno.toml``: two Unos, a pty
each) and the daemon drives it from the same file: the same demo on that robot, its sequence
made for its segments (each bent in turn, an S-shape over all of them, a tip target,
straight): uncalibrated, then the SoftPots and the model calibrated (a shorter sweep and
fewer poses than ``cablectl calibrate``'s defaults, :data:`ROBOT_FILE_POINTS` and
:data:`ROBOT_FILE_POSES`: enough for the fit, as the tests find, in a fraction of the time),
then again with the per-axis report and the tip error before vs after.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cablectl.calibration.emulated import EmulatedRig, emulated_rig
from cablectl.calibration.procedures import CalibrationError, Robot, progress_callback
from cablectl.calibration.references import EmulatorReference
from cablectl.calibration.run import full_to_file, model_to_file, sensors_to_file
from cablectl.client import CablectlClient
from cablectl.emulator import EmulatorParams
from cablectl.emulator.mechanics import MechanicsParams
from cablectl.emulator.params import TruthKind
from cablectl.errors import ApiError
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription

ROBOT_FILE_POINTS = 16
"""Sweep points on the cone of a robot file's SoftPot calibration in the demo (+4 radial)."""
ROBOT_FILE_POSES = 48
"""Model poses of a robot file's calibration in the demo (three quarters fitted: 108
residuals for the three-segment robot's 45 parameters)."""
DEMO_CORRECTION_POSES = 64
"""Correction poses of the demo's full calibration on the mechanical truth (``cablectl
calibrate model --full`` visits 300: the demo's share of its accuracy in a seventh of its
robot time)."""
DEMO_BEND_FRACTION = 0.7
"""How far the demo's correction poses bend (of the limits): its few poses cover the region
of its targets (bends up to a third of the limits) densely, where the full calibration's 300
spread to :data:`~cablectl.calibration.procedures.CORRECTION_BEND_FRACTION`."""


@dataclass(frozen=True, slots=True)
class Step:
    """One move of the demo sequence."""

    name: str
    method: str
    params: dict[str, Any]


STEPS: tuple[Step, ...] = (
    Step("bend segment 1", "set_arcs", {"segments": [(2.0, 0.0), (0.0, 0.0)]}),
    Step("bend segment 2", "set_arcs", {"segments": [(0.0, 0.0), (3.0, math.pi / 2)]}),
    Step("S-shape", "set_arcs", {"segments": [(1.5, math.pi), (3.0, 0.0)]}),
    Step("tip target", "set_tip", {"position_m": [0.03, -0.02, 0.41]}),
    Step("straight", "set_arcs", {"segments": [(0.0, 0.0), (0.0, 0.0)]}),
)


@dataclass(frozen=True, slots=True)
class StepResult:
    """What one move achieved."""

    step: Step
    arrived: bool
    duration_s: float
    target_mm: tuple[float, ...]
    measured_mm: tuple[float, ...]
    true_mm: tuple[float, ...]
    target_tip_m: tuple[float, ...]
    true_tip_m: tuple[float, ...]
    why: str = ""
    """Why a move did not arrive (the latched fault, or the daemon's last errors)."""

    @property
    def tip_error_mm(self) -> float:
        """Distance between the tip the target implies and the true tip, mm."""
        return 1e3 * math.dist(self.target_tip_m, self.true_tip_m)

    @property
    def max_axis_error_mm(self) -> float:
        """Largest |measured − target| over the six cables, mm."""
        return max(abs(m - t) for m, t in zip(self.measured_mm, self.target_mm, strict=True))


async def _move(client: CablectlClient, step: Step) -> dict[str, Any]:
    if step.method == "set_arcs":
        return await client.set_arcs(step.params["segments"])
    if step.method == "set_tip":
        return await client.set_tip(step.params["position_m"])
    return await client.set_cable_lengths(step.params["lengths_mm"])


def format_result(result: StepResult) -> str:
    """The per-axis table of one step."""
    lines = [
        f"== {result.step.name}: {'arrived' if result.arrived else 'NOT ARRIVED'} "
        f"in {result.duration_s:.2f} s" + (f" ({result.why})" if result.why else ""),
        "cable  target_mm  measured_mm  true_mm  meas-target  true-target",
    ]
    for i in range(len(result.target_mm)):
        t, m, r = result.target_mm[i], result.measured_mm[i], result.true_mm[i]
        lines.append(f"{i + 1:>5} {t:10.3f} {m:12.3f} {r:8.3f} {m - t:+12.3f} {r - t:+12.3f}")
    tgt = ", ".join(f"{v * 1e3:.1f}" for v in result.target_tip_m)
    true = ", ".join(f"{v * 1e3:.1f}" for v in result.true_tip_m)
    lines.append(f"tip target ({tgt}) mm, true ({true}) mm: error {result.tip_error_mm:.2f} mm")
    return "\n".join(lines)


def _why_not_arrived(status: dict[str, Any]) -> str:
    fault = status.get("fault")
    if fault:
        return f"{fault['cause']} fault: {fault['message']}"
    errors = [e["message"] for e in status.get("errors") or [] if e.get("active", True)]
    return "; ".join(errors[-3:]) or ("still moving" if status.get("moving") else "cancelled")


async def _run_steps(
    rig: EmulatedRig, steps: tuple[Step, ...], out: Callable[[str], None] | None
) -> list[StepResult]:
    client = rig.client
    description = rig.daemon.controller.robot
    robot = Robot(client)
    results: list[StepResult] = []
    for step in steps:
        here = await robot.status()
        started = robot.board_s
        try:
            reply = await _move(client, step)
        except ApiError as exc:
            # refused (e.g. unreachable): the robot stays; the step did not arrive
            reply = {"lengths_mm": [a["measured_mm"] for a in here["axes"]]}
            arrived, why = False, f"refused: {exc.message}"
        else:
            done = await client.wait_until_arrived(120.0)
            arrived = bool(done["arrived"])
            why = "" if arrived else _why_not_arrived(done["status"])
        await robot.wait_board_s(0.3)
        status = await robot.status()
        truth = rig.emulator.truth()
        target = tuple(float(v) for v in reply["lengths_mm"])
        if step.method == "set_tip":
            target_tip = tuple(float(v) for v in step.params["position_m"])
        else:
            arcs = rk.lengths_to_arcs(np.asarray(target) * 1e-3, description)
            target_tip = tuple(float(v) for v in rk.tip_transform(arcs)[:3, 3])
        result = StepResult(
            step=step,
            arrived=arrived,
            duration_s=robot.board_s - started,
            target_mm=target,
            measured_mm=tuple(float(a["measured_mm"]) for a in status["axes"]),
            true_mm=tuple(truth.cable_lengths_mm),
            target_tip_m=target_tip,
            true_tip_m=tuple(truth.tip_position_m),
            why=why,
        )
        results.append(result)
        if out is not None:
            out(format_result(result))
    return results


def steps_for(robot: RobotDescription) -> tuple[Step, ...]:
    """The demo sequence for any number of segments: each bent alone, an S-shape, a tip
    target (the tip of a moderate bend of every segment), straight."""
    n = robot.segment_count
    m = rk.routed_model(robot)
    straight = [(0.0, 0.0)] * n
    bends = []
    for j in range(n):
        kp = list(straight)
        kp[j] = (0.3 * float(m.max_curvature_per_m[j]), j * math.pi / 2)
        bends.append(Step(f"bend segment {j + 1}", "set_arcs", {"segments": kp}))
    s_shape = [(0.25 * float(k), math.pi * (j % 2)) for j, k in enumerate(m.max_curvature_per_m)]
    tip_arcs = np.zeros((n, 3))
    tip_arcs[:, 0] = m.rest_length_m
    tip_arcs[:, 1] = 0.2 * m.max_curvature_per_m
    tip_arcs[:, 2] = np.linspace(0.3, 2.0, n)
    tip = [round(float(v), 4) for v in rk.tip_transform(tip_arcs)[:3, 3]]
    return (
        *bends,
        Step("S-shape", "set_arcs", {"segments": s_shape}),
        Step("tip target", "set_tip", {"position_m": tip}),
        Step("straight", "set_arcs", {"segments": straight}),
    )


def tip_steps(steps: tuple[Step, ...], robot: RobotDescription) -> tuple[Step, ...]:
    """A ``set_tip`` step to the tip of every bent ``set_arcs`` shape of ``steps`` (on the
    drawing): on a robot that is not constant curvature the tip correction acts on tip
    targets, while a shape asked for as arcs is the model's (protocol.md ``set_arcs``)."""
    out: list[Step] = []
    for step in steps:
        if step.method != "set_arcs" or not any(k for k, _ in step.params["segments"]):
            continue
        arcs = np.array(
            [
                (length, k, phi)
                for length, (k, phi) in zip(
                    rk.routed_model(robot).rest_length_m, step.params["segments"], strict=True
                )
            ]
        )
        tip = [round(float(v), 4) for v in rk.tip_transform(arcs)[:3, 3]]
        out.append(Step(f"{step.name} (tip)", "set_tip", {"position_m": tip}))
    return tuple(out)


def _truth_line(params: EmulatorParams) -> str:
    if params.truth == "mech":
        return f"; mechanical truth, mounted {params.mechanics.mount}"
    return ""


async def run_robot_file_demo(
    robot_file: str,
    *,
    seed: int = 7,
    out: Callable[[str], None] = print,
    truth: TruthKind = "cc",
    mechanics: MechanicsParams | None = None,
    points: int = ROBOT_FILE_POINTS,
    poses: int | None = ROBOT_FILE_POSES,
    progress: bool | None = None,
) -> list[StepResult]:
    """The demo on the built robot of a description: the sequence of :func:`steps_for`
    uncalibrated, the SoftPots and the model calibrated, the sequence again; return the
    results of every step after calibration."""
    robot = RobotDescription.from_toml(robot_file)
    params = EmulatorParams(
        seed=seed, robot=robot, truth=truth, mechanics=mechanics or MechanicsParams()
    )
    async with emulated_rig(params, robot_file=robot_file) as rig:
        boards = ", ".join(
            f"{robot.board_spec(b).model} of {e.board.board_channels} channels on {e.host}"
            for b, e in enumerate(rig.emulator.boards)
        )
        out(
            f"emulator: {robot.name} ({robot.segment_count} segments, {robot.cable_count} "
            f"cables; board(s): {boards}), built robot of seed {seed}, fast lockstep clock"
            f"{_truth_line(params)}; daemon on {robot_file}: link ready"
        )
        out("== uncalibrated (nominal SoftPot map, the description's geometry)")
        full = truth == "mech"
        steps = steps_for(robot)
        before, results = await _calibrated_sequence(
            rig,
            steps + tip_steps(steps, robot) if full else steps,
            out,
            seed=seed,
            points=points,
            poses=poses,
            progress=progress,
            full=full,
        )
        status = await rig.client.get_status()
    _summary(before, results, out)
    for entry in (status.get("boards") or [])[1:]:
        skew = entry["clock"].get("skew") or {}
        out(
            f"board {entry['board']}: {entry['link']['telemetry_frames']} samples, every "
            f"acted-on cycle with board 0's ({skew.get('count', 0)}); on the fast lockstep "
            "clock its clock alignment is not physical (cablectl emulator --realtime)"
        )
    return results


async def _calibrated_sequence(
    rig: EmulatedRig,
    steps: tuple[Step, ...],
    out: Callable[[str], None],
    *,
    seed: int,
    points: int,
    poses: int | None,
    progress: bool | None,
    full: bool = False,
    correction_poses: int = DEMO_CORRECTION_POSES,
) -> tuple[list[StepResult], list[StepResult]]:
    """The sequence uncalibrated (a line per move), both calibrations against the emulator's
    instruments, the sequence again (the per-axis report); both runs' results.

    ``full``: the model calibration is the full one (the drawing pretensioned and a tip
    correction over ``correction_poses`` IK poses, ``cablectl calibrate model --full``), for
    a robot that is not constant curvature; otherwise the constant-curvature fit.
    """
    before = await _run_steps(rig, steps, None)
    for r in before:
        out(f"   {r.step.name:<22} tip error {r.tip_error_mm:6.2f} mm")
    reference = await EmulatorReference.connect(rig.control_socket, seed=seed)
    try:
        update, close = progress_callback("calibrate sensors", enabled=progress)
        sensors = await sensors_to_file(
            rig.client,
            reference,
            os.path.join(rig.workdir, "softpots.toml"),
            points=points,
            progress=update,
        )
        close()
        rms = max(f.rms_mm for f in sensors.fits) * 1e3
        out(
            f"== calibrated the SoftPots: {sensors.raw.shape[0]} points of a coordinated "
            f"sweep, residual RMS <= {rms:.0f} µm, {sensors.board_s:.0f} s of robot time"
        )
        update, close = progress_callback("calibrate model", enabled=progress)
        try:
            if full:
                model_line = await _full_calibration(
                    rig, reference, seed=seed, poses=correction_poses, progress=update
                )
            else:
                model_line = await _model_calibration(
                    rig, reference, seed=seed, poses=poses, progress=update
                )
        except CalibrationError as exc:
            # the constant-curvature model cannot represent every robot (the mechanical
            # truth): a refused fit leaves the drawing's model in force
            model_line = f"== the model calibration was refused: {exc}"
        finally:
            close()
    finally:
        await reference.close()
    out(model_line)
    out("== calibrated")
    results = await _run_steps(rig, steps, out)
    return before, results


async def _model_calibration(
    rig: EmulatedRig,
    reference: EmulatorReference,
    *,
    seed: int,
    poses: int | None,
    progress: Callable[[int, int], None] | None,
) -> str:
    """The constant-curvature model fit; the line that reports it."""
    model = await model_to_file(
        rig.client,
        reference,
        os.path.join(rig.workdir, "geometry.toml"),
        poses=poses,
        seed=seed,
        progress=progress,
    )
    f = model.fit
    return (
        f"== calibrated the model: {f.fit_residuals_mm.size} poses fitted, held-out tip "
        f"RMS {f.rms_before_mm:.2f} mm → {f.rms_after_mm:.3f} mm, {model.board_s:.0f} s "
        "of robot time"
    )


async def _full_calibration(
    rig: EmulatedRig,
    reference: EmulatorReference,
    *,
    seed: int,
    poses: int,
    progress: Callable[[int, int], None] | None,
) -> str:
    """The full calibration (pretensioned drawing + tip correction); the line that reports it."""
    run = await full_to_file(
        rig.client,
        reference,
        os.path.join(rig.workdir, "full.toml"),
        correction_poses=poses,
        seed=seed,
        progress=progress,
        bend_fraction=DEMO_BEND_FRACTION,
    )
    c = run.correction
    return (
        f"== calibrated the model (full: the drawing pretensioned, a tip correction over "
        f"{c.fit_residuals_mm.size} IK poses): held-out tip RMS {c.rms_before_mm:.2f} mm → "
        f"{c.rms_after_mm:.3f} mm ({c.holdout_after_mm.size} poses), {run.board_s:.0f} s of "
        "robot time"
    )


def _summary(
    before: list[StepResult], results: list[StepResult], out: Callable[[str], None]
) -> None:
    out("tip error (truth) per move, before → after calibration:")
    for b, a in zip(before, results, strict=True):
        out(f"   {a.step.name:<22} {b.tip_error_mm:6.2f} mm → {a.tip_error_mm:6.3f} mm")
    worst = max(r.max_axis_error_mm for r in results)
    out(
        f"summary: {len(results)} moves, all arrived: {all(r.arrived for r in results)}; "
        f"worst cable error (measured) {worst:.3f} mm"
    )
    for label, method in (("tip targets (set_tip)", "set_tip"), ("shapes (set_arcs)", "set_arcs")):
        pairs = [(b, a) for b, a in zip(before, results, strict=True) if a.step.method == method]
        if pairs:
            out(
                f"   worst tip error (truth) of the {label}: "
                f"{max(b.tip_error_mm for b, _ in pairs):.2f} mm before, "
                f"{max(a.tip_error_mm for _, a in pairs):.3f} mm after calibration"
            )


async def run_demo(
    *,
    seed: int = 7,
    steps: tuple[Step, ...] = STEPS,
    out: Callable[[str], None] = print,
    points: int = 22,
    poses: int = 40,
    progress: bool | None = None,
    truth: TruthKind = "mech",
    mechanics: MechanicsParams | None = None,
) -> list[StepResult]:
    """Run the whole demo; return the results of every step after calibration.

    The sequence runs once on the uncalibrated built robot (one line per move), then the
    SoftPots and the model are calibrated against the emulator's instruments, then the
    sequence runs again with the full per-axis report and the tip error before vs after.
    """
    params = EmulatorParams(seed=seed, truth=truth, mechanics=mechanics or MechanicsParams())
    async with emulated_rig(params) as rig:
        out(
            f"emulator: built robot of seed {seed} (SoftPot offsets/gains/nonlinearity, cable "
            f"and hole errors), board on {rig.emulator.host}, fast lockstep clock"
            f"{_truth_line(params)}; daemon: link ready"
        )
        out("== uncalibrated (nominal SoftPot map, the drawing's geometry)")
        full = truth == "mech"
        before, results = await _calibrated_sequence(
            rig,
            steps + tip_steps(steps, rig.daemon.controller.robot) if full else steps,
            out,
            seed=seed,
            points=points,
            poses=poses,
            progress=progress,
            full=full,
        )
    _summary(before, results, out)
    return results
