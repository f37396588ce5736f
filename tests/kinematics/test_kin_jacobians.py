"""Analytic Jacobians against central finite differences on seeded random batches."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from cablectl.kinematics import (
    RobotGeometry,
    actuator_lengths_to_arcs,
    arcs_to_actuator_lengths,
    arcs_to_curvature_vectors,
    curvature_vectors_to_arcs,
    jacobian_arcs,
    jacobian_curvature_vectors,
    jacobian_lengths,
    tip_transform,
)
from cablectl.kinematics.workspace import sample_valid_arcs

GEOMETRY = RobotGeometry()


def _twist_fd(pose: Callable[[np.ndarray], np.ndarray], x: np.ndarray, h: float) -> np.ndarray:
    """Central differences of a pose map: rows (velocity, angular velocity), shape (B, 6, 6)."""
    cols = []
    for j in range(x.shape[-1]):
        e = np.zeros(x.shape[-1])
        e[j] = h
        tp, tm = pose(x + e), pose(x - e)
        v = (tp[..., :3, 3] - tm[..., :3, 3]) / (2 * h)
        dr = (tp[..., :3, :3] - tm[..., :3, :3]) / (2 * h)
        mid = 0.5 * (tp[..., :3, :3] + tm[..., :3, :3])
        w_hat = dr @ np.swapaxes(mid, -1, -2)
        w = 0.5 * np.stack(
            [
                w_hat[..., 2, 1] - w_hat[..., 1, 2],
                w_hat[..., 0, 2] - w_hat[..., 2, 0],
                w_hat[..., 1, 0] - w_hat[..., 0, 1],
            ],
            axis=-1,
        )
        cols.append(np.concatenate([v, w], axis=-1))
    return np.stack(cols, axis=-1)


def _batch(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    arcs = np.empty((40, 2, 3))
    arcs[:, :, 0] = rng.uniform(0.15, 0.25, (40, 2))
    arcs[:, :, 1] = rng.uniform(0, 12, (40, 2))
    arcs[:, :, 2] = rng.uniform(-np.pi, np.pi, (40, 2))
    arcs[:4, :, 1] = [[0.0, 0.0], [1e-9, 0.0], [0.0, 3.0], [1e-4, 1e-5]]  # at/near straight
    return arcs


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobian_arcs_vs_finite_differences(seed: int) -> None:
    arcs = _batch(seed)
    fd = _twist_fd(lambda x: tip_transform(x.reshape(-1, 2, 3)), arcs.reshape(-1, 6), 1e-6)
    np.testing.assert_allclose(jacobian_arcs(arcs, GEOMETRY), fd, rtol=0, atol=2e-8)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobian_curvature_vectors_vs_finite_differences(seed: int) -> None:
    u = arcs_to_curvature_vectors(_batch(seed))
    fd = _twist_fd(
        lambda x: tip_transform(curvature_vectors_to_arcs(x.reshape(-1, 2, 3))),
        u.reshape(-1, 6),
        1e-6,
    )
    np.testing.assert_allclose(jacobian_curvature_vectors(u, GEOMETRY), fd, rtol=0, atol=2e-8)


@pytest.mark.parametrize("seed", [0, 1])
def test_jacobian_lengths_vs_finite_differences(seed: int) -> None:
    arcs = sample_valid_arcs(40, GEOMETRY, np.random.default_rng(seed))
    arcs[:2, :, 1] = 0.0  # straight shapes too
    arcs[:, :, 0] *= np.random.default_rng(seed).uniform(0.9, 1.0, (40, 2))
    lengths = arcs_to_actuator_lengths(arcs, GEOMETRY)
    fd = _twist_fd(lambda x: tip_transform(actuator_lengths_to_arcs(x, GEOMETRY)), lengths, 1e-7)
    jac = jacobian_lengths(arcs, GEOMETRY)
    scale = np.max(np.abs(jac), axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(jac / scale, fd / scale, rtol=0, atol=1e-6)


def test_jacobian_arcs_phi_columns_vanish_when_straight() -> None:
    arcs = np.array([[0.2, 0.0, 1.0], [0.22, 0.0, -1.0]])
    jac = jacobian_arcs(arcs, GEOMETRY)
    np.testing.assert_array_equal(jac[:, 2], 0.0)
    np.testing.assert_array_equal(jac[:, 5], 0.0)
    # the curvature-vector form keeps all four bending directions independent
    ju = jacobian_curvature_vectors(arcs, GEOMETRY)
    assert np.linalg.matrix_rank(ju[:, [1, 2, 4, 5]], tol=1e-9) == 4
