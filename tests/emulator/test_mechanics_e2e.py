"""The daemon on the mechanical truth (fast lockstep clock): moves, get_truth, a stalled pair."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cablectl.calibration.emulated import EmulatedRig, emulated_rig
from cablectl.calibration.procedures import Robot
from cablectl.emulator import EmulatorParams
from cablectl.emulator.mechanics import MechanicsParams
from cablectl.emulator.params import TruthKind
from cablectl.robot.description import RobotDescription

ROBOT = Path(__file__).resolve().parents[2] / "examples" / "robots" / "cablectl-2seg.toml"


async def _truth(rig: EmulatedRig) -> dict[str, Any]:
    reader, writer = await asyncio.open_unix_connection(rig.control_socket)
    try:
        writer.write(b'{"jsonrpc": "2.0", "id": 1, "method": "get_truth", "params": {}}\n')
        await writer.drain()
        reply: dict[str, Any] = json.loads(await reader.readline())["result"]
        return reply
    finally:
        writer.close()
        await writer.wait_closed()


async def test_a_bend_arrives_and_get_truth_reports_shape_and_tensions() -> None:
    params = EmulatorParams.ideal(seed=5, truth="mech", mechanics=MechanicsParams())
    async with emulated_rig(params) as rig:
        await rig.client.set_arcs([(2.0, 0.0), (3.0, 1.57)])
        done = await rig.client.wait_until_arrived(120)
        assert done["arrived"], done
        await Robot(rig.client).wait_board_s(0.3)
        truth = await _truth(rig)
    assert truth["truth"] == "mech"
    assert truth["mount"] == "upright"
    frames = np.array(truth["section_frames_m"])
    assert frames.shape == (15, 4, 4)
    assert np.allclose(frames[-1], truth["tip_transform"])
    assert truth["tip_position_mm"] == pytest.approx([v * 1e3 for v in truth["tip_position_m"]])
    tensions = np.array(truth["cable_tensions_n"])
    slack = np.array(truth["cable_slack"])
    assert tensions.shape == (6,)
    assert slack.shape == (6,)
    assert np.all(tensions[~slack] > 0.0)
    assert np.all(tensions[slack] == 0.0)
    assert not slack.all()
    # the robot bent the way it was told (segment 1 towards +x, both segments together)
    assert truth["arcs"][0][1] > 1.0
    assert abs(truth["arcs"][0][2]) < 0.2
    assert truth["tip_position_m"][0] > 0.02


@pytest.mark.parametrize(("truth", "arrives"), [("cc", True), ("mech", False)])
async def test_a_robot_file_that_does_not_fit_drives_cables_against_each_other(
    tmp_path: Path, truth: TruthKind, arrives: bool
) -> None:
    # The daemon's robot file puts the straight shape of segment 1's three cables 10 mm further
    # in (their actuator zeros at 85 mm, the robot's at 75 mm): "straight" pulls all three in.
    # The constant-curvature robot just gets shorter; the real one's sections cannot, so the
    # cables stretch until the actuators stall, and the daemon stops.
    real = RobotDescription.from_toml(ROBOT)
    cables = tuple(
        c.model_copy(update={"actuator": c.actuator.model_copy(update={"zero_mm": 85.0})})
        if c.ends_on_segment == 1
        else c
        for c in real.cables
    )
    believed = RobotDescription.model_validate(
        real.model_copy(update={"cables": cables}).model_dump()
    )
    robot_file = tmp_path / "believed.toml"
    believed.save_toml(robot_file)
    params = EmulatorParams.ideal(seed=5, robot=real, truth=truth)
    async with emulated_rig(params, robot_file=str(robot_file)) as rig:
        await rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)])
        done = await rig.client.wait_until_arrived(60)
        status = await rig.client.get_status()
        state = await _truth(rig)
    assert done["arrived"] is arrives
    if arrives:
        assert status["fault"] is None
        return
    fault = status["fault"]
    assert fault is not None, status["errors"][-3:]
    assert fault["cause"] in ("stall", "no_progress")
    stall = params.actuator.stall_force_n
    assert min(state["cable_tensions_n"][:3]) > 0.7 * stall
    # they stalled well short of the 10 mm they were sent
    assert max(p - 75.0 for p in state["positions_mm"][:3]) < 8.0
