"""Where the true values of a calibration come from.

A reference answers two questions at one calibration point (``index``):

* :meth:`Reference.rod_positions_mm`: the actuator rod positions (one per cable), as a dial
  gauge on each rod reads them (sensor calibration);
* :meth:`Reference.tip_position_m`: the tip position in the robot's base frame, as a
  motion-capture marker reads it (model calibration).

``None`` means the reference has no value for that point (it is skipped).

References, by their command-line name (``--reference``):

* ``emulator:CONTROL_SOCKET``: the emulator's instruments, nothing a real gauge could not see:
  the true rod positions of ``get_truth`` with 0.01 mm gauge noise, its tip with 0.1 mm
  marker noise (seeded). CI and the demo use it.
* ``manual``: asks a person at the terminal (a caliper on each rod; the tip in mm).
* ``csv:FILE``: values measured by an external system, matched by point index: rows
  ``index,p1_mm,…,p6_mm`` (sensors) or ``index,x_mm,y_mm,z_mm`` (model); ``#`` comments and a
  header row are ignored, a missing index skips that point.
* ``hardstops``: no instrument; see :func:`cablectl.calibration.procedures.calibrate_hardstops`.
"""

from __future__ import annotations

import asyncio
import csv
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from cablectl.errors import ConfigError, UsageError
from cablectl.rpc import RpcClient

__all__ = [
    "GAUGE_NOISE_MM",
    "MARKER_NOISE_MM",
    "CsvReference",
    "EmulatorReference",
    "ManualReference",
    "Reference",
    "parse_reference",
]

GAUGE_NOISE_MM = 0.01
"""Standard deviation of one dial-gauge reading of the emulator reference."""
MARKER_NOISE_MM = 0.1
"""Standard deviation of one motion-capture reading (per coordinate) of the emulator reference."""


class Reference(Protocol):
    """The instrument of a calibration."""

    name: str

    async def rod_positions_mm(self, index: int, count: int = 6) -> tuple[float, ...] | None:
        """The ``count`` rod positions (one per cable) at point ``index``, mm (None: no reading)."""
        ...

    async def tip_position_m(self, index: int) -> tuple[float, float, float] | None:
        """The tip position at pose ``index`` in the base frame, m (None: no reading)."""
        ...

    async def close(self) -> None:
        """Release the instrument."""
        ...


class EmulatorReference:
    """Gauges and a marker on the emulated robot, through its control socket."""

    name = "emulator"

    def __init__(self, rpc: RpcClient, *, seed: int = 0, readings: int = 4) -> None:
        self._rpc = rpc
        self._rng = np.random.default_rng([seed, 0x6A75])
        self._readings = readings

    @classmethod
    async def connect(cls, control_socket: str, *, seed: int = 0) -> EmulatorReference:
        """Connect to the emulator's control socket."""
        return cls(await RpcClient.connect_unix(control_socket), seed=seed)

    async def _truths(self) -> list[dict[str, Any]]:
        out = []
        for _ in range(self._readings):
            out.append(await self._rpc.call("get_truth"))
        return out

    async def rod_positions_mm(self, index: int, count: int = 6) -> tuple[float, ...] | None:
        """Mean of a few gauge readings (true rod positions + gauge noise), every rod."""
        rows = np.array([t["positions_mm"] for t in await self._truths()], dtype=np.float64)
        rows += self._rng.normal(0.0, GAUGE_NOISE_MM, rows.shape)
        return tuple(float(v) for v in rows.mean(axis=0))

    async def tip_position_m(self, index: int) -> tuple[float, float, float] | None:
        """Mean of a few marker frames (true tip + marker noise)."""
        rows = np.array([t["tip_position_m"] for t in await self._truths()], dtype=np.float64)
        rows += self._rng.normal(0.0, MARKER_NOISE_MM * 1e-3, rows.shape)
        x, y, z = (float(v) for v in rows.mean(axis=0))
        return (x, y, z)

    async def close(self) -> None:
        """Close the control connection."""
        await self._rpc.close()


class ManualReference:
    """A person reads the instruments and types the values."""

    name = "manual"

    def __init__(
        self,
        ask: Callable[[str], str] = input,
        say: Callable[[str], None] = lambda s: print(s, file=sys.stderr),
    ) -> None:
        self._ask = ask
        self._say = say

    async def _numbers(self, prompt: str, count: int) -> tuple[float, ...] | None:
        while True:
            line = (await asyncio.to_thread(self._ask, prompt)).strip()
            if line in ("", "skip", "s"):
                return None
            try:
                values = tuple(float(v) for v in line.replace(",", " ").split())
            except ValueError:
                values = ()
            if len(values) == count and all(math.isfinite(v) for v in values):
                return values
            self._say(f"need {count} numbers (or 'skip'); got {line!r}")

    async def rod_positions_mm(self, index: int, count: int = 6) -> tuple[float, ...] | None:
        """Ask for the ``count`` gauge readings."""
        return await self._numbers(
            f"point {index + 1}: gauge reading of rods 1-{count}, mm (or 'skip'): ", count
        )

    async def tip_position_m(self, index: int) -> tuple[float, float, float] | None:
        """Ask for the tip position in mm."""
        v = await self._numbers(f"pose {index + 1}: tip x y z in the base frame, mm: ", 3)
        return None if v is None else (v[0] * 1e-3, v[1] * 1e-3, v[2] * 1e-3)

    async def close(self) -> None:
        """Nothing to release."""


class CsvReference:
    """Values measured elsewhere, one CSV row per point index."""

    name = "csv"

    def __init__(self, path: str | Path) -> None:
        self._rows: dict[int, tuple[float, ...]] = {}
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read reference file {path}: {exc}") from exc
        for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
            if not row or row[0].lstrip().startswith("#"):
                continue
            try:
                index = int(row[0])
                values = tuple(float(v) for v in row[1:])
            except ValueError:
                if lineno == 1:
                    continue  # a header
                raise ConfigError(f"{path}:{lineno}: not numbers: {row}") from None
            if not all(math.isfinite(v) for v in values):
                raise ConfigError(f"{path}:{lineno}: values must be finite")
            self._rows[index] = values

    def _get(self, index: int, count: int) -> tuple[float, ...] | None:
        row = self._rows.get(index)
        if row is None:
            return None
        if len(row) != count:
            raise ConfigError(f"reference row {index} has {len(row)} values, need {count}")
        return row

    async def rod_positions_mm(self, index: int, count: int = 6) -> tuple[float, ...] | None:
        """Row ``index``: ``count`` rod positions, mm."""
        return self._get(index, count)

    async def tip_position_m(self, index: int) -> tuple[float, float, float] | None:
        """Row ``index``: tip x, y, z in mm."""
        v = self._get(index, 3)
        return None if v is None else (v[0] * 1e-3, v[1] * 1e-3, v[2] * 1e-3)

    async def close(self) -> None:
        """Nothing to release."""


async def parse_reference(text: str, *, seed: int = 0) -> Reference | None:
    """The reference named on the command line; None for ``hardstops`` (no instrument)."""
    kind, _, arg = text.partition(":")
    if kind == "emulator" and arg:
        return await EmulatorReference.connect(arg, seed=seed)
    if kind == "manual" and not arg:
        return ManualReference()
    if kind == "csv" and arg:
        return CsvReference(arg)
    if kind == "hardstops" and not arg:
        return None
    raise UsageError(
        f"unknown reference {text!r}: use emulator:CONTROL_SOCKET, manual, csv:FILE or hardstops"
    )
