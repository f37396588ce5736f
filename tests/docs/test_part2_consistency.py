"""protocol.md Part 2 against the daemon and itself (issue 20): states, the port rule, stops."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from cablectl.daemon.session import LinkState

ROOT = Path(__file__).resolve().parents[2]
PROTOCOL = (ROOT / "protocol.md").read_text(encoding="utf-8")
README = (ROOT / "README.md").read_text(encoding="utf-8")


def section(text: str, heading: str) -> str:
    """The text of the section that starts with ``heading`` (up to the next heading)."""
    start = text.index(heading)
    rest = text[start + len(heading) :]
    end = re.search(r"^#{1,3} ", rest, flags=re.MULTILINE)
    return rest if end is None else rest[: end.start()]


def state_list() -> set[str]:
    """The states §2.4 says ``link.state`` takes."""
    text = section(PROTOCOL, "## 2.4 `get_status`")
    sentence = text[text.index("`link.state` is one of") :].split(". ")[0]
    return set(re.findall(r"`([a-z]+)`", sentence)) - {"link"}


def test_every_state_the_daemon_reports_is_in_the_list() -> None:
    reported = {s.value for s in LinkState} | {"starting", "none"}  # controller.status
    assert reported <= state_list()


def test_silence_and_reboot_follow_one_rule_the_port_stays_open() -> None:
    for text in (section(PROTOCOL, "## 2.6 "), section(PROTOCOL, "## 2.8 ")):
        assert "on the open port" in text
    rule = section(PROTOCOL, "## 2.6 ")
    assert "closes it, reports the loss" not in rule  # the old, contradicting rule


@pytest.mark.parametrize(
    "text",
    [section(README, "## Safety"), section(PROTOCOL, "## 2.6 "), section(PROTOCOL, "## 2.8 ")],
    ids=["README Safety", "§2.6", "§2.8"],
)
def test_the_board_stop_timing_is_stated_as_r_watchdog_does(text: str) -> None:
    flat = " ".join(text.split())
    assert "after the last command" not in flat
    assert "300 ms after the last valid MOTOR" in flat
    assert "after the last byte" in flat
