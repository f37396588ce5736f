"""Bring-up diagnostics of the daemon: ``pulse_axis`` drives one board channel open loop.

``cablectl check-wiring`` pulses each output in turn and watches which sensor moves and
which way. That needs the raw duty on one channel for a bounded time, outside the position
loops, so it is refused while a move runs, while the emergency stop is latched, without a
ready link, with a sensor fault latched, and for a duty above :data:`MAX_PULSE_DUTY_PERMILLE`.
The other channels stay at zero; the pulse ends at zero duty on every channel (and the loops
idle), after ``duration_s`` on the board's clock, or early on an emergency stop, a link loss
or a move request, which then takes over.

An output is addressed as it is wired, ``(board, channel)`` (``board`` 0 by default: on a
robot of one board, the channel is the axis as before); the robot description's actuator
maps say which cable (axis) that is, and a channel no cable is wired to is refused
(OUT_OF_RANGE). ``tune_axis`` takes its ``axis`` the same way, as a channel of ``board``.

The pulse runs in the real-time process (:class:`~cablectl.daemon.ipc.Pulse`): each sample
of the pulse gets the raw duty instead of the loops', and its result comes back as an event.
"""

from __future__ import annotations

import asyncio
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from cablectl.daemon.controller import Controller
from cablectl.daemon.ipc import Pulse, TuneAxis
from cablectl.daemon.wiring import Wiring
from cablectl.motion.tune import TuneAxisParams
from cablectl.protocol import MAX_CHANNELS
from cablectl.robot.description import RobotDescription
from cablectl.rpc import OUT_OF_RANGE, ClientContext, Dispatcher, RpcError

__all__ = [
    "MAX_PULSE_DUTY_PERMILLE",
    "MAX_PULSE_S",
    "PulseAxisParams",
    "cable_at",
    "pulse_axis",
    "register_diagnostics",
]

#: Largest duty a diagnostic pulse may use, per mille of full drive.
MAX_PULSE_DUTY_PERMILLE = 500
#: Longest diagnostic pulse, s (board time).
MAX_PULSE_S = 2.0
#: Longest wait for the motor to coast to a stop after the pulse, s (board time).
MAX_SETTLE_S = 2.0
#: Wall-clock slack over the pulse and settle times (board time) before the pulse is abandoned,
#: s: a guard against a real-time side that never answers, not a bound on the pulse (a board
#: slower than real time, the firmware in simavr on a busy machine, takes more wall time).
_WALL_SLACK_S = 30.0


class PulseAxisParams(BaseModel):
    """``pulse_axis``: raw duty on one board channel for a bounded time, then zero."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    channel: int = Field(
        ge=0, le=MAX_CHANNELS - 1, description="Output channel of the board, 0…channels − 1."
    )
    duty_permille: int = Field(
        ge=-1000, le=1000, description="Signed duty, per mille (refused above the limit)."
    )
    duration_s: float = Field(gt=0.0, le=MAX_PULSE_S, allow_inf_nan=False)
    settle_s: float = Field(default=0.3, ge=0.0, le=MAX_SETTLE_S, allow_inf_nan=False)
    board: int = Field(default=0, ge=0, le=15, description="Which board (0: the first).")


def cable_at(robot: RobotDescription, board: int, channel: int) -> int:
    """The axis (cable index) wired to ``board``'s ``channel``; OUT_OF_RANGE if none is."""
    cable = Wiring.of(robot).cable_at(board, channel)
    if cable is None:
        wired = ", ".join(
            f"{c.name} = board {c.actuator.board} channel {c.actuator.channel}"
            for c in robot.cables
        )
        raise RpcError(
            OUT_OF_RANGE,
            f"no cable of {robot.name!r} is wired to board {board} channel {channel} ({wired})",
            {"board": board, "channel": channel},
        )
    return cable


def _where(robot: RobotDescription, axis: int) -> dict[str, Any]:
    """How a reply names an axis: its index, its cable's name, board and channel."""
    cable = robot.cables[axis]
    return {
        "axis": axis,
        "cable": cable.name,
        "board": cable.actuator.board,
        "channel": cable.actuator.channel,
    }


