"""The full calibration's tip correction (pure): fit, refusal, file, inversion, consistent fit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cablectl.calibration.correction import (
    TipCorrection,
    curvature_scale_per_m,
    fit_correction,
    ik_configurations,
    model_tips_m,
    solve_corrected,
)
from cablectl.calibration.files import (
    GeometryCalibrationInfo,
    load_geometry_file,
    load_model_file,
    model_file_text,
)
from cablectl.calibration.model_fit import (
    consistent_parameters,
    fit_description,
    predict_description_tips_m,
)
from cablectl.calibration.procedures import correction_plan, correction_targets
from cablectl.errors import ConfigError, UnreachableError
from cablectl.kinematics import RobotGeometry
from cablectl.robot import kinematics as rk
from cablectl.robot.legacy import as_description
from calibration_info import calibration_info

ROBOT = as_description(RobotGeometry())
SCALE = curvature_scale_per_m(ROBOT)


def distortion_mm(q: np.ndarray) -> np.ndarray:
    """A smooth sag-like tip error of a few mm, growing with the bends (synthetic)."""
    x = 3.0 * q / SCALE  # the IK's answers bend the segments to about a third of their limits
    return np.stack(
        [
            3.0 * x[:, 0] * x[:, 2] - 1.5 * np.sin(2.0 * x[:, 1]),
            2.0 * x[:, 3] ** 2 - 1.0 * x[:, 0] + 0.8 * x[:, 1] * x[:, 2],
            -2.5 * (x[:, 0] ** 2 + x[:, 1] ** 2) - 1.2 * (x[:, 2] ** 2 + x[:, 3] ** 2),
        ],
        axis=1,
    )


def sample_q(count: int, seed: int) -> np.ndarray:
    """IK configurations of seeded reachable targets (what a calibration visits)."""
    q = correction_plan(ROBOT, count, seed=seed)
    assert q.shape[0] >= 0.9 * count
    return q


def synthetic(count: int, seed: int, noise_mm: float) -> tuple[np.ndarray, ...]:
    """Commanded q, model tips and measured tips (model + distortion + marker noise)."""
    q = sample_q(count, seed)
    model = model_tips_m(q, ROBOT)
    rng = np.random.default_rng(seed)
    measured = model + (distortion_mm(q) + rng.normal(0.0, noise_mm, model.shape)) * 1e-3
    return q, model, measured


def test_the_fit_recovers_a_known_smooth_distortion_on_held_out_poses() -> None:
    q, model, measured = synthetic(150, seed=7, noise_mm=0.03)
    fit = fit_correction(q, model, measured, SCALE, holdout_every=5, seed=7)
    assert fit.holdout_after_mm.size == q.shape[0] // 5
    assert fit.rms_before_mm > 2.0  # the distortion is there to be found
    assert fit.rms_after_mm < 0.1 * fit.rms_before_mm
    assert fit.max_after_mm < 0.15 * float(np.max(fit.holdout_before_mm))
    # and on fresh configurations it never saw, against the distortion itself
    fresh = sample_q(40, seed=99)
    guess = fit.correction.residual_m(fresh) * 1e3
    error = np.linalg.norm(guess - distortion_mm(fresh), axis=1)
    assert np.median(error) < 0.1 * np.median(np.linalg.norm(distortion_mm(fresh), axis=1))
    fit.check(1.0)  # accepted


def test_a_fit_that_cannot_predict_the_held_out_poses_is_refused() -> None:
    q = sample_q(100, seed=3)
    model = model_tips_m(q, ROBOT)
    rng = np.random.default_rng(3)
    measured = model + rng.normal(0.0, 2.0e-3, model.shape)  # 2 mm of noise, nothing smooth
    fit = fit_correction(q, model, measured, SCALE, seed=3)
    assert fit.rms_after_mm > 1.0
    with pytest.raises(ConfigError, match="held-out tip RMS"):
        fit.check(1.0)


def test_too_few_or_non_finite_poses_are_refused() -> None:
    q, model, measured = synthetic(40, seed=5, noise_mm=0.0)
    with pytest.raises(ConfigError, match="fitted poses"):
        fit_correction(q[:10], model[:10], measured[:10], SCALE)
    measured[3, 1] = np.nan
    with pytest.raises(ConfigError, match="finite"):
        fit_correction(q, model, measured, SCALE)


def _info(model: str, rms_mm: float = 0.3) -> GeometryCalibrationInfo:
    return calibration_info(model, rms_after_mm=rms_mm, board=None)


def test_the_correction_round_trips_through_its_file(tmp_path: Path) -> None:
    q, model, measured = synthetic(80, seed=11, noise_mm=0.05)
    correction = fit_correction(q, model, measured, SCALE, seed=11).correction
    geometry = RobotGeometry()
    path = tmp_path / "full.toml"
    path.write_text(model_file_text(geometry, _info("cc+correction"), correction))
    loaded, info, back = load_model_file(path, kind="geometry")
    assert loaded == geometry
    assert info is not None
    assert info.model == "cc+correction"
    assert back is not None
    probe = sample_q(20, seed=12)
    np.testing.assert_array_equal(back.residual_m(probe), correction.residual_m(probe))
    np.testing.assert_array_equal(back.points_q, correction.points_q)
    assert back.smoothing == correction.smoothing
    # the older loader still reads it (the correction stripped)
    assert load_geometry_file(path)[0] == geometry


def test_the_file_says_which_model_it_holds_and_is_checked(tmp_path: Path) -> None:
    q, model, measured = synthetic(60, seed=13, noise_mm=0.05)
    correction = fit_correction(q, model, measured, SCALE, seed=13).correction
    geometry = RobotGeometry()
    plain = tmp_path / "cc.toml"
    plain.write_text(model_file_text(geometry, _info("cc")))
    _, info, none = load_model_file(plain, kind="geometry")
    assert info is not None
    assert info.model == "cc"
    assert none is None
    # a file of before the field: the constant-curvature model
    old = tmp_path / "old.toml"
    text = plain.read_text()
    for line in ('model = "cc"\n', "correction_poses = 0\n", "pretension_mm = 0.0\n"):
        assert line in text
        text = text.replace(line, "")
    old.write_text(text)
    assert load_model_file(old, kind="geometry")[1].model == "cc"  # type: ignore[union-attr]
    text = model_file_text(geometry, _info("cc+correction"), correction)
    bad = {
        "needs its \\[correction\\]": text.split("[correction]")[0],
        "needs \\[calibration\\] model": text.replace('model = "cc+correction"', 'model = "cc"'),
        "model": text.replace('model = "cc+correction"', 'model = "cosserat"'),
        "fits badly": model_file_text(geometry, _info("cc+correction", 1.4), correction),
    }
    for i, (why, content) in enumerate(bad.items()):
        path = tmp_path / f"bad-{i}.toml"
        path.write_text(content)
        with pytest.raises(ConfigError, match=why):
            load_model_file(path, kind="geometry")
    with pytest.raises(ConfigError, match="correction"):
        model_file_text(geometry, _info("cc"), correction)


def test_the_corrected_ik_puts_the_corrected_tip_on_the_target() -> None:
    q, model, measured = synthetic(120, seed=17, noise_mm=0.0)
    correction = fit_correction(q, model, measured, SCALE, seed=17).correction
    targets = correction_targets(ROBOT, 6, seed=18)

    def solve(target: np.ndarray) -> np.ndarray:
        found, ok = ik_configurations(target[None, :], ROBOT)
        if not ok[0]:
            raise UnreachableError("unreachable")
        one: np.ndarray = found[0]
        return one

    for target in targets:
        plain = solve(target)
        solved, error_m = solve_corrected(target, solve, correction)
        corrected_tip = model_tips_m(solved, ROBOT) + correction.residual_m(solved)
        assert np.linalg.norm(corrected_tip - target) < 1e-5
        assert error_m < 1e-5
        # the uncorrected answer misses by the distortion there
        missed = model_tips_m(plain, ROBOT) + correction.residual_m(plain) - target
        assert np.linalg.norm(missed) > 1e-4


def test_the_ik_of_the_correction_depends_on_the_target_alone() -> None:
    targets = correction_targets(ROBOT, 8, seed=21)
    together, ok = ik_configurations(targets, ROBOT)
    assert ok.all()
    for i, target in enumerate(targets):
        alone, _ = ik_configurations(target[None, :], ROBOT)
        np.testing.assert_allclose(alone[0], together[i], atol=1e-6)


def test_the_correction_covers_where_it_was_measured() -> None:
    q = sample_q(40, seed=23)
    correction = TipCorrection(q, np.zeros((q.shape[0], 3)), SCALE, 0.0)
    assert correction.covers(q).all()
    assert correction.covers(q.reshape(4, -1, 4)).shape == (4, q.shape[0] // 4)
    rng = np.random.default_rng(24)
    step = rng.normal(size=q.shape)
    step /= np.linalg.norm(step, axis=1, keepdims=True)
    assert correction.covers(q + 0.99 * correction.reach * step * SCALE).all()
    # beyond every pose's curvature limits: nothing was measured there
    assert not correction.covers(2.5 * SCALE)
    assert not correction.covers(-2.5 * SCALE)


def test_a_correction_with_bad_data_is_refused() -> None:
    q, model, measured = synthetic(40, seed=23, noise_mm=0.0)
    r = (measured - model) * 1e3
    with pytest.raises(ConfigError, match=r"shape|points"):
        TipCorrection(q[:, :3], r, SCALE[:3], 0.0)
    with pytest.raises(ConfigError, match="positive"):
        TipCorrection(q, r, -SCALE, 0.0)
    table = TipCorrection(q, r, SCALE, 0.0).to_table()
    with pytest.raises(ConfigError, match="kind"):
        TipCorrection.from_table({**table, "kind": "poly"})
    with pytest.raises(ConfigError, match="kernel"):
        TipCorrection.from_table({**table, "kernel": "gaussian"})


def test_the_consistent_fit_keeps_every_segment_common_cable_length() -> None:
    drawing = ROBOT
    x = np.random.default_rng(5).normal(0.0, 1.0, 24)
    v = consistent_parameters(drawing, x)
    assert abs(v[:3].mean()) < 1e-12
    assert abs(v[3:6].mean()) < 1e-12
    np.testing.assert_allclose(v[:3] - v[:3].mean(), x[:3] - x[:3].mean())
    np.testing.assert_array_equal(v[6:], x[6:])
    # a robot whose cables differ (not in common) from the drawing: recovered, means as drawn
    true_x = np.zeros(24)
    true_x[:6] = [0.6, -0.2, -0.4, 0.3, -0.5, 0.2]
    true_x[6:9] = [0.02, -0.01, 0.015]
    from cablectl.calibration.model_fit import description_from_parameters

    truth = description_from_parameters(drawing, true_x)
    shapes = correction_plan(drawing, 40, seed=31)
    arcs = rk.u_to_arcs(rk.curvatures_to_u(shapes, drawing))
    positions = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, truth), truth)
    tips = predict_description_tips_m(truth, positions)
    fit = fit_description(drawing, positions, tips, consistent=True)
    offsets = fit.parameters[:6]
    assert abs(offsets[:3].mean()) < 1e-9
    assert abs(offsets[3:].mean()) < 1e-9
    np.testing.assert_allclose(offsets, true_x[:6], atol=0.02)
    assert fit.rms_after_mm < 0.01


def test_the_correction_in_force_interpolates_every_pose_the_held_out_ones_included() -> None:
    q, model, measured = synthetic(100, seed=29, noise_mm=0.0)
    held = np.arange(4, q.shape[0], 5)
    fit = fit_correction(q, model, measured, SCALE, seed=29, smoothings=(0.0,))
    assert fit.correction.points_q.shape[0] == q.shape[0]
    # no smoothing: the correction passes through every measured residual, held-out ones too
    np.testing.assert_allclose(
        fit.correction.residual_m(q[held]), measured[held] - model[held], atol=1e-9
    )
    # the figures are those of the interpolant of the other poses, on the held-out ones
    part = fit_correction(q, model, measured, SCALE, seed=29, smoothings=(0.0,), refit_all=False)
    assert part.correction.points_q.shape[0] == q.shape[0] - held.size
    guess = part.correction.residual_m(q[held])
    np.testing.assert_allclose(
        np.linalg.norm(guess - (measured[held] - model[held]), axis=1) * 1e3,
        fit.holdout_after_mm,
    )
    assert fit.max_after_mm > 0.01  # they are not the all-poses interpolant's zeros
    # on configurations neither saw, the fifth more poses predict the distortion better
    fresh = sample_q(40, seed=98)
    truth = distortion_mm(fresh)
    errors = [
        np.linalg.norm(f.correction.residual_m(fresh) * 1e3 - truth, axis=1) for f in (fit, part)
    ]
    assert np.median(errors[0]) < np.median(errors[1])


def test_the_correction_poses_bend_segment_2_past_the_set_tip_targets_configurations() -> None:
    # set_tip targets as the benchmark draws them (tips of shapes within 70 % of the limits),
    # solved by the IK the correction is inverted through; the correction's poses must not
    # end where they do: the interpolant is worst at its data's boundary, and segment 2's
    # large bends are where the mechanical robot's residual changes fastest (a slack cable)
    goals = correction_targets(ROBOT, 100, seed=5, bend_fraction=0.7, margin_mm=8.0)
    targets_q, ok = ik_configurations(goals, ROBOT)
    assert ok.all()
    poses = correction_plan(ROBOT, 150, seed=0)
    limit = rk.routed_model(ROBOT).max_curvature_per_m[1]
    target_bend = np.hypot(targets_q[:, 2], targets_q[:, 3]) / limit
    pose_bend = np.hypot(poses[:, 2], poses[:, 3]) / limit
    assert np.mean(pose_bend > np.max(target_bend)) > 0.1
