"""N-segment kinematics against an independent model: chained section transforms and holes.

The reference here builds every section of every segment as a rotation about its centre of
curvature (4x4 transforms, Rodrigues' formula), chains them disc by disc, places each cable's
hole in each disc it passes and sums the hole-to-hole distances: none of the package's
closed forms is used.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from cablectl.errors import KinematicsError
from cablectl.robot import RobotDescription
from cablectl.robot import kinematics as rk

F = NDArray[np.float64]


def _robot(segments: int, *, continuous: bool = False, seed: int = 0) -> RobotDescription:
    """A robot of ``segments`` segments, 3 or 4 cables ending on each, irregular holes."""
    rng = np.random.default_rng(seed)
    segs = [
        {
            "rest_length_m": float(rng.uniform(0.05, 0.2)),
            "sections": "continuous"
            if continuous and j == segments - 1
            else int(rng.integers(1, 9)),
            "max_bend_deg": 110,
        }
        for j in range(segments)
    ]
    cables = []
    channel = 0
    for j in range(segments):
        count = 4 if j == 1 else 3
        for i in range(count):
            base = 360.0 / count * i + 17.0 * j
            route = [
                {
                    "radius_m": float(rng.uniform(0.005, 0.03)) if k < j else 0.02 - 0.003 * k,
                    "angle_deg": base + float(rng.uniform(-8, 8)),
                }
                for k in range(j + 1)
            ]
            cables.append(
                {
                    "name": f"s{j}c{i}",
                    "ends_on_segment": j + 1,
                    "route": route,
                    "actuator": {"channel": channel, "stroke_mm": 100.0, "zero_mm": 50.0},
                }
            )
            channel += 1
    return RobotDescription.from_dict({"segments": segs, "cables": cables})


def _rot(axis: F, angle: float) -> F:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    out: F = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)
    return out


def _section(length: float, kappa: float, phi: float) -> F:
    """One section: a rotation by kappa*length about the line through the centre of curvature.

    The translation ``(I - R) c`` with ``c = n / kappa`` is expanded with Rodrigues' formula so
    that ``1/kappa`` cancels analytically (a centre 1e9 m away loses every digit otherwise).
    """
    theta = kappa * length
    towards = np.array([math.cos(phi), math.sin(phi), 0.0])
    axis = np.array([-math.sin(phi), math.cos(phi), 0.0])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    t = np.eye(4)
    t[:3, :3] = _rot(axis, theta)
    sin_over_kappa = length * float(np.sinc(theta / math.pi))
    one_minus_cos_over_kappa = length * math.sin(theta / 2) * float(np.sinc(theta / (2 * math.pi)))
    t[:3, 3] = -(sin_over_kappa * (k @ towards) + one_minus_cos_over_kappa * (k @ k @ towards))
    return t


def _reference(
    robot: RobotDescription, arcs: F, fine: int = 4000
) -> tuple[F, list[float], list[F]]:
    """Tip transform, cable lengths and each segment's discs, from chained sections."""
    frame = np.eye(4)
    lengths = [0.0] * robot.cable_count
    discs_all: list[F] = [frame.copy()]
    for j, seg in enumerate(robot.segments):
        s, kappa, phi = arcs[j]
        n = seg.sections or fine
        step = _section(s / n, kappa, phi)
        discs = [frame]
        for _ in range(n):
            discs.append(discs[-1] @ step)
        if seg.sections is not None:
            discs_all.extend(discs[1:])
        for c, cable in enumerate(robot.cables):
            if j >= cable.ends_on_segment:
                continue
            hole = cable.route[j]
            local = np.array(
                [
                    hole.radius_m * math.cos(hole.angle_rad),
                    hole.radius_m * math.sin(hole.angle_rad),
                    0,
                    1,
                ]
            )
            pts = [d @ local for d in discs]
            lengths[c] += sum(float(np.linalg.norm(pts[i + 1][:3] - pts[i][:3])) for i in range(n))
        frame = discs[-1]
    return frame, lengths, discs_all


@pytest.mark.parametrize("segments", [1, 2, 3])
def test_lengths_and_tip_match_chained_sections(segments: int) -> None:
    robot = _robot(segments, seed=segments)
    rng = np.random.default_rng(100 + segments)
    arcs = rk.sample_arcs(robot, rng, 40)
    arcs[0, :, 1] = 0.0
    arcs[1, 0, 1] = 1e-9
    got_l = rk.cable_lengths(arcs, robot)
    got_t = rk.tip_transform(arcs)
    got_d = rk.disc_frames(arcs, robot)
    for b in range(arcs.shape[0]):
        tip, lengths, discs = _reference(robot, arcs[b])
        np.testing.assert_allclose(got_l[b], lengths, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got_t[b], tip, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got_d[b], np.stack(discs), rtol=0, atol=1e-12)


