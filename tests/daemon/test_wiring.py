"""Cables ↔ (board, channel): the wiring of the robot descriptions, pure."""

from __future__ import annotations

from pathlib import Path

import pytest

from cablectl.daemon.wiring import Wiring, pad_config, pad_duty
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


def test_too_many_cables_for_one_sample_are_refused() -> None:
    data = _robot("cablectl-3seg.toml").model_dump()
    cable = data["cables"][0]
    data["cables"] = [*data["cables"]] + [
        {**cable, "name": f"extra{k}", "actuator": {**cable["actuator"], "board": 1, "channel": k}}
        for k in range(8)
    ]
    with pytest.raises(ConfigError, match="at most 16 cables"):
        Wiring.of(RobotDescription.model_validate(data))
