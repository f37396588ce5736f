"""A virtual cablectl board: firmware logic, actuators, SoftPots and robot, sans-I/O at its core.

* :class:`BoardModel` is the device: bytes in, bytes out, stepped with ``now``.
* :class:`Emulator` runs a :class:`BoardModel` against a
  :class:`~cablectl.transport.ByteStream` (an in-memory pair or a pty) on an
  asyncio clock: real time, paced, or as fast as possible.
"""

from cablectl.emulator.actuators import ActuatorBank, SlipFault
from cablectl.emulator.board import BoardModel, LinkDirection, LinkNoise, PowerState
from cablectl.emulator.faults import FaultKind, FaultSpec
from cablectl.emulator.firmware import BoardState, Firmware
from cablectl.emulator.params import ActuatorParams, BoardParams, EmulatorParams, SensorParams
from cablectl.emulator.plant import Plant
from cablectl.emulator.runner import ClockMode, Emulator
from cablectl.emulator.sensors import SensorMode, SoftPotBank
from cablectl.emulator.truth import Truth, compute_truth

__all__ = [
    "ActuatorBank",
    "ActuatorParams",
    "BoardModel",
    "BoardParams",
    "BoardState",
    "ClockMode",
    "Emulator",
    "EmulatorParams",
    "FaultKind",
    "FaultSpec",
    "Firmware",
    "LinkDirection",
    "LinkNoise",
    "Plant",
    "PowerState",
    "SensorMode",
    "SensorParams",
    "SlipFault",
    "SoftPotBank",
    "Truth",
    "compute_truth",
]
