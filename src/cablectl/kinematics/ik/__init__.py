"""Inverse kinematics: actuator lengths that put the tip at a target position.

The segments are inextensible (``s_i`` fixed at the rest length), leaving four unknowns,
the curvature vectors ``(kx_i, ky_i) = kappa_i (cos phi_i, sin phi_i)``, which are smooth
through the straight shape. A position target fixes three of them; the remaining degree of
freedom is resolved toward the given current configuration (or, with ``target_direction``,
toward aiming the tip's z axis along that direction, a secondary objective that never
trades tip position).

Method, per target:

- far from the target (tip error >= 2 cm): Levenberg-Marquardt on the tip error plus stiff
  one-sided penalty rows on the cable lengths (actuator stroke and no-slack: every position
  in ``[slack_margin_m, stroke_m]``, aimed a small margin inside). The rows that count are
  those violated at the *end* of the step (a look-ahead of a few solves), so a step does
  not jump across a limit and bounce back;
- near the target: the minimum-norm Gauss-Newton step on the position plus a Newton step
  along the null vector of the 3 x 4 position Jacobian on the secondary objective (pull
  toward the current configuration or the direction error, plus the same look-ahead
  penalty). Its curvature includes the bending of the solution curve (the Hessian of the
  Lagrangian, from a central difference of the tip), which makes that part converge
  quadratically. The null-vector coefficient is boxed so the step keeps both bend angles
  ``kappa_i s_i <= max_bend_i``; every iterate is also projected onto those limits.

An attempt ends when it converges, after ``max_iterations``, or when it stops getting
nearer (a stall). Targets that do not converge from the given start are retried from the
straight shape (from where nearly every reachable target converges) and then stored seed
configurations whose tips lie nearest the target, eight restarts at most (shorter attempts; the
search stops once two restarts that ended within the limits found about the same nearest
point again, the mark of a target out of reach). A target still not reached then gets the
nearest-point search (:func:`cablectl.kinematics.ik.batch._nearest_search`): the 16
configurations of a fixed library of 16,384 (half on the bend limits, the rest pulled onto
the stroke limits) whose tips lie nearest the target start, in one batch, a plain
Levenberg-Marquardt on the tip distance plus the limit penalty that slides along active
bend limits; the nearest of their end points within the limits is the answer. That is
global enough that an independent multi-start least-squares solver finds no nearer point
(by more than 0.03 mm) on 200 random unreachable targets
(tests/kinematics/test_kin_ik_nearest.py), where the restarts alone were more than 0.1 mm
farther on 55 of them, up to 22 mm; it costs about 7–10 ms per unreachable target in a
batch, 30–40 ms for one (benchmarks/bench_kinematics.py). A result
counts as converged only if the tip error is below the tolerance and the configuration
passes :func:`~cablectl.kinematics.within_limits`, the one definition of valid. Otherwise
the result is the nearest point within the limits found. :func:`solve_ik` raises
:class:`~cablectl.errors.UnreachableError` then; :func:`solve_ik_batch` never raises and
flags such targets with ``converged = False``.

One target and a batch run the same vectorised iteration; its tip, Jacobians and cable
lengths are those of the one kinematics (:mod:`cablectl.robot.kinematics`, through
:mod:`cablectl.kinematics.ik.model`). A straight segment is reported with
``kappa = phi = 0``.
"""

from cablectl.kinematics.ik.results import IkBatchResult, IkResult
from cablectl.kinematics.ik.solve import solve_ik, solve_ik_batch

__all__ = ["IkBatchResult", "IkResult", "solve_ik", "solve_ik_batch"]
