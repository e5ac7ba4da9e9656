"""Driver codec: COBS, CRC, framing, resynchronisation after garbage, payload validation."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.io_board import codec
from simulators.io_board import wire


@given(st.binary(max_size=600))
def test_cobs_round_trip_and_no_zero(data: bytes) -> None:
    stuffed = codec.cobs_encode(data)
    assert 0 not in stuffed
    assert codec.cobs_decode(stuffed) == data
    assert wire.unstuff(wire.stuff(data)) == data
    assert wire.stuff(data) == stuffed


@given(st.integers(0, 255), st.integers(0, 255), st.binary(max_size=250))
def test_frame_round_trip(seq: int, msg_type: int, payload: bytes) -> None:
    data = codec.encode_frame(codec.Frame(seq, msg_type, payload))
    assert data[-1] == 0 and 0 not in data[:-1]
    assert codec.FrameDecoder().feed(data) == [codec.Frame(seq, msg_type, payload)]


def test_decoder_resynchronises_after_garbage_and_split_reads() -> None:
    good = codec.encode_frame(codec.Frame(7, codec.Msg.HEARTBEAT | codec.REPLY_FLAG, struct.pack("<Q", 99)))
    corrupted = bytearray(good)
    corrupted[3] ^= 0x01
    stream = b"\x13\x37garbage\x00" + bytes(corrupted) + good
    decoder = codec.FrameDecoder()
    frames = []
    for i in range(0, len(stream), 3):  # bytes arrive in small pieces
        frames += decoder.feed(stream[i : i + 3])
    assert frames == [codec.Frame(7, 0x83, struct.pack("<Q", 99))]
    assert decoder.bad_frames == 2


def test_decoder_drops_long_noise_without_delimiter() -> None:
    decoder = codec.FrameDecoder()
    assert decoder.feed(b"\x01" * 600) == []
    assert decoder.bad_frames == 1
    assert decoder.feed(codec.encode_frame(codec.Frame(1, 3))) == [codec.Frame(1, 3)]


def test_short_and_bad_crc_frames_raise() -> None:
    with pytest.raises(codec.CodecError):
        codec.decode_frame(codec.cobs_encode(b"\x01\x02"))
    body = b"\x01\x03\x00\x00"
    with pytest.raises(codec.CodecError, match="CRC"):
        codec.decode_frame(codec.cobs_encode(body))


@pytest.mark.parametrize(
    "call",
    [
        lambda: codec.pack_set_laser(True, 100.5),
        lambda: codec.pack_set_laser(True, -1.0),
        lambda: codec.pack_arm(0, 0),
        lambda: codec.pack_arm(100, 2_000_000),
        lambda: codec.pack_set_watchdog(70_000),
        lambda: codec.pack_set_outputs({"conveyor": True}),
        lambda: codec.encode_frame(codec.Frame(256, 1)),
        lambda: codec.encode_frame(codec.Frame(1, 1, b"\x01" * 260)),
    ],
)
def test_invalid_values_are_refused_before_the_wire(call: object) -> None:
    with pytest.raises(codec.CodecError):
        call()  # type: ignore[operator]


def test_outputs_mask_leaves_unnamed_outputs_alone() -> None:
    assert codec.pack_set_outputs({"part_nok": True}) == bytes([0b010, 0b010])
    assert codec.pack_set_outputs({"part_ok": False, "busy": True}) == bytes([0b101, 0b100])


def test_identity_and_fault_names() -> None:
    payload = bytes([1, 1, 2, 0, 3]) + b"ABC" + bytes([2]) + b"XY"
    ident = codec.parse_identity(payload)
    assert ident == codec.Identity(1, (1, 2, 0), "ABC", "XY")
    with pytest.raises(codec.CodecError):
        codec.parse_identity(payload[:-1])
    assert codec.names_of(0b1011, codec.FAULT_BITS) == {"watchdog", "interlock", "laser"}
    assert codec.names_of(1 << 9, codec.FAULT_BITS) == {"bit9"}


def test_wrong_payload_length_is_a_codec_error() -> None:
    with pytest.raises(codec.CodecError, match="expected 8"):
        codec.parse_heartbeat(b"\x00" * 7)
    with pytest.raises(codec.CodecError):
        codec.parse_event(codec.Frame(0, 0x4F, b""))


def test_fire_is_the_only_command_not_repeated() -> None:
    commands = {m for m in codec.Msg if m < 0x40}
    assert commands - codec.IDEMPOTENT == {codec.Msg.FIRE}


@given(st.lists(st.binary(max_size=80), max_size=20))
def test_decoders_never_raise_on_line_noise(chunks: list[bytes]) -> None:
    """Whatever arrives on the wire, both sides keep running and only ever yield CRC-valid frames."""
    driver_side, board_side = codec.FrameDecoder(), wire.Splitter()
    for chunk in chunks:
        for frame in driver_side.feed(chunk):
            assert codec.decode_frame(codec.encode_frame(frame)[:-1]) == frame
        for seq, msg_type, payload in board_side.push(chunk):
            assert wire.build(seq, msg_type, payload)[-1] == 0
