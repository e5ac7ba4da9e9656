"""A small threaded TCP listener with a refusal window, shared by every port of the simulator."""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)


class Listener:
    """Accepts connections on ``host:port`` and hands each one to ``handler`` on its own thread.

    ``refusing()`` is asked on every accept: while it is true a new connection is closed at once, which is
    what a client sees when the network is down (docs/ur-rtde-protocol.md 6.4).
    """

    def __init__(
        self,
        name: str,
        host: str,
        port: int,
        handler: Callable[[socket.socket], None],
        refusing: Callable[[], bool] = lambda: False,
    ) -> None:
        self.name = name
        self.host = host
        self.requested_port = port
        self.handler = handler
        self.refusing = refusing
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._workers: list[threading.Thread] = []

    @property
    def port(self) -> int:
        if self._sock is None:
            return self.requested_port
        return int(self._sock.getsockname()[1])

    def start(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self.requested_port))
        except OSError:
            sock.close()
            raise
        sock.listen(16)
        sock.settimeout(0.2)
        self._sock = sock
        self._thread = threading.Thread(
            target=self._accept_loop, name=f"ursim-{self.name}-accept", daemon=True
        )
        self._thread.start()

    def _accept_loop(self) -> None:
        assert self._sock is not None
        while not self._stopping.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            if self.refusing():
                _close_quietly(conn)
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            worker = threading.Thread(
                target=self._serve, args=(conn,), name=f"ursim-{self.name}-conn", daemon=True
            )
            self._workers = [w for w in self._workers if w.is_alive()]
            self._workers.append(worker)
            worker.start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            self.handler(conn)
        except Exception:  # a broken client must not take the listener down
            log.exception("%s connection handler failed", self.name)
        finally:
            _close_quietly(conn)

    def close(self) -> None:
        """Stop accepting (without waiting for the threads; ``stop`` joins them)."""
        self._stopping.set()
        if self._sock is not None:
            _close_quietly(self._sock)

    def stop(self, timeout_s: float = 2.0) -> None:
        self.close()
        if self._thread is not None:
            self._thread.join(timeout_s)
        for w in self._workers:
            w.join(timeout_s)


def _close_quietly(sock: socket.socket) -> None:
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_RDWR)
    with contextlib.suppress(OSError):
        sock.close()
