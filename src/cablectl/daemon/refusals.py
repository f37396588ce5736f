"""Why a motion command is refused now: the one rule both daemon processes apply (pure).

The API process asks it before it spends time on a target (IK, paths), the real-time
process again when the command arrives (the state may have changed in between); both give
the same code, message and data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from cablectl.daemon.ipc import FaultInfo
from cablectl.rpc import NOT_READY, REJECTED

__all__ = ["Refusal", "motion_refusal"]


@dataclass(frozen=True, slots=True)
class Refusal:
    """A refused motion command: JSON-RPC error code, message and data."""

    code: int
    message: str
    data: Any = None


def motion_refusal(
    *,
    estopped: bool,
    fault: FaultInfo | None,
    link_ready: bool,
    link_state: str,
    rail_mask: int,
    axes: int,
) -> Refusal | None:
    """Why nothing may move now (latched estop, latched fault, link, sensor rail), or None."""
    if estopped:
        return Refusal(REJECTED, "emergency stop is latched; send reset first")
    if fault is not None:
        return Refusal(
            REJECTED,
            f"{fault.cause} fault latched on axis {fault.axis}: {fault.message}; "
            "fix it and send reset",
            {"axis": fault.axis, "cause": fault.cause},
        )
    if not link_ready:
        return Refusal(NOT_READY, f"board link is not ready (state: {link_state})")
    if rail_mask:
        bad = [i for i in range(axes) if rail_mask & (1 << i)]
        return Refusal(
            REJECTED,
            f"sensor fault latched on channel(s) {bad}; fix the wiring and send reset",
            {"channels": bad},
        )
    return None
