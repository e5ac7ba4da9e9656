"""``NetStereoCamera``: client of the virtual camera wire protocol (docs/camera-protocol.md).

Frames are requested by trigger id; the server waits for the pair, so one request covers rendering and
transfer. Every failure (timeout, dropped pair, wrong trigger id, broken connection) is a ``CommError``;
the connection is rebuilt on the next request after any failure, since its stream state is then unknown.
"""

from __future__ import annotations

import json
import socket
import struct
import threading
from typing import Any
from urllib.parse import urlparse

import numpy as np

from station.errors import CommError
from station.interfaces import FramePair

PROTOCOL_VERSION = 1
TRANSFER_MARGIN_S = 1.0  # beyond the server-side wait: header + two images over loopback or GigE
MAX_HEADER_BYTES = 65536
DEVICE = "camera"


def parse_tcp_url(url: str) -> tuple[str, int]:
    parsed = urlparse(url)
    if parsed.scheme != "tcp" or not parsed.hostname or parsed.port is None:
        raise CommError(f"camera URL must be tcp://HOST:PORT, got {url!r}", device=DEVICE)
    return parsed.hostname, parsed.port


def _recv_exact(sock: socket.socket, n: int) -> bytearray:
    """``n`` bytes straight into one buffer (``recv_into``: no chunk objects, no joining copies)."""
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:], min(n - got, 1 << 22))
        if not k:
            raise ConnectionError("server closed the connection")
        got += k
    return buf


def send_message(sock: socket.socket, header: dict[str, Any], payload: bytes = b"") -> None:
    body = json.dumps({**header, "payload_bytes": len(payload)}).encode()
    sock.sendall(struct.pack(">I", len(body)) + body + payload)


def recv_message(sock: socket.socket) -> tuple[dict[str, Any], bytes | bytearray]:
    (n,) = struct.unpack(">I", _recv_exact(sock, 4))
    if n > MAX_HEADER_BYTES:
        raise ValueError(f"header of {n} bytes")
    header = json.loads(_recv_exact(sock, n))
    if not isinstance(header, dict):
        raise ValueError("header is not a JSON object")
    size = int(header.get("payload_bytes", 0))
    return header, _recv_exact(sock, size) if size else b""


class NetStereoCamera:
    """A stereo camera served over TCP: ``NetStereoCamera("tcp://127.0.0.1:5000")``."""

    def __init__(self, url: str, timeout_s: float = 2.0) -> None:
        self.url = url
        self.timeout_s = timeout_s
        self._address = parse_tcp_url(url)
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self.server_info: dict[str, Any] = {}
        with self._lock:
            self._connect()

    def wait_pair(self, trigger_id: int, timeout_s: float) -> FramePair:
        request = {"op": "get_pair", "trigger_id": int(trigger_id), "timeout_ms": round(timeout_s * 1000)}
        header, payload = self._request(request, timeout_s + TRANSFER_MARGIN_S)
        if header.get("op") == "error":
            code = header.get("code", "?")
            raise CommError(
                f"no frame pair for trigger {trigger_id}: {code} ({header.get('message', '')})",
                device=DEVICE,
                detail={"trigger_id": trigger_id, "server_code": code, "timeout_s": timeout_s},
            )
        return self._pair_from(trigger_id, header, payload)

    def status(self) -> dict[str, Any]:
        header, _ = self._request({"op": "status"}, self.timeout_s)
        return header

    def close(self) -> None:
        with self._lock:
            self._drop()

    # --- internals ------------------------------------------------------------------------------------

    def _connect(self) -> None:
        try:
            sock = socket.create_connection(self._address, timeout=self.timeout_s)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            send_message(sock, {"op": "hello", "version": PROTOCOL_VERSION})
            header, _ = recv_message(sock)
        except (OSError, ValueError) as exc:
            raise CommError(f"cannot reach camera server {self.url}: {exc}", device=DEVICE) from exc
        if header.get("op") != "hello" or header.get("version") != PROTOCOL_VERSION:
            sock.close()
            raise CommError(
                f"camera server {self.url} refused protocol {PROTOCOL_VERSION}: {header}", device=DEVICE
            )
        self._sock = sock
        self.server_info = header

    def _drop(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _request(self, header: dict[str, Any], deadline_s: float) -> tuple[dict[str, Any], bytes | bytearray]:
        with self._lock:
            if self._sock is None:
                self._connect()
            assert self._sock is not None
            try:
                self._sock.settimeout(deadline_s)
                send_message(self._sock, header)
                return recv_message(self._sock)
            except TimeoutError as exc:
                self._drop()
                raise CommError(
                    f"camera server {self.url}: no reply within {deadline_s:.2f} s", device=DEVICE
                ) from exc
            except (OSError, ValueError) as exc:
                self._drop()
                raise CommError(f"camera server {self.url}: {exc}", device=DEVICE) from exc

    def _pair_from(self, trigger_id: int, header: dict[str, Any], payload: bytes | bytearray) -> FramePair:
        got = header.get("trigger_id")
        if header.get("op") != "pair" or got != trigger_id:
            raise CommError(
                f"asked for trigger {trigger_id}, server sent {header.get('op')} for trigger {got}",
                device=DEVICE,
                detail={"trigger_id": trigger_id, "received_trigger_id": got},
            )
        try:
            w, h = int(header["width"]), int(header["height"])
            n_left, n_right = int(header["left_bytes"]), int(header["right_bytes"])
            if header.get("encoding") != "mono8" or n_left != w * h or n_right != w * h:
                raise ValueError(f"{header.get('encoding')} {n_left}+{n_right} bytes for {w} x {h}")
            if len(payload) != n_left + n_right:
                raise ValueError(f"payload of {len(payload)} bytes, header says {n_left + n_right}")
            # views of the payload buffer (a bytearray this pair alone holds: writable, no copies)
            left = np.frombuffer(payload, np.uint8, n_left).reshape(h, w)
            right = np.frombuffer(payload, np.uint8, n_right, offset=n_left).reshape(h, w)
            if not isinstance(payload, bytearray):
                left, right = left.copy(), right.copy()
            meta = dict(header.get("meta") or {})
            meta["t_board_us"] = header.get("t_board_us")
            return FramePair(
                trigger_id=trigger_id,
                left=left,
                right=right,
                t_exposure_s=float(header["t_exposure_s"]),
                exposure_us=int(header.get("exposure_us", 0)),
                meta=meta,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CommError(f"malformed frame pair for trigger {trigger_id}: {exc}", device=DEVICE) from exc
