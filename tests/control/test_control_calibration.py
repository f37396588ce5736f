from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cablectl.control.calibration import RAW_FULL_SCALE, AxisCalibration, Calibration
from cablectl.errors import ConfigError


def test_nominal_mapping_is_the_documented_line() -> None:
    cal = AxisCalibration.nominal()
    # position = raw / 16368 × 200 − 25: the 150 mm stroke centred on the 200 mm strip.
    assert cal.raw_to_mm(0) == pytest.approx(-25.0)
    assert cal.raw_to_mm(RAW_FULL_SCALE) == pytest.approx(175.0)
    assert cal.raw_to_mm(2046) == pytest.approx(0.0)
    assert cal.raw_to_mm(14322) == pytest.approx(150.0)
    assert cal.mm_to_raw(75.0) == pytest.approx(RAW_FULL_SCALE / 2)
    rev = AxisCalibration.nominal(reversed=True)
    assert rev.raw_to_mm(2046) == pytest.approx(150.0)
    assert not rev.increasing


def _wavy(raw: float) -> float:
    """A nonlinear strip: nominal plus a ±1.5 mm wave, as the SoftPot datasheet allows."""
    x = raw / RAW_FULL_SCALE * 200.0 - 25.0
    return x + 1.5 * math.sin(2 * math.pi * 1.5 * raw / RAW_FULL_SCALE)


TABLES = [
    AxisCalibration.nominal(),
    AxisCalibration.nominal(reversed=True),
    AxisCalibration(raw=(1000.0, 5000.0, 9000.0, 15000.0), mm=(0.0, 48.0, 101.0, 150.0)),
    AxisCalibration(raw=(100.0, 8000.0, 16000.0), mm=(160.0, 70.0, -10.0)),
]


@settings(max_examples=200, deadline=None)
@given(index=st.integers(0, len(TABLES) - 1), raw=st.floats(-2000.0, 18000.0))
def test_round_trip_raw_mm_raw(index: int, raw: float) -> None:
    cal = TABLES[index]
    assert cal.mm_to_raw(cal.raw_to_mm(raw)) == pytest.approx(raw, abs=1e-6)


@settings(max_examples=200, deadline=None)
@given(index=st.integers(0, len(TABLES) - 1), mm=st.floats(-30.0, 180.0))
def test_round_trip_mm_raw_mm(index: int, mm: float) -> None:
    cal = TABLES[index]
    assert cal.raw_to_mm(cal.mm_to_raw(mm)) == pytest.approx(mm, abs=1e-9)


def test_table_interpolates_and_extrapolates_linearly() -> None:
    cal = TABLES[2]
    assert cal.raw_to_mm(3000.0) == pytest.approx(24.0)
    assert cal.raw_to_mm(12000.0) == pytest.approx(125.5)
    # Beyond the ends the end segments continue (never clamped).
    assert cal.raw_to_mm(0.0) == pytest.approx(-12.0)
    assert cal.raw_to_mm(16000.0) == pytest.approx(150.0 + 49.0 / 6000.0 * 1000.0)
    arr = cal.raw_to_mm_array(np.array([0.0, 3000.0, 12000.0, 16000.0]))
    assert arr == pytest.approx([cal.raw_to_mm(x) for x in (0.0, 3000.0, 12000.0, 16000.0)])


def test_fit_recovers_a_nonlinear_strip_from_noisy_pairs() -> None:
    rng = np.random.default_rng(11)
    raw = rng.uniform(1500, 14900, 300)
    ref_mm = np.array([_wavy(r) for r in raw]) + rng.normal(0.0, 0.05, raw.size)
    cal = AxisCalibration.fit(raw, ref_mm, segments=16)
    probe = np.linspace(2046, 14322, 500)
    truth = np.array([_wavy(r) for r in probe])
    fitted = cal.raw_to_mm_array(probe)
    nominal = AxisCalibration.nominal().raw_to_mm_array(probe)
    assert np.max(np.abs(nominal - truth)) > 1.4  # the nominal map is off by up to 1.5 mm
    assert np.max(np.abs(fitted - truth)) < 0.15
    assert cal.increasing


