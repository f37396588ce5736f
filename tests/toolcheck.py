"""Skip-or-fail helper for tests that need an external tool (import: ``from toolcheck import ...``).

Kept out of conftest.py: pytest rebinds ``sys.modules["conftest"]`` to whichever conftest it
loaded last, so ``from conftest import ...`` breaks once a sub-folder has its own conftest.
"""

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
    reason = f"needs {', '.join(missing)} on PATH (see .ci/run for the Debian packages)"
    if IN_CI:
        pytest.fail(f"required in CI: {reason}")
    pytest.skip(reason)
