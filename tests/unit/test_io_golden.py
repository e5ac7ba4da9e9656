"""The golden byte vectors of docs/io-board-protocol.md, checked against BOTH sides independently.

The vectors are read from the document itself, so the document, the driver codec and the emulator's wire
code cannot drift apart without a failing test.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from drivers.io_board import codec
from simulators.io_board import wire

DOC = Path(__file__).resolve().parents[2] / "docs" / "io-board-protocol.md"
ROW = re.compile(
    r"^\| (?P<name>[^|]+?) \| (?P<seq>[0-9a-f]{2}) \| (?P<type>[0-9a-f]{2}) "
    r"\| (?P<payload>[^|]+) \| `(?P<wire>[0-9a-f ]+)` \|$"
)


def _vectors() -> list[tuple[str, int, int, bytes, bytes]]:
    out = []
    for line in DOC.read_text().splitlines():
        m = ROW.match(line)
        if m:
            payload = m["payload"].strip().strip("`")
            out.append(
                (
                    m["name"],
                    int(m["seq"], 16),
                    int(m["type"], 16),
                    bytes.fromhex(payload) if payload != "-" else b"",
                    bytes.fromhex(m["wire"]),
                )
            )
    return out


VECTORS = _vectors()


def test_document_lists_the_vectors() -> None:
    names = " ".join(v[0] for v in VECTORS)
    assert len(VECTORS) >= 16
    for needed in ("HELLO", "HEARTBEAT", "SET_LASER", "ARM", "FIRE", "GET_STATUS", "ERROR", "EVT_WATCHDOG"):
        assert needed in names


@pytest.mark.parametrize(
    ("name", "seq", "msg_type", "payload", "wire_bytes"), VECTORS, ids=[v[0] for v in VECTORS]
)
def test_driver_codec_matches_golden_vector(
    name: str, seq: int, msg_type: int, payload: bytes, wire_bytes: bytes
) -> None:
    assert codec.encode_frame(codec.Frame(seq, msg_type, payload)) == wire_bytes
    decoder = codec.FrameDecoder()
    assert decoder.feed(wire_bytes) == [codec.Frame(seq, msg_type, payload)]


@pytest.mark.parametrize(
    ("name", "seq", "msg_type", "payload", "wire_bytes"), VECTORS, ids=[v[0] for v in VECTORS]
)
def test_emulator_wire_matches_golden_vector(
    name: str, seq: int, msg_type: int, payload: bytes, wire_bytes: bytes
) -> None:
    assert wire.build(seq, msg_type, payload) == wire_bytes
    assert wire.Splitter().push(wire_bytes) == [(seq, msg_type, payload)]


def test_crc_check_value_on_both_sides() -> None:
    assert codec.crc16_ccitt(b"123456789") == 0x29B1
    assert wire.crc16(b"123456789") == 0x29B1


def test_golden_payloads_parse_to_their_meaning() -> None:
    by_name = {v[0]: v for v in VECTORS}
    fire = next(v for n, v in by_name.items() if n.startswith("FIRE reply"))
    reply = codec.parse_trigger(fire[3])
    assert (reply.trigger_id, reply.t_board_us, reply.pulse_width_us, reply.laser_power_pct) == (
        42,
        5_000_000,
        200,
        75.0,
    )
    status = codec.parse_status(next(v for n, v in by_name.items() if n.startswith("GET_STATUS reply"))[3])
    assert status.interlock_closed and status.laser_on and status.watchdog_enabled and not status.armed
    assert status.temperature_c == pytest.approx(31.5)
    assert status.inputs["part_present"] and status.outputs["part_ok"] and not status.faults
    laser = next(v for n, v in by_name.items() if n.startswith("SET_LASER on"))
    assert laser[3] == codec.pack_set_laser(True, 75.0)
    arm = next(v for n, v in by_name.items() if n.startswith("ARM"))
    assert arm[3] == codec.pack_arm(200, 500, 3)
    err = codec.parse_error(next(v for n, v in by_name.items() if n.startswith("ERROR"))[3])
    assert err.name == "INTERLOCK_OPEN" and err.command == codec.Msg.SET_LASER
    wd = next(v for n, v in by_name.items() if n.startswith("EVT_WATCHDOG"))
    event = codec.parse_event(codec.Frame(wd[1], wd[2], wd[3]))
    assert (event.kind, event.value, event.t_board_us) == ("watchdog", 500, 7_000_000)
