"""Even, entire functions of the bend angle that keep the kinematics exact at zero curvature.

The transform and the cable lengths only need :func:`sinc` (branch-free and exact at 0).
The Jacobians also need second-order quotients such as ``(cos x - sinc x) / x**2``, whose
closed form cancels catastrophically near 0; those use their Taylor series for
``|x| < _SERIES_BELOW`` (truncated far below machine precision) and the closed form above,
selected element-wise, so every value is accurate to a few ulp everywhere.
"""

from __future__ import annotations

from math import factorial

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_SERIES_BELOW = 0.5
_TERMS = 9  # x**16 / 19! at x = 0.5 is ~1e-22 of the leading term


def sinc(x: FloatArray) -> FloatArray:
    """Unnormalised ``sin(x) / x`` with ``sinc(0) = 1``.

    Computed like ``np.sinc`` (which substitutes 1e-20 for an exact 0, where
    ``sin(1e-20) / 1e-20 == 1`` exactly), without its Python-level overhead and scaling.
    """
    y = np.where(x == 0, 1.0e-20, x)
    result: FloatArray = np.sin(y) / y
    return result


def cross_columns(a: FloatArray, b: FloatArray) -> FloatArray:
    """Cross product along axis -2 of ``a`` (..., 3, k) with ``b`` (..., 3, 1) or (..., 3, k)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0, :] = a[..., 1, :] * b[..., 2, :] - a[..., 2, :] * b[..., 1, :]
    out[..., 1, :] = a[..., 2, :] * b[..., 0, :] - a[..., 0, :] * b[..., 2, :]
    out[..., 2, :] = a[..., 0, :] * b[..., 1, :] - a[..., 1, :] * b[..., 0, :]
    return out


def one_minus_cos_over_sq(x: FloatArray) -> FloatArray:
    """``F(x) = (1 - cos x) / x**2 = sinc(x/2)**2 / 2``, exact and branch-free at 0."""
    h = sinc(0.5 * x)
    return 0.5 * h * h


def _series(x2: FloatArray, coefficients: tuple[float, ...]) -> FloatArray:
    out = np.full_like(x2, coefficients[-1])
    for c in coefficients[-2::-1]:
        out = out * x2 + c
    return out


# Taylor coefficients (in powers of x**2) of the three quotients below.
_G_COEFFS = tuple((-1.0) ** (i + 1) * (2 * i + 2) / factorial(2 * i + 4) for i in range(_TERMS))
_H_COEFFS = tuple((-1.0) ** (i + 1) * (2 * i + 2) / factorial(2 * i + 3) for i in range(_TERMS))
_E_COEFFS = tuple((-1.0) ** i / factorial(2 * i + 3) for i in range(_TERMS))


def _blend(
    x: FloatArray, coefficients: tuple[float, ...], closed: FloatArray, x2: FloatArray
) -> FloatArray:
    return np.where(np.abs(x) < _SERIES_BELOW, _series(x2, coefficients), closed)


def dF_over_x(x: FloatArray) -> FloatArray:  # noqa: N802 - F is the name used in the docs
    """``G(x) = F'(x) / x = (sinc x - 2 F(x)) / x**2``; ``G(0) = -1/12``."""
    x = np.asarray(x, dtype=np.float64)
    x2 = x * x
    safe = np.where(np.abs(x) < _SERIES_BELOW, 1.0, x2)
    closed = (sinc(x) - 2.0 * one_minus_cos_over_sq(x)) / safe
    return _blend(x, _G_COEFFS, closed, x2)


def dsinc_over_x(x: FloatArray) -> FloatArray:
    """``H(x) = sinc'(x) / x = (cos x - sinc x) / x**2``; ``H(0) = -1/3``."""
    x = np.asarray(x, dtype=np.float64)
    x2 = x * x
    safe = np.where(np.abs(x) < _SERIES_BELOW, 1.0, x2)
    closed = (np.cos(x) - sinc(x)) / safe
    return _blend(x, _H_COEFFS, closed, x2)


def one_minus_sinc_over_sq(x: FloatArray) -> FloatArray:
    """``E(x) = (1 - sinc x) / x**2``; ``E(0) = 1/6``."""
    x = np.asarray(x, dtype=np.float64)
    x2 = x * x
    safe = np.where(np.abs(x) < _SERIES_BELOW, 1.0, x2)
    closed = (1.0 - sinc(x)) / safe
    return _blend(x, _E_COEFFS, closed, x2)


def asin_over_x(x: FloatArray) -> FloatArray:
    """``asin(x) / x`` for ``|x| <= 1`` with value 1 at 0, branch-free: ``1 / sinc(asin x)``."""
    return 1.0 / sinc(np.arcsin(x))
