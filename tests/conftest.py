"""Shared pytest helpers."""

from __future__ import annotations

import os
import shutil

import pytest

IN_CI = os.environ.get("CI", "").lower() == "true"


def require_tool(*names: str) -> None:
    """Skip the calling test when a tool is missing locally; fail in CI, where it is required."""
    missing = [n for n in names if shutil.which(n) is None]
    if not missing:
        return
    reason = (
        f"needs {', '.join(missing)} on PATH (apt-get install gcc-avr avr-libc arduino-core-avr)"
    )
    if IN_CI:
        pytest.fail(f"required in CI: {reason}")
    pytest.skip(reason)
