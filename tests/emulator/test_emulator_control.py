"""The control socket (JSON-RPC over a Unix socket) and the ``cablectl emulator`` command."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from emulator_harness import AsyncHost, fast_params

from cablectl.emulator import ClockMode, Emulator
from cablectl.emulator.control import serve_control
from cablectl.errors import ApiError
from cablectl.kinematics import RobotGeometry
from cablectl.protocol import Fault, FaultCode, Hello, Identify, MotorCommand, ResetCause, Telemetry
from cablectl.rpc import ErrorCode, RpcClient
from fwbuild import firmware_backend


async def test_control_methods_in_process(tmp_path: Path) -> None:
    async with Emulator.memory(fast_params(ideal=True), clock=ClockMode.FAST) as emu:
        server = await serve_control(tmp_path / "ctl", emu)
        client = await RpcClient.connect_unix(tmp_path / "ctl")
        try:
            truth = await client.call("get_truth")
            height = sum(s.rest_length_m for s in RobotGeometry().segments)
            assert truth["positions_mm"] == [75.0] * 6
            assert truth["tip_position_m"] == pytest.approx([0, 0, height], abs=1e-12)
            assert len(truth["tip_transform"]) == 4
            assert all(len(row) == 4 for row in truth["tip_transform"])
            assert len(truth["cable_lengths_mm"]) == 6

            host = AsyncHost.on_stream(emu.host)
            await host.wait_type(Identify)
            host.send(Hello())
            await host.wait_type(Identify)
            result = await client.call("inject_fault", {"kind": "stall", "channel": 0})
            assert result["faults"]["stalled"] == [0]
            for _ in range(100):
                await host.wait_type(Telemetry)
                host.send(MotorCommand(duty=(1000,) * 6))
            truth = await client.call("get_truth")
            assert truth["positions_mm"][0] == 75.0
            assert truth["positions_mm"][1] > 75.0
            assert truth["board_time_us"] > 400_000

            await client.call("inject_fault", {"kind": "sensor_open", "channel": 5})
            fault = await host.wait_for(lambda m: isinstance(m, Fault))
            assert isinstance(fault, Fault)
            assert (fault.code, fault.channel) == (FaultCode.SENSOR_RAIL, 5)
            stats = await client.call("get_stats")
            assert stats["state"] == "armed"
            assert stats["decoder"]["frames"] >= 100
            assert stats["decoder"]["crc_errors"] == 0
            cleared = await client.call("clear_faults")
            assert cleared["faults"]["stalled"] == []
            assert cleared["faults"]["sensors"] == {}

            moved = await client.call("set_positions", {"positions_mm": [10, 20, 30, 40, 50, 60]})
            assert moved["positions_mm"] == [10, 20, 30, 40, 50, 60]

            with pytest.raises(ApiError) as err:
                await client.call("inject_fault", {"kind": "slip"})  # no channel
            assert err.value.code == ErrorCode.INVALID_PARAMS
            with pytest.raises(ApiError) as err:
                await client.call("inject_fault", {"kind": "drop", "rate": 2})
            assert err.value.code == ErrorCode.INVALID_PARAMS

            info = await client.call("unplug")
            assert info["plugged"] is False
            info = await client.call("replug")
            assert info["plugged"] is True
            assert info["plugs"] == 2
            await host.stop()
        finally:
            await client.close()
            await server.aclose()


@pytest.mark.parametrize("backend", ["model", "firmware"])
def test_cli_emulator_end_to_end(tmp_path: Path, backend: str) -> None:
    link, control = tmp_path / "board", tmp_path / "ctl"
    extra: list[str] = []
    env = dict(os.environ)
    if backend == "firmware":
        elf, simrun = firmware_backend()
        extra = ["--firmware", str(elf)]
        env["CABLECTL_SIMRUN_LIB"] = str(simrun)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cablectl",
            "emulator",
            "--link",
            str(link),
            "--control",
            str(control),
            "--boot-delay",
            "0.02",
            "--seed",
            "3",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert proc.stdout is not None
        first = json.loads(proc.stdout.readline())
        assert first["link"] == str(link)
        assert first["control"] == str(control)
        assert os.path.realpath(link) == first["pty"]
        assert first["clock"] == "realtime"
        assert first["backend"] == backend
        asyncio.run(_drive_cli_emulator(str(link), str(control)))
        replug = json.loads(proc.stdout.readline())
        assert replug["event"] == "replug"
        assert os.path.realpath(link) == replug["pty"]
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=10)
        finally:
            proc.kill()
    assert code == 0, proc.stderr.read() if proc.stderr else ""
    assert not os.path.lexists(link)
    assert not os.path.exists(control)


async def _drive_cli_emulator(link: str, control: str) -> None:
    host, writer = await AsyncHost.on_serial(link)
    client = await RpcClient.connect_unix(control)
    try:
        # The open resets the board (external). The power-on IDENTIFY may come first: it left
        # the board before the open and can be on its way still (the firmware in simavr, read
        # late on a busy machine; on an Uno, the USB chip's buffer).
        ident = await host.wait_type(Identify, limit_s=5)
        if ident.reset_cause == ResetCause.POWER_ON:
            ident = await host.wait_type(Identify, limit_s=5)
        assert ident.reset_cause == ResetCause.EXTERNAL
        host.send(Hello())
        await host.wait_type(Telemetry, limit_s=5)
        truth = await client.call("get_truth")
        assert truth["positions_mm"] == [75.0] * 6
        await client.call("replug")
    finally:
        await client.close()
        await host.stop()
        writer.close()
