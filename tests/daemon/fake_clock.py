"""A host clock the test sets, for the link and board-set tests (no real time passes)."""

from __future__ import annotations

import asyncio


class FakeClock:
    """Host time the test sets: the code under test reads exactly ``t`` whenever it looks."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t

    async def run_for(self, seconds: float, step_s: float = 0.005) -> None:
        """Let ``seconds`` of host time pass in small steps (no stall), yielding meanwhile."""
        end = self.t + seconds
        while self.t < end:
            self.t = min(end, self.t + step_s)
            await asyncio.sleep(0.001)
