from __future__ import annotations

import subprocess
import sys

import pytest

from cablectl import errors
from cablectl.cli import build_parser, main


def test_version_flag(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert "cablectl" in capsys.readouterr().out


def test_no_command_prints_help_and_fails(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "usage" in capsys.readouterr().out


def test_parser_builds() -> None:
    assert build_parser().prog == "cablectl"


def test_module_entry_point() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "cablectl", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.startswith("cablectl ")


def test_exception_tree_separates_local_and_remote() -> None:
    assert issubclass(errors.LocalProtocolError, errors.UsageError)
    assert issubclass(errors.UsageError, errors.CablectlError)
    assert issubclass(errors.RemoteProtocolError, errors.CablectlError)
    assert not issubclass(errors.RemoteProtocolError, errors.UsageError)
    assert issubclass(errors.LinkTimeoutError, TimeoutError)
    exc = errors.VersionMismatchError(1, 2)
    assert "v1" in str(exc)
    assert "v2" in str(exc)
