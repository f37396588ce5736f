from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from cablectl.control.loop import ControlLoop
from cablectl.errors import UsageError
from cablectl.kinematics import RobotGeometry, tip_transform
from cablectl.motion.paths import (
    arc_space_path,
    arcs_from_kappa_phi,
    manifold_deviation_mm,
    measured_curvatures,
)
from cablectl.motion.simulate import ControlPlant, run_closed_loop
from cablectl.motion.trajectory import (
    FollowTrajectoryParams,
    TrajectoryError,
    build_trajectory,
    natural_cubic,
)

GEOM = RobotGeometry()


def circle_points(
    r_m: float = 0.05, z_m: float = 0.38, period_s: float = 30.0, n: int = 61
) -> list[dict[str, Any]]:
    return [
        {
            "t_s": period_s * k / (n - 1),
            "tip_m": [
                r_m * math.cos(2 * math.pi * k / (n - 1)),
                r_m * math.sin(2 * math.pi * k / (n - 1)),
                z_m,
            ],
        }
        for k in range(n)
    ]


def test_every_intermediate_shape_of_a_tip_circle_is_on_the_manifold() -> None:
    params = FollowTrajectoryParams.model_validate({"points": circle_points()})
    traj = build_trajectory(params)
    assert traj.space == "arc"
    # Every 10 ms sample between the points: backbones at their rest lengths.
    assert traj.manifold_deviation_mm(GEOM) < 1e-9
    # The points themselves are where the IK put the tip.
    for k, pt in enumerate(params.points):
        pos = traj.point_positions_mm[k]
        arcs = measured_curvatures(pos.tolist(), GEOM)
        assert tip_transform(arcs, GEOM)[:3, 3] == pytest.approx(pt.tip_m, abs=2e-6)
    # Its speeds are within the actuators' (a 50 mm circle in 30 s needs about 2.2 mm/s).
    assert 1.0 < traj.max_speed_mm_s().max() < 3.0


def test_a_trajectory_faster_than_the_actuators_is_refused_naming_the_first_bad_point() -> None:
    rest = [200.0, 200.0, 200.0, 420.0, 420.0, 420.0]
    quick = [rest[0], 210.0, 190.0, *rest[3:]]  # a bend of segment 1 (a valid shape)
    pts = [
        {"t_s": 0.0, "lengths_mm": rest},
        {"t_s": 4.0, "lengths_mm": rest},
        {"t_s": 5.0, "lengths_mm": quick},  # 10 mm in 1 s: twice the actuators' speed
        {"t_s": 9.0, "lengths_mm": quick},
    ]
    with pytest.raises(TrajectoryError, match="faster than the actuators") as info:
        build_trajectory(
            FollowTrajectoryParams.model_validate({"points": pts, "interpolation": "linear"})
        )
    assert info.value.point_index == 1
    # Within the limit at the points but not between them: the cubic spline overshoots.
    slow = [rest[0], 204.5, 195.5, *rest[3:]]
    pts2 = [
        {"t_s": 0.0, "lengths_mm": rest},
        {"t_s": 1.0, "lengths_mm": slow},
        {"t_s": 2.0, "lengths_mm": rest},
        {"t_s": 3.0, "lengths_mm": slow},
    ]
    linear = build_trajectory(
        FollowTrajectoryParams.model_validate({"points": pts2, "interpolation": "linear"})
    )
    assert linear.max_speed_mm_s().max() == pytest.approx(4.5)
    with pytest.raises(TrajectoryError, match="faster") as info:
        build_trajectory(FollowTrajectoryParams.model_validate({"points": pts2}))
    assert info.value.point_index in (0, 1, 2)


def test_out_of_stroke_and_unreachable_points_are_named() -> None:
    rest = [200.0, 200.0, 200.0, 420.0, 420.0, 420.0]
    pts = [{"t_s": 0.0, "lengths_mm": rest}, {"t_s": 100.0, "lengths_mm": [*rest[:5], 600.0]}]
    with pytest.raises(TrajectoryError, match="out of stroke") as info:
        build_trajectory(FollowTrajectoryParams.model_validate({"points": pts}))
    assert info.value.point_index == 1
    tips = [{"t_s": 0.0, "tip_m": [0.0, 0.0, 0.42]}, {"t_s": 50.0, "tip_m": [0.0, 0.0, 0.9]}]
    with pytest.raises(TrajectoryError, match="unreachable") as info:
        build_trajectory(FollowTrajectoryParams.model_validate({"points": tips}))
    assert info.value.point_index == 1
    bend = [
        {"t_s": 0.0, "arcs": [[0.0, 0.0], [0.0, 0.0]]},
        {"t_s": 60.0, "arcs": [[30.0, 0.0], [0.0, 0.0]]},
    ]
    with pytest.raises(TrajectoryError, match="bend") as info:
        build_trajectory(FollowTrajectoryParams.model_validate({"points": bend}))
    assert info.value.point_index == 1


