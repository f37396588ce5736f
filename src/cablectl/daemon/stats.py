"""Cheap running statistics for the daemon's hot path."""

from __future__ import annotations

from array import array

import numpy as np


class LatencyRecorder:
    """The last ``capacity`` latencies (seconds) in a ring buffer; percentiles on demand.

    ``record`` costs one array store, so it can sit in the control path.
    """

    def __init__(self, capacity: int = 65536) -> None:
        self._buf = array("d", bytes(8 * capacity))
        self._capacity = capacity
        self._next = 0
        self.count = 0
        self.max_s = 0.0

    def record(self, seconds: float) -> None:
        """Add one latency."""
        self._buf[self._next] = seconds
        self._next = (self._next + 1) % self._capacity
        self.count += 1
        if seconds > self.max_s:
            self.max_s = seconds

    def values(self) -> np.ndarray:
        """The latencies held (at most ``capacity``), oldest first."""
        data = np.frombuffer(self._buf, dtype=np.float64)
        if self.count < self._capacity:
            return data[: self.count].copy()
        return np.concatenate([data[self._next :], data[: self._next]])

    def summary_us(self) -> dict[str, float | int | None]:
        """p50/p99/p99.9 over the window and the all-time maximum, microseconds."""
        values = self.values()
        if values.size == 0:
            return {"count": 0, "p50_us": None, "p99_us": None, "p999_us": None, "max_us": None}
        p50, p99, p999 = np.percentile(values, [50, 99, 99.9]) * 1e6
        return {
            "count": self.count,
            "p50_us": float(p50),
            "p99_us": float(p99),
            "p999_us": float(p999),
            "max_us": self.max_s * 1e6,
        }
