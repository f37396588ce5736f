"""``get_status`` is built once per change of what it shows (cheap under a storm, issue 19)."""

from __future__ import annotations

import asyncio

from cablectl.daemon.api import STATUS_CACHE_MAX_AGE_S, StatusCache
from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.controller import Controller
from cablectl.daemon.rtcore import LoopDriver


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


async def test_get_status_waits_for_the_state_that_shows_the_last_event() -> None:
    """Read-your-writes (protocol.md §2.4): an event comes before the state showing it."""
    config = DaemonConfig()
    controller = Controller(config)
    to_api = controller.rt._on_message  # what the real-time process's messages reach
    core = LoopDriver(config, publish=to_api, emit=to_api)
    core._published()
    await asyncio.wait_for(controller.caught_up(), 0.1)  # nothing outstanding: at once
    core.note_error("safety", "no_progress on axis 0")  # e.g. the "started" of a trajectory
    waiting = asyncio.create_task(controller.caught_up(timeout_s=5.0))
    await asyncio.sleep(0.01)
    assert not waiting.done()  # the state before the event does not show it
    core._published()
    await asyncio.wait_for(waiting, 0.1)
    # A real-time process that went away never sends that state: the wait ends, once.
    core.note_error("safety", "again")
    await asyncio.wait_for(controller.caught_up(timeout_s=0.05), 1.0)
    await asyncio.wait_for(controller.caught_up(timeout_s=5.0), 0.1)
