"""The batch forward kinematics against the textbook two-step and matrix-product forms."""

from __future__ import annotations

from decimal import localcontext

import numpy as np
import pytest
import refmath

from cablectl.errors import KinematicsError
from cablectl.kinematics import (
    RobotGeometry,
    SegmentGeometry,
    actuator_lengths_to_arcs,
    arc_to_lengths,
    arc_transform,
    arcs_to_actuator_lengths,
    lengths_to_arc,
    tip_transform,
)
from cablectl.kinematics.workspace import sample_valid_arcs

GEOMETRY = RobotGeometry()
_CHUNK = 8192  # a large batch: more rows than fit the cache in one go


def _random_arcs(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    arcs = np.empty((n, 2, 3))
    arcs[:, :, 0] = rng.uniform(0.1, 0.3, (n, 2))
    arcs[:, :, 1] = rng.uniform(0.0, 2.0, (n, 2)) / arcs[:, :, 0]
    arcs[:, :, 2] = rng.uniform(-np.pi, np.pi, (n, 2))
    arcs[::7, 0, 1] = 0.0  # straight segments in the mix, also across block boundaries
    arcs[3::11, 1, 1] = 0.0
    return arcs


def test_tip_transform_is_the_product_of_the_arc_transforms() -> None:
    n = 2 * _CHUNK + 37
    arcs = _random_arcs(n, 1)
    t = arc_transform(arcs[..., 0], arcs[..., 1], arcs[..., 2])  # (n, 2, 4, 4)
    expected = t[:, 0] @ t[:, 1]
    got = tip_transform(arcs)
    assert got.shape == (n, 4, 4)
    np.testing.assert_allclose(got, expected, rtol=0, atol=2e-15)
    np.testing.assert_array_equal(got[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (n, 4)))


def test_tip_transform_keeps_the_batch_shape() -> None:
    arcs = _random_arcs(30, 2).reshape(5, 3, 2, 2, 3)
    got = tip_transform(arcs)
    assert got.shape == (5, 3, 2, 4, 4)
    np.testing.assert_array_equal(got.reshape(-1, 4, 4), tip_transform(arcs.reshape(-1, 2, 3)))
    assert tip_transform(np.empty((0, 2, 3))).shape == (0, 4, 4)


def test_straight_robot_is_an_exact_translation() -> None:
    arcs = np.array([[0.2, 0.0, 1.3], [0.22, 0.0, -2.9]])
    expected = np.eye(4)
    expected[2, 3] = 0.2 + 0.22
    np.testing.assert_array_equal(tip_transform(arcs), expected)


def _two_step(lengths: np.ndarray, geometry: RobotGeometry) -> np.ndarray:
    """docs/kinematics.md literally: solve segment 1, subtract its part of cables 4-6, solve 2."""
    g1, g2 = geometry.segments
    s1, k1, p1 = lengths_to_arc(
        lengths[..., :3], g1.cable_radius_m, g1.cable_angles_rad, g1.sections
    )
    through = arc_to_lengths(s1, k1, p1, geometry.d2_in_1_m, g2.cable_angles_rad, g1.sections)
    s2, k2, p2 = lengths_to_arc(
        lengths[..., 3:] - through, g2.cable_radius_m, g2.cable_angles_rad, g2.sections
    )
    return np.stack([np.stack([s1, k1, p1], -1), np.stack([s2, k2, p2], -1)], -2)


@pytest.mark.parametrize("d2_in_1", [0.0, 0.03, 0.045])
@pytest.mark.parametrize("sections", [(7, 7), (None, 3), (1, None)])
def test_lengths_to_arcs_matches_the_two_step_solution(
    d2_in_1: float, sections: tuple[int | None, int | None]
) -> None:
    geometry = RobotGeometry(
        segment1=GEOMETRY.segment1.model_copy(update={"sections": sections[0]}),
        segment2=SegmentGeometry(
            rest_length_m=0.22,
            sections=sections[1],
            cable_radius_m=0.03,
            cable_angles_rad=(np.pi / 6, 3 * np.pi / 2, 5 * np.pi / 6),  # clockwise order
        ),
        d2_in_1_m=d2_in_1,
    )
    arcs = _random_arcs(_CHUNK + 5, 3)
    lengths = arcs_to_actuator_lengths(arcs, geometry)
    got = actuator_lengths_to_arcs(lengths, geometry)
    ref = _two_step(lengths, geometry)
    np.testing.assert_allclose(got[..., 0], ref[..., 0], rtol=1e-14)
    np.testing.assert_allclose(got[..., 1] * got[..., 0], ref[..., 1] * ref[..., 0], atol=1e-12)
    bent = ref[..., 1] * ref[..., 0] > 1e-6
    dphi = np.angle(np.exp(1j * (got[..., 2] - ref[..., 2])))
    np.testing.assert_allclose(dphi[bent], 0.0, atol=1e-9)
    # and both reproduce the configuration the lengths came from
    np.testing.assert_allclose(tip_transform(got), tip_transform(arcs), rtol=0, atol=1e-12)


def test_lengths_to_arcs_keeps_the_batch_shape() -> None:
    arcs = sample_valid_arcs(12, GEOMETRY, np.random.default_rng(4))
    lengths = arcs_to_actuator_lengths(arcs, GEOMETRY).reshape(3, 4, 6)
    got = actuator_lengths_to_arcs(lengths, GEOMETRY)
    assert got.shape == (3, 4, 2, 3)
    np.testing.assert_allclose(
        tip_transform(got).reshape(12, 4, 4), tip_transform(arcs), atol=1e-12
    )
    assert actuator_lengths_to_arcs(np.empty((0, 6)), GEOMETRY).shape == (0, 2, 3)


def test_rest_lengths_give_the_straight_shape() -> None:
    got = actuator_lengths_to_arcs(GEOMETRY.arrays.rest_lengths_m, GEOMETRY)
    np.testing.assert_allclose(got[:, 0], [0.2, 0.22], rtol=1e-15)
    assert np.all(got[:, 1] * got[:, 0] < 1e-14)


@pytest.mark.parametrize("segment", [0, 1])
def test_lengths_no_n_section_arc_allows_raise(segment: int) -> None:
    lengths = GEOMETRY.arrays.rest_lengths_m.copy()
    # two cables 1.3 m longer than the third: kappa mean / (2n) = (2/3) 1.3 / (2n d) > 1
    lengths = np.tile(lengths, (_CHUNK + 3, 1))
    lengths[-1, 3 * segment + 1 : 3 * segment + 3] += 1.3
    with pytest.raises(KinematicsError, match="n-section"):
        actuator_lengths_to_arcs(lengths, GEOMETRY)


@pytest.mark.parametrize("kappa", [0.0, 1e-14, 1e-10, 1e-6, 1e-3, 0.5, 8.0])
def test_tip_transform_matches_high_precision_at_any_curvature(kappa: float) -> None:
    # 60-digit product of the textbook transforms; naive (1 - cos)/kappa would be off by
    # ~1e-3 m at kappa = 1e-14
    cases = [(kappa, 0.3, 0.2, kappa, -2.5, 0.22), (kappa, 2.2, 0.2, 2 * kappa, 2.2 + np.pi, 0.22)]
    for k1, p1, s1, k2, p2, s2 in cases:
        with localcontext() as ctx:
            ctx.prec = 60
            a = refmath.arc_transform(s1, k1, p1)
            b = refmath.arc_transform(s2, k2, p2)
            ref = np.array(
                [
                    [float(sum(a[i][j] * b[j][m] for j in range(4))) for m in range(4)]
                    for i in range(4)
                ]
            )
        got = tip_transform(np.array([[s1, k1, p1], [s2, k2, p2]]))
        np.testing.assert_allclose(got[:3, :3], ref[:3, :3], rtol=0, atol=2e-15)
        np.testing.assert_allclose(got[:3, 3], ref[:3, 3], rtol=1e-12, atol=1e-17)
