"""The emulator's control socket: newline-delimited JSON-RPC 2.0 (cablectl.rpc) on a Unix socket.

Methods (params → result):

* ``get_truth`` → ``{"truth": "cc"|"mech", "mount": str|null, "positions_mm": [C],
  "cable_lengths_mm": [C], "arcs": [[s, kappa, phi]×N], "tip_transform": 4×4 (m),
  "tip_position_m": [3], "tip_position_mm": [3], "section_frames_m": [4×4 (m)×D],
  "cable_tensions_n": [C]|null, "cable_slack": [C]|null, "cable_path_lengths_mm": [C]|null,
  "board_time_us": int|null, "time_s": float, "true_parameters": {...},
  "boards": [{"board", "board_time_us", "clock_ppm", "clock_start_us", "channel_count",
  "pty", "link"}]}`` (tensions, slack and path lengths from the mechanical truth only;
  ``boards``: every board's clock at the same true instant)
* ``inject_fault`` :class:`~cablectl.emulator.faults.FaultSpec` (``{"kind": ..., "channel"?,
  "rate"?, "direction"?, "count"?, "loss_fraction"?, "drift_mm_s"?, "duration_s"?}``)
  → ``{"faults": active faults, "port": port info}``
* ``clear_faults`` → ``{"faults": active faults}`` (a pulled cable stays pulled: use ``replug``)
* ``unplug`` / ``replug`` ``{"board"?: B}`` → port info ``{"plugged", "pty", "link", "plugs"}``
* ``reset`` ``{"board"?: B}`` → port info (press the board's reset button: it reboots, cause
  EXTERNAL)
* ``set_positions`` ``{"positions_mm": [C]}`` → truth (teleport the rods, for test set-up)
* ``get_stats`` → board, decoder and link counters (see :meth:`BoardModel.stats`)
"""

from __future__ import annotations

import os
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from cablectl.emulator.faults import FaultSpec
from cablectl.emulator.runner import Emulator
from cablectl.errors import UsageError
from cablectl.protocol import ResetCause
from cablectl.rpc import ClientContext, Dispatcher, ErrorCode, NoParams, RpcServer, serve_unix

__all__ = [
    "BoardParam",
    "SetPositions",
    "board_info",
    "build_control_dispatcher",
    "port_info",
    "serve_control",
]


class BoardParam(BaseModel):
    """Params of ``unplug``/``replug``/``reset``: which board (default 0)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    board: int = Field(default=0, ge=0, le=15)


def _board(emu: Emulator[Any], board: int) -> Emulator[Any]:
    boards = emu.boards
    if board >= len(boards):
        raise UsageError(f"board {board}: the robot has {len(boards)} board(s)")
    return boards[board]


def board_info(emu: Emulator[Any]) -> list[dict[str, Any]]:
    """Every board: its clock now (all at one true instant), clock parameters and port."""
    times = emu.board_times_us()
    out = []
    for b, (e, t) in enumerate(zip(emu.boards, times, strict=True)):
        host: Any = e.host if e.plugged else None
        out.append(
            {
                "board": b,
                "board_time_us": t,
                "clock_ppm": e.params.board.clock_ppm,
                "clock_start_us": e.params.board.clock_start_us,
                "channel_count": e.board.board_channels,
                "pty": host if isinstance(host, str) else None,
                "link": e.link_path,
            }
        )
    return out


class SetPositions(BaseModel):
    """Params of ``set_positions``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    positions_mm: list[float] = Field(min_length=1, max_length=64, description="one per cable")


def port_info(emu: Emulator[Any]) -> dict[str, Any]:
    """Where the host finds the board now."""
    host: Any = emu.host if emu.plugged else None
    return {
        "plugged": emu.plugged,
        "pty": host if isinstance(host, str) else None,
        "link": emu.link_path,
        "plugs": emu.plugs,
    }


def build_control_dispatcher(emu: Emulator[Any]) -> Dispatcher:
    """The control methods bound to ``emu``."""
    dispatcher = Dispatcher(default_timeout_s=10.0)
    dispatcher.map_exception(UsageError, ErrorCode.INVALID_PARAMS)

    @dispatcher.method("get_truth")
    async def get_truth(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        result = emu.truth().as_dict()
        result["boards"] = board_info(emu)
        return result

    @dispatcher.method("inject_fault")
    async def inject_fault(params: FaultSpec, ctx: ClientContext) -> dict[str, Any]:
        await emu.inject_fault(params)
        return {"faults": emu.board.active_faults(), "port": port_info(emu)}

    @dispatcher.method("clear_faults")
    async def clear_faults(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        emu.clear_faults()
        return {"faults": emu.board.active_faults()}

    @dispatcher.method("unplug")
    async def unplug(params: BoardParam, ctx: ClientContext) -> dict[str, Any]:
        board = _board(emu, params.board)
        await board.unplug()
        return port_info(board)

    @dispatcher.method("replug")
    async def replug(params: BoardParam, ctx: ClientContext) -> dict[str, Any]:
        board = _board(emu, params.board)
        await board.replug()
        return port_info(board)

    @dispatcher.method("reset")
    async def reset(params: BoardParam, ctx: ClientContext) -> dict[str, Any]:
        board = _board(emu, params.board)
        board.board.reset(emu.now(), ResetCause.EXTERNAL)
        return port_info(board)

    @dispatcher.method("set_positions")
    async def set_positions(params: SetPositions, ctx: ClientContext) -> dict[str, Any]:
        emu.board.set_positions_mm(params.positions_mm, emu.now())
        return emu.truth().as_dict()

    @dispatcher.method("get_stats")
    async def get_stats(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        return emu.stats()

    return dispatcher


async def serve_control(path: str | os.PathLike[str], emu: Emulator[Any]) -> RpcServer:
    """Serve the control methods of ``emu`` on a Unix socket at ``path`` (mode 0600)."""
    return await serve_unix(path, build_control_dispatcher(emu), mode=0o600)
