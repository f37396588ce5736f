"""The daemon's configuration takes its robot from one description (robot_file or legacy)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from cablectl.cli.client import arc_pairs
from cablectl.cli.daemon import load_config
from cablectl.control import AxisGeometry, AxisMap
from cablectl.daemon.app import Daemon
from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.wiring import Wiring
from cablectl.errors import ConfigError, UsageError
from cablectl.kinematics import RobotGeometry, arcs_to_actuator_lengths
from cablectl.robot import kinematics as rk

ROBOTS = Path(__file__).resolve().parents[2] / "examples" / "robots"
THREE = ROBOTS / "cablectl-3seg.toml"


def test_legacy_tables_give_todays_actuator_map() -> None:
    config = DaemonConfig.from_toml("[axes]\nzero_mm = [70.0, 75.0, 75.0, 75.0, 75.0, 80.0]\n")
    robot = config.robot()
    assert (robot.segment_count, robot.cable_count) == (2, 6)
    g = RobotGeometry()
    rest = g.arrays.rest_lengths_m * 1e3
    expected = AxisMap(
        axes=tuple(
            AxisGeometry(
                rest_length_mm=float(rest[i]),
                zero_mm=z,
                sign=1,
                stroke_min_mm=2.0,
                stroke_max_mm=148.0,
            )
            for i, z in enumerate((70.0, 75.0, 75.0, 75.0, 75.0, 80.0))
        )
    )
    assert config.axis_map() == expected
    # and the description's kinematics are the geometry's
    arcs = np.array([[0.2, 3.0, 0.4], [0.22, 5.0, -2.0]])
    np.testing.assert_allclose(
        rk.cable_lengths(arcs, robot), arcs_to_actuator_lengths(arcs, g), atol=1e-12
    )


def test_robot_file_sets_the_axis_count_and_the_board_channels() -> None:
    config = DaemonConfig.from_toml(f'robot_file = "{THREE}"\n')
    assert config.axis_count == 9
    assert config.control.duty_sign == (1,) * 9
    cfg = config.board_config(config.calibration())
    assert cfg.channels() == 9
    assert len(config.axis_map().axes) == 9


def test_relative_robot_file_is_read_beside_the_config(tmp_path: Path) -> None:
    (tmp_path / "robot.toml").write_text(THREE.read_text())
    path = tmp_path / "cablectl.toml"
    path.write_text('robot_file = "robot.toml"\n')
    assert DaemonConfig.load(path).robot().name == "cablectl-3seg"


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ("[geometry]\nstroke_m = 0.15\n", "geometry"),
        ("[axes]\nsign = [1, 1, 1, 1, 1, 1]\n", "axes.sign"),
        ("[control]\nduty_sign = [1, 1, 1, 1, 1, 1]\n", "duty_sign has 6 entries"),
    ],
)
def test_a_robot_described_twice_is_a_clear_error(extra: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        DaemonConfig.from_toml(f'robot_file = "{THREE}"\n' + extra)


def test_cli_arc_takes_two_numbers_per_segment() -> None:
    assert arc_pairs([1.0, 0.5, 2.0, -1.0, 3.0, 0.0]) == [(1.0, 0.5), (2.0, -1.0), (3.0, 0.0)]
    with pytest.raises(UsageError, match="2×N"):
        arc_pairs([1.0, 0.5, 2.0])


def test_print_config_of_a_robot_file_config_loads_back(tmp_path: Path) -> None:
    config = DaemonConfig.from_toml(f'robot_file = "{THREE}"\n')
    text = config.to_toml()
    assert "[geometry]" not in text
    again = DaemonConfig.from_toml(text)
    assert again.robot() == config.robot()
    assert again.control.duty_sign == (1,) * 9
    # and the unset robot_file of a legacy config is shown as a commented line
    assert "# robot_file = ..." in DaemonConfig().to_toml()


def test_a_robot_wired_out_of_order_is_mapped_cable_by_cable() -> None:
    # ftdcr-v4's tendons sit on channels 1-9 out of their order: the daemon maps them
    config = DaemonConfig.from_toml(f'robot_file = "{ROBOTS / "ftdcr-v4.toml"}"\n')
    wiring = Wiring.of(config.robot())
    assert wiring.channels_used == (10,)
    assert [ch for _, ch in wiring.where] == [4, 3, 9, 5, 2, 8, 6, 1, 7]


TWO_UNOS = ROBOTS / "cablectl-3seg-2uno.toml"


def test_a_robot_on_two_boards_needs_a_port_for_each() -> None:
    unported = DaemonConfig.from_toml(f'robot_file = "{TWO_UNOS}"\n')  # --port may follow
    with pytest.raises(ConfigError, match=r"link.ports needs one serial device per board"):
        unported.require_ports()
    with pytest.raises(ConfigError, match=r"link.ports needs one serial device per board"):
        Daemon(unported)
    with pytest.raises(ConfigError, match=r"names 3 ports"):
        DaemonConfig.from_toml(
            f'robot_file = "{TWO_UNOS}"\n[link]\nports = ["/dev/a", "/dev/b", "/dev/c"]\n'
        )
    with pytest.raises(ConfigError, match=r"both name board 0"):
        DaemonConfig.from_toml('[link]\nport = "/dev/a"\nports = ["/dev/b"]\n')
    config = DaemonConfig.from_toml(
        f'robot_file = "{TWO_UNOS}"\n[link]\nports = ["/dev/uno-a", "/dev/uno-b"]\n'
    ).require_ports()
    assert [config.link.port_of(b) for b in (0, 1)] == ["/dev/uno-a", "/dev/uno-b"]
    text = config.to_toml()
    assert 'ports = [\n    "/dev/uno-a",' in text or 'ports = ["/dev/uno-a", "/dev/uno-b"]' in text
    assert DaemonConfig.from_toml(text).link == config.link
    # today's single port is board 0's, and a one-board robot needs nothing more
    legacy = DaemonConfig.from_toml('[link]\nport = "/dev/ttyACM0"\n')
    assert legacy.link.port_of(0) == "/dev/ttyACM0"
    assert "# ports = ..." in legacy.to_toml()


def test_cli_port_given_once_per_board(tmp_path: Path) -> None:
    path = tmp_path / "d.toml"
    path.write_text(f'robot_file = "{TWO_UNOS}"\n[link]\nports = ["/dev/x", "/dev/y"]\n')
    args = argparse.Namespace(config=str(path), port=["/dev/p0", "/dev/p1"], socket=None)
    config = load_config(args)
    assert config.link.ports == ("/dev/p0", "/dev/p1")
    # a config that names no ports, given them on the command line
    bare = tmp_path / "bare.toml"
    bare.write_text(f'robot_file = "{TWO_UNOS}"\n')
    args = argparse.Namespace(config=str(bare), port=["/dev/p0", "/dev/p1"], socket=None)
    assert load_config(args).require_ports().link.port_of(1) == "/dev/p1"
    one = load_config(argparse.Namespace(config=None, port=["/dev/ttyUSB3"], socket=None))
    assert (one.link.port, one.link.ports) == ("/dev/ttyUSB3", None)


def test_cli_port_given_once_replaces_board_0s_and_keeps_the_others(tmp_path: Path) -> None:
    path = tmp_path / "d.toml"
    path.write_text(f'robot_file = "{TWO_UNOS}"\n[link]\nports = ["/dev/x", "/dev/y"]\n')
    args = argparse.Namespace(config=str(path), port=["/dev/p0"], socket=None)
    config = load_config(args).require_ports()
    assert [config.link.port_of(b) for b in (0, 1)] == ["/dev/p0", "/dev/y"]


def test_two_boards_on_one_device_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"ports names /dev/a for more than one board"):
        DaemonConfig.from_toml(f'robot_file = "{TWO_UNOS}"\n[link]\nports = ["/dev/a", "/dev/a"]\n')
    # a udev-style symlink and the device it names are one device too
    device = tmp_path / "ttyACM0"
    device.write_text("")
    link = tmp_path / "cablectl-uno-b"
    link.symlink_to(device)
    config = DaemonConfig.from_toml(
        f'robot_file = "{TWO_UNOS}"\n[link]\nports = ["{device}", "{link}"]\n'
    )
    with pytest.raises(ConfigError, match=r"boards 0 and 1 are both on"):
        config.require_ports()
