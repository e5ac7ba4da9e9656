"""The fault-injection control port every simulator process offers: one JSON document per line.

A request line is handed to ``handle`` (which never raises: bad input gets an error reply), its reply
goes back as one JSON line. Shared so the cell and the UR controller speak exactly the same framing.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Callable
from typing import Any


def serve_json_lines(
    sock: socket.socket,
    handle: Callable[[str], dict[str, Any]],
    stopping: Callable[[], bool],
    poll_s: float = 0.2,
) -> None:
    """Answer request lines on ``sock`` until the peer closes, the socket fails or ``stopping()``."""
    sock.settimeout(poll_s)
    buf = b""
    while not stopping():
        try:
            data = sock.recv(65536)
        except TimeoutError:
            continue
        except OSError:
            return
        if not data:
            return
        buf += data
        while b"\n" in buf:
            raw, buf = buf.split(b"\n", 1)
            if raw.strip():
                reply = handle(raw.decode("utf-8", errors="replace"))
                sock.sendall((json.dumps(reply) + "\n").encode("utf-8"))