def _check_duty(duty: int) -> None:
    if duty == 0 or abs(duty) > MAX_PULSE_DUTY_PERMILLE:
        raise RpcError(
            OUT_OF_RANGE,
            f"duty_permille must be non-zero and at most {MAX_PULSE_DUTY_PERMILLE} in size "
            f"for a diagnostic pulse, got {duty}",
            {"max_duty_permille": MAX_PULSE_DUTY_PERMILLE},
        )


async def pulse_axis(
    controller: Controller,
    channel: int,
    duty_permille: int,
    duration_s: float,
    settle_s: float = 0.3,
    *,
    board: int = 0,
) -> dict[str, Any]:
    """Drive ``board``'s ``channel`` at ``duty_permille`` for ``duration_s`` (board time),
    then zero.

    Runs in the real-time process (a ``Pulse`` command on the axis wired there); returns the
    readings (calibrated positions, mm, and raw) of every axis before the pulse and after
    ``settle_s`` of coasting, their differences per axis, the pulsed axis (its index, cable,
    board and channel), and why it ended (``"completed"``, ``"estop"``, ``"stopped"``,
    ``"link_lost"``, ``"move"``), or ``"timeout"`` if the real-time side never said.
    """
    _check_duty(duty_permille)
    robot = controller.robot
    axis = cable_at(robot, board, channel)
    controller.require_link()
    done = controller.expect_event("pulse_done")  # registered before the command goes out
    try:
        await controller.rt.request(Pulse(axis, duty_permille, duration_s, settle_s))
        deadline = duration_s + settle_s + _WALL_SLACK_S
        try:
            event = await asyncio.wait_for(asyncio.shield(done), deadline)
        except TimeoutError:
            # the real-time side never said it ended: make sure it has, whatever it was doing
            stopped = await _stop_quietly(controller)
            return {
                **_where(robot, axis),
                "duty_permille": duty_permille,
                "ended": "timeout",
                "stopped": stopped,
            }
    finally:
        controller.forget_event(done)
    return {**event.fields, **_where(robot, axis)}


async def _stop_quietly(controller: Controller) -> bool:
    """Stop every axis after a diagnostic that did not report its end; whether confirmed."""
    try:
        await controller.stop()
    except (RpcError, TimeoutError):
        return False
    return True


#: Longest a relay experiment may take before the API gives up waiting, s.
MAX_TUNE_S = 120.0


async def tune_axis(controller: Controller, params: TuneAxisParams) -> dict[str, Any]:
    """Run a relay experiment on the axis wired to ``params.board``'s channel ``params.axis``
    in the real-time process; return its trace, naming the axis (index, cable, board,
    channel)."""
    robot = controller.robot
    axis = cable_at(robot, params.board, params.axis)
    controller.require_link()
    done = controller.expect_event("tune_done")  # registered before the command goes out
    try:
        await controller.rt.request(TuneAxis(params, axis))
        try:
            event = await asyncio.wait_for(asyncio.shield(done), MAX_TUNE_S)
        except TimeoutError:
            raise await controller.stop_after_timeout(
                f"the relay experiment did not end within {MAX_TUNE_S:g} s", {"axis": axis}
            ) from None
    finally:
        controller.forget_event(done)
    return {**event.fields, **_where(robot, axis)}


def register_diagnostics(rpc: Dispatcher, controller: Controller) -> None:
    """Add the diagnostic methods (``pulse_axis``) to the daemon's dispatcher."""

    @rpc.method("pulse_axis", timeout_s=MAX_PULSE_S + MAX_SETTLE_S + 2 * _WALL_SLACK_S)
    async def pulse_axis_method(params: PulseAxisParams, ctx: ClientContext) -> dict[str, Any]:
        """Raw duty on one board channel for a bounded time, then zero (bring-up checks)."""
        return await pulse_axis(
            controller,
            params.channel,
            params.duty_permille,
            params.duration_s,
            params.settle_s,
            board=params.board,
        )

    @rpc.method("tune_axis", timeout_s=MAX_TUNE_S + 10.0)
    async def tune_axis_method(params: TuneAxisParams, ctx: ClientContext) -> dict[str, Any]:
        """Relay-feedback experiment on one axis (``cablectl tune``): the recorded trace."""
        return await tune_axis(controller, params)
