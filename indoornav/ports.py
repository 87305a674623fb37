"""Free loopback TCP ports for the processes this one starts."""

from __future__ import annotations

import socket
import threading

_given: set[int] = set()
_lock = threading.Lock()


def free_port(host: str = "127.0.0.1") -> int:
    """A port nothing listens on now, and never one this process handed out before.

    The probe socket is closed before the port is used, and the kernel may then give the
    same port to the next probe: two components handed one port collide (a Ray node given
    one port for two of its servers refuses to start). Remembering what was handed out
    rules that out within a process; another process may still take a port in between.
    """
    with _lock:
        for _ in range(1000):
            with socket.socket() as s:
                s.bind((host, 0))
                port = s.getsockname()[1]
            if port not in _given:
                _given.add(port)
                return port
    raise RuntimeError("no free port found that was not handed out already")
