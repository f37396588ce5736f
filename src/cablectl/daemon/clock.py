"""Where a board sample sits on the host's clock: offset estimation and sample age.

The board stamps each telemetry frame with the instant its sample was taken, on its own
microsecond clock. The host sees the frame some time later: the frame's time on the wire,
the USB or pty hop, and whatever the host was busy with. :class:`BoardClock` estimates the
offset between the two clocks as the *smallest* ``host_receive − board_time`` seen over a
sliding window (the fastest deliveries bound the transport delay from below; a backlog after
a host stall only produces larger differences and never moves the estimate), and from it
the age of any sample: ``now − (board_time + offset) + wire_time``.

The window keeps the estimate fresh against the drift of the board's crystal (±100 ppm is
100 µs over the default 1 s window). Pure code: host time is passed in.
"""

from __future__ import annotations

from collections import deque


class BoardClock:
    """Estimate of the board → host clock offset, following the board clock's drift.

    The offset is the lower envelope of ``receive time − board time``: the minimum over the
    last ``window_s``, and, once ``fit_buckets`` half-second buckets have been seen, a line
    fitted through the buckets' minima (so a board clock that runs a little fast or slow —
    the Uno's ceramic resonator is within about ±0.5 % — does not make every sample look
    older or younger as time goes on). Buckets that sit above the line (a stall, a backlog)
    are left out of the fit.

    Parameters
    ----------
    window_s
        How far back (host seconds) the plain minimum looks.
    wire_time_s
        Time one telemetry frame spends on the serial line before the host can read it
        (frame bits / baud); subtracted so that ages count from the sample instant.
    """

    def __init__(
        self,
        window_s: float = 1.0,
        wire_time_s: float = 0.0,
        *,
        bucket_s: float = 0.5,
        buckets: int = 16,
        fit_buckets: int = 4,
        recent_s: float = 0.1,
    ) -> None:
        self._window_s = window_s
        self._wire_s = wire_time_s
        self._bucket_s = bucket_s
        self._max_buckets = buckets
        self._fit_buckets = fit_buckets
        # (host time, offset) with offsets strictly increasing from the front: the front is
        # the minimum of the window (a monotonic queue: O(1) amortised per observation).
        self._queue: deque[tuple[float, float]] = deque()
        self._buckets: deque[tuple[float, float]] = deque()
        self._bucket_start: float | None = None
        self._bucket_min: tuple[float, float] | None = None
        self._line: tuple[float, float, float] | None = None  # (t0, offset at t0, slope)
        self._recent: deque[tuple[float, float]] = deque()
        self._recent_s = recent_s
        self._residual_us: float | None = None
        self._slope_se: float | None = None

    @property
    def wire_time_s(self) -> float:
        """Wire time of one telemetry frame, s (settable: the board's frame size is known
        once it identified)."""
        return self._wire_s

    @wire_time_s.setter
    def wire_time_s(self, value: float) -> None:
        self._wire_s = value

    @property
    def drift_ppm(self) -> float | None:
        """The board clock's rate against the host's, ppm (None until the line is fitted)."""
        line = self._line
        # offset = host - board grows by (1 - board rate / host rate) per host second
        return None if line is None else -line[2] * 1e6

    @property
    def drift_stderr_ppm(self) -> float | None:
        """Standard error of :attr:`drift_ppm` from the fitted buckets' scatter, ppm (None
        until fitted): a busy host or a board that lags its own clock widens it."""
        return None if self._slope_se is None else self._slope_se * 1e6

    @property
    def fit_residual_us(self) -> float | None:
        """RMS of the fitted buckets' minima about the line, µs (None until fitted): how
        tightly the fastest deliveries pin the mapping."""
        return self._residual_us

    def reset(self) -> None:
        """Forget everything (a new connection: the board's clock restarted)."""
        self._queue.clear()
        self._recent.clear()
        self._buckets.clear()
        self._bucket_start = None
        self._bucket_min = None
        self._line = None
        self._residual_us = None
        self._slope_se = None

    def observe(self, board_time_us: int, received_s: float) -> None:
        """Add one frame: its board stamp and the host time it was read."""
        offset = received_s - board_time_us * 1e-6
        q = self._queue
        while q and q[-1][1] >= offset:
            q.pop()
        q.append((received_s, offset))
        horizon = received_s - self._window_s
        while len(q) > 1 and q[0][0] < horizon:
            q.popleft()
        r = self._recent
        r.append((received_s, offset))
        while len(r) > 1 and r[0][0] < received_s - self._recent_s:
            r.popleft()
        if self._bucket_start is None:
            self._bucket_start = received_s
        if self._bucket_min is None or offset < self._bucket_min[1]:
            self._bucket_min = (received_s, offset)
        if received_s - self._bucket_start >= self._bucket_s:
            self._buckets.append(self._bucket_min)
            if len(self._buckets) > self._max_buckets:
                self._buckets.popleft()
            self._bucket_start = received_s
            self._bucket_min = None
            self._line = self._fit()
            line = self._line
            if line is not None:
                t0, base, slope = line
                below = [o - (base + slope * (t - t0)) for t, o in self._buckets]
                kept = [r for r in below if r < 0.5e-3]
                if kept:
                    self._residual_us = (sum(r * r for r in kept) / len(kept)) ** 0.5 * 1e6

    def _fit(self) -> tuple[float, float, float] | None:
        points = list(self._buckets)
        if len(points) < self._fit_buckets:
            return None
        for _ in range(3):
            n = len(points)
            t0 = points[-1][0]
            mt = sum(t - t0 for t, _ in points) / n
            mo = sum(o for _, o in points) / n
            var = sum((t - t0 - mt) ** 2 for t, _ in points)
            if var <= 0.0:
                return None
            slope = sum((t - t0 - mt) * (o - mo) for t, o in points) / var
            base = mo - slope * mt
            sse = sum((o - (base + slope * (t - t0))) ** 2 for t, o in points)
            self._slope_se = (sse / max(n - 2, 1) / var) ** 0.5
            # keep the lower envelope: drop buckets well above the line (stalls, backlogs)
            kept = [(t, o) for t, o in points if o - (base + slope * (t - t0)) < 0.5e-3]
            if len(kept) == n or len(kept) < self._fit_buckets:
                return (t0, base, slope)
            points = kept
        return (t0, base, slope)

    def _offset(self, at_s: float) -> float:
        line = self._line
        if line is None:
            return self._queue[0][1]
        t0, base, slope = line
        predicted = base + slope * (at_s - t0)
        # The freshest deliveries, carried to `at_s` along the drift, when they are lower
        # than the line: the line is the bound a backlog never lifts.
        recent = min(o + slope * (at_s - t) for t, o in self._recent)
        return min(predicted, recent)

    @property
    def offset_s(self) -> float | None:
        """The mapping in force, ``host_s = board_us * 1e-6 + offset_s`` (None before a frame)."""
        if not self._queue:
            return None
        return self._offset(self._queue[-1][0]) - self._wire_s

    def host_time_of(self, board_time_us: int) -> float | None:
        """The host time of a board instant (None before the first frame)."""
        offset = self.offset_s
        return None if offset is None else board_time_us * 1e-6 + offset

    def age_s(self, board_time_us: int, now: float) -> float:
        """How long ago, at host time ``now``, the board took this sample (0 if unknown)."""
        at = self.host_time_of(board_time_us)
        return 0.0 if at is None else now - at
