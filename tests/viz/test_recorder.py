"""``cablectl record``: a move recorded into MCAP, read back with the mcap library; kill -9."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from viz_rig import VizRig

from cablectl.viz.channels import TOPICS
from cablectl.viz.plots import read_recording, save_run_png
from cablectl.viz.recorder import Recorder

pytestmark = pytest.mark.timeout(120)


def _rate_hz(times_ns: list[int]) -> float:
    return (len(times_ns) - 1) / ((times_ns[-1] - times_ns[0]) * 1e-9)


async def test_recording_of_a_move_reads_back(rig: VizRig, tmp_path: Path) -> None:
    out = tmp_path / "move.mcap"
    recorder = Recorder(rig.socket, out, duration_s=4.0)
    task = asyncio.create_task(recorder.run())
    await asyncio.wait_for(recorder.feed.connected.wait(), 10.0)
    await rig.client.set_arcs([(3.0, 0.0), (2.0, 1.0)])
    await asyncio.sleep(2.5)
    await rig.client.estop()  # an error entry for /log (a channel appears with its 1st message)
    summary = await asyncio.wait_for(task, 20.0)
    # 4 s at 100 Hz; the API process runs niced, so a busy machine thins its fan-out
    # (telemetry is dropped, never queued): judge the count loosely, the content exactly.
    assert summary.messages["/telemetry"] > 40  # 10 Hz; 89 at load 17, 400 when quiet

    with out.open("rb") as f:  # a finished file: summary section, index, statistics
        reader = make_reader(f)
        s = reader.get_summary()
        assert s is not None
        assert {c.topic: s.schemas[c.schema_id].name for c in s.channels.values()} == TOPICS
        encodings = {c.topic: c.message_encoding for c in s.channels.values()}
        assert encodings["/telemetry"] == "json"
        assert encodings["/scene"] == "protobuf"
        assert s.statistics is not None
        by_channel = {
            s.channels[i].topic: n for i, n in s.statistics.channel_message_counts.items()
        }
        assert by_channel["/telemetry"] == summary.messages["/telemetry"]
        times: dict[str, list[int]] = {t: [] for t in TOPICS}
        telemetry = []
        for _schema, channel, message in reader.iter_messages():
            times[channel.topic].append(message.log_time)
            if channel.topic == "/telemetry":
                telemetry.append(json.loads(message.data))
        header = reader.get_header()
        assert header.profile == "cablectl"
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert "geometry" in metadata["cablectl"]
    # Rates from the log times: telemetry at the subscription rate, scene/tf decimated to 20 Hz.
    # Never above the subscription's rates (the rates are measured in bench_viz.py).
    assert 25.0 <= _rate_hz(times["/telemetry"]) <= 102.0
    assert 5.0 <= _rate_hz(times["/scene"]) <= 20.5
    assert 5.0 <= _rate_hz(times["/tf"]) <= 20.5
    assert 1 <= len(times["/status"]) <= 9  # 1 Hz over ~4 s
    moving = [t for t in telemetry if t["moving"]]
    assert len(moving) > 40
    assert moving[-1]["target_arcs"][0]["kappa_per_m"] == pytest.approx(3.0, abs=1e-6)
    assert telemetry[-1]["estopped"] is True
    assert len(times["/log"]) >= 1

    rec = read_recording(out)
    assert not rec.truncated
    assert rec.samples == by_channel["/telemetry"]
    assert rec.channels == TOPICS
    png = save_run_png(rec, tmp_path / "move.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
async def test_killed_recorder_leaves_a_readable_file(rig: VizRig, tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        *("-m", "cablectl", "record", "--socket", rig.socket, "--out", str(out)),
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )
    try:
        await rig.client.set_arcs([(2.0, 0.5), (1.0, 0.0)])
        deadline = time.monotonic() + 30.0
        seen = 0
        while seen < 150:  # 1.5 s of telemetry on disk, i.e. at least one flush done
            assert time.monotonic() < deadline, "the recorder wrote nothing"
            await asyncio.sleep(0.5)
            if out.exists() and out.stat().st_size > 0:
                seen = read_recording(out).samples
        await asyncio.sleep(2.0)
    finally:
        kill_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        await proc.wait()
    assert proc.returncode == -signal.SIGKILL

    rec = read_recording(out)  # no summary, perhaps a torn chunk: read up to the last one
    assert rec.truncated
    # /log carries the daemon's errors: there only if it had one (a loaded machine can delay
    # the real-time emulator enough for a board watchdog trip, say)
    errors = (await rig.client.get_status())["errors"]
    assert {t: n for t, n in rec.channels.items() if t != "/log"} == {
        t: n for t, n in TOPICS.items() if t != "/log"
    }
    if not errors:
        assert "/log" not in rec.channels
    assert rec.samples >= seen + 100  # the 2 s after were flushed too ...
    last_ns = max(rec.log_times_ns["/telemetry"])
    assert (kill_ns - last_ns) * 1e-9 <= 2.0  # ... all but the last second (policy: 1 s)

    # The mcap library's own streaming reader reads the same messages.
    from mcap.reader import NonSeekingReader

    count = 0
    with out.open("rb") as f:
        try:
            for _s, channel, _m in NonSeekingReader(f).iter_messages(log_time_order=False):
                count += channel.topic == "/telemetry"
        except Exception:  # the torn tail
            pass
    assert count == rec.samples
