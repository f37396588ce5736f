"""Trajectories of the three-segment, nine-cable robot: arcs, tips and CSV columns of N."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cablectl.cli.run import load_trajectory_file, validate
from cablectl.daemon.config import axis_map_of
from cablectl.motion.trajectory import FollowTrajectoryParams, TrajectoryError, build_trajectory
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription

THREE = RobotDescription.from_toml(
    Path(__file__).resolve().parents[2] / "examples/robots/cablectl-3seg.toml"
)


def _params(points: list[dict[str, object]]) -> FollowTrajectoryParams:
    return FollowTrajectoryParams.model_validate({"points": points})


def test_arc_points_interpolate_on_constant_curvature_shapes() -> None:
    params = _params(
        [
            {"t_s": 0.0, "arcs": [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]},
            {"t_s": 8.0, "arcs": [[2.0, 0.5], [3.0, -1.0], [4.0, 2.0]]},
            {"t_s": 16.0, "arcs": [[1.0, 1.5], [0.0, 0.0], [2.0, 0.0]]},
        ]
    )
    amap = axis_map_of(THREE)
    traj = build_trajectory(params, geometry=THREE, axis_map=amap)
    assert traj.positions_mm.shape[1] == 9
    assert traj.space == "arc"
    assert traj.manifold_deviation_mm(THREE, amap) < 0.05
    goal = rk.lengths_to_positions_mm(
        rk.cable_lengths(np.array([[0.2, 1.0, 1.5], [0.22, 0.0, 0.0], [0.18, 2.0, 0.0]]), THREE),
        THREE,
    )
    np.testing.assert_allclose(traj.positions_mm[-1], goal, atol=1e-9)


def test_wrong_counts_name_the_point() -> None:
    params = _params(
        [
            {"t_s": 0.0, "arcs": [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]},
            {"t_s": 5.0, "arcs": [[1.0, 0.0], [1.0, 0.0]]},
        ]
    )
    with pytest.raises(TrajectoryError, match="3 segments") as info:
        build_trajectory(params, geometry=THREE, axis_map=axis_map_of(THREE))
    assert info.value.point_index == 1


def test_csv_with_nine_lengths_and_tip_points(tmp_path: Path) -> None:
    rest = (rk.routed_model(THREE).zero_lengths_m * 1e3).tolist()
    header = "t_s," + ",".join(f"lengths_mm_{i}" for i in range(1, 10))
    bent = (
        rk.cable_lengths(np.array([[0.2, 1.0, 0.0], [0.22, 1.0, 1.0], [0.18, 1.0, 2.0]]), THREE)
        * 1e3
    ).tolist()
    rows = [f"0.0,{','.join(map(str, rest))}", f"6.0,{','.join(map(str, bent))}"]
    path = tmp_path / "nine.csv"
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    params = load_trajectory_file(path)
    assert len(params["points"][1]["lengths_mm"]) == 9
    assert validate(params, 5.4, THREE).positions_mm.shape[1] == 9
    tips = tmp_path / "tips.csv"
    tips.write_text("t_s,x_m,y_m,z_m\n0.0,0.0,0.0,0.6\n8.0,0.05,-0.03,0.58\n")
    traj = validate(load_trajectory_file(tips), 5.4, THREE)
    assert traj.positions_mm.shape[1] == 9
    arcs_csv = tmp_path / "arcs.csv"
    arcs_csv.write_text(
        "t_s,kappa1_per_m,phi1_rad,kappa2_per_m,phi2_rad,kappa3_per_m,phi3_rad\n"
        "0,0,0,0,0,0,0\n9,1,0,2,1,3,2\n"
    )
    assert len(load_trajectory_file(arcs_csv)["points"][1]["arcs"]) == 3