def test_fit_of_a_reversed_strip_is_decreasing() -> None:
    rng = np.random.default_rng(12)
    raw = rng.uniform(1000, 15000, 100)
    mm = 175.0 - raw / RAW_FULL_SCALE * 200.0
    cal = AxisCalibration.fit(raw, mm, segments=4)
    assert not cal.increasing
    assert cal.raw_to_mm(8184.0) == pytest.approx(75.0, abs=1e-6)


@pytest.mark.parametrize(
    ("raw", "mm", "message"),
    [
        ([0, 4000, 8000, 12000, 16000] * 3, [0, 50, 100, 50, 0] * 3, "not monotone"),
        ([1, 2], [1, 2], "at least 3"),
        ([1, 2, 3], [1, 2], "as many"),
        ([1, 2, math.nan], [1, 2, 3], "finite"),
        ([5, 5, 5], [1, 2, 3], "distinct"),
    ],
)
def test_fit_rejects_bad_data(raw: list[float], mm: list[float], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        AxisCalibration.fit(raw, mm)


@pytest.mark.parametrize(
    ("raw", "mm"),
    [
        ((0.0, 100.0, 100.0), (0.0, 1.0, 2.0)),  # raw not strictly increasing
        ((0.0, 100.0, 200.0), (0.0, 1.0, 0.5)),  # mm not monotone
        ((0.0,), (0.0,)),
        ((0.0, 1.0), (0.0, math.inf)),
        ((0.0, 1.0, 2.0), (0.0, 1.0)),
    ],
)
def test_table_validation(raw: tuple[float, ...], mm: tuple[float, ...]) -> None:
    with pytest.raises(ConfigError):
        AxisCalibration(raw=raw, mm=mm)


def test_toml_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    raw = rng.uniform(1500, 14900, 120)
    fitted = AxisCalibration.fit(raw, [_wavy(r) for r in raw], segments=10)
    cal = Calibration(axes=(fitted, *TABLES[:3], fitted, TABLES[3]), note="bench, 2024-05-01")
    path = tmp_path / "cal.toml"
    cal.save(path)
    back = Calibration.load(path)
    assert back == cal
    assert back.raw_to_mm([8000] * 6) == cal.raw_to_mm([8000] * 6)
    text = path.read_text()
    assert 'format = "cablectl-calibration"' in text
    assert text.count("[[axis]]") == 6


def test_six_axis_helpers() -> None:
    cal = Calibration.nominal()
    assert cal.raw_to_mm([2046] * 6) == pytest.approx([0.0] * 6)
    assert cal.mm_to_raw([150.0] * 6) == pytest.approx([14322.0] * 6, abs=0.5)
    with pytest.raises(ConfigError):
        cal.raw_to_mm([0] * 5)
    with pytest.raises(ConfigError):
        Calibration(axes=())
    assert len(Calibration.nominal(9).raw_to_mm([2046] * 9)) == 9  # a nine-cable robot


GOOD_AXIS = "[[axis]]\nraw = [0.0, 16368.0]\nmm = [-25.0, 175.0]\n"
HEADER = 'format = "cablectl-calibration"\nversion = 1\n'


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("format = [", "not valid TOML"),
        ('format = "other"\nversion = 1\n' + GOOD_AXIS * 6, "format"),
        ('format = "cablectl-calibration"\nversion = 2\n' + GOOD_AXIS * 6, "version"),
        (HEADER, "one \\[\\[axis\\]\\] table per axis"),
        (HEADER + "extra = 1\n" + GOOD_AXIS * 6, "unknown keys"),
        (HEADER + GOOD_AXIS * 5 + '[[axis]]\nraw = [0, 1]\nmm = ["a", "b"]\n', "numbers"),
        (HEADER + GOOD_AXIS * 5 + "[[axis]]\nraw = [0, 1]\nmm = [1, 1]\n", "axis 5"),
        (HEADER + GOOD_AXIS * 5 + "[[axis]]\nraw = [0, 1]\n", "exactly the keys"),
    ],
)
def test_toml_errors_name_the_problem(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        Calibration.from_toml(text)


def test_load_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        Calibration.load(tmp_path / "nope.toml")
