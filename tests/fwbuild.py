"""The firmware ELF and the simavr runner for tests that run the real sketch (skip or fail).

Import: ``from fwbuild import firmware_backend``. Builds once per pytest session with
firmware/Makefile (avr-gcc, the Arduino core) and cablectl.emulator.simavr (cc, libsimavr);
skips locally with the reason when a tool is missing, fails in CI where they are required.
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from cablectl.emulator.simavr import build_simrun, simavr_available
from toolcheck import IN_CI, require_tool

REPO_ROOT = Path(__file__).resolve().parents[1]


def _source_key() -> str:
    """A hash of what the ELF is built from: the sketch, the Makefile and the build id."""
    digest = hashlib.sha256()
    fw = REPO_ROOT / "firmware"
    for path in sorted([fw / "Makefile", *(fw / "arduino").rglob("*")]):
        if path.is_file():
            digest.update(str(path.relative_to(fw)).encode() + b"\0" + path.read_bytes())
    head = subprocess.run(
        ["git", "-C", str(REPO_ROOT), "rev-parse", "--short=8", "HEAD"],
        capture_output=True,
        text=True,
        check=False,
    )
    digest.update(head.stdout.strip().encode())
    return digest.hexdigest()[:16]


def shared_build(target: str, product: str, board: str = "uno") -> Path:
    """``make -C firmware BOARD=<board> <target>`` once per source state; the product's path.

    The build directory is keyed by :func:`_source_key` under the temporary directory, and a
    lock makes pytest-xdist's workers (and later runs) wait for one build and reuse it. The
    build's output is kept beside the product as ``make.log``.
    """
    suffix = target if board == "uno" else f"{board}-{target}"
    build = Path(tempfile.gettempdir()) / f"cablectl-fw-{_source_key()}-{suffix}"
    out = build / product
    with open(f"{build}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not out.is_file():
            staging = Path(tempfile.mkdtemp(prefix="cablectl-fw-build-"))
            proc = subprocess.run(
                [
                    "make",
                    "-C",
                    str(REPO_ROOT / "firmware"),
                    f"BUILD={staging}",
                    f"BOARD={board}",
                    "-j2",
                    target,
                ],
                capture_output=True,
                text=True,
                timeout=300,
                check=False,
            )
            if proc.returncode != 0:
                shutil.rmtree(staging, ignore_errors=True)
                raise AssertionError(
                    f"make -C firmware BOARD={board} {target} failed:\n{proc.stdout}\n{proc.stderr}"
                )
            (staging / "make.log").write_text(proc.stdout + proc.stderr)
            shutil.rmtree(build, ignore_errors=True)
            os.replace(staging, build)
    return out


@functools.cache
def _build(board: str) -> tuple[Path, Path]:
    elf = shared_build("all", "cablectl.elf", board)
    with open(f"{elf.parent}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # simrun is compiled (once) into the same directory
        simrun = build_simrun(elf.parent)
    return elf, simrun


def firmware_backend(board: str = "uno") -> tuple[Path, Path]:
    """(ELF for ``board``, simrun); skips (locally) or fails (CI) if they cannot be built."""
    require_tool("avr-gcc", "avr-g++", "avr-objcopy", "avr-size", "make", "cc")
    why = simavr_available()
    if why is not None:
        if IN_CI:
            pytest.fail(f"required in CI: {why}")
        pytest.skip(why)
    return _build(board)
