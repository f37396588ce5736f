"""The unit's MemoryDenyWriteExecute=yes does not break the daemon's stack.

systemd implements it with a seccomp filter; the kernel's prctl(PR_SET_MDWE) (Linux >= 6.3)
enforces the same rule (no writable+executable mappings), so a child process under it imports
and exercises numpy, pydantic, structlog, pyserial and the RPC server and client.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

CHILD = textwrap.dedent(
    """
    import ctypes, mmap, sys
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(65, 1, 0, 0, 0) != 0:  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
        print("NO-MDWE"); sys.exit(0)
    try:
        mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    except OSError:
        pass
    else:
        raise SystemExit("W+X mapping was allowed: MDWE not in force")

    import asyncio, io, shutil, tempfile
    import numpy as np
    import pydantic, serial, serial_asyncio, structlog
    from serial.tools import list_ports
    from cablectl.rpc import ClientContext, Dispatcher, RpcClient, serve_unix
    from cablectl.service import configure_logging

    rng = np.random.default_rng(1)
    a = rng.normal(size=(120, 120))
    x = np.linalg.solve(a, np.ones(120))
    assert np.allclose(a @ x, 1.0)
    assert np.linalg.svd(a, compute_uv=False)[0] > 0
    list_ports.comports()
    configure_logging(json=True, stream=io.StringIO())

    class P(pydantic.BaseModel):
        v: float

    d = Dispatcher()

    @d.method("double")
    async def double(p: P, ctx: ClientContext) -> float:
        return 2 * p.v

    async def main() -> None:
        directory = tempfile.mkdtemp(dir="/tmp")
        try:
            async with await serve_unix(directory + "/s", d):
                async with await RpcClient.connect_unix(directory + "/s") as c:
                    assert await c.call("double", {"v": 1.5}) == 3.0
        finally:
            shutil.rmtree(directory)

    asyncio.run(main())
    print("OK")
    """
)


def test_stack_runs_without_writable_executable_memory() -> None:
    proc = subprocess.run(
        [sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=120, check=False
    )
    if proc.stdout.strip() == "NO-MDWE":
        pytest.skip("kernel without PR_SET_MDWE (Linux < 6.3)")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith("OK")
