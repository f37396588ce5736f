"""The speed limit of planned motion (the ``control.profile`` configuration section).

Moves are time-optimal on the actuators' measured top speed and lag
(:mod:`cablectl.control.path`); trajectories are validated against
``max_speed_mm_s`` so that the PID keeps headroom (:mod:`cablectl.motion.trajectory`).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["ProfileLimits"]


class ProfileLimits(BaseModel):
    """Speed limit of trajectories (per axis, actuator space)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_speed_mm_s: float = Field(
        default=5.4,
        gt=0.0,
        description=(
            "Fastest a trajectory may ask any axis to move, mm/s (follow_trajectory refuses"
            " faster ones). Keep it a little below the actuators' 5.7 mm/s at full duty so"
            " the PID has headroom."
        ),
    )
    max_accel_mm_s2: float = Field(
        default=50.0,
        gt=0.0,
        description=(
            "Not used: moves are time-optimal on the actuators' measured dynamics"
            " (cablectl.control.path); kept so that configuration files naming it load."
        ),
    )
