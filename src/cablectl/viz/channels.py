"""The viewers' channels, one set per foxglove ``Context`` (the bridge's or a recording's).

| topic | schema | rate (default) |
| --- | --- | --- |
| ``/telemetry`` | ``cablectl.Telemetry`` (JSON) | every daemon sample, 100 Hz |
| ``/tf`` | ``foxglove.FrameTransforms`` | 20 Hz |
| ``/scene`` | ``foxglove.SceneUpdate`` | 20 Hz |
| ``/status`` | ``cablectl.Status`` (JSON, the whole ``get_status``) | each poll, ≤ 2 Hz |
| ``/log`` | ``foxglove.Log`` | each new daemon error (faults, link losses, estops) |

Messages are built only for channels that have a sink (a subscribed viewer or an open MCAP
writer), so an idle bridge costs little more than receiving the samples.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import foxglove
from foxglove.channels import FrameTransformsChannel, LogChannel, SceneUpdateChannel
from foxglove.messages import Log, LogLevel

from cablectl.robot.legacy import Robot
from cablectl.viz.model import Decimator, Shape, TelemetryBuilder, shape_from_truth
from cablectl.viz.scene import frame_transforms, scene_update, timestamp
from cablectl.viz.schemas import STATUS_SCHEMA, TELEMETRY_SCHEMA

__all__ = ["TOPICS", "VizChannels"]

#: Topic → schema name of every channel.
TOPICS: dict[str, str] = {
    "/telemetry": "cablectl.Telemetry",
    "/tf": "foxglove.FrameTransforms",
    "/scene": "foxglove.SceneUpdate",
    "/status": "cablectl.Status",
    "/log": "foxglove.Log",
}


class VizChannels:
    """Creates the channels in ``context`` and logs daemon samples and status to them."""

    def __init__(
        self, context: foxglove.Context, geometry: Robot, *, scene_hz: float = 20.0
    ) -> None:
        self.builder = TelemetryBuilder(geometry)
        self.telemetry = foxglove.Channel("/telemetry", schema=TELEMETRY_SCHEMA, context=context)
        self.tf = FrameTransformsChannel("/tf", context=context)
        self.scene = SceneUpdateChannel("/scene", context=context)
        self.status = foxglove.Channel("/status", schema=STATUS_SCHEMA, context=context)
        self.log = LogChannel("/log", context=context)
        self._scene_gate = Decimator(scene_hz)
        self._seen_errors: set[tuple[Any, ...]] = set()
        self.counts = dict.fromkeys(TOPICS, 0)
        self.truth: Shape | None = None
        """The robot's true shape (an emulator's ``get_truth``), drawn beside the measured."""

    @property
    def geometry(self) -> Robot:
        """The robot (description or geometry) the shapes are computed with."""
        return self.builder.geometry

    def set_geometry(self, geometry: Robot) -> None:
        """Use the daemon's robot (from ``get_robot`` on each connection)."""
        if geometry != self.builder.geometry:
            self.builder = TelemetryBuilder(geometry)

    def publish_sample(
        self,
        snapshot: Mapping[str, Any],
        time_ns: int,
        now_s: float,
        status: Mapping[str, Any] | None = None,
        status_age_s: float | None = None,
    ) -> None:
        """Log one daemon sample's telemetry; its transforms and scene when the scene is due.

        ``time_ns`` is the log time (ns since the epoch), ``now_s`` a monotonic clock reading
        for the scene rate; ``status`` the latest ``get_status`` answer, ``status_age_s`` old.
        """
        view = self.builder.view(snapshot, status, status_age_s)
        if self.telemetry.has_sinks():
            self.telemetry.log(json.dumps(view.message).encode(), log_time=time_ns)
            self.counts["/telemetry"] += 1
        if not self._scene_gate.due(now_s):
            return
        tf_wanted, scene_wanted = self.tf.has_sinks(), self.scene.has_sinks()
        if not (tf_wanted or scene_wanted):
            return
        measured, target = self.builder.shapes(view)
        if tf_wanted:
            self.tf.log(frame_transforms(measured, target, time_ns), log_time=time_ns)
            self.counts["/tf"] += 1
        if scene_wanted:
            duty = [a["duty_permille"] for a in view.message["axes"]]
            self.scene.log(
                scene_update(measured, target, self.geometry, time_ns, duty, self.truth),
                log_time=time_ns,
            )
            self.counts["/scene"] += 1

    def set_truth(self, truth: Mapping[str, Any] | None) -> None:
        """Draw the true shape of an emulator ``get_truth`` answer (None: no more)."""
        self.truth = None if truth is None else shape_from_truth(truth, self.geometry)

    def publish_status(self, status: Mapping[str, Any], time_ns: int) -> None:
        """Log a ``get_status`` answer, and each daemon error not logged before."""
        if self.status.has_sinks():
            self.status.log(json.dumps(status).encode(), log_time=time_ns)
            self.counts["/status"] += 1
        current: set[tuple[Any, ...]] = set()
        for err in status.get("errors") or []:
            if not isinstance(err, Mapping):
                continue
            key = (err.get("time_unix_s"), err.get("source"), err.get("message"))
            current.add(key)
            if key in self._seen_errors:
                continue
            if self.log.has_sinks():
                t = err.get("time_unix_s")
                stamp_ns = int(float(t) * 1e9) if isinstance(t, int | float) else time_ns
                self.log.log(
                    Log(
                        timestamp=timestamp(stamp_ns),
                        level=LogLevel.Error,
                        message=str(err.get("message")),
                        name=f"cablectl.{err.get('source', 'daemon')}",
                    ),
                    log_time=time_ns,
                )
                self.counts["/log"] += 1
        # The daemon lists its 20 latest errors, each stamped: remembering that window is enough.
        self._seen_errors = current
