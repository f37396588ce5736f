"""Running cablectl as a service: systemd notify/watchdog, logging set-up."""

from __future__ import annotations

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
    "notify",
    "watchdog_interval",
    "watchdog_ping_interval",
]
