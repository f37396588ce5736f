"""Calibration from motion capture: a synthetic recording of a known robot is fitted back.

The real recordings (shared/reference/tdcr-mocap beside the clone, or CABLECTL_MOCAP_DIR) are
only read by the last test, skipped when they are absent.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from cablectl.calibration.mocap import (
    DEFAULT_MODEL,
    MODELS,
    MocapFit,
    Recording,
    bend_features,
    bend_play,
    description_model,
    error_stats,
    fit_recording,
    fit_residual,
    initial_parameters,
    lag_features,
    play_operator,
    predict_tips_m,
    predict_with_description,
    read_recording,
    residual_features,
    select_samples,
    split_by_time,
)
from cablectl.cli import main
from cablectl.errors import ConfigError
from cablectl.robot import RobotDescription

ROOT = Path(__file__).resolve().parents[2]
FTDCR = ROOT / "examples" / "robots" / "ftdcr-v4.toml"
MOCAP_DIR = Path(
    os.environ.get("CABLECTL_MOCAP_DIR", ROOT.parent / "shared" / "reference" / "tdcr-mocap")
)


def _positions(rng: np.random.Generator, count: int, cables: int) -> np.ndarray:
    """Smooth random pulls (mm, negative = in) per segment's cable set, starting at rest."""
    t = np.linspace(0.0, 1.0, count)
    out = np.zeros((count, cables))
    for c in range(cables):
        f = rng.uniform(1.0, 4.0)
        out[:, c] = -rng.uniform(0.5, 3.0) * (1 - np.cos(2 * np.pi * f * t + rng.uniform(0, 1)))
    out[:5] = 0.0
    return out


def _synthetic(model: str, truth: dict[str, np.ndarray], count: int, seed: int) -> Recording:
    d = RobotDescription.from_toml(FTDCR)
    rng = np.random.default_rng(seed)
    pos = _positions(rng, count, d.cable_count)
    rec = Recording(
        np.arange(count, dtype=np.float64) * 0.5, ("synthetic",) * count, pos, np.zeros((count, 3))
    )
    tips = predict_tips_m(d, model, truth, rec)
    return Recording(rec.timestamps_s, rec.labels, pos, tips)


def _truth(model: str) -> dict[str, np.ndarray]:
    d = RobotDescription.from_toml(FTDCR)
    p = {k: v.copy() for k, v in initial_parameters(d, model).items()}
    p["base_position_mm"] = np.array([4.0, -3.0, 6.0])
    p["base_rotation_rad"] = np.array([0.04, -0.03, 0.3])
    p["marker_offset_mm"] = np.array([9.0])
    p["segment_length_scale"] = np.array([1.04, 0.97, 1.02])
    if model == "cc":
        p["set_angle_rad"] = np.array([0.0, 0.06, -0.05])
        p["segment_gain"] = np.array([0.85, 0.9, 0.8])
    else:
        p["cable_gain"] = np.array([0.9, 0.85, 0.95, 0.9, 0.8, 0.9, 0.95, 0.85, 0.9])
        p["cable_slack_mm"] = np.array([0.3, 0.0, 0.2, 0.0, 0.4, 0.1, 0.0, 0.2, 0.3])
        p["log_stiffness_ratio"] = np.array([6.3, 6.0, 5.8])
        if "play_mm" in p:
            p["play_mm"] = np.array([0.4, 0.6, 0.3, 0.5, 0.4, 0.7, 0.5, 0.3, 0.6])
    return p


