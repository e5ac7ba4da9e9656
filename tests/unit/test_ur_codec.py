"""RTDE codec of the UR simulator: framing, the type table and data packages, as byte strings."""

from __future__ import annotations

import struct

import pytest

from simulators.ur_controller import rtde_codec as rc


def test_frame_layout_is_big_endian_size_including_header() -> None:
    assert rc.encode(rc.REQUEST_PROTOCOL_VERSION, b"\x00\x02") == b"\x00\x05V\x00\x02"
    assert rc.encode(rc.START) == b"\x00\x03S"


def test_framer_splits_and_joins_messages_across_reads() -> None:
    stream = rc.encode(ord("V"), b"\x00\x02") + rc.encode(ord("v")) + rc.encode(ord("S"))
    framer = rc.Framer()
    got = []
    for i in range(len(stream)):  # one byte per recv: the worst case
        got += framer.feed(stream[i : i + 1])
    assert got == [(ord("V"), b"\x00\x02"), (ord("v"), b""), (ord("S"), b"")]
    assert rc.Framer().feed(stream) == got  # all in one recv


def test_framer_rejects_a_size_shorter_than_the_header() -> None:
    with pytest.raises(ValueError):
        rc.Framer().feed(b"\x00\x01U")


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("timestamp", "DOUBLE"),
        ("actual_TCP_pose", "VECTOR6D"),
        ("payload_cog", "VECTOR3D"),
        ("actual_digital_output_bits", "UINT64"),
        ("runtime_state", "UINT32"),
        ("safety_mode", "INT32"),
        ("joint_mode", "VECTOR6INT32"),
        ("standard_digital_output_mask", "UINT8"),
        ("input_int_register_47", "INT32"),
        ("output_double_register_0", "DOUBLE"),
        ("input_double_register_48", None),
        ("no_such_variable", None),
    ],
)
def test_variable_types(name: str, expected: str | None) -> None:
    assert rc.variable_type(name) == expected


def test_names_tolerate_the_trailing_comma_of_ur_rtde() -> None:
    assert rc.parse_names(b"timestamp,actual_q,") == ["timestamp", "actual_q"]


def test_recipe_packs_scalars_and_vectors_in_order() -> None:
    recipe = rc.Recipe(
        1, ["timestamp", "actual_q", "robot_mode", "payload_cog"], ["DOUBLE", "VECTOR6D", "INT32", "VECTOR3D"]
    )
    payload = recipe.pack([1.5, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0], 7, [0.1, 0.2, 0.3]])
    assert payload[0] == 1
    assert payload[1:] == struct.pack(">d6di3d", 1.5, 0, 1, 2, 3, 4, 5, 7, 0.1, 0.2, 0.3)
    assert len(payload) == 1 + 8 + 48 + 4 + 24


def test_input_recipe_unpacks_what_ur_rtde_sends() -> None:
    recipe = rc.Recipe(4, ["input_int_register_0"], ["INT32"])
    assert recipe.unpack(struct.pack(">i", 255)) == {"input_int_register_0": 255}
    io = rc.Recipe(
        2,
        ["input_int_register_23", "standard_digital_output_mask", "standard_digital_output"],
        ["INT32", "UINT8", "UINT8"],
    )
    assert io.unpack(b"\x00\x00\x00\x0d\x08\x08") == {
        "input_int_register_23": 13,
        "standard_digital_output_mask": 8,
        "standard_digital_output": 8,
    }


def test_setup_and_version_replies() -> None:
    assert rc.setup_reply(3, ["INT32", "IN_USE"]) == b"\x03INT32,IN_USE"
    assert rc.version_reply(5, 15, 0, 0) == struct.pack(">IIII", 5, 15, 0, 0)
    msg = rc.text_message("hi", "sim", 2)
    assert msg == b"\x02hi\x03sim\x02"
