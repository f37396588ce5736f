"""``cablectl run`` and ``cablectl tune``: dry runs, simulation, and the daemon side with fakes."""

from __future__ import annotations

import io
import json
import math
from collections.abc import AsyncIterator, Mapping
from pathlib import Path
from typing import Any

import pytest

from cablectl.cli import main
from cablectl.cli.run import load_trajectory_file, run_on_daemon, validate
from cablectl.cli.tune import relay_from_reply
from cablectl.client import CablectlClient
from cablectl.motion.trajectory import FollowTrajectoryParams
from cablectl.motion.tune import RelayExperiment, TuneAxisParams
from cablectl.rpc import ClientContext, Dispatcher, NoParams
from cablectl.rpc.server import serve_unix

REST = [200.0, 200.0, 200.0, 420.0, 420.0, 420.0]


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def lengths_csv(tmp_path: Path, step_mm: float = 2.0, dt: float = 2.0) -> Path:
    cols = ",".join(f"lengths_mm_{i}" for i in range(1, 7))
    rows = [f"t_s,{cols}"]
    for k in range(4):
        ls = list(REST)
        ls[0] -= step_mm * (k % 2)
        rows.append(f"{k * dt}," + ",".join(str(v) for v in ls))
    return write(tmp_path, "t.csv", "\n".join(rows) + "\n")


