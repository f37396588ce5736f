"""Sans-I/O control core: PID, time-optimal path moves, trajectories, calibration, 6-axis loop.

Pure code: no asyncio, no clock reads. Time is the board's, in seconds (float),
passed in by the caller; positions are in mm, duties in ‰ of full scale.
"""

from cablectl.control.axes import AxisGeometry, AxisMap, StrokeLimitError
from cablectl.control.calibration import AxisCalibration, Calibration
from cablectl.control.loop import (
    AxisMonitor,
    ControlConfig,
    ControlLoop,
    ControlStatus,
    LoopStats,
    Reference,
    StepSample,
    TargetOutOfRangeError,
    TrajectoryProgress,
)
from cablectl.control.path import MovePlan, PathMove, SampledPath
from cablectl.control.pid import PidController, PidGains
from cablectl.control.profile import ProfileLimits

__all__ = [
    "AxisCalibration",
    "AxisGeometry",
    "AxisMap",
    "AxisMonitor",
    "Calibration",
    "ControlConfig",
    "ControlLoop",
    "ControlStatus",
    "LoopStats",
    "MovePlan",
    "PathMove",
    "PidController",
    "PidGains",
    "ProfileLimits",
    "Reference",
    "SampledPath",
    "StepSample",
    "StrokeLimitError",
    "TargetOutOfRangeError",
    "TrajectoryProgress",
]
