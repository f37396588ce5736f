"""Load tests/vectors/generate.py (the independent reference model) and the JSON vectors."""

from __future__ import annotations

import importlib.util
import json
import sys
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import Any

VECTORS_DIR = Path(__file__).resolve().parents[1] / "vectors"


@cache
def reference() -> ModuleType:
    """The vector generator module: spec re-statement, bitwise CRC, byte-at-a-time decoder."""
    name = "cablectl_test_vector_reference"
    spec = importlib.util.spec_from_file_location(name, VECTORS_DIR / "generate.py")
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def load(name: str) -> Any:
    return json.loads((VECTORS_DIR / name).read_text())
