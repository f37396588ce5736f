"""check-wiring, pulse_axis and jog against the emulator (deterministic clock)."""

from __future__ import annotations

import pytest
from cli_runner import run_cli
from daemon_rig import Rig

from cablectl.cli.bringup import check_wiring, jog_lengths
from cablectl.errors import ApiError
from cablectl.rpc import OUT_OF_RANGE, REJECTED


async def test_check_wiring_finds_a_correct_robot_correct(
    fast_rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    start = await fast_rig.client.get_status()
    report = await check_wiring(fast_rig.client)
    assert report.ok, report.problems()
    assert report.channel_map == (1, 2, 3, 4, 5, 6)
    # the pulses went forth and back, then a closed-loop move back: the robot is where it was
    assert "not moved back" not in capsys.readouterr().err
    status = await fast_rig.client.get_status()
    for axis, before in zip(status["axes"], start["axes"], strict=True):
        assert axis["measured_mm"] == pytest.approx(before["measured_mm"], abs=0.25)


async def test_check_wiring_names_swapped_channels(
    fast_rig: Rig, capsys: pytest.CaptureFixture[str]
) -> None:
    await fast_rig.emulator.inject_fault("swap_channels", channel=1, other_channel=4)
    sock = fast_rig.daemon.socket_path
    code, out, err = await run_cli(capsys, "check-wiring", "--socket", sock)
    assert code == 1, out + err
    assert "axes 2 and 5 are swapped" in err
    assert "do not drive" in err
    assert out.count("MISMATCH") == 2


async def test_check_wiring_names_a_reversed_motor_and_writes_the_fix(
    fast_rig: Rig, tmp_path: object, capsys: pytest.CaptureFixture[str]
) -> None:
    import pathlib

    assert isinstance(tmp_path, pathlib.Path)
    await fast_rig.emulator.inject_fault("reverse_motor", channel=3)
    out_file = tmp_path / "fixed.toml"
    code, out, err = await run_cli(
        capsys,
        "check-wiring",
        "--socket",
        fast_rig.daemon.socket_path,
        "--write-config",
        str(out_file),
    )
    assert code == 1, out + err
    assert "axis 4: a positive duty lowers the position" in err
    from cablectl.daemon.config import DaemonConfig

    fixed = DaemonConfig.load(out_file)
    assert fixed.control.duty_sign == (1, 1, 1, -1, 1, 1)


async def test_pulse_axis_moves_one_channel_or_is_refused(fast_rig: Rig) -> None:
    client = fast_rig.client
    result = await client.pulse_axis(2, 400, 0.5)  # the robot at rest: only axis 3 moves
    assert result["ended"] == "completed"
    assert result["delta_mm"][2] > 0.4
    # the others only by the sensors' noise: 0.07 mm rms between two readings in the emulator
    others = [d for i, d in enumerate(result["delta_mm"]) if i != 2]
    assert all(abs(d) < 0.3 for d in others), result["delta_mm"]
    for duty in (0, 501, -900):
        with pytest.raises(ApiError) as exc:
            await client.pulse_axis(0, duty, 0.1)
        assert exc.value.code == OUT_OF_RANGE
    with pytest.raises(ApiError) as exc:
        await client.rpc.call("pulse_axis", {"channel": 6, "duty_permille": 100, "duration_s": 1})
    assert "channel" in str(exc.value.data)
    with pytest.raises(ApiError):
        await client.rpc.call("pulse_axis", {"channel": 0, "duty_permille": 100, "duration_s": 9})
    await client.set_arcs([(3.0, 0.0), (0.0, 0.0)])
    with pytest.raises(ApiError) as exc:
        await client.pulse_axis(0, 200, 0.1)
    assert exc.value.code == REJECTED  # a move is running
    await client.estop()
    with pytest.raises(ApiError) as exc:
        await client.pulse_axis(0, 200, 0.1)
    assert exc.value.code == REJECTED
    await client.reset()


async def test_jog_moves_one_cable(fast_rig: Rig, capsys: pytest.CaptureFixture[str]) -> None:
    before = await fast_rig.client.get_status()
    code, out, err = await run_cli(
        capsys,
        "jog",
        "--axis",
        "2",
        "--mm",
        "1.5",
        "--speed-mm-s",
        "0.75",
        "--socket",
        fast_rig.daemon.socket_path,
    )
    assert code == 0, out + err
    assert "jog: arrived" in out
    assert "at up to 0.75 mm/s in 3.0 s" in out  # 1.5 x 1.5 mm / 0.75 mm/s
    after = await fast_rig.client.get_status()
    # slow: it took the trajectory's 3 s on the board's clock (a full-drive move takes 0.3 s)
    elapsed_s = (after["board"]["board_time_us"] - before["board"]["board_time_us"]) * 1e-6
    assert elapsed_s >= 3.0
    # the target: axis 2 changed by 1.5 mm, the others held where they were (jog read them a
    # moment after this test did: the same up to the sensors' noise, which is 0.1 mm rms per
    # reading in the emulator, 0.05 mm after 4x oversampling, 0.07 mm between two readings)
    expected = jog_lengths(before, 2, 1.5)
    for axis, want in zip(after["axes"], expected, strict=True):
        assert axis["target_mm"] == pytest.approx(want, abs=0.3)
    for axis in after["axes"]:  # reached: the loop's 0.2 mm plus a reading step or two
        assert axis["measured_mm"] == pytest.approx(axis["target_mm"], abs=0.3)
