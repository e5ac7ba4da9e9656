"""Dashboard server (port 29999): a greeting line, then one answer line per command line.

Answers are the strings the ur_rtde client checks (docs/ur-rtde-protocol.md 4); the exact ones (``Stopped``,
``Protective stop releasing``, ``Starting program``, ``Pausing program``) are kept exact.
"""

from __future__ import annotations

import contextlib
import socket
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from simulators.ur_controller.controller import URControllerSim

GREETING = "Connected: Universal Robots Dashboard Server"


class DashboardConnection:
    def __init__(self, sim: URControllerSim, sock: socket.socket) -> None:
        self.sim = sim
        self.sock = sock
        self.closed = False
        self.kind = "dashboard"

    def close(self) -> None:
        self.closed = True
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)

    def _send(self, line: str) -> None:
        self.sock.sendall((line + "\n").encode("utf-8"))

    def serve(self) -> None:
        self.sock.settimeout(0.2)
        buf = b""
        try:
            self._send(GREETING)
            while not self.closed and not self.sim.stopping:
                try:
                    data = self.sock.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    break
                if not data:
                    break
                buf += data
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    cmd = raw.decode("utf-8", errors="replace").strip()
                    if not cmd:
                        continue
                    answer, close_after = self.sim.dashboard_command(cmd)
                    self._send(answer)
                    if close_after:
                        return
        except OSError:
            pass
        finally:
            self.closed = True
            self.sim.forget_connection(self)
