"""systemd socket activation (``sd_listen_fds(3)``) with the stdlib.

With a ``.socket`` unit, systemd binds the listening socket itself and passes it to the
service as file descriptor 3 onwards, announced by ``$LISTEN_PID`` and ``$LISTEN_FDS``. The
daemon hands such a socket to :func:`cablectl.rpc.serve_socket` instead of binding one.
"""

from __future__ import annotations

import os
import socket
from collections.abc import MutableMapping
from typing import Final

SD_LISTEN_FDS_START: Final = 3
_VARIABLES: Final = ("LISTEN_PID", "LISTEN_FDS", "LISTEN_FDNAMES")


def listen_fds(
    *, unset_environment: bool = True, env: MutableMapping[str, str] | None = None
) -> list[socket.socket]:
    """Return the sockets passed by systemd (empty when not socket-activated).

    Like ``sd_listen_fds``: only honoured when ``$LISTEN_PID`` is this process; the
    descriptors are made close-on-exec, and the variables are removed (by default) so that
    child processes do not take the sockets for theirs.
    """
    environ = os.environ if env is None else env
    pid_text, count_text = environ.get("LISTEN_PID", ""), environ.get("LISTEN_FDS", "")
    if unset_environment:
        for name in _VARIABLES:
            environ.pop(name, None)
    try:
        pid, count = int(pid_text), int(count_text)
    except ValueError:
        return []
    if pid != os.getpid() or count <= 0:
        return []
    sockets = []
    for fd in range(SD_LISTEN_FDS_START, SD_LISTEN_FDS_START + count):
        os.set_inheritable(fd, False)
        sockets.append(socket.socket(fileno=fd))
    return sockets
