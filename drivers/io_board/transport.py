"""Serial transport of the IO board: a port from ``serial.serial_for_url``, a reader thread, exchanges.

One exchange = one command frame out, the reply with the same ``seq`` back, under one deadline. Several
exchanges may be in flight (the heartbeat thread beside the caller). Events from the board go to a
callback. Every pyserial/OS exception is wrapped into ``CommError`` here, and a failing port marks the link
down: exchanges in flight fail at once instead of waiting for their deadline.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import serial

from drivers.io_board import codec
from station.errors import CommError

log = logging.getLogger(__name__)
READ_POLL_S = 0.02


@dataclass
class _Pending:
    done: threading.Event = field(default_factory=threading.Event)
    reply: codec.Frame | None = None
    t_recv_s: float = 0.0
    error: str | None = None


@dataclass(frozen=True)
class Exchange:
    """A reply and the host monotonic times just before sending and at receipt (a clock sample)."""

    reply: codec.Frame
    t_sent_s: float
    t_recv_s: float

    @property
    def round_trip_s(self) -> float:
        return self.t_recv_s - self.t_sent_s


class SerialLink:
    def __init__(
        self,
        url: str,
        *,
        baudrate: int = 115200,
        on_event: Callable[[codec.Frame], None] | None = None,
        device: str = "io_board",
    ) -> None:
        self.url = url
        self.baudrate = baudrate
        self.device = device
        self._on_event = on_event
        self._port: Any = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()  # guards _pending, _seq, _port writes
        self._pending: dict[int, _Pending] = {}
        self._seq = 0
        self._connected = False
        self.decoder = codec.FrameDecoder()
        self.stale_replies = 0
        self.disconnects = 0

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def bad_frames(self) -> int:
        return self.decoder.bad_frames

    def open(self) -> None:
        self.close()
        try:
            port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=READ_POLL_S)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise CommError(
                f"cannot open {self.url}: {exc}", device=self.device, detail={"url": self.url}
            ) from exc
        self._port = port
        self.decoder = codec.FrameDecoder()
        self._stop.clear()
        self._connected = True
        self._reader = threading.Thread(target=self._read_loop, name=f"{self.device}-reader", daemon=True)
        self._reader.start()

    def close(self) -> None:
        self._stop.set()
        reader = self._reader
        if reader is not None and reader is not threading.current_thread():
            reader.join(timeout=1.0)
        self._reader = None
        self._mark_down("link closed")
        port, self._port = self._port, None
        if port is not None:
            self._release(port)

    def _release(self, port: Any) -> None:
        """Close a port we no longer use; a failed port is closed at once so no half-open socket lingers."""
        with self._lock:
            if self._port is port:
                self._port = None
        if self.url.startswith("socket://"):
            # pyserial's socket close sleeps 0.3 s after closing; nothing waits for it, so do it aside
            threading.Thread(target=self._close_port, args=(port,), name="port-close", daemon=True).start()
        else:
            self._close_port(port)

    def _close_port(self, port: Any) -> None:
        try:
            port.close()
        except (serial.SerialException, OSError) as exc:
            log.debug("closing %s: %s", self.url, exc)

    def exchange(self, msg_type: int, payload: bytes, timeout_s: float) -> Exchange:
        """Send one command and wait for its reply (or an error reply) until ``timeout_s``."""
        pending = _Pending()
        with self._lock:
            if not self._connected or self._port is None:
                raise CommError(f"{self.url} is not connected", device=self.device)
            seq = self._next_seq()
            self._pending[seq] = pending
            data = codec.encode_frame(codec.Frame(seq, msg_type, payload))
            t_sent = time.monotonic()
            try:
                self._port.write(data)
            except (serial.SerialException, OSError) as exc:
                self._pending.pop(seq, None)
                if self._connected:  # the write saw the pulled cable before the reader did
                    self.disconnects += 1
                self._connected = False
                raise CommError(f"write to {self.url} failed: {exc}", device=self.device) from exc
        done = pending.done.wait(timeout_s)
        with self._lock:
            self._pending.pop(seq, None)
        if pending.reply is not None:
            return Exchange(pending.reply, t_sent, pending.t_recv_s)
        if pending.error is not None:
            raise CommError(f"{pending.error} during command 0x{msg_type:02X}", device=self.device)
        assert not done
        raise CommError(
            f"no reply to command 0x{msg_type:02X} within {timeout_s:.3f} s",
            device=self.device,
            detail={"command": msg_type, "seq": seq, "timeout_s": timeout_s},
        )

    def _next_seq(self) -> int:
        for _ in range(256):
            self._seq = (self._seq + 1) & 0xFF
            if self._seq not in self._pending:
                return self._seq
        raise CommError("256 exchanges in flight", device=self.device)

    def _read_loop(self) -> None:
        port = self._port
        while not self._stop.is_set() and port is not None:
            try:
                data = port.read(max(1, port.in_waiting))
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                if not self._stop.is_set():
                    log.warning("%s disconnected: %s", self.url, exc)
                    with self._lock:
                        if self._connected:  # not already counted by a failed write
                            self.disconnects += 1
                    self._mark_down(f"{self.url} disconnected ({exc})")
                    self._release(port)
                return
            if not data:
                continue
            t_recv = time.monotonic()
            for frame in self.decoder.feed(data):
                self._dispatch(frame, t_recv)

    def _dispatch(self, frame: codec.Frame, t_recv_s: float) -> None:
        if codec.is_event(frame.msg_type):
            if self._on_event is not None:
                try:
                    self._on_event(frame)
                except Exception:  # a faulty callback must not kill the reader
                    log.exception("event callback failed")
            return
        with self._lock:
            pending = self._pending.get(frame.seq)
            if pending is None or pending.done.is_set():
                self.stale_replies += 1
                return
            pending.reply = frame
            pending.t_recv_s = t_recv_s
            pending.done.set()

    def _mark_down(self, reason: str) -> None:
        with self._lock:
            self._connected = False
            for pending in self._pending.values():
                if not pending.done.is_set():
                    pending.error = reason
                    pending.done.set()
