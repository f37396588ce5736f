"""``cablectl daemon``: run the control daemon (the systemd service's ExecStart)."""

from __future__ import annotations

import argparse
import asyncio
import sys

from cablectl.daemon.config import DaemonConfig


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``daemon`` command."""
    p = subparsers.add_parser(
        "daemon",
        help="run the control daemon",
        description="Own the board link, run the six position loops, serve the socket API.",
    )
    p.add_argument("--config", metavar="FILE", help="TOML configuration file")
    p.add_argument(
        "--port",
        metavar="PATH",
        action="append",
        help="serial port (overrides link.port); given once per board, board 0 first, for a "
        "robot wired to several boards (overrides link.ports); once with link.ports set: "
        "board 0's only",
    )
    p.add_argument("--socket", metavar="PATH", help="API socket path (overrides api.socket)")
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the effective configuration as TOML and exit",
    )
    p.set_defaults(handler=_run)


def load_config(args: argparse.Namespace) -> DaemonConfig:
    """The configuration from ``--config`` with the command-line overrides applied."""
    config = DaemonConfig.load(args.config) if args.config else DaemonConfig()
    if args.port:
        ports: list[str] = list(args.port)
        update: dict[str, object] = {"port": ports[0], "ports": None}
        if len(ports) > 1:
            update = {"port": None, "ports": tuple(ports)}
        elif config.link.ports is not None:
            # once, with a config of several boards: board 0's port, the others' kept
            update = {"port": None, "ports": (ports[0], *config.link.ports[1:])}
        config = config.model_copy(update={"link": config.link.model_copy(update=update)})
    if args.socket:
        config = config.model_copy(
            update={"api": config.api.model_copy(update={"socket": args.socket})}
        )
    return config


def _run(args: argparse.Namespace) -> int:
    from cablectl.daemon.app import run_daemon
    from cablectl.service import configure_logging

    config = load_config(args)
    if args.print_config:
        sys.stdout.write(config.to_toml())
        return 0
    configure_logging(json=config.logging.json_output, level=config.logging.level)
    asyncio.run(run_daemon(config))
    return 0
