"""The client commands' formatting, argument checks and socket choice (no daemon needed)."""

from __future__ import annotations

import argparse
import copy
import subprocess
import sys
from collections.abc import Iterator
from typing import Any

import pytest

from cablectl.cli import EXIT_BROKEN_PIPE, build_parser, main
from cablectl.cli.client import EXIT_TIMEOUT, arrival_verdict, format_status, format_telemetry
from cablectl.client import SOCKET_ENV, resolve_socket, robot_socket
from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.controller import Controller
from cablectl.errors import UsageError

CLIENT_COMMANDS = ("status", "move", "stop", "estop", "reset", "watch", "jog", "check-wiring")


def _link_down_status() -> dict[str, Any]:
    """What a daemon with no board reports (a controller that never saw a link)."""
    return Controller(DaemonConfig()).status().model_dump(mode="json")


def _link_down_snapshot() -> dict[str, Any]:
    return Controller(DaemonConfig()).snapshot().model_dump(mode="json")


def _noned(value: Any) -> Iterator[Any]:
    """Copies of ``value`` with one node (at every depth, one at a time) replaced by None."""
    if isinstance(value, dict):
        for key in value:
            for sub in [None, *_noned(value[key])]:
                out = copy.copy(value)
                out[key] = sub
                yield out
    elif isinstance(value, list):
        for i in range(len(value)):
            for sub in [None, *_noned(value[i])]:
                items = list(value)
                items[i] = sub
                yield items


def _all_none(value: Any) -> Any:
    """``value`` with every leaf None (lists keep their length)."""
    if isinstance(value, dict):
        return {k: _all_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_all_none(v) for v in value]
    return None


def _sample_status() -> dict[str, Any]:
    status = _link_down_status()
    status["link"] = {"state": "ready", "crc_errors": 1, "frames_lost": 2, "connects": 3}
    status["board"] = {"build_id": "0000abcd"}
    for i, axis in enumerate(status["axes"]):
        axis.update(target_mm=200.0 + i, measured_mm=200.5 + i, position_mm=75.0, duty=-12)
    status["tip_position_m"] = [0.01, -0.02, 0.4]
    status["errors"] = [{"time_unix_s": 1.7e9, "source": "board", "message": "fault X"}]
    return status


def test_status_with_link_down_formats() -> None:
    text = format_status(_link_down_status())
    assert "link: none" in text
    assert text.count("—") >= 6 * 4  # target, measured, error, position, duty per axis


def test_status_with_none_anywhere_formats() -> None:
    full = _sample_status()
    variants = [_all_none(full), {}, *_noned(full)]
    assert len(variants) > 50
    for variant in variants:
        text = format_status(variant)
        assert text.startswith("link: ")


def test_status_values_and_units() -> None:
    text = format_status(_sample_status())
    assert "   1    200.000      200.500     0.500" in text
    assert "tip (from measured lengths): (10.0, -20.0, 400.0) mm" in text
    assert "reconnects 2" in text
    assert "s ago) [board]: fault X" in text
    assert "duty_permille" in text


def test_telemetry_with_none_anywhere_formats() -> None:
    note = _link_down_snapshot()
    assert format_telemetry(note).count("—") >= 6 * 4
    note.update(board_time_us=1_500_000, measured_mm=[200.0] * 6, target_mm=[201.0] * 6)
    note.update(duty=[10] * 6, tip_position_m=[0.0, 0.0, 0.42])
    assert "     1.500 s" in format_telemetry(note)
    assert "tip: (0.0, 0.0, 420.0) mm" in format_telemetry(note)
    for variant in [_all_none(note), {}, *_noned(note)]:
        assert format_telemetry(variant).startswith("board time:")


