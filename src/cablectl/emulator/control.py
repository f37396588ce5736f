"""The emulator's control socket: newline-delimited JSON-RPC 2.0 (cablectl.rpc) on a Unix socket.

Methods (params → result):

* ``get_truth`` → ``{"truth": "cc"|"mech", "mount": str|null, "positions_mm": [C],
  "cable_lengths_mm": [C], "arcs": [[s, kappa, phi]×N], "tip_transform": 4×4 (m),
  "tip_position_m": [3], "tip_position_mm": [3], "section_frames_m": [4×4 (m)×D],
  "cable_tensions_n": [C]|null, "cable_slack": [C]|null, "cable_path_lengths_mm": [C]|null,
  "board_time_us": int|null, "time_s": float, "true_parameters": {...}}`` (tensions, slack
  and path lengths from the mechanical truth only)
* ``inject_fault`` :class:`~cablectl.emulator.faults.FaultSpec` (``{"kind": ..., "channel"?,
  "rate"?, "direction"?, "count"?, "loss_fraction"?, "drift_mm_s"?, "duration_s"?}``)
  → ``{"faults": active faults, "port": port info}``
* ``clear_faults`` → ``{"faults": active faults}`` (a pulled cable stays pulled: use ``replug``)
* ``unplug`` / ``replug`` → port info ``{"plugged", "pty", "link", "plugs"}``
* ``reset`` → port info (press the board's reset button: it reboots, cause EXTERNAL)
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
from cablectl.protocol import MAX_CHANNELS, ResetCause
from cablectl.rpc import ClientContext, Dispatcher, ErrorCode, NoParams, RpcServer, serve_unix

__all__ = ["SetPositions", "build_control_dispatcher", "port_info", "serve_control"]


class SetPositions(BaseModel):
    """Params of ``set_positions``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    positions_mm: list[float] = Field(
        min_length=1, max_length=MAX_CHANNELS, description="one per channel"
    )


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
        return emu.truth().as_dict()

    @dispatcher.method("inject_fault")
    async def inject_fault(params: FaultSpec, ctx: ClientContext) -> dict[str, Any]:
        await emu.inject_fault(params)
        return {"faults": emu.board.active_faults(), "port": port_info(emu)}

    @dispatcher.method("clear_faults")
    async def clear_faults(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        emu.clear_faults()
        return {"faults": emu.board.active_faults()}

    @dispatcher.method("unplug")
    async def unplug(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        await emu.unplug()
        return port_info(emu)

    @dispatcher.method("replug")
    async def replug(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        await emu.replug()
        return port_info(emu)

    @dispatcher.method("reset")
    async def reset(params: NoParams, ctx: ClientContext) -> dict[str, Any]:
        emu.board.reset(emu.now(), ResetCause.EXTERNAL)
        return port_info(emu)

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