def test_cc_fit_recovers_the_parameters() -> None:
    truth = _truth("cc")
    train = _synthetic("cc", truth, 200, seed=1)
    held = _synthetic("cc", truth, 60, seed=2)
    d = RobotDescription.from_toml(FTDCR)
    fit = fit_recording(d, train, validation=held, model="cc", max_evaluations=60)
    assert fit.train.rmse_mm < 1e-3
    assert fit.validation is not None
    assert fit.validation.rmse_mm < 1e-3
    # the base turn about z and a common turn of every cable set are one motion: compare
    # the set angles relative to segment 1's
    got = {k: np.array(v) for k, v in fit.parameters.items()}
    got["set_angle_rad"] = got["set_angle_rad"] - got["set_angle_rad"][0]
    for name in ("base_position_mm", "marker_offset_mm", "segment_length_scale", "segment_gain"):
        np.testing.assert_allclose(got[name], truth[name], atol=2e-3, err_msg=name)
    np.testing.assert_allclose(got["set_angle_rad"], truth["set_angle_rad"], atol=2e-3)


def test_hysteresis_model_fits_its_own_data_better_than_cc() -> None:
    truth = _truth("statics+hysteresis")
    train = _synthetic("statics+hysteresis", truth, 80, seed=3)
    d = RobotDescription.from_toml(FTDCR)
    cc = fit_recording(d, train, model="cc", max_evaluations=40)
    hyst = fit_recording(d, train, model="statics+hysteresis", max_evaluations=6, start=cc)
    assert hyst.train.rmse_mm < 0.5 * cc.train.rmse_mm
    assert hyst.description.mechanics.model == "statics+hysteresis"


@pytest.mark.parametrize("model", MODELS)
def test_every_model_predicts_and_its_fit_round_trips(model: str, tmp_path: Path) -> None:
    d = RobotDescription.from_toml(FTDCR)
    rec = _synthetic("cc", _truth("cc"), 40, seed=6)
    fit = fit_recording(d, rec, validation=rec, model=model, max_evaluations=1)
    assert np.isfinite(fit.train.rmse_mm)
    assert fit.description.mechanics.model == description_model(model)
    again = RobotDescription.from_toml_str(fit.description.to_toml_str())
    assert again == fit.description
    # the fitted file alone predicts what the fit did (and the report's parameters agree)
    np.testing.assert_allclose(
        predict_with_description(again, rec),
        predict_tips_m(d, model, fit.parameters, rec),
        rtol=0,
        atol=1e-9,
    )
    np.testing.assert_allclose(
        predict_with_description(again, rec, model=model, calibration=fit.parameters),
        predict_tips_m(d, model, fit.parameters, rec),
        rtol=0,
        atol=1e-9,
    )
    nominal = predict_tips_m(d, model, initial_parameters(d, model), rec)
    assert nominal.shape == (40, 3)
    assert np.all(np.isfinite(nominal))


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("spline", "unknown model base"),
        ("cc+magic", "model options"),
        ("cc+links+links", "distinct"),
    ],
)
def test_unknown_models_are_refused(name: str, message: str) -> None:
    d = RobotDescription.from_toml(FTDCR)
    rec = _synthetic("cc", _truth("cc"), 20, seed=7)
    with pytest.raises(ConfigError, match=message):
        fit_recording(d, rec, model=name)


def test_gravity_needs_the_linear_model() -> None:
    d = RobotDescription.from_toml(FTDCR)
    rec = _synthetic("cc", _truth("cc"), 20, seed=7)
    with pytest.raises(ConfigError, match="gravity option needs the linear model"):
        fit_recording(d, rec, model="cc-cable+gravity")


def test_play_operator() -> None:
    x = np.array([[0.0], [1.0], [2.0], [1.5], [1.0], [0.0], [0.4]])
    y = play_operator(x, np.array([1.0]))
    np.testing.assert_allclose(y[:, 0], [0.0, 0.5, 1.5, 1.5, 1.5, 0.5, 0.5])


def test_error_stats() -> None:
    s = error_stats(
        np.zeros((4, 3)), np.array([[0.001, 0, 0], [0, 0.002, 0], [0, 0, 0], [0.003, 0, 0]])
    )
    assert s.rmse_mm == pytest.approx(np.sqrt((1 + 4 + 9) / 4))
    assert s.median_mm == pytest.approx(1.5)
    assert s.count == 4


