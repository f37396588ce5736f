"""The robot description: TOML round trip, validation errors, today's robot converted."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cablectl.errors import ConfigError
from cablectl.kinematics import (
    RobotGeometry,
    arcs_to_actuator_lengths,
    lengths_to_positions,
    tip_transform,
)
from cablectl.kinematics.geometry import SegmentGeometry
from cablectl.robot import RobotDescription, description_from_geometry
from cablectl.robot import kinematics as rk

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples" / "robots"
VECTORS = ROOT / "tests" / "kinematics" / "data" / "kinematics-vectors.json"


def _minimal(**changes: Any) -> dict[str, Any]:
    cables = [
        {
            "name": f"c{i}",
            "ends_on_segment": 1,
            "route": [{"radius_m": 0.01, "angle_deg": 120 * i}],
            "actuator": {"channel": i, "stroke_mm": 20.0, "zero_mm": 10.0},
        }
        for i in range(3)
    ]
    data: dict[str, Any] = {"segments": [{"rest_length_m": 0.1, "sections": 5}], "cables": cables}
    data.update(changes)
    return data


@pytest.mark.parametrize("name", ["cablectl-2seg", "ftdcr-v4"])
def test_examples_round_trip(name: str) -> None:
    d = RobotDescription.from_toml(EXAMPLES / f"{name}.toml")
    again = RobotDescription.from_toml_str(d.to_toml_str())
    assert again == d
    assert again.to_toml_str() == d.to_toml_str()


def test_ftdcr_example_shape() -> None:
    d = RobotDescription.from_toml(EXAMPLES / "ftdcr-v4.toml")
    assert d.segment_count == 3
    assert [c.ends_on_segment for c in d.cables] == [1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert sorted(c.actuator.channel for c in d.cables) == list(range(1, 10))
    assert [s.rest_length_m for s in d.segments] == [0.06, 0.0625, 0.064]
    assert d.mechanics.marker_offset_m == pytest.approx(0.008)


def test_example_2seg_is_todays_robot() -> None:
    d = RobotDescription.from_toml(EXAMPLES / "cablectl-2seg.toml")
    g = RobotGeometry()
    arcs = rk.sample_arcs(d, np.random.default_rng(3), 500)
    np.testing.assert_allclose(
        rk.cable_lengths(arcs, d), arcs_to_actuator_lengths(arcs, g), rtol=0, atol=1e-12
    )


def _built_geometry() -> RobotGeometry:
    """A geometry with holes and offsets off the drawing (the calibrated form)."""
    deg = np.pi / 180
    return RobotGeometry(
        segment1=SegmentGeometry(
            rest_length_m=0.21,
            sections=5,
            cable_radius_m=0.05,
            cable_angles_rad=(90 * deg, 210 * deg, 330 * deg),
            hole_radii_m=(0.051, 0.049, 0.0505),
            hole_angles_rad=(91 * deg, 208 * deg, 331 * deg),
        ),
        segment2=SegmentGeometry(
            rest_length_m=0.19,
            sections=None,
            cable_radius_m=0.03,
            cable_angles_rad=(30 * deg, 150 * deg, 270 * deg),
        ),
        d2_in_1_m=0.025,
        d2_in_1_hole_radii_m=(0.026, 0.024, 0.025),
        cable_length_offsets_m=(0.001, -0.002, 0.0, 0.0005, 0.0, -0.001),
    )


@pytest.mark.parametrize("geometry", [RobotGeometry(), _built_geometry()], ids=["drawing", "built"])
def test_converter_lengths_and_tip_equal_todays(geometry: RobotGeometry) -> None:
    d = description_from_geometry(geometry)
    rng = np.random.default_rng(11)
    arcs = rk.sample_arcs(d, rng, 2000)
    arcs[:10, :, 1] = 0.0  # straight segments too
    np.testing.assert_allclose(
        rk.cable_lengths(arcs, d), arcs_to_actuator_lengths(arcs, geometry), rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(rk.tip_transform(arcs), tip_transform(arcs, geometry), atol=1e-12)
    # today's actuator map: p = zero + L_rest + offset - L
    lengths = rk.cable_lengths(arcs, d)
    rest = rk.routed_model(d).zero_lengths_m
    expected_mm = 1e3 * (geometry.zero_position_m + rest - lengths)
    np.testing.assert_allclose(rk.lengths_to_positions_mm(lengths, d), expected_mm, atol=1e-9)
    todays_mm = 1e3 * lengths_to_positions(lengths, geometry)
    np.testing.assert_allclose(rk.lengths_to_positions_mm(lengths, d), todays_mm, atol=1e-9)
    np.testing.assert_allclose(
        rk.positions_mm_to_lengths(todays_mm, d), lengths, rtol=0, atol=1e-12
    )


def test_central_channel_converts() -> None:
    d = description_from_geometry(RobotGeometry(d2_in_1_m=0.0))
    arcs = rk.sample_arcs(d, np.random.default_rng(5), 100)
    np.testing.assert_allclose(
        rk.cable_lengths(arcs, d),
        arcs_to_actuator_lengths(arcs, RobotGeometry(d2_in_1_m=0.0)),
        atol=1e-12,
    )


def test_reference_vectors_two_segment() -> None:
    data = json.loads(VECTORS.read_text())
    d = description_from_geometry(RobotGeometry())
    cases = [c for c in data["cases"] if c["kind"] == "two_segment"]
    assert cases
    for case in cases:
        arcs = np.array(case["config"]).reshape(2, 3)
        np.testing.assert_allclose(rk.cable_lengths(arcs, d), case["cable_lengths"], atol=1e-12)
        np.testing.assert_allclose(rk.tip_transform(arcs), case["tip"], atol=1e-12)
        back = rk.lengths_to_arcs(np.array(case["cable_lengths"]), d)
        np.testing.assert_allclose(rk.arcs_to_u(back), rk.arcs_to_u(arcs), atol=1e-9)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"segments": []}, "segments"),
        ({"segments": [{"rest_length_m": 0.1}] * 6}, "segments"),
        ({"segments": [{"rest_length_m": -0.1}]}, "rest_length_m"),
        ({"name": ""}, "name"),
    ],
)
def test_field_errors_name_the_field(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        RobotDescription.from_dict(_minimal(**changes))


def test_semantic_errors() -> None:
    base = _minimal()
    bad = json.loads(json.dumps(base))
    bad["cables"][0]["route"].append({"radius_m": 0.01})
    with pytest.raises(ConfigError, match="needs 1 route entries"):
        RobotDescription.from_dict(bad)
    bad = json.loads(json.dumps(base))
    bad["cables"][1]["actuator"]["channel"] = 0
    with pytest.raises(ConfigError, match=r"\(board, channel\)"):
        RobotDescription.from_dict(bad)
    bad = json.loads(json.dumps(base))
    bad["cables"][1]["name"] = "c0"
    with pytest.raises(ConfigError, match="unique"):
        RobotDescription.from_dict(bad)
    bad = json.loads(json.dumps(base))
    bad["cables"][2]["ends_on_segment"] = 2
    bad["cables"][2]["route"].append({"radius_m": 0.01})
    with pytest.raises(ConfigError, match="segments"):
        RobotDescription.from_dict(bad)
    bad = json.loads(json.dumps(base))
    bad["segments"].append({"rest_length_m": 0.1})
    with pytest.raises(ConfigError, match="segment 2 has 0 cables"):
        RobotDescription.from_dict(bad)
    bad = json.loads(json.dumps(base))
    for i, c in enumerate(bad["cables"]):
        c["route"] = [{"radius_m": 0.01 * i, "angle_deg": 0}]
    with pytest.raises(ConfigError, match="one line"):
        RobotDescription.from_dict(bad)
    bad = json.loads(json.dumps(base))
    bad["cables"][0]["actuator"]["zero_mm"] = 30.0
    with pytest.raises(ConfigError, match="usable travel"):
        RobotDescription.from_dict(bad)
    bad = json.loads(json.dumps(base))
    bad["cables"][0]["route"][0]["angle_rad"] = 0.0
    with pytest.raises(ConfigError, match="not both"):
        RobotDescription.from_dict(bad)
    with pytest.raises(ConfigError, match="malformed"):
        RobotDescription.from_toml_str("segments = [")
    with pytest.raises(ConfigError, match="cannot read"):
        RobotDescription.from_toml(ROOT / "no-such-robot.toml")


def test_frozen() -> None:
    d = RobotDescription.from_dict(_minimal())
    with pytest.raises(ValueError, match="frozen"):
        d.segments[0].rest_length_m = 1.0


def _one_segment(d: float, sigma: list[float], sections: int | None, s: float) -> RobotDescription:
    return RobotDescription.from_dict(
        {
            "segments": [
                {"rest_length_m": s, "sections": "continuous" if sections is None else sections}
            ],
            "cables": [
                {
                    "name": f"c{i}",
                    "ends_on_segment": 1,
                    "route": [{"radius_m": d, "angle_rad": a}],
                    "actuator": {"channel": i, "stroke_mm": 10.0},
                }
                for i, a in enumerate(sigma)
            ],
        }
    )


def test_reference_vectors_one_segment() -> None:
    data = json.loads(VECTORS.read_text())
    lengths_cases = [c for c in data["cases"] if c["kind"] == "arc_to_lengths"]
    transform_cases = [c for c in data["cases"] if c["kind"] == "arc_transform"]
    assert lengths_cases
    assert transform_cases
    for case in lengths_cases:
        robot = _one_segment(case["d"], case["sigma"], case["sections"], case["s"])
        arcs = np.array([[case["s"], case["kappa"], case["phi"]]])
        np.testing.assert_allclose(rk.cable_lengths(arcs, robot), case["lengths"], atol=1e-12)
    for case in transform_cases:
        arcs = np.array([[case["s"], case["kappa"], case["phi"]]])
        np.testing.assert_allclose(rk.tip_transform(arcs), case["T"], atol=1e-12)
