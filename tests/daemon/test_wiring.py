"""Cables ↔ (board, channel): the wiring of the robot descriptions, pure."""

from __future__ import annotations

from pathlib import Path

import pytest

from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.wiring import CableConfig, Wiring, pad_config, pad_duty
from cablectl.errors import ConfigError
from cablectl.protocol import BoardConfig, StateFlag, Telemetry
from cablectl.robot.description import RobotDescription

ROBOTS = Path(__file__).resolve().parents[2] / "examples/robots"


def _robot(name: str) -> RobotDescription:
    return RobotDescription.from_toml(ROBOTS / name)


def test_the_example_robots_wiring() -> None:
    mega = Wiring.of(_robot("cablectl-3seg-mega.toml"))
    assert (mega.boards, mega.channels_used) == (1, (9,))
    unos = Wiring.of(_robot("cablectl-3seg-2uno.toml"))
    assert (unos.boards, unos.channels_used) == (2, (6, 3))
    assert unos.cables_on(1) == ((6, 0), (7, 1), (8, 2))
    assert unos.cable_at(1, 2) == 8
    assert unos.cable_at(1, 3) is None
    assert unos.where[5][0] == 0
    assert unos.cables_on(0) == tuple((i, i) for i in range(6))


def test_board_config_takes_each_boards_cables_with_their_invert_bits() -> None:
    unos = Wiring.of(_robot("cablectl-3seg-2uno.toml"))
    config = BoardConfig(
        soft_min=tuple(100 + i for i in range(9)),
        soft_max=tuple(16000 - i for i in range(9)),
        invert_mask=0b1_0100_0001,  # cables 1, 7 and 9
    )
    first, second = unos.board_config(config, 0), unos.board_config(config, 1)
    assert first.soft_min == (100, 101, 102, 103, 104, 105)
    assert first.invert_mask == 0b000001
    assert second.soft_min == (106, 107, 108)
    assert second.soft_max == (15994, 15993, 15992)
    assert second.invert_mask == 0b101
    with pytest.raises(ConfigError):
        unos.board_config(BoardConfig(), 0)  # six values for nine cables


def test_pad_config_and_duty_leave_the_extra_channels_alone() -> None:
    config = BoardConfig(soft_min=(5,) * 3, soft_max=(900,) * 3, invert_mask=0b10)
    wide = pad_config(config, 6)
    assert wide.soft_min == (5, 5, 5, 0, 0, 0)
    assert wide.soft_max == (900, 900, 900, 16368, 16368, 16368)
    assert wide.invert_mask == 0b10
    assert wide.validation_error() is None
    assert pad_config(wide, 6) is wide
    with pytest.raises(ConfigError):
        pad_config(wide, 3)
    assert pad_duty((1, -2, 3), 6) == (1, -2, 3, 0, 0, 0)


def test_board_duty_and_merge_are_inverse_and_drop_unused_channels() -> None:
    unos = Wiring.of(_robot("cablectl-3seg-2uno.toml"))
    duty = tuple(range(-4, 5))
    assert unos.board_duty(duty, 0, 6) == duty[:6]
    assert unos.board_duty(duty, 1, 6) == (*duty[6:], 0, 0, 0)
    a = Telemetry(100, tuple(range(10, 16)), duty[:6], StateFlag.ARMED, 0b000010, 0b100000, 7)
    b = Telemetry(
        900, (20, 21, 22, 8184, 8184, 8184), (*duty[6:], 0, 0, 0), StateFlag.ARMED, 0b111100, 0, 3
    )
    merged = unos.merge([a, b], 100)
    assert merged.raw == (10, 11, 12, 13, 14, 15, 20, 21, 22)
    assert merged.duty == duty
    # board 1's rail bits on its channels 3-5 are no cable's: not monitored; channel 2 is cable 9
    assert merged.rail_mask == (1 << 1) | (1 << 8)
    assert merged.limit_mask == 1 << 5
    assert merged.state_flags == StateFlag.ARMED
    assert merged.last_motor_seq == 7
    b_unarmed = Telemetry(900, b.raw, b.duty, StateFlag.WATCHDOG, 0, 0, 3)
    flags = unos.merge([a, b_unarmed], 100).state_flags
    assert flags & StateFlag.WATCHDOG
    assert not flags & StateFlag.ARMED


def twenty_cables() -> RobotDescription:
    """Five segments of four cables each on two Megas: cables 1-12 on board 0, 13-20 on
    board 1 (more cables than one board's u16 masks hold)."""
    segments = [{"rest_length_m": 0.12, "sections": 5, "max_bend_deg": 90} for _ in range(5)]
    cables = []
    for j in range(5):
        radius = 0.05 - 0.008 * j
        for k in range(4):
            i = 4 * j + k
            cables.append(
                {
                    "name": f"c{i + 1}",
                    "ends_on_segment": j + 1,
                    "route": [
                        {"radius_m": radius, "angle_deg": 90 * k + 20 * j} for _ in range(j + 1)
                    ],
                    "actuator": {
                        "board": i // 12,
                        "channel": i % 12,
                        "zero_mm": 75.0,
                        "stroke_mm": 150.0,
                        "end_stop_margin_mm": 2.0,
                    },
                }
            )
    return RobotDescription.model_validate(
        {
            "name": "twenty-cables",
            "boards": [{"model": "mega2560"}, {"model": "mega2560"}],
            "segments": segments,
            "cables": cables,
        }
    )


def test_more_cables_than_one_boards_masks_split_over_the_boards() -> None:
    """20 cables on two boards: the cable-order CONFIG and the merged sample are not wire
    messages, each board's part is (12 and 8 channels), and cable 20's bits are bit 19."""
    robot = twenty_cables()
    wiring = Wiring.of(robot)
    assert (wiring.cables, wiring.channels_used) == (20, (12, 8))
    config = CableConfig(
        sample_rate_hz=200,
        oversample=4,
        watchdog_ms=100,
        rail_low=64,
        rail_high=16304,
        soft_min=tuple(100 + i for i in range(20)),
        soft_max=tuple(16000 - i for i in range(20)),
        invert_mask=(1 << 19) | (1 << 12) | 1,
    )
    first, second = wiring.board_config(config, 0), wiring.board_config(config, 1)
    assert first.channels() == 12
    assert second.channels() == 8
    assert second.soft_min == tuple(112 + k for k in range(8))
    assert (first.invert_mask, second.invert_mask) == (1, 0b1000_0001)
    assert first.validation_error() is None
    assert second.validation_error() is None
    a = Telemetry(5, tuple(range(12)), (0,) * 12, StateFlag.ARMED, 0b1, 0, 1)
    b = Telemetry(9, tuple(range(100, 112)), (0,) * 12, StateFlag.ARMED, 0b1000_0000, 0b1, 2)
    merged = wiring.merge([a, b], 5)
    assert merged.raw == (*range(12), *range(100, 108))
    assert merged.rail_mask == 1 | 1 << 19
    assert merged.limit_mask == 1 << 12


def test_a_daemon_config_of_twenty_cables(tmp_path: Path) -> None:
    path = tmp_path / "twenty.toml"
    twenty_cables().save_toml(path)
    config = DaemonConfig.from_toml(f'robot_file = "{path}"\n')
    assert config.axis_count == 20
    cable_order = config.board_config(config.calibration())
    assert cable_order.channels() == 20
    wiring = Wiring.of(config.robot())
    assert [wiring.board_config(cable_order, b).channels() for b in (0, 1)] == [12, 8]