def test_read_recording_maps_columns_and_refuses_missing(tmp_path: Path) -> None:
    d = RobotDescription.from_toml(FTDCR)
    cols = [c.actuator.column for c in d.cables]
    header = [
        "timestamp",
        "pattern_label",
        *reversed([str(c) for c in cols]),
        "tip_x",
        "tip_y",
        "tip_z",
    ]
    lines = [",".join(header)]
    for i in range(3):
        lines.append(
            ",".join([str(10 - i), "p", *[str(i * 10 + k) for k in range(9)], "1", "2", "3"])
        )
    f = tmp_path / "r.csv"
    f.write_text("\n".join(lines) + "\n")
    rec = read_recording(f, d)
    assert rec.timestamps_s.tolist() == [8.0, 9.0, 10.0]  # sorted by time
    np.testing.assert_allclose(rec.positions_mm[0], [28 - k for k in range(9)])
    np.testing.assert_allclose(rec.tips_m[0], [0.001, 0.002, 0.003])
    f.write_text("\n".join(lines).replace("servo_7_mm", "servo_x") + "\n")
    with pytest.raises(ConfigError, match="servo_7_mm"):
        read_recording(f, d)


def test_cli_robot_file_writes_fit_and_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    truth = _truth("cc")
    d = RobotDescription.from_toml(FTDCR)
    cols = [str(c.actuator.column) for c in d.cables]
    for name, seed, count in (("train", 4, 150), ("val", 5, 40)):
        rec = _synthetic("cc", truth, count, seed)
        lines = [",".join(["timestamp", "pattern_label", *cols, "tip_x", "tip_y", "tip_z"])]
        for i, (t, p, tip) in enumerate(
            zip(rec.timestamps_s, rec.positions_mm, rec.tips_m * 1e3, strict=True)
        ):
            label = "rep1_tendon0_pull" if i < 10 else "syn"
            lines.append(
                ",".join([repr(float(t)), label, *map(repr, p.tolist()), *map(repr, tip.tolist())])
            )
        (tmp_path / f"{name}.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "fitted.toml"
    code = main(
        [
            "calibrate",
            "model",
            "--robot-file",
            str(FTDCR),
            "--reference",
            f"csv:{tmp_path / 'train.csv'}",
            "--validate",
            f"csv:{tmp_path / 'val.csv'}",
            "--out",
            str(out),
            "--model",
            "cc",
            "--max-evaluations",
            "40",
            "--exclude-label",
            "tendon",
        ]
    )
    assert code == 0
    assert "held out (40)" in capsys.readouterr().out
    fitted = RobotDescription.from_toml(out)
    assert fitted.mechanics.model == "cc"
    assert fitted.mechanics.marker_offset_m == pytest.approx(0.009, abs=1e-4)
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["validation"]["rmse_mm"] < 1e-2
    assert set(report["validation"]) >= {"rmse_mm", "median_mm", "p95_mm"}
    assert report["excluded_samples"] == 10
    assert report["train"]["count"] == 140


def test_cli_validate_needs_robot_file(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        [
            "calibrate",
            "model",
            "--reference",
            "csv:x.csv",
            "--validate",
            "csv:y.csv",
            "--out",
            "o.toml",
        ]
    )
    assert code == 1
    assert "--validate needs --robot-file" in capsys.readouterr().err


@pytest.mark.skipif(
    not (MOCAP_DIR / "ftdcr_v4" / "train.csv").exists(),
    reason=f"no motion-capture data at {MOCAP_DIR} (set CABLECTL_MOCAP_DIR)",
)
def test_real_recording_cc_matches_the_anchor() -> None:
    d = RobotDescription.from_toml(FTDCR)
    train = read_recording(MOCAP_DIR / "ftdcr_v4" / "train.csv", d)
    val = read_recording(MOCAP_DIR / "ftdcr_v4" / "val.csv", d)
    assert train.positions_mm.shape == (1620, 9)
    fit = fit_recording(d, train, validation=val, model="cc", max_evaluations=100)
    assert fit.validation is not None
    # the README's anchor for calibrated constant curvature: 12.5-12.8 mm
    assert fit.validation.rmse_mm < 13.5


def test_bend_play_holds_within_its_radius_and_drags_beyond() -> None:
    x = np.zeros((5, 1, 2))
    x[:, 0, 0] = [0.0, 0.05, 0.2, 0.1, -0.2]
    y = bend_play(x, np.array([0.1]))
    np.testing.assert_allclose(y[:, 0, 0], [0.0, 0.0, 0.1, 0.1, -0.1])
    np.testing.assert_allclose(y[:, 0, 1], 0.0)
    # in 2-D the output trails the input at the radius, along the line between them
    z = np.zeros((2, 1, 2))
    z[1, 0] = [0.3, 0.4]
    np.testing.assert_allclose(bend_play(z, np.array([0.1]))[1, 0], [0.24, 0.32])


def test_residual_features_remember_the_last_motion() -> None:
    d = np.array([[0.0], [2.0], [1.5], [-1.0]])
    phi = residual_features(d)
    assert phi.shape == (4, 4)
    np.testing.assert_allclose(phi[:, 0], 1.0)
    np.testing.assert_allclose(phi[:, 1], d[:, 0] / 5.0)
    np.testing.assert_allclose(phi[:, 2], np.maximum(d[:, 0], 0.0) / 5.0)
    # +1 after a pay-out (release), -1 after a pull, in between inside the play
    np.testing.assert_allclose(phi[:, 3], [0.0, 1.0, 0.0, -1.0])


def test_residual_stage_learns_a_bend_correction_that_generalises() -> None:
    d = RobotDescription.from_toml(FTDCR)
    model = "cc-cable+residual"
    truth = {k: v.copy() for k, v in initial_parameters(d, model).items()}
    base = _truth("cc")
    for k in ("base_position_mm", "base_rotation_rad", "marker_offset_mm"):
        truth[k] = base[k]
    rng = np.random.default_rng(11)
    w = np.zeros_like(truth["residual_w"]).reshape(-1, 2 * d.segment_count)
    w[19:28] = rng.normal(0.0, 0.004, (9, 2 * d.segment_count))  # on the direction memory
    w[1:10] = rng.normal(0.0, 0.004, (9, 2 * d.segment_count))
    truth["residual_w"] = w.ravel()
    train = _synthetic(model, truth, 200, seed=12)
    held = _synthetic(model, truth, 80, seed=13)
    # the physics stage at its truth: what the correction alone must explain
    physics = {k: tuple(float(x) for x in np.atleast_1d(v)) for k, v in truth.items()}
    del physics["residual_w"]
    plain = predict_tips_m(d, "cc-cable", physics, held)
    before = error_stats(plain, held.tips_m).rmse_mm
    stats = error_stats(plain, held.tips_m)
    start = MocapFit("cc-cable", d, physics, stats, stats, 0)
    fit = fit_residual(d, model, start, train, held, ridge=1e-6)
    assert fit.validation is not None
    assert before > 1.0  # the correction matters
    assert fit.validation.rmse_mm < 0.05 * before


def test_split_and_select() -> None:
    rec = Recording(
        np.arange(10.0),
        ("a_tendon",) * 3 + ("seg",) * 7,
        np.zeros((10, 9)),
        np.zeros((10, 3)),
    )
    first, last = split_by_time(rec, 0.2)
    assert first.timestamps_s.tolist() == list(np.arange(8.0))
    assert last.timestamps_s.tolist() == [8.0, 9.0]
    kept = select_samples(rec, exclude_labels=("tendon",))
    assert kept.labels == ("seg",) * 7
    assert kept.positions_mm.shape == (7, 9)
    with pytest.raises(ConfigError, match="cannot hold out"):
        split_by_time(rec, 1.0)
    with pytest.raises(ConfigError, match="no samples left"):
        select_samples(rec, exclude_labels=("a", "seg"))


def test_calibration_options_need_their_parameters() -> None:
    d = RobotDescription.from_toml(FTDCR)
    rec = _synthetic("cc", _truth("cc"), 40, seed=7)
    fit = fit_recording(d, rec, model="cc-cable+measured+release", max_evaluations=1)
    assert fit.description.mechanics.model == "cc-cable+release"
    # a file of the physics alone (as written before [mechanics] held the release gains)
    plain = fit_recording(d, rec, model="cc-cable", max_evaluations=1)
    with pytest.raises(ConfigError, match="needs the parameters"):
        predict_with_description(plain.description, rec, model="cc-cable+release")
    with pytest.raises(ConfigError, match="has 2 values"):
        predict_with_description(
            plain.description,
            rec,
            model="cc-cable+release",
            calibration={"release_gain": [1.0, 1.0]},
        )
    with pytest.raises(ConfigError, match="not the description's"):
        predict_with_description(fit.description, rec, model="cc+release")
    with pytest.raises(ConfigError, match="distinct"):
        fit_recording(d, rec, model="cc-cable+release+release")


_REAL = pytest.mark.skipif(
    not (MOCAP_DIR / "ftdcr_v4" / "train.csv").exists(),
    reason=f"no motion-capture data at {MOCAP_DIR} (set CABLECTL_MOCAP_DIR)",
)


@_REAL
def test_real_recording_residual_beats_its_physics_on_the_holdout_quick() -> None:
    """Quick tier: every 4th operating sample, cc physics + residual, scored on the last 20 %."""
    d = RobotDescription.from_toml(FTDCR)
    rec = select_samples(
        read_recording(MOCAP_DIR / "ftdcr_v4" / "train.csv", d), exclude_labels=("tendon",)
    )
    first, held = split_by_time(rec, 0.2)
    every = Recording(
        first.timestamps_s[::4], first.labels[::4], first.positions_mm[::4], first.tips_m[::4]
    )
    physics = fit_recording(d, every, validation=held, model="cc", max_evaluations=30)
    fit = fit_residual(d, "cc+residual", physics, every, held, ridge=1e-3)
    assert physics.validation is not None
    assert fit.validation is not None
    assert fit.validation.rmse_mm < physics.validation.rmse_mm - 0.5


@_REAL
@pytest.mark.slow
def test_real_recording_default_model_beats_the_anchors() -> None:
    """Slow tier: the default model on all of train (less the single-tendon pulls)."""
    d = RobotDescription.from_toml(FTDCR)
    train = select_samples(
        read_recording(MOCAP_DIR / "ftdcr_v4" / "train.csv", d), exclude_labels=("tendon",)
    )
    val = read_recording(MOCAP_DIR / "ftdcr_v4" / "val.csv", d)
    fit = fit_recording(d, train, validation=val, model=DEFAULT_MODEL, max_evaluations=100)
    assert fit.validation is not None
    # the anchors: calibrated constant curvature 12.5-12.8 mm, the authors' MuJoCo 12.11 mm
    assert fit.validation.rmse_mm < 12.0


def test_slack_model_a_released_tendon_does_not_push() -> None:
    d = RobotDescription.from_toml(FTDCR)
    model = "linear+measured+slack"
    p = initial_parameters(d, model)
    p["log_bend_weight"] = np.full(d.segment_count, -3.0)
    pos = np.zeros((4, d.cable_count))
    pos[1, 0] = 3.0  # tendon 0 paid out alone: slack, no bend
    pos[2, 0] = -2.0  # tendon 0 pulled, its antagonists held: they resist
    pos[3, 0] = -2.0  # ... and released: the pull bends the segment further
    pos[3, 1:3] = 3.0
    rec = Recording(np.arange(4.0), ("t",) * 4, pos, np.zeros((4, 3)))
    tips = predict_tips_m(d, model, p, rec)
    moved = np.linalg.norm(tips - tips[0], axis=1) * 1e3
    assert moved[1] < 1.0  # the hinge is smoothed over 20 um: a trace of pull remains
    assert moved[2] > 5.0
    assert moved[3] > 1.2 * moved[2]


def _write_csv(path: Path, rec: Recording, cols: list[str]) -> None:
    lines = [",".join(["timestamp", "pattern_label", *cols, "tip_x", "tip_y", "tip_z"])]
    for t, lab, p, tip in zip(
        rec.timestamps_s, rec.labels, rec.positions_mm, rec.tips_m * 1e3, strict=True
    ):
        lines.append(
            ",".join([repr(float(t)), lab, *map(repr, p.tolist()), *map(repr, tip.tolist())])
        )
    path.write_text("\n".join(lines) + "\n")


def _slice(rec: Recording, sl: slice) -> Recording:
    return Recording(rec.timestamps_s[sl], rec.labels[sl], rec.positions_mm[sl], rec.tips_m[sl])


def _cli_fit_reproduces_its_validation(train: Recording, val: Recording, tmp_path: Path) -> None:
    """``calibrate model`` with the default model; the written file alone gives its figures."""
    d = RobotDescription.from_toml(FTDCR)
    cols = [str(c.actuator.column) for c in d.cables]
    _write_csv(tmp_path / "train.csv", train, cols)
    _write_csv(tmp_path / "val.csv", val, cols)
    out = tmp_path / "fitted.toml"
    args = ["calibrate", "model", "--robot-file", str(FTDCR)]
    args += ["--reference", f"csv:{tmp_path / 'train.csv'}"]
    args += ["--validate", f"csv:{tmp_path / 'val.csv'}", "--out", str(out)]
    assert main([*args, "--max-evaluations", "3"]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["model"] == DEFAULT_MODEL
    fitted = RobotDescription.from_toml(out)
    assert fitted.mechanics.model == description_model(DEFAULT_MODEL)
    # the release gains and the residual weights are in the file, not only in the report
    assert [cm.release_gain for cm in fitted.cable_mechanics()] == report["parameters"][
        "release_gain"
    ]
    w = np.array(fitted.mechanics.residual_bend_rad)
    np.testing.assert_array_equal(w.ravel(), report["parameters"]["residual_w"])
    assert np.any(w != 0.0)
    again = error_stats(
        predict_with_description(fitted, read_recording(tmp_path / "val.csv", fitted)),
        val.tips_m,
    )
    for key in ("rmse_mm", "median_mm", "p95_mm", "max_mm"):
        assert getattr(again, key) == pytest.approx(report["validation"][key], rel=1e-9, abs=0)


def test_cli_fitted_file_reproduces_the_validation_synthetic(tmp_path: Path) -> None:
    truth = _truth("cc")
    _cli_fit_reproduces_its_validation(
        _synthetic("cc", truth, 90, seed=21), _synthetic("cc", truth, 30, seed=22), tmp_path
    )


@_REAL
def test_cli_fitted_file_reproduces_the_validation_real_slice(tmp_path: Path) -> None:
    d = RobotDescription.from_toml(FTDCR)
    train = select_samples(
        read_recording(MOCAP_DIR / "ftdcr_v4" / "train.csv", d), exclude_labels=("tendon",)
    )
    val = read_recording(MOCAP_DIR / "ftdcr_v4" / "val.csv", d)
    # single segments 1 and 2 (the start of train), the first same-direction bends of val
    _cli_fit_reproduces_its_validation(
        _slice(train, slice(0, 240, 2)), _slice(val, slice(0, 40)), tmp_path
    )


_OLD_MECHANICS = """
[mechanics]
base_position_m = [0.001, -0.002, 0.003]
base_rotation_vector_rad = [0.01, 0.02, 3.0]
marker_offset_m = 0.0045
model = "linear+links+hysteresis"
links_m = [0.001, 0.002, 0.003]
log10_bend_weight = [-2.0, -2.5, -3.0]
"""


def test_a_file_without_the_new_mechanics_fields_still_loads_and_predicts() -> None:
    text = FTDCR.read_text().split("[mechanics]")[0] + _OLD_MECHANICS
    for _ in range(9):
        text += "\n[[mechanics.cables]]\ngain = 0.9\nslack_mm = 0.0\nhysteresis_mm = 0.7\n"
    old = RobotDescription.from_toml_str(text)
    mech = old.mechanics
    assert mech.model == "linear+links+hysteresis"
    assert mech.residual_bend_rad == ()
    assert mech.bend_play_rad == ()
    assert {cm.release_gain for cm in old.cable_mechanics()} == {1.0}
    rec = _synthetic("cc", _truth("cc"), 30, seed=23)
    plain = predict_with_description(old, rec)
    assert plain.shape == (30, 3)
    assert np.all(np.isfinite(plain))
    # the old way: the report's parameters give the calibration-only blocks
    model = "linear+links+hysteresis+measured+release+residual"
    extra = initial_parameters(old, model)
    extra["release_gain"] = np.full(9, 1.5)
    rng = np.random.default_rng(24)
    extra["residual_w"] = rng.normal(0.0, 0.01, extra["residual_w"].shape)
    old_way = predict_with_description(old, rec, model=model, calibration=extra)
    assert np.max(np.abs(old_way - plain)) > 1e-4
    # ... the same as a file that carries them itself
    data = old.model_dump()
    data["mechanics"]["model"] = description_model(model)
    for cm in data["mechanics"]["cables"]:
        cm["release_gain"] = 1.5
    rows = extra["residual_w"].reshape(-1, 6)
    data["mechanics"]["residual_bend_rad"] = [list(r) for r in rows]
    new = RobotDescription.from_toml_str(RobotDescription.model_validate(data).to_toml_str())
    np.testing.assert_allclose(predict_with_description(new, rec), old_way, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"model": "linear+residual"}, "needs mechanics.residual_bend_rad"),
        ({"model": "linear+bendplay"}, "needs mechanics.bend_play_rad"),
        ({"model": "linear+memory"}, "need the residual option"),
        ({"bend_play_rad": [0.01, 0.01]}, "one value per segment"),
        ({"bend_play_rad": [0.01, -0.01, 0.0]}, ">= 0"),
        ({"residual_bend_rad": [[0.0] * 4]}, "rows of 2 per segment"),
        ({"residual_bend_rad": [[0.0] * 6, [0.0] * 5]}, "same length"),
        ({"residual_play_mm": [1.0, 0.0]}, "must be > 0"),
        ({"residual_lag_s": [-1.0]}, ">= 0"),
        ({"model": "linear+creep"}, "need the residual option"),
    ],
)
def test_the_new_mechanics_fields_are_validated(change: dict[str, object], message: str) -> None:
    data = RobotDescription.from_toml(FTDCR).model_dump()
    data["mechanics"] |= change
    with pytest.raises(ConfigError, match=message):
        RobotDescription.from_dict(data)


