"""The six SoftPots and the Uno's ADC: nonlinearity, noise, 10-bit quantisation, oversampling.

A reading follows the firmware: ``oversample`` 10-bit conversions of the wiper
voltage, summed, scaled by 16 and divided by the count, giving raw units of 1/16
ADC count (0 … 16368). A lost wiper contact reads 0 through the pull-down; a
wiper shorted to the supply reads full scale.
"""

from __future__ import annotations

import enum
import math
import random
from collections.abc import Sequence

import numpy as np

from cablectl.emulator.params import ADC_COUNTS_MAX, RAW_PER_COUNT, SensorParams
from cablectl.errors import UsageError
from cablectl.protocol import CHANNELS

__all__ = ["SensorMode", "SoftPotBank"]


class SensorMode(enum.StrEnum):
    """The electrical state of one SoftPot channel."""

    OK = "ok"
    OPEN = "open"  # wiper lost contact: the pull-down reads 0
    SHORT = "short"  # wiper tied to 5 V: full scale


class SoftPotBank:
    """Six SoftPots with seeded per-sensor nonlinearity and noise, mounting offset and gain.

    A SoftPot mounted ``offset`` further along its rod with gain ``gain`` sees the track
    coordinate ``offset_mm + gain × (position + offset)`` (``offset_mm`` of
    :class:`SensorParams`: where the stroke's 0 mm sits on the 200 mm track), plus the
    track's nonlinearity there.
    """

    __slots__ = (
        "_amp_matrix",
        "_amplitudes",
        "_gains",
        "_harmonics",
        "_mount_mm",
        "_np_rng",
        "_params",
        "_rng",
        "modes",
        "supply_open",
    )

    def __init__(
        self,
        params: SensorParams | None = None,
        seed: int = 0,
        *,
        mount_offsets_mm: Sequence[float] | None = None,
        gains: Sequence[float] | None = None,
        channels: int = CHANNELS,
    ) -> None:
        self._params = params or SensorParams()
        self._mount_mm = np.asarray(mount_offsets_mm or (0.0,) * channels, dtype=np.float64)
        self._gains = np.asarray(gains or (1.0,) * channels, dtype=np.float64)
        if self._mount_mm.shape != (channels,) or self._gains.shape != (channels,):
            raise UsageError(f"need {channels} mounting offsets and gains")
        self._rng = random.Random(f"softpot-noise-{seed}")
        shape_rng = random.Random(f"softpot-shape-{seed}")
        self._amplitudes = [
            self._shape(shape_rng, self._params.nonlinearity_mm) for _ in range(channels)
        ]
        self._amp_matrix = np.array(self._amplitudes)  # (6, terms)
        self._harmonics = np.pi * np.arange(1, self._params.nonlinearity_terms + 1)
        self._np_rng = np.random.default_rng(self._rng.getrandbits(64))
        self.modes: list[SensorMode] = [SensorMode.OK] * channels
        #: The hardware e-stop's normally-closed contact is open (the button is pressed): it
        #: feeds the six SoftPots, so every wiper reads 0 (protocol.md §1.5 rule 6).
        self.supply_open = False

    def _shape(self, rng: random.Random, peak_mm: float) -> tuple[float, ...]:
        """Seeded sine-series amplitudes whose sum peaks at exactly ``peak_mm``."""
        terms = self._params.nonlinearity_terms
        raw = [rng.uniform(-1.0, 1.0) / (k + 1) for k in range(terms)]
        grid = [j / 400 for j in range(401)]
        peak = max(abs(self._series(raw, u)) for u in grid)
        scale = peak_mm / peak if peak > 0 else 0.0
        return tuple(a * scale for a in raw)

    @staticmethod
    def _series(amplitudes: Sequence[float], u: float) -> float:
        return sum(a * math.sin((k + 1) * math.pi * u) for k, a in enumerate(amplitudes))

    @property
    def params(self) -> SensorParams:
        """The SoftPot figures."""
        return self._params

    def track_mm(self, channel: int, position_mm: float) -> float:
        """Where on the track the wiper sits for rod ``position_mm`` (mounting and gain)."""
        mount = float(self._mount_mm[channel])
        return self._params.offset_mm + float(self._gains[channel]) * (position_mm + mount)

    def nonlinearity_mm(self, channel: int, position_mm: float) -> float:
        """The track's deviation from linear at ``position_mm`` (what the sensor reads extra)."""
        u = self.track_mm(channel, position_mm) / self._params.active_length_mm
        return self._series(self._amplitudes[channel], min(max(u, 0.0), 1.0))

    def wiper_fraction(self, channel: int, position_mm: float) -> float:
        """Noise-free wiper voltage as a fraction of the supply (mode included)."""
        mode = self.modes[channel]
        if mode is SensorMode.OPEN or self.supply_open:
            return 0.0
        if mode is SensorMode.SHORT:
            return 1.0
        p = self._params
        seen_mm = self.track_mm(channel, position_mm) + self.nonlinearity_mm(channel, position_mm)
        return min(max(seen_mm / p.active_length_mm, 0.0), 1.0)

    def read(self, positions_mm: Sequence[float], oversample: int) -> tuple[int, ...]:
        """One reading of all six channels in raw units, as the firmware computes it."""
        if not 1 <= oversample <= 64:
            raise UsageError("oversample must be 1…64")
        p = self._params
        positions = np.asarray(positions_mm, dtype=np.float64)
        track = p.offset_mm + self._gains * (positions + self._mount_mm)
        u = np.clip(track / p.active_length_mm, 0.0, 1.0)
        seen_mm = track + (self._amp_matrix * np.sin(np.outer(u, self._harmonics))).sum(axis=1)
        fraction = np.clip(seen_mm / p.active_length_mm, 0.0, 1.0)
        for channel, mode in enumerate(self.modes):
            if mode is SensorMode.OPEN or self.supply_open:
                fraction[channel] = 0.0
            elif mode is SensorMode.SHORT:
                fraction[channel] = 1.0
        volts = np.repeat((fraction * ADC_COUNTS_MAX)[:, None], oversample, axis=1)
        if p.noise_counts > 0:
            volts += self._np_rng.normal(0.0, p.noise_counts, size=volts.shape)
        counts = np.clip(np.floor(volts + 0.5), 0, ADC_COUNTS_MAX).astype(np.int64)
        raw = counts.sum(axis=1) * RAW_PER_COUNT // oversample
        return tuple(int(r) for r in raw)
