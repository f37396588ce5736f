"""The bridge on an emulator-backed daemon, seen by a plain Foxglove WebSocket client."""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import subprocess
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
from fgclient import FoxgloveClient
from viz_rig import VizRig

from cablectl.daemon.app import Daemon
from cablectl.kinematics import RobotGeometry
from cablectl.viz.bridge import SERVICES, Bridge, is_loopback, parse_request
from cablectl.viz.channels import TOPICS
from cablectl.viz.plots import read_recording

pytestmark = pytest.mark.timeout(90)


@pytest.fixture
async def bridge(rig: VizRig) -> AsyncIterator[Bridge]:
    b = Bridge(rig.socket, port=0)
    task = asyncio.create_task(b.run())
    try:
        await asyncio.wait_for(b.feed.connected.wait(), 10.0)
        yield b
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def test_channels_messages_and_estop_service(rig: VizRig, bridge: Bridge) -> None:
    fg = await FoxgloveClient.connect(bridge.port)
    try:
        await fg.wait_for(lambda: set(TOPICS) <= set(fg.channels) and fg.services, 5.0)
        assert fg.server_info["capabilities"] == ["services"]
        assert {t: c["schemaName"] for t, c in fg.channels.items()} == TOPICS
        assert fg.channels["/tf"]["encoding"] == "protobuf"
        assert fg.channels["/telemetry"]["encoding"] == "json"
        assert set(fg.services) == set(SERVICES)
        await fg.subscribe(list(TOPICS))

        # A move through the bridge's own service: duties non-zero, shapes change.
        request = json.dumps({"segments": [{"kappa_per_m": 4.0, "phi_rad": 0.5}] * 2}).encode()
        result = await fg.call("set_arcs", request)
        assert result.ok, result.message
        assert "duration_s" in json.loads(result.payload)
        await fg.wait_for(lambda: len(fg.messages["/scene"]) >= 10, 10.0)
        # A busy machine slows the (niced) API process's fan-out, not what it sends: wait for
        # the messages rather than for a time.
        await fg.wait_for(lambda: len(fg.messages["/telemetry"]) >= 40, 30.0)

        tel = [json.loads(p) for _, p in fg.messages["/telemetry"]]
        assert len(tel) >= 40
        last = tel[-1]
        assert [a["cable"] for a in last["axes"]] == [1, 2, 3, 4, 5, 6]
        assert all(a["measured_mm"] is not None for a in last["axes"])
        assert any(a["duty_permille"] for t in tel for a in t["axes"])
        assert [a["segment"] for a in last["arcs"]] == [1, 2]
        assert last["target_arcs"][0]["kappa_per_m"] == pytest.approx(4.0, abs=1e-6)
        assert len(last["tip_position_m"]) == 3
        assert last["link_state"] == "ready"
        assert "crc_errors" in last["link"]
        # The transform trees name all 15 discs and the tip, measured and target.
        tf = fg.messages["/tf"][-1][1]
        for frame in (b"disc_0", b"disc_14", b"tip", b"target/disc_14", b"target/tip"):
            assert frame in tf
        scene = fg.messages["/scene"][-1][1]
        assert b"robot" in scene
        assert b"target" in scene
        await fg.wait_for(lambda: fg.messages["/status"], 3.0)  # polled at 1 Hz
        status = json.loads(fg.messages["/status"][-1][1])
        assert status["link"]["state"] == "ready"

        # The emergency stop through the service: the robot estops and refuses moves.
        result = await fg.call("estop", b"{}")
        assert result.ok, result.message
        assert json.loads(result.payload)["estopped"] is True
        assert (await rig.client.get_status())["estopped"] is True
        refused = await fg.call("set_arcs", request)
        assert not refused.ok
        assert "-32002" in refused.message
        await fg.wait_for(lambda: fg.messages["/log"], 5.0)  # the estop, as a log entry
        await fg.wait_for(
            lambda: json.loads(fg.messages["/telemetry"][-1][1])["estopped"] is True, 2.0
        )
    finally:
        await fg.close()


async def test_bad_service_requests_are_service_errors(rig: VizRig, bridge: Bridge) -> None:
    fg = await FoxgloveClient.connect(bridge.port)
    try:
        await fg.wait_for(lambda: set(SERVICES) <= set(fg.services), 5.0)
        not_json = await fg.call("set_tip", b"{nope")
        assert not not_json.ok
        assert "not JSON" in not_json.message
        bad = await fg.call("set_cable_lengths", b'{"lengths_mm": [200, 200]}')
        assert not bad.ok
        assert "-32602" in bad.message  # the daemon's INVALID_PARAMS
        status = await rig.client.get_status()
        assert status["estopped"] is False
        assert status["moving"] is False
    finally:
        await fg.close()


