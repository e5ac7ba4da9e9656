"""Server side of the camera wire format (docs/camera-protocol.md): length-prefixed JSON + raw payload."""

from __future__ import annotations

import json
import socket
import struct
from typing import Any

MAX_HEADER_BYTES = 65536


def read_exact(sock: socket.socket, n: int) -> bytes | None:
    """``n`` bytes, or None when the peer closed the connection first."""
    chunks = []
    while n:
        data = sock.recv(min(n, 1 << 20))
        if not data:
            return None
        chunks.append(data)
        n -= len(data)
    return b"".join(chunks)


def read_message(sock: socket.socket) -> tuple[dict[str, Any], bytes] | None:
    prefix = read_exact(sock, 4)
    if prefix is None:
        return None
    size = int.from_bytes(prefix, "big")
    if size > MAX_HEADER_BYTES:
        raise ValueError(f"header of {size} bytes")
    raw = read_exact(sock, size)
    if raw is None:
        return None
    header = json.loads(raw.decode("utf-8"))
    if not isinstance(header, dict):
        raise ValueError("header must be a JSON object")
    extra = int(header.get("payload_bytes", 0))
    payload = read_exact(sock, extra) if extra else b""
    if payload is None:
        return None
    return header, payload


def _jsonable(value: Any) -> Any:
    """Renderer truth may hold numpy values; the wire carries plain JSON."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def write_message(sock: socket.socket, header: dict[str, Any], *payload: bytes | memoryview) -> None:
    """One message; payload parts are sent as they are (an image's memoryview: no copy of it)."""
    total = sum(memoryview(p).nbytes for p in payload)
    raw = json.dumps(dict(header, payload_bytes=total), default=_jsonable).encode("utf-8")
    sock.sendall(struct.pack(">I", len(raw)) + raw)
    for part in payload:
        sock.sendall(part)


def image_bytes(image: Any) -> memoryview:
    """The bytes of a C-contiguous uint8 image as a flat memoryview (for ``write_message``, no copy)."""
    return memoryview(image).cast("B")