def test_continuous_segment_is_the_limit_of_fine_sections() -> None:
    robot = _robot(3, continuous=True, seed=9)
    arcs = rk.sample_arcs(robot, np.random.default_rng(4), 6)
    got = rk.cable_lengths(arcs, robot)
    for b in range(arcs.shape[0]):
        _, lengths, _ = _reference(robot, arcs[b], fine=3000)
        # chords over 3000 steps are shorter than arcs by ~theta^2/(24 n^2) of the length
        np.testing.assert_allclose(got[b], lengths, rtol=0, atol=1e-8)


@pytest.mark.parametrize("segments", [1, 2, 3])
def test_lengths_to_arcs_inverts(segments: int) -> None:
    robot = _robot(segments, seed=20 + segments)
    arcs = rk.sample_arcs(robot, np.random.default_rng(7), 500)
    arcs[..., 0] *= np.random.default_rng(8).uniform(0.9, 1.1, arcs.shape[:-1])
    back = rk.lengths_to_arcs(rk.cable_lengths(arcs, robot), robot)
    np.testing.assert_allclose(rk.arcs_to_u(back), rk.arcs_to_u(arcs), rtol=0, atol=1e-10)


def test_lengths_to_arcs_refuses_impossible_lengths() -> None:
    robot = _robot(2, seed=1)
    lengths = rk.cable_lengths(rk.sample_arcs(robot, np.random.default_rng(1), 1), robot)
    bad = lengths.copy()
    bad[0, :3] = -1.0
    with pytest.raises(KinematicsError, match="segment 1"):
        rk.lengths_to_arcs(bad, robot)


@pytest.mark.parametrize("segments", [1, 2, 3])
def test_jacobians_match_finite_differences(segments: int) -> None:
    robot = _robot(segments, seed=30 + segments)
    arcs = rk.sample_arcs(robot, np.random.default_rng(2), 20)
    arcs[0, :, 1] = 0.0  # straight: the curvature-vector form is smooth there
    u = rk.arcs_to_u(arcs)
    jt = rk.tip_jacobian_u(u)
    jl = rk.cable_lengths_jacobian_u(u, robot)
    h = 1e-6
    for j in range(segments):
        for k in range(3):
            up, um = u.copy(), u.copy()
            up[:, j, k] += h
            um[:, j, k] -= h
            tp, tm = rk.tip_transform(rk.u_to_arcs(up)), rk.tip_transform(rk.u_to_arcs(um))
            dp = (tp[:, :3, 3] - tm[:, :3, 3]) / (2 * h)
            np.testing.assert_allclose(jt[:, :3, j, k], dp, rtol=0, atol=1e-7)
            # angular velocity from dR R^T (skew part)
            dr = (tp[:, :3, :3] - tm[:, :3, :3]) / (2 * h)
            w = dr @ np.swapaxes(rk.tip_transform(arcs)[:, :3, :3], -1, -2)
            omega = np.stack([w[:, 2, 1], w[:, 0, 2], w[:, 1, 0]], axis=-1)
            np.testing.assert_allclose(jt[:, 3:, j, k], omega, rtol=0, atol=1e-6)
            dl = (
                rk.cable_lengths(rk.u_to_arcs(up), robot)
                - rk.cable_lengths(rk.u_to_arcs(um), robot)
            ) / (2 * h)
            np.testing.assert_allclose(jl[:, :, j, k], dl, rtol=0, atol=1e-7)


def test_positions_round_trip_and_sign() -> None:
    robot = _robot(2, seed=3)
    m = rk.routed_model(robot)
    lengths = rk.cable_lengths(rk.sample_arcs(robot, np.random.default_rng(3), 10), robot)
    p = rk.lengths_to_positions_mm(lengths, robot)
    np.testing.assert_allclose(rk.positions_mm_to_lengths(p, robot), lengths, atol=1e-15)
    np.testing.assert_allclose(rk.lengths_to_positions_mm(m.zero_lengths_m, robot), 50.0)
    shorter = m.zero_lengths_m - 1e-3  # pulled in by 1 mm: position up with sign +1
    np.testing.assert_allclose(rk.lengths_to_positions_mm(shorter, robot), 51.0)


def test_bend_limits_and_sampling() -> None:
    robot = _robot(3, seed=5)
    arcs = rk.sample_arcs(robot, np.random.default_rng(5), 1000)
    assert rk.within_bend_limits(arcs, robot).all()
    over = arcs.copy()
    over[:, 1, 1] = 1.01 * math.radians(110) / over[:, 1, 0]
    assert not rk.within_bend_limits(over, robot).any()
