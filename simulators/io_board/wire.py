"""Board side of the wire format (docs/io-board-protocol.md section 1), written from the document.

Deliberately independent of ``drivers.io_board.codec``: the golden vectors of the document are tested
against both, which is what keeps the two sides honest.
"""

from __future__ import annotations


def _make_crc_table() -> list[int]:
    table = []
    for n in range(256):
        value = n << 8
        for _ in range(8):
            value = (value << 1) ^ 0x1021 if value & 0x8000 else value << 1
        table.append(value & 0xFFFF)
    return table


_CRC_TABLE = _make_crc_table()


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE, table-driven as a firmware would do it."""
    crc = 0xFFFF
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]
    return crc


def stuff(data: bytes) -> bytes:
    """COBS-encode: split at zeros; each piece is sent as (len + 1) followed by its bytes."""
    out = bytearray()
    for piece in data.split(b"\x00"):
        while len(piece) >= 254:
            out.append(0xFF)
            out += piece[:254]
            piece = piece[254:]
        out.append(len(piece) + 1)
        out += piece
    return bytes(out)


def unstuff(data: bytes) -> bytes | None:
    """COBS-decode; ``None`` for an invalid encoding."""
    out = bytearray()
    pos = 0
    while pos < len(data):
        code = data[pos]
        if code == 0 or pos + code > len(data):
            return None
        out += data[pos + 1 : pos + code]
        pos += code
        if code < 0xFF and pos < len(data):
            out.append(0)
    return bytes(out)


def build(seq: int, msg_type: int, payload: bytes = b"") -> bytes:
    body = bytes([seq & 0xFF, msg_type & 0xFF]) + payload
    crc = crc16(body)
    return stuff(body + bytes([crc & 0xFF, crc >> 8])) + b"\x00"


class Splitter:
    """Collects bytes, yields (seq, type, payload) of the valid frames; counts the rest as garbled."""

    MAX_UNDELIMITED = 512

    def __init__(self) -> None:
        self._pending = b""
        self.garbled = 0

    def push(self, data: bytes) -> list[tuple[int, int, bytes]]:
        self._pending += data
        *chunks, self._pending = self._pending.split(b"\x00")
        if len(self._pending) > self.MAX_UNDELIMITED:
            self._pending = b""
            self.garbled += 1
        frames = []
        for chunk in chunks:
            if not chunk:
                continue
            body = unstuff(chunk)
            if body is None or len(body) < 4 or crc16(body[:-2]) != body[-2] | body[-1] << 8:
                self.garbled += 1
                continue
            frames.append((body[0], body[1], body[2:-2]))
        return frames
