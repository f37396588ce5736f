"""``cablectl calibrate``: the command line (the runs themselves: test_e2e_emulator.py)."""

from __future__ import annotations

import pytest

from cablectl.cli import main


def test_calibrate_is_a_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["calibrate", "--help"])
    assert "sensors|model" in capsys.readouterr().out


def test_unknown_reference_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["calibrate", "sensors", "--reference", "gauge", "--out", "x.toml"])
    assert code == 1
    assert "unknown reference 'gauge'" in capsys.readouterr().err


def test_hardstops_needs_yes(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        [
            "calibrate",
            "sensors",
            "--reference",
            "hardstops",
            "--out",
            "x.toml",
            "--socket",
            "/nonexistent/sock",
        ]
    )
    assert code == 1
    assert "add --yes" in capsys.readouterr().err


def test_model_refuses_hardstops(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        [
            "calibrate",
            "model",
            "--reference",
            "hardstops",
            "--out",
            "x.toml",
            "--socket",
            "/nonexistent/sock",
        ]
    )
    assert code == 1
    assert "needs a tip reference" in capsys.readouterr().err


def test_model_full_is_an_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["calibrate", "model", "--help"])
    out = capsys.readouterr().out
    assert "--full" in out
    assert "--correction-poses" in out


def test_correction_poses_need_full(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        [
            "calibrate",
            "model",
            "--reference",
            "manual",
            "--out",
            "x.toml",
            "--correction-poses",
            "50",
            "--socket",
            "/nonexistent/sock",
        ]
    )
    assert code == 1
    assert "--correction-poses needs --full" in capsys.readouterr().err
