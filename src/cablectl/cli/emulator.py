"""``cablectl emulator``: a virtual board on a pseudo-terminal, with an optional control socket.

On start it prints one JSON line to stdout and flushes it::

    {"pty": "/dev/pts/7", "link": "/tmp/cablectl-board" | null, "control": PATH | null,
     "seed": 0, "clock": "realtime", "speed": 1.0, "boot_delay_s": 1.0,
     "backend": "model" | "firmware", "firmware": PATH.elf | null,
     "truth": "cc" | "mech", "mount": "upright" | "hanging" | "horizontal" | null,
     "boards": [{"board": 0, "pty": ..., "link": ..., "channels": 6}, ...]}

A ``--robot-file`` robot wired to several boards (``actuator.board``) gets one pty per
board, all on one robot plant and one clock: ``pty``/``link`` are board 0's, ``boards`` lists
every board's (``--link`` once per board, board 0 first; given once, board B's link is
``PATH-B``). Each board has its own clock (``[[boards]]`` ``clock_offset_us``, ``clock_ppm``).

With ``--firmware PATH.elf`` the board runs the compiled sketch (``make -C firmware`` builds
``firmware/build/cablectl.elf``) in simavr instead of the Python model of the firmware, behind
the same pty, link, control socket and physics (needs libsimavr-dev and a C compiler).

Open ``pty`` (or the stable ``link``) like the board's serial port. After a
re-plug through the control socket, another line ``{"event": "replug", "pty": ...}``
follows. Runs until SIGINT/SIGTERM, then removes the pty, the link and the socket.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import sys
from typing import Any

from cablectl.emulator.board import LinkDirection
from cablectl.emulator.control import serve_control
from cablectl.emulator.group import build_boards, needs_pins
from cablectl.emulator.mechanics import MOUNTS, MechanicsParams
from cablectl.emulator.params import (
    TRUTHS,
    ActuatorParams,
    BoardParams,
    BuildErrorParams,
    EmulatorParams,
    SensorParams,
    TruthKind,
)
from cablectl.emulator.runner import ClockMode, Emulator
from cablectl.errors import ConfigError, UsageError
from cablectl.robot.description import RobotDescription
from cablectl.service.logging import configure_logging

__all__ = [
    "add_truth_arguments",
    "mechanics_from_args",
    "params_from_args",
    "register",
    "truth_from_args",
]


def add_truth_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``--truth``, ``--mount`` and ``--tip-mass-kg`` (the emulator and the demo)."""
    p.add_argument(
        "--truth",
        choices=TRUTHS,
        default=None,
        help="what the emulated robot is: mech = the mechanical robot (rigid sections on "
        "ball joints, elastic cables with slack, gravity, joint friction; MuJoCo; the "
        "default), cc = its constant-curvature model as built (the default with --ideal)",
    )
    p.add_argument(
        "--mount",
        choices=MOUNTS,
        default="upright",
        help="with --truth mech: how the base is mounted (gravity along the base's -z, +z "
        "or -x; default upright)",
    )
    p.add_argument(
        "--tip-mass-kg",
        type=float,
        default=0.0,
        metavar="KG",
        help="with --truth mech: a payload at the tip (default 0)",
    )


def truth_from_args(args: argparse.Namespace) -> TruthKind:
    """The truth the command line asks for: ``--truth``, else mech (cc with ``--ideal``: the
    ideal robot is its own model)."""
    truth: TruthKind | None = getattr(args, "truth", None)
    if truth is not None:
        return truth
    return "cc" if getattr(args, "ideal", False) else "mech"


