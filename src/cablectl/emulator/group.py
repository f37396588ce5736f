"""The boards a robot description names, on one shared robot plant.

A robot whose actuators are wired to several boards (``actuator.board``; the description's
``[[boards]]`` table says what each is: an Uno of 6 channels, a Mega 2560 of 12, a model board
of any count) is emulated as one :class:`~cablectl.emulator.plant.Plant` of all its cables
and one :class:`~cablectl.emulator.board.BoardModel` per board: its own firmware, its own
port, its own clock (``clock_offset_us``: micros() at its sketch start; ``clock_ppm``: its
rate error, added to the emulator's ``--clock-ppm``) and its own boot (each board after the
first boots :data:`BOOT_STAGGER_S` later than the one before, so the boards sample at
different instants, as independent boards do). Each board's channel ``k`` drives and reads
the cable wired to ``(board, k)``; a channel no cable uses drives nothing and reads
mid-scale.

:func:`build_boards` makes the boards; :meth:`Emulator.group
<cablectl.emulator.runner.Emulator.group>` serves them, one port each.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from cablectl.emulator.board import BoardModel, ChannelPins, PlantClock
from cablectl.emulator.params import EmulatorParams
from cablectl.emulator.plant import Plant
from cablectl.errors import UsageError
from cablectl.robot.description import RobotDescription

__all__ = ["BOOT_STAGGER_S", "board_params", "build_boards", "needs_pins"]

BOOT_STAGGER_S = 0.0017
"""Each board after the first boots this much later (a third of a 200 Hz period): the boards'
samples fall at different instants."""


def needs_pins(robot: RobotDescription | None) -> bool:
    """Whether the robot's boards are not simply one board of one channel per cable."""
    if robot is None:
        return False
    if robot.board_count > 1:
        return True
    identity = all(c.actuator.channel == i for i, c in enumerate(robot.cables))
    return not identity or robot.board_spec(0).channel_count != robot.cable_count


def board_params(params: EmulatorParams, board: int) -> EmulatorParams:
    """``params`` for board ``board`` of its robot: its build id, clock and boot."""
    robot = params.robot
    b = params.board
    if robot is None:
        return params
    spec = robot.board_spec(board)
    return replace(
        params,
        board=replace(
            b,
            build_id=(b.build_id + board) & 0xFFFF_FFFF,
            clock_ppm=b.clock_ppm + spec.clock_ppm,
            clock_start_us=(b.clock_start_us + spec.clock_offset_us) % 2**32,
            boot_delay_s=b.boot_delay_s + board * BOOT_STAGGER_S,
        ),
    )


def build_boards(
    params: EmulatorParams,
    now: float = 0.0,
    *,
    firmware: Sequence[str | os.PathLike[str]] | None = None,
    simrun: Path | None = None,
) -> list[BoardModel]:
    """One unpowered board per board of ``params.robot``, on one shared plant: the model
    firmware, or with ``firmware`` (one ELF per board) the compiled sketch in simavr."""
    robot = params.robot
    if firmware is not None and len(firmware) != (1 if robot is None else robot.board_count):
        raise UsageError("give one firmware ELF per board")
    if not needs_pins(robot) and firmware is None:
        return [BoardModel(params, now, powered=False)]
    if robot is None:
        assert firmware is not None
        from cablectl.emulator.simavr import SimavrBoard  # ctypes, a compiler: only if asked

        return [SimavrBoard(firmware[0], params, now, powered=False, simrun=simrun)]
    plant = Plant(params)
    clock = PlantClock(now)
    duties = [0] * plant.channels
    wires = {(c.actuator.board, c.actuator.channel): i for i, c in enumerate(robot.cables)}
    boards: list[BoardModel] = []
    for b in range(robot.board_count):
        channels = robot.board_spec(b).channel_count
        cable_of = [wires.get((b, k)) for k in range(channels)]
        pins = ChannelPins(plant, cable_of, duties)
        if firmware is None:
            boards.append(
                BoardModel(
                    board_params(params, b),
                    now,
                    powered=False,
                    plant=plant,
                    pins=pins,
                    plant_clock=clock,
                )
            )
            continue
        used = [c for c in cable_of if c is not None]
        if cable_of[: len(used)] != used:
            raise UsageError(
                f"board {b}: the sketch in simavr needs its cables on channels 0 … "
                f"{len(used) - 1} without a gap"
            )
        from cablectl.emulator.simavr import SimavrBoard

        boards.append(
            SimavrBoard(
                firmware[b],
                board_params(params, b),
                now,
                powered=False,
                simrun=simrun,
                plant=plant,
                pins=pins,
                plant_clock=clock,
                cables=used,
            )
        )
    return boards
