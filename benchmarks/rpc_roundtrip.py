"""RPC figures over a real Unix socket: call latency, pipelined throughput, notification rate.

Run: .venv/bin/python benchmarks/rpc_roundtrip.py
"""

from __future__ import annotations

import asyncio
import shutil
import statistics
import tempfile
import time

from pydantic import BaseModel

from cablectl.rpc import ClientContext, Dispatcher, RpcClient, serve_unix
from cablectl.service import configure_logging


class Move(BaseModel):
    lengths_mm: list[float]
    speed_mm_s: float = 5.7


def make_dispatcher() -> Dispatcher:
    d = Dispatcher()

    @d.method("move")
    async def move(params: Move, ctx: ClientContext) -> dict[str, object]:
        return {"accepted": True, "lengths_mm": params.lengths_mm}

    return d


async def main() -> None:
    directory = tempfile.mkdtemp(prefix="rpcb", dir="/tmp")
    path = directory + "/s.sock"
    params = {"lengths_mm": [10.0, 20.0, 30.0, 40.0, 50.0, 60.0]}
    try:
        async with await serve_unix(path, make_dispatcher(), max_queue=4096) as server:
            async with await RpcClient.connect_unix(path) as client:
                for _ in range(200):  # warm-up
                    await client.call("move", params)
                n = 3000
                samples = []
                for _ in range(n):
                    t0 = time.perf_counter()
                    await client.call("move", params)
                    samples.append(time.perf_counter() - t0)
                samples.sort()
                print(
                    f"sequential call latency over {n} calls: "
                    f"median {statistics.median(samples) * 1e6:.0f} us, "
                    f"p99 {samples[int(0.99 * n)] * 1e6:.0f} us"
                )

                batch, rounds = 50, 60
                t0 = time.perf_counter()
                for _ in range(rounds):
                    await asyncio.gather(*(client.call("move", params) for _ in range(batch)))
                dt = time.perf_counter() - t0
                print(f"pipelined ({batch} in flight): {batch * rounds / dt:.0f} calls/s")

            clients = [await RpcClient.connect_unix(path, notification_buffer=100_000)]
            clients += [
                await RpcClient.connect_unix(path, notification_buffer=100_000) for _ in range(3)
            ]
            await asyncio.sleep(0.05)
            total = 5000
            telemetry = {"t_s": 0.0, "lengths_mm": [1.0] * 6, "sensors": [512] * 6}
            t0 = time.perf_counter()
            publish_dt = 0.0  # time spent inside notify_all only (encode once + 4 enqueues)
            for i in range(total):
                t1 = time.perf_counter()
                server.notify_all("telemetry", telemetry)
                publish_dt += time.perf_counter() - t1
                if i % 100 == 0:
                    await asyncio.sleep(0)

            async def drain(c: RpcClient) -> int:
                got = 0
                async for _ in c.notifications():
                    got += 1
                    if got == total:
                        break
                return got

            counts = await asyncio.wait_for(asyncio.gather(*(drain(c) for c in clients)), 60)
            dt = time.perf_counter() - t0
            print(
                f"notify_all to {len(clients)} clients: {total} notifications, "
                f"{publish_dt / total * 1e6:.1f} us per notify_all call, "
                f"{sum(counts) / dt:.0f} delivered/s, dropped {server.stats.notifications_dropped}"
            )
            for c in clients:
                await c.close()
    finally:
        shutil.rmtree(directory, ignore_errors=True)


if __name__ == "__main__":
    configure_logging(level="warning")
    asyncio.run(main())
