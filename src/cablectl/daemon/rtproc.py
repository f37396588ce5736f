"""The real-time process: board link and six loops, alone on their own interpreter.

Started by the API process (:class:`~cablectl.daemon.rtclient.RealtimeProcess`) as
``python -m cablectl.daemon.rtproc FD``, with ``FD`` its end of the socket pair
(:mod:`cablectl.daemon.ipc`). Nothing else runs here: no IK, no log output (log records are
forwarded to the API process, which writes them), and of the clients only the small stop
socket (:mod:`cablectl.daemon.stopsocket`: ``estop`` and ``stop``, 8 connections, 1 KiB
lines), so that neither a flooding client nor a slow journal shares the loops' interpreter,
GIL or event loop, and nothing the API process does delays an emergency stop.

Exit status: 0 after a requested shutdown (or SIGTERM/SIGINT, or the API process gone),
70 after an unexpected failure — in every case after an all-zero MOTOR was written.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import os
import pickle
import signal
import socket
import sys
import time
from collections.abc import MutableMapping
from typing import Any

import structlog

from cablectl.daemon.boards import BoardSet
from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.ipc import (
    Channel,
    Command,
    ErrorInfo,
    Event,
    Init,
    Reply,
    Request,
    Shutdown,
    SlowState,
    Started,
    read_first_message,
)
from cablectl.daemon.link import LinkTiming, Opener
from cablectl.daemon.rtcore import CommandRefusedError, LoopDriver
from cablectl.daemon.stopsocket import serve_stop_socket, stop_socket_path
from cablectl.daemon.wiring import Wiring
from cablectl.errors import CablectlError, RpcError
from cablectl.rpc import INTERNAL_ERROR, RpcServer
from cablectl.transport import ByteStream
from cablectl.transport.serial import SerialStream, find_board_port

_log = structlog.get_logger("cablectl.rt")

#: Exit status after an unexpected failure (EX_SOFTWARE).
EXIT_FAILURE = 70
#: How long a shutdown waits for telemetry confirming every duty is zero, s.
SHUTDOWN_CONFIRM_S = 0.5
#: How often counters and latency summaries go to the API process, s.
SLOW_STATE_INTERVAL_S = 0.2


def serial_opener(config: DaemonConfig, board: int = 0) -> Opener:
    """Open board ``board``'s configured port, or (board 0 of a one-board robot without
    one) look the board up by USB VID/PID on each attempt."""

    async def open_port() -> ByteStream:
        port = config.link.port_of(board) or find_board_port()
        return await SerialStream.open(port, config.link.baudrate)

    return open_port


def _forward_logs(channel: Channel) -> None:
    """Send every log record to the API process instead of writing it here."""

    def forward(_logger: Any, method: str, event_dict: MutableMapping[str, Any]) -> Any:
        message = str(event_dict.pop("event", ""))
        fields = {
            k: v if isinstance(v, int | float | str | bool | None) else repr(v)
            for k, v in event_dict.items()
        }
        channel.send(Event("log", time.time(), method, message, fields))
        raise structlog.DropEvent

    structlog.configure(
        processors=[structlog.contextvars.merge_contextvars, forward],
        cache_logger_on_first_use=True,
    )


def _set_priority(config: DaemonConfig) -> tuple[int, str]:
    """Apply the configured niceness and scheduling policy; return what is in force."""
    rt = config.realtime
    if rt.nice is not None:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, rt.nice)
        except OSError as exc:
            _log.warning("cannot_set_nice", nice=rt.nice, error=str(exc))
    policy = "other"
    if rt.sched_fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.sched_fifo_priority))
            policy = f"fifo:{rt.sched_fifo_priority}"
        except (OSError, AttributeError) as exc:
            _log.warning("cannot_set_sched_fifo", error=str(exc))
    if rt.cpu is not None:
        try:
            os.sched_setaffinity(0, {rt.cpu})
        except (OSError, AttributeError) as exc:
            _log.warning("cannot_set_affinity", cpu=rt.cpu, error=str(exc))
    return os.getpriority(os.PRIO_PROCESS, 0), policy


class RealtimeService:
    """The real-time process's objects and its run loop."""

    def __init__(self, config: DaemonConfig, sock: socket.socket) -> None:
        self.config = config
        self.channel = Channel(sock, self._on_message, self._on_eof)
        self.driver = LoopDriver(
            config,
            publish=lambda state: self.channel.send(state, droppable=True),
            emit=self.channel.send,
        )
        lc = config.link
        robot = config.robot()
        wiring = Wiring.of(robot)
        self.link = BoardSet(
            wiring,
            [serial_opener(config, b) for b in range(wiring.boards)],
            self.driver,
            board_config=config.board_config(self.driver.calibration),
            names=[lc.port_of(b) or f"board {b}" for b in range(wiring.boards)],
            timing=LinkTiming(
                handshake_timeout_s=lc.handshake_timeout_s,
                telemetry_timeout_s=lc.telemetry_timeout_s,
                backoff_min_s=lc.backoff_min_s,
                backoff_max_s=lc.backoff_max_s,
                max_sample_age_s=config.max_sample_age_s,
                repeat_command_s=config.repeat_command_s,
                repeat_hold_s=config.safety.repeat_hold_ms * 1e-3,
                repeat_fade_s=config.safety.repeat_fade_ms * 1e-3,
            ),
            baudrate=lc.baudrate,
        )
        self.driver.attach(self.link)
        self._stop = asyncio.Event()
        self._shutdown_ids: list[int] = []

    def _on_message(self, message: object) -> None:
        if not isinstance(message, Request):
            _log.warning("unexpected_message", type=type(message).__name__)
            return
        if isinstance(message.command, Shutdown):
            self._shutdown_ids.append(message.id)
            self._stop.set()
            return
        try:
            result = self.driver.execute(message.command)
        except CommandRefusedError as exc:
            self.channel.send(Reply(message.id, error=exc.info))
        except Exception as exc:  # a bug: refuse, stop driving, keep the board safe
            _log.exception("command_failed", command=type(message.command).__name__)
            self.driver.stop_driving()
            self.channel.send(Reply(message.id, error=ErrorInfo(INTERNAL_ERROR, repr(exc))))
        else:
            self.channel.send(Reply(message.id, result=result))

    def _execute_local(self, command: Command) -> dict[str, Any]:
        """Run a command of the stop socket: as one of the API process, answered in place."""
        try:
            return self.driver.execute(command)
        except CommandRefusedError as exc:
            raise RpcError(exc.info.code, exc.info.message, exc.info.data) from None
        except Exception:
            _log.exception("command_failed", command=type(command).__name__)
            self.driver.stop_driving()
            raise

    async def _open_stop_socket(self) -> RpcServer | None:
        """Serve ``estop``/``stop`` here, beside the API socket (protocol.md §2.1a)."""
        api = self.config.api
        path = stop_socket_path(api.socket)
        try:
            return await serve_stop_socket(path, self._execute_local, mode=api.socket_mode)
        except CablectlError as exc:
            # The API's estop still works; say loudly that the fast path is missing.
            _log.error("stop_socket_unavailable", path=path, error=str(exc))
            self.channel.send(
                Event("error", time.time(), "realtime", f"no stop socket at {path}: {exc}")
            )
            return None

    def _on_eof(self) -> None:
        self._stop.set()  # the API process is gone: stop driving and exit

    async def _slow_loop(self) -> None:
        driver, link = self.driver, self.link
        while True:
            timing = link.timing_summary()
            timing["compute_time_max_us"] = driver.compute_time_max_s * 1e6
            timing["ipc_states_dropped"] = self.channel.dropped
            self.channel.send(
                SlowState(link.stats(), timing, driver.motion_summary(), link.boards_summary()),
                droppable=True,
            )
            await asyncio.sleep(SLOW_STATE_INTERVAL_S)

    async def _stop_motors(self) -> None:
        """Zero every duty and wait (bounded) for the board to confirm it."""
        self.driver.stopping = True
        self.driver.stop_driving()
        deadline = time.monotonic() + SHUTDOWN_CONFIRM_S
        while time.monotonic() < deadline and not self.driver.board_confirms_zero():
            self.link.send_zero()
            await asyncio.sleep(0.01)

    async def run(self) -> int:
        """Serve until asked to stop; return the exit status."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._stop.set)
        self.channel.start()
        stop_server = await self._open_stop_socket()
        nice, policy = _set_priority(self.config)
        # Everything built so far lives as long as the process: keep it out of the collector's
        # scans, so collections during operation stay short.
        gc.collect()
        gc.freeze()
        self.channel.send(Started(os.getpid(), nice, policy))
        status = 0
        try:
            async with asyncio.TaskGroup() as tg:
                link_task = tg.create_task(self.link.run(), name="cablectl-link")
                slow_task = tg.create_task(self._slow_loop(), name="cablectl-rt-slow")
                await self._stop.wait()
                await self._stop_motors()
                link_task.cancel()
                slow_task.cancel()
        except* Exception:
            _log.exception("realtime_task_failed")
            status = EXIT_FAILURE
        finally:
            self.driver.stop_driving()
            if stop_server is not None:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(stop_server.aclose(), 1.0)
            for ident in self._shutdown_ids:
                self.channel.send(Reply(ident, result={"stopped": True}))
            await asyncio.sleep(0.05)  # let the replies and the last log records go out
            self.channel.close()
        return status


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m cablectl.daemon.rtproc FD``."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or not args[0].isdigit():
        sys.stderr.write("usage: python -m cablectl.daemon.rtproc FD (started by the daemon)\n")
        return 2
    sock = socket.socket(fileno=int(args[0]))
    sock.setblocking(True)
    sock.settimeout(30.0)
    try:
        init = read_first_message(sock)
    except (OSError, pickle.UnpicklingError, EOFError, CablectlError) as exc:
        sys.stderr.write(f"cablectl realtime: no configuration from the daemon: {exc}\n")
        return 2
    if not isinstance(init, Init):
        sys.stderr.write("cablectl realtime: the first message is not Init\n")
        return 2
    config = DaemonConfig.model_validate_json(init.config_json)

    async def run() -> int:
        service = RealtimeService(config, sock)
        _forward_logs(service.channel)
        return await service.run()

    with contextlib.suppress(KeyboardInterrupt):
        return asyncio.run(run())
    return 0


if __name__ == "__main__":
    sys.exit(main())