@pytest.mark.parametrize("rate", ["0", "nan", "-1", "inf", "-inf", "fast"])
def test_watch_rate_is_checked_in_the_cli(rate: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["watch", f"--rate-hz={rate}", "--socket", "/nonexistent.sock"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--rate-hz" in err
    assert "Hz" in err


def test_move_timeout_is_checked(capsys: pytest.CaptureFixture[str]) -> None:
    for bad in ("0", "nan", "601"):
        with pytest.raises(SystemExit):
            main(["move", "--arc", "0", "0", "0", "0", "--timeout", bad])
        assert "--timeout" in capsys.readouterr().err


def test_tip_in_mm_given_as_m_is_refused_before_connecting(
    capsys: pytest.CaptureFixture[str],
) -> None:
    code = main(["move", "--tip", "30", "-20", "410", "--socket", "/nonexistent/x.sock"])
    assert code == 1
    err = capsys.readouterr().err
    assert "--tip takes metres" in err
    assert "--tip-mm 30 -20 410" in err


def test_tip_mm_is_converted() -> None:
    from cablectl.cli.client import tip_target_m

    args = build_parser().parse_args(["move", "--tip-mm", "30", "-20", "410"])
    assert tip_target_m(args) == pytest.approx([0.03, -0.02, 0.41])


def test_arrival_verdicts() -> None:
    arrived = {"arrived": True, "status": {"moving": False, "last_move": {"duration_s": 2.5}}}
    assert arrival_verdict(arrived, 10) == (0, "arrived in 2.50 s")
    code, text = arrival_verdict({"arrived": False, "status": {"moving": True}}, 1)
    assert code == EXIT_TIMEOUT
    assert "carries on" in text
    code, text = arrival_verdict({"arrived": False, "status": {"estopped": True}}, 1)
    assert code == 1
    assert "emergency stop" in text
    cancelled = {"arrived": False, "status": {"moving": False, "last_move": {"cancelled": True}}}
    assert "cancelled" in arrival_verdict(cancelled, 1)[1]
    assert arrival_verdict({"arrived": None, "status": None}, 1)[0] == 1


def test_socket_precedence(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(SOCKET_ENV, raising=False)
    assert resolve_socket() == "/run/cablectl/cablectl.sock"
    monkeypatch.setenv(SOCKET_ENV, "/tmp/env.sock")
    assert resolve_socket() == "/tmp/env.sock"
    assert resolve_socket(robot="left") == "/run/cablectl/left.sock"
    assert resolve_socket("/tmp/explicit.sock") == "/tmp/explicit.sock"
    with pytest.raises(UsageError):
        resolve_socket("/tmp/explicit.sock", "left")


@pytest.mark.parametrize("name", ["", "../etc", "a/b", "-x", "x" * 70, "a..b"])
def test_bad_robot_names_are_refused(name: str) -> None:
    with pytest.raises(UsageError, match="robot name"):
        robot_socket(name)


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


@pytest.mark.parametrize("command", CLIENT_COMMANDS)
def test_every_client_command_takes_robot_and_socket(command: str) -> None:
    sub = _subcommands()[command]
    options = {o for a in sub._actions for o in a.option_strings}
    assert {"--robot", "--socket"} <= options


def test_robot_selects_its_socket(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["status", "--robot", "no-such-robot-here"]) == 1
    assert "/run/cablectl/no-such-robot-here.sock" in capsys.readouterr().err


def test_robot_and_socket_are_exclusive(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["stop", "--robot", "a", "--socket", "/tmp/a.sock"])
    assert "not allowed with" in capsys.readouterr().err


def _closed_pipe_run(*args: str) -> subprocess.CompletedProcess[bytes]:
    """Run cablectl with stdout a pipe whose reader has already gone (like ``| head``)."""
    import os

    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        return subprocess.run(
            [sys.executable, "-m", "cablectl", *args],
            stdout=write_end,
            stderr=subprocess.PIPE,
            timeout=60,
            check=False,
        )
    finally:
        os.close(write_end)


@pytest.mark.parametrize(
    "args",
    [
        ("kin", "forward", "--lengths-mm", "200", "200", "200", "420", "420", "420"),
        ("protocol", "encode", "PING", "-f", "token=7"),
    ],
)
def test_closed_stdout_exits_cleanly(args: tuple[str, ...]) -> None:
    done = _closed_pipe_run(*args)
    assert done.returncode == EXIT_BROKEN_PIPE
    assert b"Traceback" not in done.stderr
    assert b"BrokenPipeError" not in done.stderr


def test_api_errors_show_their_details() -> None:
    from cablectl.cli import describe_error
    from cablectl.errors import ApiError

    exc = ApiError(
        -32602,
        "invalid params: 1 validation error",
        {"errors": [{"loc": "rate_hz", "msg": "Input should be greater than 0", "type": "gt"}]},
    )
    text = describe_error(exc)
    assert text.startswith("[-32602] invalid params")
    assert "\n  rate_hz: Input should be greater than 0" in text
    nested = ApiError(
        -32602, "bad", {"errors": [{"loc": ["segments", 1, "kappa_per_m"], "msg": "x"}]}
    )
    assert "segments.1.kappa_per_m: x" in describe_error(nested)
    assert describe_error(ApiError(-32002, "rejected", None)) == "[-32002] rejected"


def test_status_names_a_latched_fault_and_duty_chatter() -> None:
    text = format_status(
        {
            "fault": {"axis": 2, "cause": "no_progress", "message": "axes 2: 1.2 s past plan"},
            "motion": {"chatter": {"events": [0, 0, 3, 0, 0, 1], "last_event_axis": 5}},
        }
    )
    assert "FAULT no_progress (all axes stopped; send reset): axes 2: 1.2 s past plan" in text
    assert "duty chatter events per axis: 0 0 3 0 0 1 (last on axis 5)" in text
    assert "chatter" not in format_status({"motion": {"chatter": {"events": [0] * 6}}})


def test_status_and_live_view_say_when_the_hardware_estop_is_pressed() -> None:
    assert "E-STOP BUTTON PRESSED" in format_status({"estopped": True, "estop_button": True})
    assert "E-STOP BUTTON" not in format_status({"estopped": True, "estop_button": False})
    assert "E-STOP BUTTON PRESSED" in format_telemetry({"estop_button": True})
    assert "E-STOP BUTTON" not in format_telemetry({})
