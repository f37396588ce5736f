"""check-wiring, pulse_axis and tune on the three-segment robot on two Unos (deterministic clock).

Cables 1-6 are on board 0 (channels 0-5), cables 7-9 on board 1 (channels 0-2,
examples/robots/cablectl-3seg-2uno.toml): an output of board 1 is addressed as its
``(board, channel)``, and what the commands report names the cable, its board and channel.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_runner import run_cli
from daemon_rig import Rig
from test_boards_e2e import _boards_ready, _status_until

from cablectl.cli.bringup import check_wiring
from cablectl.daemon.config import DaemonConfig
from cablectl.errors import ApiError
from cablectl.rpc import OUT_OF_RANGE

WIRED = [(0, ch) for ch in range(6)] + [(1, ch) for ch in range(3)]


async def test_check_wiring_pulses_every_cable_where_it_is_wired(two_uno_rig: Rig) -> None:
    rig = two_uno_rig
    await _status_until(rig, _boards_ready)
    start = await rig.client.get_status()
    report = await check_wiring(rig.client)
    assert report.ok, report.problems()
    assert report.channel_map == tuple(range(1, 10))
    outputs = [f.output for f in report.findings]
    assert all(o is not None for o in outputs)
    assert [(o.board, o.channel) for o in outputs if o is not None] == WIRED
    assert [o.cable for o in outputs if o is not None] == [f"cable{i}" for i in range(1, 10)]
    status = await rig.client.get_status()
    for axis, before in zip(status["axes"], start["axes"], strict=True):
        assert axis["measured_mm"] == pytest.approx(before["measured_mm"], abs=0.25)


async def test_check_wiring_names_board_1s_swapped_and_reversed_cables(
    two_uno_rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    rig = two_uno_rig
    await _status_until(rig, _boards_ready)
    # the emulator's channel faults take the robot's cable index: cables 7 and 9 swapped
    # (board 1, channels 0 and 2), cable 8's motor reversed (board 1, channel 1)
    await rig.emulator.inject_fault("swap_channels", channel=6, other_channel=8)
    await rig.emulator.inject_fault("reverse_motor", channel=7)
    code, out, err = await run_cli(capsys, "check-wiring", "--socket", rig.daemon.socket_path)
    assert code == 1, out + err
    assert "axes 7 and 9 are swapped" in err
    assert "cable7 on board 1 channel 0; cable9 on board 1 channel 2" in err
    assert "axis 8: a positive duty lowers the position" in err
    assert "cable8 on board 1 channel 1" in err
    rows = [line.split() for line in out.splitlines() if line.split()[:1] in (["7"], ["9"])]
    assert [r[1:4] for r in rows] == [["cable7", "1", "0"], ["cable9", "1", "2"]]
    assert out.count("MISMATCH") == 3


async def test_check_wiring_writes_the_sign_of_a_cable_on_board_1(
    two_uno_rig: Rig, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rig = two_uno_rig
    await _status_until(rig, _boards_ready)
    await rig.emulator.inject_fault("reverse_motor", channel=7)
    fixed = tmp_path / "fixed.toml"
    code, out, err = await run_cli(
        capsys, "check-wiring", "--socket", rig.daemon.socket_path, "--write-config", str(fixed)
    )
    assert code == 1, out + err
    assert DaemonConfig.load(fixed).control.duty_sign == (1,) * 7 + (-1, 1)


async def test_pulse_axis_takes_board_and_channel(two_uno_rig: Rig) -> None:
    rig = two_uno_rig
    client = rig.client
    await _status_until(rig, _boards_ready)
    result = await client.pulse_axis(1, 400, 0.5, board=1)  # cable 8
    assert result["ended"] == "completed"
    assert (result["axis"], result["cable"], result["board"], result["channel"]) == (
        7,
        "cable8",
        1,
        1,
    )
    assert result["delta_mm"][7] > 0.4
    others = [d for i, d in enumerate(result["delta_mm"]) if i != 7]
    assert all(abs(d) < 0.3 for d in others), result["delta_mm"]
    # board 0's channel 1 is cable 2, not cable 8
    result = await client.pulse_axis(1, 400, 0.5)
    assert (result["axis"], result["cable"]) == (1, "cable2")
    assert result["delta_mm"][1] > 0.4
    for board, channel in ((1, 4), (2, 0), (0, 6)):  # an unused channel, no board 2, beyond
        with pytest.raises(ApiError) as exc:
            await client.pulse_axis(channel, 100, 0.1, board=board)
        assert exc.value.code == OUT_OF_RANGE
        assert f"board {board} channel {channel}" in str(exc.value)


async def test_tune_on_a_channel_of_board_1(
    two_uno_rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    rig = two_uno_rig
    await _status_until(rig, _boards_ready)
    trace = await rig.client.tune_axis(2, cycles=3, board=1)  # cable 9
    assert trace["ended"] == "completed"
    assert (trace["axis"], trace["cable"], trace["board"], trace["channel"]) == (8, "cable9", 1, 2)
    assert {d for d in trace["duty"] if d} == {-400, 400}
    assert max(trace["position_mm"]) - min(trace["position_mm"]) > 0.05
    code, out, err = await run_cli(
        capsys,
        "tune",
        "--axis",
        "0",
        "--board",
        "1",
        "--cycles",
        "3",
        "--plot",
        "",
        "--socket",
        rig.daemon.socket_path,
    )
    assert code == 0, out + err
    assert "axis 6 = cable7 on board 1 channel 0 (daemon tune_axis)" in out
    assert "[control.axis_gains.6]" in out  # the gains' key is the cable's axis index
    with pytest.raises(ApiError) as exc:
        await rig.client.tune_axis(5, board=1)
    assert exc.value.code == OUT_OF_RANGE
