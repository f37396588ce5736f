"""Logging set-up for the daemon and CLIs: structlog in front, stdlib logging routed through it.

JSON lines (one object per record with ``event``, ``level``, ``timestamp``, ``logger`` and the
bound key-values) when the stream is not a terminal — what journald stores under systemd — and
a coloured console renderer on a terminal. Timestamps are ISO 8601 UTC. Logs go to stderr by
default so that a CLI's JSON output on stdout stays clean.
"""

from __future__ import annotations

import logging
import sys
from typing import Any, TextIO

import structlog
from structlog.typing import Processor

from cablectl.errors import ConfigError

_LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "warn": logging.WARNING,
    "error": logging.ERROR,
    "critical": logging.CRITICAL,
}

_HANDLER_NAME = "cablectl"


def _level_number(level: str | int) -> int:
    if isinstance(level, int):
        return level
    try:
        return _LEVELS[level.lower()]
    except KeyError:
        raise ConfigError(
            f"unknown log level {level!r}; use one of {', '.join(sorted(_LEVELS))}"
        ) from None


def _isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


class _StderrHandler(logging.StreamHandler[TextIO]):
    """A stream handler that writes to whatever ``sys.stderr`` is when a record comes.

    A handler bound to the stderr of the moment it was made goes on writing to that stream
    after it is replaced and closed (a test harness's capture, a redirected CLI), and each
    record then ends in "Logging error: I/O operation on closed file" instead of in the log.
    """

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self) -> TextIO:
        """The current ``sys.stderr``."""
        return sys.stderr

    @stream.setter
    def stream(self, _value: TextIO) -> None:
        pass


def configure_logging(
    json: bool | None = None,
    level: str | int = "info",
    *,
    stream: TextIO | None = None,
) -> None:
    """Configure structlog and the stdlib root logger (idempotent; call once at start-up).

    ``json=None`` picks JSON when ``stream`` (default: stderr) is not a TTY.
    """
    out = stream if stream is not None else sys.stderr
    use_json = not _isatty(out) if json is None else json
    level_no = _level_number(level)

    shared: list[Processor] = [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_log_level,
        structlog.stdlib.add_logger_name,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.stdlib.ExtraAdder(),
        structlog.processors.StackInfoRenderer(),
    ]
    renderer: Processor
    if use_json:
        shared_tail: list[Processor] = [
            structlog.processors.format_exc_info,
            structlog.processors.UnicodeDecoder(),
        ]
        renderer = structlog.processors.JSONRenderer(sort_keys=False)
    else:
        shared_tail = []
        renderer = structlog.dev.ConsoleRenderer(colors=_isatty(out))

    structlog.configure(
        processors=[
            structlog.stdlib.filter_by_level,
            *shared,
            structlog.stdlib.PositionalArgumentsFormatter(),
            structlog.stdlib.ProcessorFormatter.wrap_for_formatter,
        ],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=False,
    )

    formatter = structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=shared,
        processors=[
            structlog.stdlib.ProcessorFormatter.remove_processors_meta,
            *shared_tail,
            renderer,
        ],
    )
    handler: logging.StreamHandler[TextIO] = (
        logging.StreamHandler(out) if stream is not None else _StderrHandler()
    )
    handler.set_name(_HANDLER_NAME)
    handler.setFormatter(formatter)

    root = logging.getLogger()
    for old in [h for h in root.handlers if h.get_name() == _HANDLER_NAME]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level_no)
    logging.captureWarnings(True)


def get_logger(name: str | None = None, **initial_values: Any) -> Any:
    """Return a structlog logger (after :func:`configure_logging` it goes through stdlib)."""
    return structlog.get_logger(name, **initial_values)
