"""``cablectl foxglove``: serve the robot to Foxglove (3-D view, plots, service buttons)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import sys

from cablectl.cli._viz_common import add_feed_options, on_signals, require_viz, socket_of


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``foxglove`` command."""
    p = subparsers.add_parser(
        "foxglove",
        help="Foxglove WebSocket bridge: live 3-D view, plots, service calls",
        description=(
            "Serve the Foxglove WebSocket protocol: transform trees, the 3-D scene, telemetry "
            "and status, and the services set_cable_lengths, set_arcs, set_tip, stop, estop, "
            "reset. A client of the daemon's socket API, in its own process. The protocol has "
            "no authentication: keep the default loopback address unless the network is yours."
        ),
    )
    add_feed_options(p, telemetry_hz=100.0, scene_hz=20.0)
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (default 8765)")
    p.add_argument(
        "--record",
        metavar="FILE.mcap",
        help="also record every channel into this MCAP file (one daemon subscription for both)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace the --record file")
    p.add_argument(
        "--truth-socket",
        metavar="PATH",
        help="an emulator's control socket (cablectl emulator --control PATH): draw the "
        "robot's true shape (get_truth) beside the measured one",
    )
    p.add_argument(
        "--print-layout",
        action="store_true",
        help="print the Foxglove layout (3-D view, plots, service buttons) to import, and exit",
    )
    p.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    if args.print_layout:
        from importlib import resources

        sys.stdout.write(resources.files("cablectl.viz").joinpath("layout.json").read_text("utf-8"))
        return 0
    require_viz()
    from cablectl.service import configure_logging
    from cablectl.viz.bridge import Bridge, is_loopback

    configure_logging(level="info")
    if not 0 <= args.port <= 65535:
        print("cablectl: error: --port must be 0..65535", file=sys.stderr)
        return 2
    if not is_loopback(args.host):
        print(
            f"cablectl: warning: serving on {args.host}: the Foxglove protocol has no "
            "authentication; anyone who can reach this port can move and stop the robot",
            file=sys.stderr,
        )

    async def main() -> None:
        bridge = Bridge(
            socket_of(args),
            host=args.host,
            port=args.port,
            telemetry_hz=args.telemetry_hz,
            scene_hz=args.scene_hz,
            status_hz=args.status_hz,
            record=args.record,
            overwrite=args.overwrite,
            truth_socket=args.truth_socket,
        )
        try:
            bridge.start_server()
            task = asyncio.create_task(bridge.run())

            def cancel() -> None:
                task.cancel()

            on_signals(asyncio.get_running_loop(), cancel)  # before the line saying we listen
            print(f"foxglove bridge on ws://{args.host}:{bridge.port}", flush=True)
            with contextlib.suppress(asyncio.CancelledError):
                await task
        finally:
            bridge.close()  # also when cancelled before run() began

    asyncio.run(main())
    return 0