@pytest.mark.parametrize(
    "bad",
    [
        {"points": [{"t_s": "0", "tip_m": [0, 0, 0.4]}, {"t_s": 1, "tip_m": [0, 0, 0.4]}]},
        {"points": [{"t_s": 0, "tip_m": [True, 0, 0.4]}, {"t_s": 1, "tip_m": [0, 0, 0.4]}]},
        {"points": [{"t_s": 0, "tip_m": [math.nan, 0, 0.4]}, {"t_s": 1, "tip_m": [0, 0, 0.4]}]},
        {
            "points": [
                {"t_s": 0, "tip_m": [0, 0, 0.4], "lengths_mm": [200] * 6},
                {"t_s": 1, "tip_m": [0, 0, 0.4]},
            ]
        },
        {"points": [{"t_s": 0, "tip_m": [0, 0, 0.4]}, {"t_s": 0, "tip_m": [0, 0, 0.4]}]},
        {"points": [{"t_s": 1, "tip_m": [0, 0, 0.4]}, {"t_s": 2, "tip_m": [0, 0, 0.4]}]},
        {"points": [{"t_s": 0, "tip_m": [0, 0, 0.4]}]},
        {"points": [{"t_s": 0, "arcs": [[-1, 0], [0, 0]]}, {"t_s": 1, "arcs": [[0, 0], [0, 0]]}]},
        {
            "points": [{"t_s": 0, "tip_m": [0, 0, 0.4]}, {"t_s": 1, "tip_m": [0, 0, 0.4]}],
            "interpolation": "quintic",
        },
        {
            "points": [{"t_s": 0, "tip_m": [0, 0, 0.4]}, {"t_s": 1, "tip_m": [0, 0, 0.4]}],
            "extra": 1,
        },
    ],
)
def test_params_are_strict(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        FollowTrajectoryParams.model_validate(bad)


def test_params_round_trip() -> None:
    p = FollowTrajectoryParams.model_validate(
        {"points": circle_points(n=5), "interpolation": "linear"}
    )
    again = FollowTrajectoryParams.model_validate_json(p.model_dump_json(exclude_none=True))
    assert again == p


def test_natural_cubic_reproduces_a_cubic_through_its_knots_and_a_line_exactly() -> None:
    t = np.array([0.0, 1.0, 2.5, 4.0])
    y = np.stack([2.0 * t - 1.0, t * 0.0 + 3.0], axis=1)
    tq = np.linspace(0, 4, 41)
    val, der = natural_cubic(t, y, tq)
    assert val[:, 0] == pytest.approx(2.0 * tq - 1.0)
    assert der[:, 0] == pytest.approx(np.full_like(tq, 2.0))
    rng = np.random.default_rng(3)
    yr = rng.normal(size=(4, 1))
    vr, _ = natural_cubic(t, yr, t)
    assert vr[:, 0] == pytest.approx(yr[:, 0])


def test_arc_space_path_keeps_every_sample_on_the_manifold() -> None:
    a0 = arcs_from_kappa_phi([(0.0, 0.0), (0.0, 0.0)], GEOM)
    a1 = arcs_from_kappa_phi([(4.0, 1.0), (3.0, -2.0)], GEOM)
    path = arc_space_path(a0, a1, GEOM, samples=33)
    assert path.shape == (33, 6)
    assert manifold_deviation_mm(path, GEOM).max() < 1e-9
    # The straight line in actuator space between the same ends leaves it (slightly).
    line = np.linspace(path[0], path[-1], 33)
    assert 1e-4 < manifold_deviation_mm(line, GEOM).max() < 0.05


def test_stop_cancels_a_trajectory_and_a_finished_one_is_done() -> None:
    plant = ControlPlant(start_mm=[75.0] * 6, seed=4)
    loop = ControlLoop()
    run_closed_loop(loop, plant, 0.2, start_time_s=1.0)
    traj = build_trajectory(
        FollowTrajectoryParams.model_validate({"points": circle_points(period_s=20.0)})
    )
    now = 1.2
    loop.set_target(traj.sample(0.0)[0], now - 0.005)
    run_closed_loop(loop, plant, 7.0, start_time_s=now)  # 30 mm to the circle's start
    assert not loop.moving
    now += 7.0
    loop.follow(traj, now + 0.1)
    run_closed_loop(loop, plant, 4.0, start_time_s=now)
    prog = loop.trajectory_progress()
    assert prog is not None
    assert not prog.done
    assert prog.point_index > 0
    loop.stop(now + 4.0 - 0.005)
    tr = run_closed_loop(loop, plant, 1.0, start_time_s=now + 4.0)
    prog = loop.trajectory_progress()
    assert prog is not None
    assert prog.cancelled
    assert not prog.done
    assert not loop.moving
    assert np.abs(np.diff(tr.true_mm[-50:], axis=0)).max() < 0.02  # at rest
    # Run the whole (shorter) trajectory: done once its last point is reached and settled.
    short = build_trajectory(
        FollowTrajectoryParams.model_validate({"points": circle_points(period_s=20.0, n=11)[:3]})
    )
    now += 5.0
    loop.set_target(short.sample(0.0)[0], now - 0.005)
    run_closed_loop(loop, plant, 3.0, start_time_s=now)
    now += 3.0
    loop.follow(short, now)
    run_closed_loop(loop, plant, short.duration_s + 1.0, start_time_s=now)
    prog = loop.trajectory_progress()
    assert prog is not None
    assert prog.done
    assert prog.point_index == 2
    assert max(prog.max_abs_error_mm) < 0.3
    with pytest.raises(UsageError, match="first point"):
        loop.follow(traj, now + 10.0)


@pytest.mark.parametrize("plant_kind", ["control", "emulator"])
def test_tip_circle_tracking_on_the_true_plant(plant_kind: str) -> None:
    from cablectl.motion.simulate import EmulatedPlant

    traj = build_trajectory(FollowTrajectoryParams.model_validate({"points": circle_points()}))
    start = list(traj.sample(0.0)[0])
    sim: ControlPlant | EmulatedPlant = (
        ControlPlant(start_mm=start, seed=11)
        if plant_kind == "control"
        else EmulatedPlant(start, seed=11)
    )
    loop = ControlLoop()
    run_closed_loop(loop, sim, 0.5, start_time_s=1.0)
    loop.set_target(start, 1.495)
    run_closed_loop(loop, sim, 1.0, start_time_s=1.5)
    loop.follow(traj, 2.6)
    run = run_closed_loop(loop, sim, traj.duration_s + 0.5, start_time_s=2.5)
    t = run.time_s - 2.6
    sel = (t >= 1.0) & (t <= traj.duration_s)
    ref = np.array([traj.sample(x)[0] for x in t[sel]])
    err = run.true_mm[sel] - ref  # = minus the cable-length error
    assert np.abs(err).max() < 0.3
    assert np.sqrt((err**2).mean(axis=0)).max() < 0.1
    prog = loop.trajectory_progress()
    assert prog is not None
    assert prog.done
    assert prog.point_index == prog.point_count - 1


def test_a_new_move_cancels_a_running_trajectory() -> None:
    traj = build_trajectory(FollowTrajectoryParams.model_validate({"points": circle_points()}))
    p0 = list(traj.sample(0.0)[0])
    loop = ControlLoop()
    loop.step(0.0, p0)
    loop.follow(traj, 0.0)
    t = 0.005
    for _ in range(200):
        loop.step(t, list(traj.sample(t)[0]))  # perfect axes
        t += 0.005
    st = loop.status()
    assert st.trajectory is not None
    assert st.trajectory.point_index == traj.point_index(t - 0.005)
    assert max(abs(e) for e in st.trajectory.tracking_error_mm) < 1e-9
    loop.set_target(p0, t)
    prog = loop.trajectory_progress()
    assert prog is not None
    assert prog.cancelled
    assert not prog.done
    assert loop.status().trajectory is None  # the move, not the trajectory, is running now


def test_lengths_no_shape_takes_are_refused_at_their_point() -> None:
    """The same rule as set_cable_lengths (kinematics.check_lengths), named by its point."""
    rest = [200.0, 200.0, 200.0, 420.0, 420.0, 420.0]
    slack = [203.0, 203.0, 203.0, 423.0, 423.0, 423.0]  # every cable paid out 3 mm
    pts = [
        {"t_s": 0.0, "lengths_mm": rest},
        {"t_s": 5.0, "lengths_mm": rest},
        {"t_s": 10.0, "lengths_mm": slack},
    ]
    with pytest.raises(TrajectoryError, match="inextensible") as info:
        build_trajectory(FollowTrajectoryParams.model_validate({"points": pts}))
    assert info.value.point_index == 2
    # within the backbone's tolerance (1 mm by default) the same point is accepted
    with pytest.raises(TrajectoryError):
        build_trajectory(
            FollowTrajectoryParams.model_validate({"points": pts}), arc_length_tolerance_m=2e-3
        )
    build_trajectory(
        FollowTrajectoryParams.model_validate({"points": pts}), arc_length_tolerance_m=4e-3
    )