def test_dry_run_of_a_lengths_csv_prints_the_plan(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = lengths_csv(tmp_path)
    assert main(["run", str(path), "--dry-run", "--interpolation", "linear"]) == 0
    out = capsys.readouterr().out
    assert "4 points, 6.000 s, linear interpolation in actuator space" in out
    assert main(["run", str(path), "--dry-run", "--json", "--interpolation", "linear"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["duration_s"] == 6.0
    assert plan["max_speed_mm_s"][0] == pytest.approx(1.0)  # 2 mm in 2 s
    assert plan["max_speed_mm_s"][1:] == [0.0] * 5


def test_dry_run_of_arcs_and_tip_csv_and_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    arcs = "t_s,kappa1_per_m,phi1_rad,kappa2_per_m,phi2_rad\n0,0,0,0,0\n10,2,0.5,1,0\n20,0,0,0,0\n"
    assert main(["run", str(write(tmp_path, "a.csv", arcs)), "--dry-run", "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["space"] == "arc"
    assert plan["interpolation"] == "cubic"
    tip = "t_s,x_m,y_m,z_m\n0,0,0,0.42\n15,0.03,0,0.41\n"
    assert main(["run", str(write(tmp_path, "t.csv", tip)), "--dry-run"]) == 0
    assert "2 points" in capsys.readouterr().out
    params = {"points": [{"t_s": 0, "lengths_mm": REST}, {"t_s": 5, "lengths_mm": REST}]}
    assert main(["run", str(write(tmp_path, "p.json", json.dumps(params))), "--dry-run"]) == 0


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("a.csv", "time,x_m,y_m,z_m\n0,0,0,0.4\n", "t_s column"),
        ("b.csv", "t_s,x_m,y_m\n0,0,0\n", "exactly one set of columns"),
        ("c.csv", "t_s,x_m,y_m,z_m\n0,0,zero,0.4\n", "not a number"),
        ("d.csv", "t_s,x_m,y_m,z_m\n0,0,0,0.42\n1,0,0,0.9\n", "point 1: unreachable"),
        ("e.json", '{"points": [{"t_s": "0", "tip_m": [0, 0, 0.4]}]}', "invalid trajectory"),
        ("f.json", "[1, 2]", "JSON object"),
    ],
)
def test_bad_files_are_refused_with_a_clear_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, text: str, message: str
) -> None:
    assert main(["run", str(write(tmp_path, name, text)), "--dry-run"]) == 1
    assert message in capsys.readouterr().err


def test_too_fast_file_names_the_first_bad_point(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = lengths_csv(tmp_path, step_mm=2.0, dt=0.2)  # 10 mm/s
    assert main(["run", str(path), "--dry-run"]) == 1
    err = capsys.readouterr().err
    assert "trajectory point 0: faster than the actuators" in err


class FakeTrajectoryClient:
    """A daemon that runs a trajectory instantly: three progress notes, then the report."""

    def __init__(self) -> None:
        self.params: Mapping[str, Any] | None = None

    async def follow_trajectory(self, params: Mapping[str, Any]) -> dict[str, Any]:
        self.params = params
        return {"start_board_time_us": 1_000_000, "duration_s": 6.0, "points": 4}

    async def telemetry(self, rate_hz: float) -> AsyncIterator[dict[str, Any]]:
        for k, t in enumerate((0.5, 3.0, 6.0)):
            yield {
                "board_time_us": 1_000_000 + int(t * 1e6),
                "moving": True,
                "trajectory": {
                    "elapsed_s": t,
                    "point_index": k,
                    "tracking_error_mm": [0.01 * (k + 1)] * 6,
                    "done": t >= 6.0,
                    "cancelled": False,
                },
            }

    async def wait_until_arrived(self, timeout_s: float = 60.0) -> dict[str, Any]:
        report = {
            "done": True,
            "point_index": 3,
            "point_count": 4,
            "max_abs_error_mm": [0.05] * 6,
            "rms_error_mm": [0.02] * 6,
        }
        return {"arrived": True, "status": {"trajectory": report}}


async def test_run_on_the_daemon_shows_progress_and_reports(tmp_path: Path) -> None:
    params = load_trajectory_file(lengths_csv(tmp_path), "linear")
    traj = validate(params, 5.4)
    client = FakeTrajectoryClient()
    out = io.StringIO()
    done, status = await run_on_daemon(client, params, traj.duration_s, out=out)
    assert done
    assert client.params == params
    lines = out.getvalue().splitlines()
    assert len(lines) == 3
    assert "100.0 %" in lines[-1]
    assert "worst error 0.030 mm" in lines[-1]
    assert status["trajectory"]["max_abs_error_mm"] == [0.05] * 6


def relay_trace() -> dict[str, Any]:
    """A relay run on a delayed integrator, in the shape tune_axis is assumed to return."""
    exp = RelayExperiment(setpoint_mm=75.0, relay_duty_permille=400.0, hysteresis_mm=0.1)
    x, pipe, t = 75.3, [0] * 20, 0.0
    while not exp.done:
        pipe.append(exp.step(t, x))
        x += 5.7e-3 * pipe.pop(0) * 0.001
        t += 0.001
    return exp.trace()


async def test_client_methods_against_a_served_dispatcher(tmp_path: Path) -> None:
    disp = Dispatcher()
    seen: dict[str, Any] = {}

    @disp.method("follow_trajectory")
    async def follow(params: FollowTrajectoryParams, ctx: ClientContext) -> dict[str, Any]:
        seen["follow"] = params
        return {"start_board_time_us": 5, "duration_s": params.points[-1].t_s, "points": 2}

    @disp.method("tune_axis")
    async def tune(params: TuneAxisParams, ctx: ClientContext) -> dict[str, Any]:
        seen["tune"] = params
        return relay_trace()

    @disp.method("ping")
    async def ping(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        return {}

    sock = str(tmp_path / "d.sock")
    server = await serve_unix(sock, disp)
    try:
        async with await CablectlClient.connect(sock) as client:
            params = load_trajectory_file(lengths_csv(tmp_path))
            reply = await client.follow_trajectory(params)
            assert reply["duration_s"] == 6.0
            assert seen["follow"] == FollowTrajectoryParams.model_validate(params)
            trace = await client.tune_axis(3, relay_duty_permille=400.0, hysteresis_mm=0.1)
            assert seen["tune"] == TuneAxisParams(axis=3, relay_duty_permille=400.0)
    finally:
        await server.aclose()

    class Args:
        relay_duty = 400.0
        hysteresis_mm = 0.1
        cycles = 6

    result, _ = relay_from_reply(trace, Args())  # type: ignore[arg-type]
    assert result.period_s == pytest.approx(4 * 0.02 + 4 * 0.1 / (5.7e-3 * 400.0), rel=0.02)


def test_tune_simulate_prints_gains_and_writes_the_plot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png = tmp_path / "tune.png"
    assert main(["tune", "--axis", "1", "--simulate", "--json", "--plot", str(png)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["source"] == "plant model"
    assert report["rule"] == "tyreus_luyben"
    ku = report["relay"]["ultimate_gain_permille_per_mm"]
    assert report["proposed"]["kp"] == pytest.approx(ku / 2.2)
    for which in ("default", "proposed"):
        fig = report["step_response_on_model"][which]
        assert fig["overshoot_mm"] < 0.15
        assert math.isfinite(fig["settling_time_s"])
    assert png.read_bytes()[:4] == b"\x89PNG"
    # a cable beyond the sixth (a nine-cable robot's): the plant model's axes are alike
    assert main(["tune", "--axis", "8", "--simulate", "--json", "--plot", ""]) == 0
    assert json.loads(capsys.readouterr().out)["axis"] == 8
    assert main(["tune", "--axis", "16", "--simulate"]) == 1
    assert "channel 0-15" in capsys.readouterr().err
    assert main(["tune", "--axis", "1", "--board", "1", "--simulate"]) == 1
    assert "no --board" in capsys.readouterr().err