def test_the_residual_size_must_match_its_features() -> None:
    d = RobotDescription.from_toml(FTDCR)
    data = d.model_dump()
    data["mechanics"] |= {"model": "cc-cable+residual", "residual_bend_rad": [[0.0] * 6] * 5}
    rec = _synthetic("cc", _truth("cc"), 10, seed=25)
    with pytest.raises(ConfigError, match="residual_w has 30 values, the model needs 168"):
        predict_with_description(RobotDescription.from_dict(data), rec)
    data["mechanics"]["residual_bend_rad"] = [[0.0] * 6] * 28
    assert predict_with_description(RobotDescription.from_dict(data), rec).shape == (10, 3)


def test_memory_features_are_plays_of_several_widths_and_the_load_release() -> None:
    d = np.array([[0.0, 0.0], [3.0, -2.0], [2.0, -2.0], [-1.0, 1.0]])
    phi = residual_features(d, (1.0, 4.0), load_release=True)
    assert phi.shape == (4, 1 + 2 * 2 + 2 * 2 + 2)
    np.testing.assert_allclose(phi[:, :7], residual_features(d, (1.0,)))
    # the 4 mm play: d - play(d, 4) over 2 mm; column 0 goes 0, 3 -> +1 (edge), 2 -> 0.5 ...
    np.testing.assert_allclose(phi[:, 7], [0.0, 1.0, 0.5, -1.0])
    np.testing.assert_allclose(phi[:, 8], [0.0, -1.0, -1.0, 0.5])
    # a release under the load of the other's pull: 3 mm out while 2 mm in, over 25 mm^2
    np.testing.assert_allclose(phi[:, 9], [0.0, 3.0 * 2.0 / 25, 2.0 * 2.0 / 25, 0.0])
    np.testing.assert_allclose(phi[:, 10], [0.0, 0.0, 0.0, 1.0 * 1.0 / 25])