def mechanics_from_args(args: argparse.Namespace) -> MechanicsParams:
    """The mechanical robot's figures the command line asks for."""
    return MechanicsParams(
        mount=getattr(args, "mount", "upright"), tip_mass_kg=getattr(args, "tip_mass_kg", 0.0)
    )


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``cablectl emulator``."""
    defaults_a, defaults_s, defaults_b = ActuatorParams(), SensorParams(), BoardParams()
    p = subparsers.add_parser(
        "emulator",
        help="run a virtual board (actuators, SoftPots, robot) on a pty",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--link",
        metavar="PATH",
        action="append",
        help="keep a symlink to the pty here (like udev); once per board for a robot of "
        "several boards (given once: PATH-1, PATH-2, ... for boards 1, 2, ...)",
    )
    p.add_argument("--control", metavar="PATH", help="serve the JSON-RPC control socket here")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of all noise and of the built robot's errors (default 0)",
    )
    p.add_argument(
        "--ideal",
        action="store_true",
        help="the robot as drawn: no SoftPot offset, gain error or nonlinearity, no cable "
        "length or hole errors (default: an imperfect robot seeded by --seed)",
    )
    p.add_argument(
        "--robot-file",
        metavar="ROBOT.toml",
        help="emulate this robot description (examples/robots/): its segments, cables and "
        "one board channel per cable (default: today's two-segment, six-cable robot)",
    )
    add_truth_arguments(p)
    p.add_argument(
        "--firmware",
        metavar="PATH.elf",
        action="append",
        help="run this build of the sketch in simavr instead of the model firmware (an Uno or "
        "a Mega 2560 ELF: the MCU is taken from the ELF); once per board of a robot of several "
        "(given once: the same build on every board)",
    )
    p.add_argument(
        "--bootloader",
        choices=("none", "optiboot44", "optiboot6", "optiboot8", "stk500v2"),
        default="none",
        help="with --firmware: what the bootloader does to the reset flags (default none)",
    )
    p.add_argument(
        "--boot-delay",
        type=float,
        default=defaults_b.boot_delay_s,
        metavar="S",
        help=f"bootloader delay after a reset, s (default {defaults_b.boot_delay_s})",
    )
    clock = p.add_mutually_exclusive_group()
    clock.add_argument(
        "--realtime", action="store_const", const="realtime", dest="clock", help="(default)"
    )
    clock.add_argument(
        "--fast",
        action="store_const",
        const="fast",
        dest="clock",
        help="advance emulated time by --tick-s per loop pass, as fast as possible",
    )
    clock.add_argument(
        "--speed", type=float, metavar="X", help="paced: emulated time runs X times wall time"
    )
    p.add_argument("--tick-s", type=float, default=0.001, help="fast-clock tick (default 1 ms)")
    p.add_argument(
        "--no-reset-on-open", action="store_true", help="opening the port does not reset the board"
    )
    p.add_argument("--build-id", type=lambda s: int(s, 0), default=defaults_b.build_id)
    p.add_argument("--clock-ppm", type=float, default=0.0, help="board clock error, ppm")
    p.add_argument("--full-speed", type=float, default=defaults_a.full_speed_mm_s, metavar="MM_S")
    p.add_argument("--deadband", type=int, default=defaults_a.deadband_duty, metavar="PERMILLE")
    p.add_argument("--time-constant", type=float, default=defaults_a.time_constant_s, metavar="S")
    p.add_argument("--pull-slowdown", type=float, default=defaults_a.pull_slowdown)
    p.add_argument("--backlash", type=float, default=defaults_a.backlash_mm, metavar="MM")
    p.add_argument("--noise", type=float, default=defaults_s.noise_counts, metavar="LSB")
    p.add_argument("--nonlinearity", type=float, default=defaults_s.nonlinearity_mm, metavar="MM")
    p.add_argument("--drop-rate", type=float, default=0.0, help="per-byte loss, both ways")
    p.add_argument("--corrupt-rate", type=float, default=0.0, help="per-byte bit flips, both ways")
    p.add_argument("--log-level", default="warning", help="stderr log level (default warning)")
    p.set_defaults(handler=_run)


def params_from_args(args: argparse.Namespace) -> EmulatorParams:
    """The emulator parameters the command line asks for."""
    ideal = bool(getattr(args, "ideal", False))
    robot_file = getattr(args, "robot_file", None)
    return EmulatorParams(
        seed=args.seed,
        robot=None if robot_file is None else RobotDescription.from_toml(robot_file),
        build_errors=BuildErrorParams.none() if ideal else BuildErrorParams(),
        actuator=ActuatorParams(
            full_speed_mm_s=args.full_speed,
            deadband_duty=args.deadband,
            time_constant_s=args.time_constant,
            pull_slowdown=args.pull_slowdown,
            backlash_mm=args.backlash,
        ),
        sensor=SensorParams(
            noise_counts=args.noise, nonlinearity_mm=0.0 if ideal else args.nonlinearity
        ),
        board=BoardParams(
            build_id=args.build_id,
            boot_delay_s=args.boot_delay,
            clock_ppm=args.clock_ppm,
            reset_on_open=not args.no_reset_on_open,
        ),
        truth=truth_from_args(args),
        mechanics=mechanics_from_args(args),
    )


def _emit(line: dict[str, Any]) -> None:
    print(json.dumps(line), flush=True)


async def _serve(args: argparse.Namespace) -> int:
    params = params_from_args(args)
    if args.speed is not None:
        clock, speed = ClockMode.PACED, float(args.speed)
    else:
        clock, speed = ClockMode(args.clock or "realtime"), 1.0
    board = None
    robot = params.robot
    boards = 1 if robot is None else robot.board_count
    links: list[str | None] = list(args.link or [None])
    if len(links) == 1 and boards > 1:
        links += [None if links[0] is None else f"{links[0]}-{b}" for b in range(1, boards)]
    if len(links) != boards:
        raise UsageError(f"the robot has {boards} board(s): give --link once per board or once")
    elfs: list[str] = list(args.firmware or [])
    if elfs and len(elfs) == 1:
        elfs *= boards
    if elfs and len(elfs) != boards:
        raise UsageError(f"the robot has {boards} board(s): give --firmware once per board or once")
    group = None
    if elfs and (boards > 1 or needs_pins(robot)):
        group = build_boards(params, firmware=elfs)  # each board's sketch on the shared plant
    elif elfs:
        from cablectl.emulator.simavr import SimavrBoard  # only with --firmware: ctypes, cc

        board = SimavrBoard(elfs[0], params, powered=False, bootloader=args.bootloader)
        if board.sim.channels < params.channels:
            board.close()
            raise ConfigError(
                f"the sketch {elfs[0]} drives {board.sim.channels} channels; the robot "
                f"needs {params.channels} (a Mega 2560 build has 12: make -C firmware BOARD=mega)"
            )
    if boards > 1 or group is not None:
        emu = Emulator.group(
            params, links=links, clock=clock, speed=speed, tick_s=args.tick_s, boards=group
        )
    else:
        emu = Emulator.pty(
            params, link=links[0], clock=clock, speed=speed, tick_s=args.tick_s, board=board
        )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    path = await emu.start()
    server = None
    try:
        if args.drop_rate or args.corrupt_rate:
            emu.board.set_link_noise(
                LinkDirection.BOTH, drop_rate=args.drop_rate, corrupt_rate=args.corrupt_rate
            )
        if args.control:
            server = await serve_control(args.control, emu)
        _emit(
            {
                "pty": path,
                "link": links[0],
                "control": args.control,
                "seed": args.seed,
                "clock": clock.value,
                "speed": speed,
                "boot_delay_s": params.board.boot_delay_s,
                "backend": "firmware" if elfs else "model",
                "firmware": elfs[0] if len(set(elfs)) == 1 else (elfs or None),
                "truth": params.truth,
                "mount": params.mechanics.mount if params.truth == "mech" else None,
                "boards": [
                    {
                        "board": b,
                        "pty": e.host,
                        "link": e.link_path,
                        "channels": e.board.board_channels,
                    }
                    for b, e in enumerate(emu.boards)
                ],
            }
        )
        plugs = emu.plugs
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 0.1)
            if emu.plugs != plugs and emu.plugged:
                plugs = emu.plugs
                _emit({"event": "replug", "pty": emu.host, "link": links[0]})
    finally:
        if server is not None:
            await server.aclose()
        await emu.stop()
    return 0


def _run(args: argparse.Namespace) -> int:
    if args.tick_s <= 0 or (args.speed is not None and args.speed <= 0):
        raise UsageError("--tick-s and --speed must be > 0")
    configure_logging(level=args.log_level)  # stderr: stdout carries only the JSON lines
    try:
        return asyncio.run(_serve(args))
    except KeyboardInterrupt:  # pragma: no cover - the signal handler normally wins
        return 130
    finally:
        sys.stdout.flush()
