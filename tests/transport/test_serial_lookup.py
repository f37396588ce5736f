from __future__ import annotations

import pytest

from cablectl.errors import LinkError
from cablectl.transport.serial import PortInfo, find_board_port, list_board_ports

UNO = PortInfo("/dev/ttyACM0", 0x2341, 0x0043, "8573531", "Arduino Uno")
CLONE = PortInfo("/dev/ttyUSB3", 0x1A86, 0x7523, None, "USB2.0-Serial")
OTHER = PortInfo("/dev/ttyUSB0", 0x0403, 0x6001, "FT1", "FTDI")


def test_finds_the_one_board_by_vid_pid() -> None:
    assert find_board_port(ports=[OTHER, UNO]) == "/dev/ttyACM0"
    assert [p.device for p in list_board_ports(ports=[CLONE, OTHER, UNO])] == [
        "/dev/ttyACM0",
        "/dev/ttyUSB3",
    ]


def test_no_board_or_several_is_an_error_naming_them() -> None:
    with pytest.raises(LinkError, match="no board found"):
        find_board_port(ports=[OTHER])
    with pytest.raises(LinkError, match=r"ttyACM0.*ttyUSB3"):
        find_board_port(ports=[UNO, CLONE])
