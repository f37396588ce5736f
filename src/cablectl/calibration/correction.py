"""The tip correction of a full calibration: what the constant-curvature model misses (pure).

A robot that is not constant curvature (gravity sags it, its cables stretch under the
tension that holds its joints bent, its sections twist) puts its tip somewhere else than the
model of the commanded configuration says. The full calibration keeps the model's cables
mutually consistent (the drawing, every cable pretensioned:
:func:`cablectl.calibration.model_fit.pretensioned`; no segment's cables are asked for a
common length its sections cannot take, none goes slack) and learns the rest as a smooth
function of the commanded configuration,

    tip(q) = FK(q) + r(q),

``q = (kx_1, ky_1, ..., kx_N, ky_N)`` [1/m] the curvature vectors the daemon commands and
``FK`` the constant-curvature tip. ``r`` is a radial basis function interpolant
(:class:`scipy.interpolate.RBFInterpolator`: a polyharmonic kernel with its polynomial
part, the inputs scaled by each segment's curvature limit) through the residuals measured at
the calibration poses; its kernel and smoothing are chosen by k-fold cross-validation on the
fitted poses (:data:`KERNELS`, :data:`SMOOTHING_GRID`), and every ``holdout_every``-th pose is
held out and judges the fit.

The IK inverts it (:func:`solve_corrected`): it solves ``FK(q) = target - r(q)`` by a fixed
point, each round an ordinary IK for the shifted target, and the cable lengths then come from
``q`` through the consistent model, so the cables never fight. The poses must lie where the
IK will put the robot: the IK starts from the straight shape (not the present one), so the
configuration it answers is a function of the target alone, and the calibration visits the
IK's answers for targets spread over the workspace (:mod:`cablectl.calibration.procedures`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import RBFInterpolator

from cablectl.calibration.model_fit import HeldOutErrors
from cablectl.errors import ConfigError, UnreachableError
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription
from cablectl.robot.ik import solve_tip_position

__all__ = [
    "CORRECTION_KIND",
    "KERNELS",
    "SMOOTHING_GRID",
    "CorrectionFit",
    "TipCorrection",
    "curvature_scale_per_m",
    "fit_correction",
    "ik_configurations",
    "model_tips_m",
    "solve_corrected",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

CORRECTION_KIND = "tip-rbf"
"""The ``kind`` of the correction this module writes and reads."""
SMOOTHING_GRID = (0.0, 1e-3, 1e-2, 1e-1, 1.0)
"""Smoothing factors the cross-validation chooses from (residuals in mm, inputs ~1)."""
KERNELS: dict[str, int] = {"thin_plate_spline": 1, "cubic": 1, "quintic": 2}
"""The kernels the cross-validation chooses from, each with its polynomial part's degree."""
_FOLDS = 5
_MAX_ROUNDS = 30
_CONVERGED_M = 2e-6
_IK_TOLERANCE_M = 1e-6


