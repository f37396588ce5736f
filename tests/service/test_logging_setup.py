"""configure_logging: JSON lines for journald, console on a terminal, stdlib routed through."""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator
from datetime import datetime, timedelta

import pytest
import structlog

from cablectl.errors import ConfigError
from cablectl.service.logging import configure_logging


class FakeTty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        yield
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)
        structlog.reset_defaults()


def _records(buf: io.StringIO) -> list[dict[str, object]]:
    return [json.loads(line) for line in buf.getvalue().splitlines()]


def test_json_lines_from_structlog_and_stdlib() -> None:
    buf = io.StringIO()  # not a TTY -> JSON by default
    configure_logging(stream=buf, level="info")
    structlog.get_logger("cablectl.test").info("link up", port="/dev/ttyACM0", baud=115200)
    logging.getLogger("some.library").warning("disk %s%% full", 93)
    structlog.get_logger("cablectl.test").debug("hidden at info")
    try:
        raise ValueError("bad frame")
    except ValueError:
        logging.getLogger("some.library").exception("decode failed")
    records = _records(buf)
    assert [r["event"] for r in records] == ["link up", "disk 93% full", "decode failed"]
    first = records[0]
    assert first["level"] == "info"
    assert first["logger"] == "cablectl.test"
    assert (first["port"], first["baud"]) == ("/dev/ttyACM0", 115200)
    assert records[1]["level"] == "warning"
    assert "ValueError: bad frame" in str(records[2]["exception"])
    for r in records:
        stamp = datetime.fromisoformat(str(r["timestamp"]).replace("Z", "+00:00"))
        assert stamp.utcoffset() == timedelta(0)


def test_console_on_a_terminal() -> None:
    tty = FakeTty()
    configure_logging(stream=tty)
    structlog.get_logger("c").info("hello", answer=42)
    text = tty.getvalue()
    assert "hello" in text
    assert "answer" in text
    with pytest.raises(json.JSONDecodeError):
        json.loads(text.splitlines()[0])


def test_explicit_json_on_a_terminal_and_level() -> None:
    tty = FakeTty()
    configure_logging(json=True, level="debug", stream=tty)
    structlog.get_logger("c").debug("visible")
    assert _records(tty)[0]["level"] == "debug"


def test_reconfiguring_replaces_the_handler() -> None:
    first, second = io.StringIO(), io.StringIO()
    configure_logging(stream=first)
    configure_logging(stream=second, level="warning")
    logging.getLogger("x").warning("once")
    logging.getLogger("x").info("filtered")
    assert first.getvalue() == ""
    assert [r["event"] for r in _records(second)] == ["once"]


def test_unknown_level() -> None:
    with pytest.raises(ConfigError, match="log level"):
        configure_logging(level="loud", stream=io.StringIO())


def test_the_default_stream_is_stderr_when_the_record_comes(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # A harness (pytest's capture, a redirected CLI) replaces and closes sys.stderr after
    # set-up; records must reach the stderr of their moment, not the closed one.
    first = io.StringIO()
    monkeypatch.setattr("sys.stderr", first)
    configure_logging(json=True)
    first.close()
    second = io.StringIO()
    monkeypatch.setattr("sys.stderr", second)
    structlog.get_logger("c").info("after the swap")
    assert [r["event"] for r in _records(second)] == ["after the swap"]