def test_bend_features_memory_and_capstan() -> None:
    b = np.zeros((3, 2, 2))
    b[1, 0] = [0.3, 0.0]
    b[2, 0] = [0.3, 0.4]
    b[:, 1] = [[0.0, 0.0], [0.1, 0.2], [-0.2, 0.0]]
    f = bend_features(b, (0.1,), capstan=True)
    assert f.shape == (3, 4 + 6)
    mem = (b - bend_play(b, np.full(2, 0.1))) / 0.1
    np.testing.assert_allclose(f[:, :4], mem.reshape(3, 4))
    assert np.all(np.linalg.norm(mem, axis=-1) <= 1.0 + 1e-12)
    # segment 1's bend times its size, segment 2's times segment 1's size, then its own
    np.testing.assert_allclose(f[:, 4:6], [[0.0, 0.0], [0.09, 0.0], [0.15, 0.2]])
    np.testing.assert_allclose(f[:, 6:8], [[0.0, 0.0], [0.03, 0.06], [-0.1, 0.0]])
    np.testing.assert_allclose(
        f[:, 8:], [[0.0, 0.0], np.array([0.1, 0.2]) * np.hypot(0.1, 0.2), [-0.04, 0.0]]
    )
    assert bend_features(b).shape == (3, 0)


def test_lag_features_are_the_displacement_less_its_first_order_lag() -> None:
    d = np.array([[0.0], [2.0], [2.0], [2.0]])
    ts = np.array([0.0, 1.0, 2.0, 12.0])
    f = lag_features(d, ts, (1.0, 10.0))
    assert f.shape == (4, 2)
    k1, k10 = np.exp(-1.0), np.exp(-0.1)
    # a step: the follower closes (1 - exp(-dt / tau)) of the gap each sample
    np.testing.assert_allclose(f[:, 0], [0.0, 2.0 * k1, 2.0 * k1 * k1, 2.0 * k1 * k1 * k1**10])
    np.testing.assert_allclose(f[:3, 1], [0.0, 2.0 * k10, 2.0 * k10 * k10])
    assert lag_features(d, ts, ()).shape == (4, 0)


@pytest.mark.parametrize("option", ["coupling", "friction"])
def test_linear_uses_coupling_and_friction(option: str) -> None:
    d = RobotDescription.from_toml(FTDCR)
    model = f"linear+{option}"
    rec = _synthetic("cc", _truth("cc"), 30, seed=26)
    p = initial_parameters(d, model)
    base = predict_tips_m(d, model, {**p, option: np.zeros_like(p[option])}, rec)
    moved = predict_tips_m(d, model, {**p, option: np.full_like(p[option], 0.5)}, rec)
    # fitted with linear, the block must act on the shape (it once did nothing there)
    assert np.max(np.linalg.norm(moved - base, axis=1)) > 1e-3
