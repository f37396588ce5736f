"""Calibration campaign on the seeded built robot of the emulator (one command, prints figures).

    .venv/bin/python benchmarks/bench_calibration.py [--seed 7] [--targets 32]
        [--truth cc|mech] [--mount upright|hanging|horizontal] [--no-hardstops]
        [--accept-any-fit] [--correction-poses 300] [--no-full] [--no-cc] [--hysteresis]
        [--save-poses NPZ] [--pretension-mm MM] [--only-full]

It measures against the mechanical robot (the default, as ``cablectl demo``'s;
cablectl.emulator.mechanics: gravity per ``--mount``, elastic cables with slack, joint
friction); ``--truth cc`` against the constant-curvature one; a target that does not arrive
counts as ``not arrived`` and is left out of the figures.
``--accept-any-fit`` lifts the model file's 1 mm held-out RMS limit for this run (the daemon
runs in this process), so that the constant-curvature model's accuracy on a robot it cannot
represent is measured rather than refused. ``--only-full`` skips the uncalibrated,
SoftPots-only and constant-curvature phases (the SoftPot calibration still runs);
``--hysteresis`` visits the targets again in reverse order after the full calibration (each
reached from another pose) and prints how far apart the two true tips are; ``--save-poses``
writes the correction poses (commanded ``q``, measured tips, the model) to an ``.npz``.

1. Tip error over random reachable ``set_tip`` targets against the emulator's truth:
   uncalibrated → SoftPots calibrated → SoftPots and model calibrated → SoftPots and the
   full calibration (``calibrate model --full``: the drawing with its cables pretensioned and
   a tip correction learned at ``--correction-poses`` IK poses; run from the drawing again;
   median, max).
2. True rod (= cable length up to its offset) error per axis after the SoftPot calibration.
3. ``hardstops`` against the ``emulator`` reference: error of each fitted map over the stroke.
4. Time each calibration takes on the robot (board clock) and here (wall clock; the emulator
   runs its fast lockstep clock).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import time

import numpy as np

from cablectl.calibration.emulated import EmulatedRig, emulated_rig
from cablectl.calibration.files import atomic_write_text
from cablectl.calibration.hardstops import calibrate_hardstops
from cablectl.calibration.model_fit import ModelFit
from cablectl.calibration.procedures import FullRun, ModelRun, Robot, model_poses
from cablectl.calibration.references import EmulatorReference
from cablectl.calibration.run import (
    DEFAULT_PRETENSION_MM,
    full_to_file,
    model_to_file,
    sensors_to_file,
)
from cablectl.control.calibration import RAW_FULL_SCALE, Calibration
from cablectl.control.monitor import MonitorConfig
from cablectl.daemon.config import SafetyConfig
from cablectl.emulator import EmulatorParams
from cablectl.emulator.mechanics import MechanicsParams
from cablectl.emulator.params import TruthKind
from cablectl.errors import ApiError
from cablectl.kinematics import RobotGeometry, arcs_to_actuator_lengths, tip_transform


def targets(count: int, seed: int) -> list[list[float]]:
    """Tips of random valid shapes of the drawing: reachable set_tip targets."""
    shapes = model_poses(RobotGeometry(), count, seed=seed + 1000, margin_mm=8.0)
    out = []
    for (k1, p1), (k2, p2) in shapes:
        arcs = np.array([[0.20, k1, p1], [0.22, k2, p2]])
        assert arcs_to_actuator_lengths(arcs, RobotGeometry()).shape == (6,)
        out.append(tip_transform(arcs)[:3, 3].tolist())
    return out


async def tip_errors(
    rig: EmulatedRig, goals: list[list[float]], positions: list[np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """|true tip − target| (mm) and |measured − true rod| (mm, per axis) after each set_tip.

    ``positions``: the true tips (m) are appended to it (NaN where a move did not arrive).
    """
    robot = Robot(rig.client)
    tips, rods = [], []
    for goal in goals:
        try:
            await rig.client.set_tip(goal)
        except ApiError as exc:
            print(f"  set_tip {goal} refused: {exc}")
            tips.append(math.nan)
            rods.append(np.full(6, math.nan))
            if positions is not None:
                positions.append(np.full(3, math.nan))
            continue
        if not (await rig.client.wait_until_arrived(120))["arrived"]:
            print(f"  set_tip {goal} did not arrive: {(await rig.client.get_status())['fault']}")
            tips.append(math.nan)
            rods.append(np.full(6, math.nan))
            if positions is not None:
                positions.append(np.full(3, math.nan))
            await rig.client.reset()
            continue
        await robot.wait_board_s(0.3)
        _, measured = await robot.samples(20)
        truth = rig.emulator.truth()
        tips.append(1e3 * math.dist(goal, truth.tip_position_m))
        if positions is not None:
            positions.append(np.array(truth.tip_position_m))
        rods.append(np.abs(measured - np.array(truth.positions_mm)))
    await rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)])
    await rig.client.wait_until_arrived(120)
    return np.array(tips), np.array(rods)


def line(name: str, errors: np.ndarray) -> str:
    ok = errors[~np.isnan(errors)]
    missed = errors.size - ok.size
    return f"  {name:<22} median {np.median(ok):6.3f} mm   max {np.max(ok):6.3f} mm" + (
        f"   ({missed} not arrived)" if missed else ""
    )


def map_error(
    rig: EmulatedRig, cal: Calibration, lo_mm: float = 0.0, hi_mm: float = 150.0
) -> np.ndarray:
    """Per axis, max |calibrated − true| over lo…hi mm (noise-free readings of the SoftPot)."""
    sensors = rig.emulator.board.plant.sensors
    p = np.linspace(lo_mm, hi_mm, 301)
    out = []
    for ch in range(len(cal.axes)):
        raw = [sensors.wiper_fraction(ch, v) * RAW_FULL_SCALE for v in p]
        out.append(float(np.max(np.abs(cal.axes[ch].raw_to_mm_array(raw) - p))))
    return np.array(out)


async def load_drawing(rig: EmulatedRig) -> None:
    """Put the robot as drawn back in force (the full calibration starts from it)."""
    drawing = await Robot(rig.client).drawing()
    path = os.path.join(rig.workdir, "drawing.toml")
    await asyncio.to_thread(atomic_write_text, path, drawing.to_toml_str())
    await rig.client.rpc.call("load_geometry", {"path": path})


async def main(
    seed: int,
    count: int,
    truth: TruthKind,
    mount: str,
    hardstops: bool,
    correction_poses: int | None,
    hysteresis: bool = False,
    cc_model: bool = True,
    save_poses: str | None = None,
    pretension_mm: float | None = None,
    before_full: bool = True,
) -> None:
    goals = targets(count, seed)
    params = EmulatorParams(
        seed=seed,
        truth=truth,
        mechanics=MechanicsParams(mount=mount),  # type: ignore[arg-type]
    )
    what = f"mechanical truth, mounted {mount}" if truth == "mech" else "constant-curvature truth"
    print(
        f"seeded built robot: emulator --seed {seed} ({what}); {count} random reachable tip targets"
    )
    async with emulated_rig(params) as rig:
        ref = await EmulatorReference.connect(rig.control_socket, seed=seed)
        wall = time.monotonic()
        nothing = (np.full(len(goals), math.nan), np.full((len(goals), 6), math.nan))
        before, rods0 = await tip_errors(rig, goals) if before_full else nothing
        print(f"(uncalibrated phase: {time.monotonic() - wall:.0f} s wall)")
        sensors = await sensors_to_file(rig.client, ref, os.path.join(rig.workdir, "s.toml"))
        mid, rods1 = await tip_errors(rig, goals) if before_full else nothing
        model: ModelRun | None = None
        after = np.full(len(goals), math.nan)
        if cc_model and before_full:
            model = await model_to_file(
                rig.client, ref, os.path.join(rig.workdir, "m.toml"), seed=seed
            )
            after, _ = await tip_errors(rig, goals)
        full: FullRun | None = None
        if correction_poses is not None:
            await load_drawing(rig)
            full = await full_to_file(
                rig.client,
                ref,
                os.path.join(rig.workdir, "f.toml"),
                correction_poses=correction_poses,
                seed=seed,
                pretension_mm=DEFAULT_PRETENSION_MM if pretension_mm is None else pretension_mm,
            )
            if save_poses is not None:
                np.savez(
                    save_poses,
                    q=full.q,
                    tips_m=full.tips_m,
                    holdout_every=5,
                    robot_toml=full.robot.to_toml_str(),
                )
            forward: list[np.ndarray] = []
            corrected, _ = await tip_errors(rig, goals, forward)
            if hysteresis:
                backward: list[np.ndarray] = []
                reverse, _ = await tip_errors(rig, goals[::-1], backward)
                reverse = reverse[::-1]
                apart = 1e3 * np.linalg.norm(np.array(forward) - np.array(backward[::-1]), axis=1)
        true_offsets = np.array(rig.emulator.board.plant.model.geometry.cable_length_offsets_m)
        emulator_map = map_error(rig, sensors.calibration)
        swept_map = map_error(rig, sensors.calibration, 6.5, 143.5)
        await ref.close()
    print("tip error against the truth over the targets:")
    if before_full:
        print(line("uncalibrated", before))
        print(line("SoftPots calibrated", mid))
    if model is not None:
        print(line("SoftPots + model", after))
    if full is not None:
        print(line("SoftPots + full cal.", corrected))
        if hysteresis:
            print(line("  same, reverse order", reverse))
            print(line("  |forward − reverse|", apart) + " (the same targets, other approaches)")
    print("true rod position error per axis (measured − true; = the cable length error up to")
    print("the cable's length offset, which the model calibration fits), max over the targets:")
    for name, rods in (("uncalibrated", rods0), ("after SoftPot cal.", rods1)):
        print(f"  {name:<20} " + " ".join(f"{v:6.3f}" for v in np.nanmax(rods, axis=0)) + " mm")
    if model is not None:
        f = model.fit
        print(
            f"model fit: held-out tip RMS {f.rms_before_mm:.2f} mm (drawing) → "
            f"{f.rms_after_mm:.3f} mm, max {f.max_after_mm:.3f} mm "
            f"({f.holdout_after_mm.size} held-out poses)"
        )
        assert isinstance(model.fit, ModelFit)  # today's robot: a [geometry] fit
        fitted = np.array(model.fit.geometry.cable_length_offsets_m)
        print(
            "cable length offsets at zero, fitted − true: "
            + " ".join(f"{v:+.3f}" for v in (fitted - true_offsets) * 1e3)
            + " mm"
        )
    print("time per calibration (robot time = board clock; wall = this run, fast clock):")
    print(
        f"  sensors ({sensors.raw.shape[0]} points): {sensors.board_s:6.1f} s robot, "
        f"{sensors.wall_s:5.1f} s wall"
    )
    if model is not None:
        f = model.fit
        print(
            f"  model ({f.fit_residuals_mm.size + f.holdout_after_mm.size} poses):  "
            f"{model.board_s:6.1f} s robot, {model.wall_s:5.1f} s wall"
        )
    if full is not None:
        c = full.correction
        cv = ", ".join(f"{k} {s:g}: {v:.3f}" for (k, s), v in c.cross_validation_mm.items())
        print(
            f"  full ({full.q.shape[0]} correction poses): {full.board_s:6.1f} s robot, "
            f"{full.wall_s:5.1f} s wall"
        )
        print(
            f"full calibration: correction held-out ({c.holdout_after_mm.size} poses) tip RMS "
            f"{c.rms_before_mm:.2f} → {c.rms_after_mm:.3f} mm, max {c.max_after_mm:.3f} mm; "
            f"chosen {c.correction.kernel} {c.correction.smoothing:g}; cross-validated RMS "
            f"per kernel and smoothing {{{cv}}}"
        )
    if not hardstops:
        return
    # the run's settings (calibrate_hardstops checks them): soft limits outside the stroke,
    # and a stall monitor that lets a rod rest on its stop while it is read
    safety = SafetyConfig(monitor=MonitorConfig(stall_window_s=3.0))
    async with emulated_rig(params, soft_limit_margin_mm=-8.0, safety=safety) as rig:
        hs = await calibrate_hardstops(rig.client)
        hard_map = map_error(rig, hs.calibration)
    print("SoftPot map error over the stroke, max |calibrated − true| per axis:")
    print("  emulator reference  " + " ".join(f"{v:6.3f}" for v in emulator_map) + " mm")
    print("    within the sweep  " + " ".join(f"{v:6.3f}" for v in swept_map) + " mm (6.5…143.5)")
    print("  hardstops           " + " ".join(f"{v:6.3f}" for v in hard_map) + " mm")
    print(f"  hardstops took {hs.board_s:.1f} s robot, {hs.wall_s:.1f} s wall")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--targets", type=int, default=32)
    parser.add_argument("--truth", choices=("cc", "mech"), default="mech")
    parser.add_argument("--mount", choices=("upright", "hanging", "horizontal"), default="upright")
    parser.add_argument("--no-hardstops", action="store_true", help="skip part 3")
    parser.add_argument("--accept-any-fit", action="store_true", help="no model RMS limit")
    parser.add_argument(
        "--correction-poses", type=int, default=300, help="the full calibration's IK poses"
    )
    parser.add_argument("--no-full", action="store_true", help="skip the full calibration")
    parser.add_argument("--pretension-mm", type=float, default=None, help="the full cal.'s")
    parser.add_argument("--no-cc", action="store_true", help="skip the constant-curvature fit")
    parser.add_argument(
        "--only-full",
        action="store_true",
        help="the SoftPot and the full calibration only (no uncalibrated, SoftPots-only or "
        "constant-curvature targets)",
    )
    parser.add_argument("--save-poses", metavar="NPZ", default=None, help="correction data")
    parser.add_argument(
        "--hysteresis",
        action="store_true",
        help="after the full calibration, the targets again in reverse order (other approaches)",
    )
    args = parser.parse_args()
    if args.accept_any_fit:
        import cablectl.calibration.files as files
        import cablectl.calibration.run as run

        for module in (files, run):
            setattr(module, "MAX_MODEL_RMS_MM", math.inf)  # noqa: B010
    from cablectl.service import configure_logging

    configure_logging(json=False, level="error")
    asyncio.run(
        main(
            args.seed,
            args.targets,
            args.truth,
            args.mount,
            not args.no_hardstops,
            None if args.no_full else args.correction_poses,
            args.hysteresis,
            not args.no_cc,
            args.save_poses,
            args.pretension_mm,
            not args.only_full,
        )
    )