def test_parse_request() -> None:
    assert parse_request(b"") == {}
    assert parse_request(b' {"a": 1} ') == {"a": 1}
    with pytest.raises(ValueError, match="JSON object"):
        parse_request(b"[1, 2]")


def test_loopback_detection() -> None:
    for host in ("127.0.0.1", "127.3.2.1", "::1", "localhost"):
        assert is_loopback(host), host
    for host in ("0.0.0.0", "::", "192.168.1.5", "robot.example.org"):
        assert not is_loopback(host), host


async def test_bridge_without_a_daemon_serves_and_says_so(tmp_path: Path) -> None:
    b = Bridge(str(tmp_path / "no-daemon.sock"), port=0)
    task = asyncio.create_task(b.run())
    try:
        await asyncio.wait_for(b.started.wait(), 5.0)
        fg = await FoxgloveClient.connect(b.port)
        try:
            await fg.wait_for(lambda: set(SERVICES) <= set(fg.services), 5.0)
            result = await fg.call("estop", b"{}")
            assert not result.ok
            assert "not connected to the daemon" in result.message
        finally:
            await fg.close()
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def test_cli_warns_off_loopback_and_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    args = ["foxglove", "--host", "0.0.0.0", "--port", "0", "--socket", str(tmp_path / "x.sock")]
    proc = subprocess.Popen(
        [sys.executable, "-m", "cablectl", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # printed once the server listens
        assert line.startswith("foxglove bridge on ws://0.0.0.0:")
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert "no authentication" in err


async def test_bridge_rides_through_a_daemon_restart(rig: VizRig, bridge: Bridge) -> None:
    fg = await FoxgloveClient.connect(bridge.port)
    second: Daemon | None = None
    served: asyncio.Task[None] | None = None
    try:
        await fg.wait_for(lambda: "/telemetry" in fg.channels, 5.0)
        await fg.subscribe(["/telemetry"])
        await fg.wait_for(lambda: len(fg.messages["/telemetry"]) > 10, 5.0)
        rig.daemon.request_stop()
        await fg.wait_for(lambda: not bridge.feed.connected.is_set(), 10.0)
        refused = await fg.call("stop", b"{}")
        assert not refused.ok
        assert "not connected" in refused.message
        before = len(fg.messages["/telemetry"])

        second = Daemon(rig.daemon.config)
        served = asyncio.create_task(second.run())
        await second.wait_ready(10.0)
        await asyncio.wait_for(bridge.feed.connected.wait(), 15.0)
        assert bridge.feed.stats.connects == 2
        await fg.wait_for(lambda: len(fg.messages["/telemetry"]) > before + 10, 5.0)
        assert (await fg.call("stop", b"{}")).ok  # the same Foxglove connection, all along
    finally:
        await fg.close()
        if second is not None and served is not None:
            second.request_stop()
            await asyncio.wait_for(served, 10.0)


async def test_bridge_records_on_the_same_subscription(rig: VizRig, tmp_path: Path) -> None:
    out = tmp_path / "bridge.mcap"
    b = Bridge(rig.socket, port=0, record=out)
    task = asyncio.create_task(b.run())
    try:
        await asyncio.wait_for(b.feed.connected.wait(), 10.0)
        await rig.client.set_arcs([(2.0, 1.0), (1.0, 0.0)])
        async with asyncio.timeout(30.0):  # samples, not seconds: a busy machine is slower
            while b.feed.stats.samples <= 120 or b.feed.stats.status_polls < 1:  # noqa: ASYNC110
                await asyncio.sleep(0.05)
        assert (await rig.client.get_status())["subscribers"] == 1
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    rec = read_recording(out)
    assert not rec.truncated  # closed with its summary
    assert rec.samples > 100
    assert {"/telemetry", "/tf", "/scene", "/status"} <= set(rec.channels)
    assert rec.geometry() == RobotGeometry.model_validate(
        (await rig.client.rpc.call("get_config"))["geometry"]
    )


async def test_bridge_draws_the_emulators_true_shape(rig: VizRig) -> None:
    from cablectl.emulator.control import serve_control

    control = str(Path(rig.workdir) / "ctl")
    server = await serve_control(control, rig.emulator)
    b = Bridge(rig.socket, port=0, truth_socket=control, scene_hz=20.0)
    task = asyncio.create_task(b.run())
    try:
        await asyncio.wait_for(b.feed.connected.wait(), 10.0)
        for _ in range(100):
            if b.channels.truth is not None:
                break
            await asyncio.sleep(0.05)
        shape = b.channels.truth
        assert shape is not None
        true_tip = rig.emulator.truth().tip_position_m
        assert shape.tip_position_m == pytest.approx(true_tip, abs=1e-6)
        await server.aclose()  # the emulator's socket goes away: no truth drawn any more
        for _ in range(100):
            if b.channels.truth is None:
                break
            await asyncio.sleep(0.05)
        assert b.channels.truth is None
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
