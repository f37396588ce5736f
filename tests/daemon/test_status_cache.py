"""``get_status`` is built once per change of what it shows (cheap under a storm, issue 19)."""

from __future__ import annotations

from cablectl.daemon.api import STATUS_CACHE_MAX_AGE_S, StatusCache
from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.controller import Controller


def test_the_status_is_rebuilt_only_when_its_inputs_change() -> None:
    controller = Controller(DaemonConfig())
    now = [100.0]
    cache = StatusCache(controller, clock=lambda: now[0])
    first = cache.get(0)
    assert cache.get(0) is first
    assert cache.builds == 1
    controller.note_error("api", "something happened")  # an API-side change
    second = cache.get(0)
    assert cache.builds == 2
    assert second["errors"][-1]["message"] == "something happened"
    third = cache.get(3)  # a subscriber more
    assert cache.builds == 3
    assert third["subscribers"] == 3
    assert cache.get(3) is third
    now[0] += STATUS_CACHE_MAX_AGE_S * 1.5  # the errors' ages move on: built again
    assert cache.get(3) is not third
    assert cache.builds == 4
