"""Running cablectl as a service: systemd notify/watchdog, socket activation, logging."""

from __future__ import annotations

from cablectl.service.activation import listen_fds
from cablectl.service.logging import configure_logging
from cablectl.service.sdnotify import (
    Notifier,
    notify,
    watchdog_interval,
    watchdog_ping_interval,
)

__all__ = [
    "Notifier",
    "configure_logging",
    "listen_fds",
    "notify",
    "watchdog_interval",
    "watchdog_ping_interval",
]
