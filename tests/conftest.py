"""Shared pytest set-up. Helpers live in importable modules (e.g. ``toolcheck``), not here.

Two tiers: ``pytest`` runs the quick one (the edit-and-test loop: every module, unit to
end-to-end, in about a minute on 2 cores), ``pytest --full`` adds the tests marked ``slow``
(long motion on the board's clock, the fault campaign, the calibration run, the daemon's
end-to-end suite again on the compiled firmware in simavr). CI runs ``--full``.
"""

from __future__ import annotations

import os

import pytest


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: one worker more than CPUs (the end-to-end tests wait on emulated time)."""
    return (os.cpu_count() or 1) + 1


def pytest_addoption(parser: pytest.Parser) -> None:
    """``--full``: run the slow tier too."""
    parser.addoption(
        "--full",
        action="store_true",
        default=False,
        help="also run the tests marked slow (CI does)",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Without ``--full``, deselect the slow tier (reported as deselected, not skipped)."""
    if config.getoption("--full") or config.getoption("-m"):
        return
    slow = [item for item in items if item.get_closest_marker("slow") is not None]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [item for item in items if item.get_closest_marker("slow") is None]
