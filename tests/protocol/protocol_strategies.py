"""Hypothesis strategies for every message type, covering each field's full wire width."""

from __future__ import annotations

from typing import Any

from hypothesis import strategies as st

from cablectl.protocol import MESSAGE_CLASSES, Direction, Frame, Message

_WIDTH = {
    "B": st.integers(0, 0xFF),
    "H": st.integers(0, 0xFFFF),
    "I": st.integers(0, 0xFFFF_FFFF),
    "h": st.integers(-0x8000, 0x7FFF),
}


def message_of(cls: Any) -> st.SearchStrategy[Message]:
    parts: dict[str, st.SearchStrategy[Any]] = {}
    for name, code, count in cls.LAYOUT:
        value = _WIDTH[code]
        parts[name] = value if count == 1 else st.tuples(*([value] * count))
    return st.builds(cls, **parts)


def messages(direction: Direction | None = None) -> st.SearchStrategy[Message]:
    classes = [
        cls
        for kind, cls in MESSAGE_CLASSES.items()
        if direction is None or kind.direction is direction
    ]
    return st.one_of(*(message_of(cls) for cls in classes))


def frames(direction: Direction | None = None) -> st.SearchStrategy[Frame]:
    return st.builds(Frame, st.integers(0, 255), messages(direction))
