"""``cablectl record``: the viewers' channels into an MCAP file, readable even if killed.

The recorder is an API client like the bridge (:mod:`cablectl.viz.feed`). It writes through
foxglove-sdk's MCAP writer with small chunks (64 KiB before compression) and finishes the
current chunk and flushes the file every ``flush_interval_s`` (1 s): a recorder killed with
SIGKILL leaves a file without its summary section, whose every complete chunk — all but at
most the last second — reads back with a streaming reader (:func:`cablectl.viz.plots.
read_recording` does, and so does ``mcap``'s ``StreamReader``). A normal end (duration
reached, SIGINT, SIGTERM) closes the file with its summary and index.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from cablectl import __version__
from cablectl.errors import UsageError
from cablectl.kinematics import RobotGeometry
from cablectl.robot.description import RobotDescription
from cablectl.viz.channels import VizChannels
from cablectl.viz.feed import DaemonFeed

__all__ = ["DEFAULT_CHUNK_BYTES", "McapSink", "Recorder", "RecordingSummary"]

DEFAULT_CHUNK_BYTES = 64 * 1024


@dataclass(frozen=True, slots=True)
class RecordingSummary:
    """What a finished recording holds."""

    path: str
    duration_s: float
    messages: dict[str, int]


class McapSink:
    """An MCAP file on a foxglove ``Context``: small chunks, finished and flushed periodically.

    Every channel of the context is written to it; the bridge attaches one to its own context
    for ``cablectl foxglove --record`` (one daemon subscription for both).
    """

    def __init__(
        self,
        path: str | Path,
        context: foxglove.Context,
        *,
        overwrite: bool = False,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        flush_interval_s: float = 1.0,
    ) -> None:
        if not flush_interval_s > 0.0:
            raise UsageError("the flush interval must be > 0 s")
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise UsageError(f"{self.path} exists; choose another file (or remove it)")
        self.flush_interval_s = flush_interval_s
        options = MCAPWriteOptions(
            compression=MCAPCompression.Zstd, chunk_size=chunk_bytes, profile="cablectl"
        )
        try:
            self._writer: foxglove.MCAPWriter | None = foxglove.open_mcap(
                self.path, allow_overwrite=overwrite, context=context, writer_options=options
            )
        except (OSError, RuntimeError) as exc:
            raise UsageError(f"cannot write {self.path}: {exc}") from exc
        self._metadata_written = False

    def write_metadata_once(
        self,
        geometry: RobotDescription,
        info: Mapping[str, str],
        legacy_geometry: RobotGeometry | None = None,
    ) -> None:
        """Record the robot description (``robot``; today's ``geometry`` table beside it when
        given) and ``info`` (version, socket, rates) once per file."""
        if self._writer is None or self._metadata_written:
            return
        fields = dict(info)
        fields["version"] = __version__
        fields["robot"] = json.dumps(geometry.model_dump(mode="json"))
        if legacy_geometry is not None:
            fields["geometry"] = json.dumps(legacy_geometry.model_dump(mode="json"))
        self._writer.write_metadata("cablectl", fields)
        self._metadata_written = True

    async def flush_periodically(self) -> None:
        """Finish the current chunk and flush the file every ``flush_interval_s`` (a task)."""
        while True:
            await asyncio.sleep(self.flush_interval_s)
            if self._writer is not None:
                self._writer.flush()

    def close(self) -> None:
        """Write the summary section and close the file (idempotent)."""
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()


class Recorder:
    """Records the daemon's samples and status into ``out`` until ``duration_s`` or cancelled."""

    def __init__(
        self,
        socket_path: str,
        out: str | Path,
        *,
        duration_s: float | None = None,
        telemetry_hz: float = 100.0,
        scene_hz: float = 20.0,
        status_hz: float = 1.0,
        flush_interval_s: float = 1.0,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        overwrite: bool = False,
    ) -> None:
        if duration_s is not None and not duration_s > 0.0:
            raise UsageError("--duration must be > 0 s")
        if not flush_interval_s > 0.0:
            raise UsageError("the flush interval must be > 0 s")
        self.out = Path(out)
        if self.out.exists() and not overwrite:  # checked before connecting; again on opening
            raise UsageError(f"{self.out} exists; choose another file (or remove it)")
        self.duration_s = duration_s
        self.flush_interval_s = flush_interval_s
        self.chunk_bytes = chunk_bytes
        self.overwrite = overwrite
        self.scene_hz = scene_hz
        self.feed = DaemonFeed(socket_path, telemetry_hz=telemetry_hz, status_hz=status_hz)
        self.started = asyncio.Event()
        self.channels: VizChannels | None = None
        self._sink: McapSink | None = None
        self._stop = asyncio.Event()

    def stop(self) -> None:
        """End the recording soon (from a signal handler or another task); ``run`` returns."""
        self._stop.set()

    def _on_connect(self, geometry: RobotDescription) -> None:
        assert self.channels is not None
        self.channels.set_geometry(geometry)
        if self._sink is not None:
            self._sink.write_metadata_once(
                geometry,
                {
                    "socket": self.feed.socket_path,
                    "telemetry_hz": f"{self.feed.telemetry_hz:g}",
                    "scene_hz": f"{self.scene_hz:g}",
                },
                self.feed.geometry,
            )

    def _on_sample(self, sample: Mapping[str, Any]) -> None:
        assert self.channels is not None
        now = time.monotonic()
        self.channels.publish_sample(
            sample, time.time_ns(), now, self.feed.status, self.feed.status_age_s(now)
        )

    def _on_status(self, status: Mapping[str, Any]) -> None:
        assert self.channels is not None
        self.channels.publish_status(status, time.time_ns())

    async def run(self) -> RecordingSummary:
        """Record until the duration has passed or :meth:`stop`; return what was written."""
        context = foxglove.Context()
        self._sink = McapSink(
            self.out,
            context,
            overwrite=self.overwrite,
            chunk_bytes=self.chunk_bytes,
            flush_interval_s=self.flush_interval_s,
        )
        self.channels = VizChannels(context, RobotGeometry(), scene_hz=self.scene_hz)
        start = time.monotonic()
        flusher = asyncio.create_task(self._sink.flush_periodically())
        self.started.set()
        feed = asyncio.create_task(
            self.feed.run(self._on_sample, self._on_status, on_connect=self._on_connect)
        )
        stopped = asyncio.create_task(self._stop.wait())
        try:
            await asyncio.wait(
                (feed, stopped), timeout=self.duration_s, return_when=asyncio.FIRST_COMPLETED
            )
            if feed.done():
                feed.result()  # a fatal feed error (e.g. the subscription refused) is raised
        finally:
            for task in (feed, stopped, flusher):
                task.cancel()
            await asyncio.gather(feed, stopped, flusher, return_exceptions=True)
            self._sink.close()
        return RecordingSummary(
            path=str(self.out),
            duration_s=time.monotonic() - start,
            messages=dict(self.channels.counts),
        )