@dataclass(frozen=True, eq=False)
class TipCorrection:
    """The tip residual ``r(q)`` of the commanded configuration: an RBF through measured points.

    Stored as its data (the file round-trips it exactly); the interpolant is rebuilt from
    them, deterministically.
    """

    points_q: FloatArray
    """(M, 2N) the commanded curvature vectors of the fitted poses, 1/m."""
    residuals_mm: FloatArray
    """(M, 3) measured tip minus the model's tip at each, base frame, mm."""
    scale_per_m: FloatArray
    """(2N,) what each component of ``q`` is divided by (its segment's curvature limit)."""
    smoothing: float
    """The RBF smoothing factor."""
    kernel: str = "thin_plate_spline"
    """One of :data:`KERNELS` (its polynomial degree goes with it)."""
    _rbf: RBFInterpolator = field(init=False, repr=False)
    _reach: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        q = np.array(self.points_q, dtype=np.float64)
        r = np.array(self.residuals_mm, dtype=np.float64)
        s = np.array(self.scale_per_m, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] == 0 or q.shape[1] % 2 or r.shape != (q.shape[0], 3):
            raise ConfigError(
                f"a tip correction needs (M, 2N) points and (M, 3) residuals, got {q.shape} "
                f"and {r.shape}"
            )
        if s.shape != (q.shape[1],) or not np.all(s > 0):
            raise ConfigError(f"a tip correction needs {q.shape[1]} positive scales")
        if q.shape[0] < q.shape[1] + 2:
            raise ConfigError(f"a tip correction needs at least {q.shape[1] + 2} points")
        if not (
            np.all(np.isfinite(q)) and np.all(np.isfinite(r)) and math.isfinite(self.smoothing)
        ):
            raise ConfigError("a tip correction's data must be finite")
        if self.smoothing < 0:
            raise ConfigError("a tip correction's smoothing must be >= 0")
        if self.kernel not in KERNELS:
            raise ConfigError(
                f"unknown correction kernel {self.kernel!r} (one of {', '.join(KERNELS)})"
            )
        for a in (q, r, s):
            a.setflags(write=False)
        object.__setattr__(self, "points_q", q)
        object.__setattr__(self, "residuals_mm", r)
        object.__setattr__(self, "scale_per_m", s)
        try:
            rbf = RBFInterpolator(
                q / s,
                r,
                kernel=self.kernel,
                smoothing=self.smoothing,
                degree=KERNELS[self.kernel],
            )
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ConfigError(f"a tip correction's points do not define one: {exc}") from exc
        object.__setattr__(self, "_rbf", rbf)
        scaled = q / s
        gaps = np.linalg.norm(scaled[:, None, :] - scaled[None, :, :], axis=-1)
        np.fill_diagonal(gaps, np.inf)
        object.__setattr__(self, "_reach", float(np.max(np.min(gaps, axis=1))))

    @property
    def dof(self) -> int:
        """The configuration's size 2N."""
        return int(self.points_q.shape[1])

    def residual_m(self, q: ArrayLike) -> FloatArray:
        """The tip residual ``r(q)``.

        Parameters
        ----------
        q : array-like, shape (..., 2N)
            Commanded curvature vectors [1/m].

        Returns
        -------
        r : ndarray, shape (..., 3)
            Tip offset from the constant-curvature tip [m], base frame.
        """
        qa, flat = self._scaled(q)
        out: FloatArray = (self._rbf(flat) * 1e-3).reshape(*qa.shape[:-1], 3)
        return out

    def _scaled(self, q: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``q`` as an array (..., 2N) and flattened, scaled (B, 2N); checks the shape."""
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape[-1:] != (self.dof,):
            raise ValueError(f"expected shape (..., {self.dof}), got {qa.shape}")
        flat: FloatArray = qa.reshape(-1, self.dof) / self.scale_per_m
        return qa, flat

    @property
    def reach(self) -> float:
        """How far (scaled ``q``) a configuration may lie from a fitted pose to be covered.

        The largest distance from a fitted pose to its nearest neighbour: the sampling's
        widest gap, the scale on which the cross-validation and the held-out poses judged
        the interpolant.
        """
        return self._reach

    def covers(self, q: ArrayLike) -> BoolArray:
        """Whether each configuration lies where the correction was measured.

        Parameters
        ----------
        q : array-like, shape (..., 2N)
            Commanded curvature vectors [1/m].

        Returns
        -------
        covered : ndarray of bool, shape (...)
            True where some fitted pose is within :attr:`reach` (in ``q / scale_per_m``).
        """
        qa, flat = self._scaled(q)
        nearest = np.min(
            np.linalg.norm(flat[:, None, :] - self.points_q / self.scale_per_m, axis=-1), axis=1
        )
        out: BoolArray = (nearest <= self._reach).reshape(qa.shape[:-1])
        return out

    def to_table(self) -> dict[str, object]:
        """The ``[correction]`` table of a calibration file (mm and 1/m, as plain lists)."""
        return {
            "kind": CORRECTION_KIND,
            "kernel": self.kernel,
            "smoothing": float(self.smoothing),
            "scale_per_m": [float(v) for v in self.scale_per_m],
            "points_q_per_m": [[float(v) for v in row] for row in self.points_q],
            "residuals_mm": [[float(v) for v in row] for row in self.residuals_mm],
        }

    @classmethod
    def from_table(cls, table: object) -> TipCorrection:
        """The correction of a ``[correction]`` table; :class:`ConfigError` if it is not one."""
        if not isinstance(table, dict):
            raise ConfigError("[correction] must be a table")
        known = {"kind", "kernel", "smoothing", "scale_per_m", "points_q_per_m", "residuals_mm"}
        if set(table) != known:
            raise ConfigError(f"[correction] needs exactly the keys {sorted(known)}")
        if table["kind"] != CORRECTION_KIND:
            raise ConfigError(
                f"[correction]: unknown kind {table['kind']!r} (this build reads "
                f"{CORRECTION_KIND!r})"
            )
        try:
            return cls(
                points_q=np.array(table["points_q_per_m"], dtype=np.float64),
                residuals_mm=np.array(table["residuals_mm"], dtype=np.float64),
                scale_per_m=np.array(table["scale_per_m"], dtype=np.float64),
                smoothing=float(table["smoothing"]),
                kernel=str(table["kernel"]),
            )
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"[correction]: not numbers of the right shape: {exc}") from exc


@dataclass(frozen=True, slots=True)
class CorrectionFit(HeldOutErrors):
    """A fitted correction and how well it predicts the tip on fitted and held-out poses
    (``holdout_before_mm``: the model alone; ``_after_``: with the correction)."""

    correction: TipCorrection
    """The correction to use (of every pose, if refitted: see :func:`fit_correction`)."""
    cross_validation_mm: dict[tuple[str, float], float]
    """Per kernel and smoothing tried, the cross-validated tip RMS on the fitted poses, mm."""

    def check(self, limit_rms_mm: float) -> None:
        """Refuse (:class:`ConfigError`) a fit whose held-out tip RMS exceeds the limit."""
        if not self.rms_after_mm <= limit_rms_mm:
            raise ConfigError(
                f"the tip correction fits badly: held-out tip RMS {self.rms_after_mm:.3f} mm "
                f"(limit {limit_rms_mm} mm)"
            )


def fit_correction(
    q: ArrayLike,
    model_tips_m: ArrayLike,
    measured_tips_m: ArrayLike,
    scale_per_m: ArrayLike,
    *,
    holdout_every: int = 5,
    kernels: tuple[str, ...] = tuple(KERNELS),
    smoothings: tuple[float, ...] = SMOOTHING_GRID,
    seed: int = 0,
    refit_all: bool = True,
) -> CorrectionFit:
    """Fit ``r(q)`` to poses: commanded ``q`` (M, 2N) [1/m], model and measured tips (M, 3) [m].

    Every ``holdout_every``-th pose is held out (none if it is < 2). The kernel and the
    smoothing factor are those of ``kernels`` x ``smoothings`` with the lowest k-fold
    cross-validated tip RMS (seeded folds) on the fitted poses (ties: the smoother); a
    kernel whose polynomial part has more than a third as many terms as a fold fits poses is
    not tried (it would extrapolate wildly). The held-out poses judge the interpolant of the
    others (``fit_residuals_mm`` and ``holdout_*``); with ``refit_all`` the returned
    correction is then the interpolant of every pose, held-out ones included, with the same
    kernel and smoothing (as after a cross-validation: the figures are of a correction with
    a fifth fewer poses, whose gaps the held-out poses then fill).
    Raises :class:`ConfigError` for too few poses or non-finite data.
    """
    qa = np.asarray(q, dtype=np.float64)
    model = np.asarray(model_tips_m, dtype=np.float64)
    measured = np.asarray(measured_tips_m, dtype=np.float64)
    if qa.ndim != 2 or model.shape != (qa.shape[0], 3) or measured.shape != model.shape:
        raise ConfigError(
            f"need (M, 2N) configurations and (M, 3) tips, got {qa.shape}, {model.shape} and "
            f"{measured.shape}"
        )
    if not (
        np.all(np.isfinite(qa)) and np.all(np.isfinite(model)) and np.all(np.isfinite(measured))
    ):
        raise ConfigError("tip correction data must be finite")
    scale = np.asarray(scale_per_m, dtype=np.float64)
    residual_mm = (measured - model) * 1e3
    held = np.zeros(qa.shape[0], dtype=bool)
    if holdout_every > 1:
        held[holdout_every - 1 :: holdout_every] = True
    train = np.flatnonzero(~held)
    if train.size < 2 * (qa.shape[1] + 2):
        raise ConfigError(
            f"need at least {2 * (qa.shape[1] + 2)} fitted poses for a tip correction, "
            f"got {train.size}"
        )
    if not kernels or not smoothings:
        raise ConfigError("a tip correction needs a kernel and a smoothing to choose from")
    cv: dict[tuple[str, float], float] = {}
    rng = np.random.default_rng([seed, 0x5243])
    folds = np.array_split(rng.permutation(train), _FOLDS)
    fold_train = train.size - max(f.size for f in folds)
    usable = [
        k for k in kernels if fold_train >= 3 * math.comb(qa.shape[1] + KERNELS[k], KERNELS[k])
    ]
    for kernel in usable or [min(kernels, key=lambda k: KERNELS[k])]:
        for s in smoothings:
            errors = []
            for k, fold in enumerate(folds):
                rest = np.concatenate([f for i, f in enumerate(folds) if i != k])
                try:
                    part = TipCorrection(qa[rest], residual_mm[rest], scale, s, kernel)
                except ConfigError:
                    errors.append(np.full(fold.size, np.inf))
                    continue
                guess = part.residual_m(qa[fold]) * 1e3
                errors.append(np.linalg.norm(guess - residual_mm[fold], axis=1))
            cv[kernel, s] = float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))
    kernel, smoothing = min(cv, key=lambda ks: (cv[ks], -ks[1]))
    correction = TipCorrection(qa[train], residual_mm[train], scale, smoothing, kernel)

    def errors_mm(rows: NDArray[np.intp]) -> FloatArray:
        if rows.size == 0:
            return np.zeros(0)
        guess = correction.residual_m(qa[rows]) * 1e3
        out: FloatArray = np.linalg.norm(guess - residual_mm[rows], axis=1)
        return out

    held_rows = np.flatnonzero(held)
    final = (
        TipCorrection(qa, residual_mm, scale, smoothing, kernel)
        if refit_all and held_rows.size
        else correction
    )
    return CorrectionFit(
        correction=final,
        fit_residuals_mm=errors_mm(train),
        holdout_before_mm=np.linalg.norm(residual_mm[held_rows], axis=1),
        holdout_after_mm=errors_mm(held_rows),
        cross_validation_mm=cv,
    )


def solve_corrected(
    target_m: ArrayLike,
    solve: Callable[[FloatArray], FloatArray],
    correction: TipCorrection,
    *,
    tolerance_m: float = _CONVERGED_M,
    max_rounds: int = _MAX_ROUNDS,
) -> tuple[FloatArray, float]:
    """The configuration ``q`` (2N,) whose corrected tip ``FK(q) + r(q)`` reaches the target.

    ``solve(target)`` is the ordinary IK: the configuration (2N,) [1/m] whose model tip is
    ``target`` (3,) [m], raising :class:`UnreachableError` if there is none. Each round
    solves it for ``target - r(q)`` of the last answer; it stops when the shifted target
    moves less than ``tolerance_m``. Returns ``q`` and the corrected tip's distance from the
    target [m]. Raises :class:`UnreachableError` if a shifted target is unreachable, or if the
    rounds do not settle (the correction then bends too fast to be inverted this way).
    """
    target = np.asarray(target_m, dtype=np.float64)
    shift = np.zeros(3)
    moved = math.inf
    q = solve(target)
    for _ in range(max_rounds):
        new_shift = correction.residual_m(q)
        moved = float(np.linalg.norm(new_shift - shift))
        shift = new_shift
        if moved <= tolerance_m:
            return q, moved
        q = solve(target - shift)
    raise UnreachableError(
        f"the corrected IK did not settle in {max_rounds} rounds (the shifted target still "
        f"moves {moved * 1e3:.4f} mm a round)"
    )


def ik_configurations(
    targets_m: ArrayLike, robot: RobotDescription
) -> tuple[FloatArray, BoolArray]:
    """The ordinary IK the correction is inverted through, for a batch of tip targets.

    The N-segment IK from the straight shape with the actuators' usable travel
    (:func:`cablectl.robot.ik.solve_tip_position`, seeded): its answer is a function of the
    target alone (each target is solved on its own), so the daemon
    (:meth:`Controller.solve_tip`) and the calibration poses meet the same configurations.

    Parameters
    ----------
    targets_m : array-like, shape (B, 3)
        Tip targets [m], base frame.
    robot : RobotDescription

    Returns
    -------
    q : ndarray, shape (B, 2N)
        Curvature vectors [1/m].
    converged : ndarray of bool, shape (B,)
    """
    targets = np.atleast_2d(np.asarray(targets_m, dtype=np.float64))
    q = np.zeros((targets.shape[0], 2 * robot.segment_count))
    converged = np.zeros(targets.shape[0], dtype=bool)
    # one target at a time: the batch's seeded restarts depend on which rows need them
    for i, target in enumerate(targets):
        result = solve_tip_position(
            target[None, :], robot, tolerance_m=_IK_TOLERANCE_M, within_travel=True
        )
        q[i] = rk.arcs_to_curvatures(result.arcs[0])
        converged[i] = bool(result.converged[0])
    return q, converged


def curvature_scale_per_m(robot: RobotDescription) -> FloatArray:
    """(2N,) every segment's curvature limit, twice: what the correction divides ``q`` by."""
    return np.repeat(rk.routed_model(robot).max_curvature_per_m, 2)


def model_tips_m(q: ArrayLike, robot: RobotDescription) -> FloatArray:
    """Constant-curvature tips (..., 3) [m] of curvature vectors (..., 2N) [1/m]."""
    arcs = rk.u_to_arcs(rk.curvatures_to_u(q, robot))
    tips: FloatArray = rk.tip_transform(arcs)[..., :3, 3]
    return tips
