"""The emulator built from a robot description: a nine-channel board for the 3-segment robot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from emulator_harness import AsyncHost

from cablectl.emulator import ClockMode, Emulator, EmulatorParams
from cablectl.emulator.params import RobotModel
from cablectl.emulator.truth import compute_truth
from cablectl.errors import ConfigError
from cablectl.protocol import (
    ADC_MAX,
    BoardConfig,
    Direction,
    FrameDecoder,
    Hello,
    Identify,
    MotorCommand,
    Telemetry,
)
from cablectl.robot import kinematics as rk
from cablectl.robot.description import RobotDescription

ROBOTS = Path(__file__).resolve().parents[2] / "examples" / "robots"
THREE = RobotDescription.from_toml(ROBOTS / "cablectl-3seg.toml")


def test_truth_is_the_description_kinematics() -> None:
    model = RobotModel.build(EmulatorParams.ideal(robot=THREE))
    arcs = np.array([[0.2, 2.0, 0.3], [0.22, 1.5, -1.0], [0.18, 3.0, 2.0]])
    positions = rk.lengths_to_positions_mm(rk.cable_lengths(arcs, THREE), THREE)
    truth = compute_truth(positions.tolist(), model=model)
    np.testing.assert_allclose(np.array(truth.arcs), arcs, atol=1e-9)
    np.testing.assert_allclose(truth.tip_position_m, rk.tip_transform(arcs)[:3, 3], atol=1e-12)


def test_built_robot_differs_from_the_drawing_by_its_seed() -> None:
    built = RobotModel.build(EmulatorParams(seed=3, robot=THREE))
    assert built.description is not None
    assert len(built.softpot_offset_mm) == 9
    offsets = [c.length_offset_m for c in built.description.cables]
    assert any(abs(v) > 1e-5 for v in offsets)
    assert RobotModel.build(EmulatorParams(seed=3, robot=THREE)) == built


def test_refuses_a_robot_wired_to_a_channel_its_board_lacks() -> None:
    data = THREE.model_dump()
    data["boards"] = [{"model": "uno"}]  # six channels; the nine cables use 0-8
    with pytest.raises(ConfigError, match=r"board 0 .uno, 6 channels.: its cables use channel 8"):
        RobotDescription.from_dict(data)
    data["cables"][0]["actuator"]["board"] = 2  # boards 0 and 2: a gap
    data.pop("boards")
    with pytest.raises(ConfigError, match="without a gap"):
        RobotDescription.from_dict(data)


async def test_nine_channel_board_speaks_nine_channel_frames() -> None:
    params = EmulatorParams.ideal(robot=THREE)
    async with Emulator.memory(params, clock=ClockMode.FAST) as emu:
        host = AsyncHost.on_stream(emu.host)
        host.decoder = FrameDecoder(Direction.BOARD_TO_HOST, channels=9)
        await host.wait_type(Identify)
        host.send(Hello())
        ident = await host.wait_type(Identify)
        assert ident.channel_count == 9
        host.send(BoardConfig(soft_min=(0,) * 9, soft_max=(ADC_MAX,) * 9))
        start = emu.board.plant.actuators.positions_mm
        for _ in range(100):
            tele = await host.wait_type(Telemetry, limit_s=30)
            assert len(tele.raw) == 9
            host.send(MotorCommand((0,) * 8 + (800,)))
        after = emu.board.plant.actuators.positions_mm
        assert after[8] > start[8] + 1.0  # channel 8 moved ...
        assert after[:8] == start[:8]  # ... and only it
        await host.stop()
