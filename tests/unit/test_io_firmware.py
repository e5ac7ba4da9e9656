"""The emulator's firmware state machine, driven with raw payloads (no driver, no I/O)."""

from __future__ import annotations

import struct

import pytest

from simulators.io_board import firmware as fw


@pytest.fixture
def board() -> tuple[fw.Firmware, list[tuple[int, bytes]], list[tuple[int, int]]]:
    events: list[tuple[int, bytes]] = []
    fired: list[tuple[int, int]] = []
    firmware = fw.Firmware(
        watchdog_ms=500,
        serial_number="T-1",
        emit=lambda t, p: events.append((t, p)),
        fired=lambda i, t: fired.append((i, t)),
    )
    firmware.power_up(1000)
    return firmware, events, fired


def _error_code(reply: tuple[int, bytes]) -> int:
    assert reply[0] == fw.ERROR
    return reply[1][1]


def test_power_up_announces_boot(board) -> None:  # type: ignore[no-untyped-def]
    _, events, _ = board
    assert events == [(fw.EVT_BOOT, struct.pack("<BBQ", 1, 1, 1000))]


def test_version_negotiation(board) -> None:  # type: ignore[no-untyped-def]
    firmware, _, _ = board
    assert firmware.handle(fw.HELLO, bytes([1, 3]), 0) == (0x81, bytes([1, 1, 1]))
    reply = firmware.handle(fw.HELLO, bytes([2, 3]), 0)
    assert _error_code(reply) == fw.E_VERSION
    assert struct.unpack("<BBH", reply[1])[2] == (1 << 8) | 1


def test_unknown_command_and_bad_length(board) -> None:  # type: ignore[no-untyped-def]
    firmware, _, _ = board
    assert _error_code(firmware.handle(0x3E, b"", 0)) == fw.E_UNKNOWN
    reply = firmware.handle(fw.SET_LASER, b"\x01", 0)
    assert _error_code(reply) == fw.E_LENGTH and struct.unpack("<BBH", reply[1])[2] == 3


def test_interlock_turns_laser_off_and_latches(board) -> None:  # type: ignore[no-untyped-def]
    firmware, events, _ = board
    assert firmware.handle(fw.SET_LASER, struct.pack("<BH", 1, 500), 0)[0] == 0x90
    firmware.set_interlock(False, 2000)
    assert not firmware.state.laser_on
    assert events[-1] == (fw.EVT_INTERLOCK, struct.pack("<BQ", 0, 2000))
    assert _error_code(firmware.handle(fw.SET_LASER, struct.pack("<BH", 1, 500), 0)) == fw.E_INTERLOCK
    # clearing while still open keeps the fault; after closing it clears
    assert firmware.handle(fw.CLEAR_FAULTS, struct.pack("<H", 0xFFFF), 0)[1] == struct.pack(
        "<H", fw.F_INTERLOCK
    )
    firmware.set_interlock(True, 3000)
    reply = firmware.handle(fw.SET_LASER, struct.pack("<BH", 1, 500), 0)
    assert _error_code(reply) == fw.E_FAULT and struct.unpack("<BBH", reply[1])[2] == fw.F_INTERLOCK
    assert firmware.handle(fw.CLEAR_FAULTS, struct.pack("<H", 0xFFFF), 0)[1] == b"\x00\x00"
    assert firmware.handle(fw.SET_LASER, struct.pack("<BH", 1, 500), 0)[1] == struct.pack("<BH", 1, 500)


def test_fire_needs_arm_counts_and_is_busy_during_pulse(board) -> None:  # type: ignore[no-untyped-def]
    firmware, _, fired = board
    assert _error_code(firmware.handle(fw.FIRE, b"", 0)) == fw.E_NOT_ARMED
    assert _error_code(firmware.handle(fw.ARM, struct.pack("<IIB", 200, 0, 0), 0)) == fw.E_VALUE
    firmware.handle(fw.ARM, struct.pack("<IIB", 200, 1000, 3), 0)
    first = firmware.handle(fw.FIRE, b"", 10_000)
    assert struct.unpack("<IQIHB", first[1])[:2] == (1, 10_000)
    assert _error_code(firmware.handle(fw.FIRE, b"", 10_500)) == fw.E_BUSY  # strobe window still open
    second = firmware.handle(fw.FIRE, b"", 11_000)
    assert struct.unpack("<IQIHB", second[1])[0] == 2
    assert fired == [(1, 10_000), (2, 11_000)]
    assert firmware.handle(fw.LAST_TRIGGER, b"", 0)[1] == second[1]


def test_camera_only_trigger_allowed_with_fault(board) -> None:  # type: ignore[no-untyped-def]
    firmware, _, _ = board
    firmware.trip_watchdog(5)
    firmware.handle(fw.ARM, struct.pack("<IIB", 100, 0, 3), 0)
    ok = firmware.handle(fw.FIRE, b"", 0)
    assert ok[0] == 0x92 and struct.unpack("<IQIHB", ok[1])[3] == 0  # no laser power
    firmware.handle(fw.ARM, struct.pack("<IIB", 100, 500, 3), 0)
    assert _error_code(firmware.handle(fw.FIRE, b"", 10_000)) == fw.E_FAULT


def test_overtemp_and_outputs_and_inputs(board) -> None:  # type: ignore[no-untyped-def]
    firmware, events, _ = board
    firmware.handle(fw.SET_LASER, struct.pack("<BH", 1, 1000), 0)
    firmware.set_temperature(65.0, 7)
    assert not firmware.state.laser_on and events[-1][0] == fw.EVT_FAULT
    assert firmware.handle(fw.SET_OUTPUTS, bytes([0b011, 0b001]), 0)[1] == bytes([0b001])
    assert firmware.handle(fw.SET_OUTPUTS, bytes([0b010, 0b010]), 0)[1] == bytes([0b011])
    firmware.set_input("start", True, 9)
    assert firmware.handle(fw.GET_INPUTS, b"", 0)[1] == bytes([0b10])
    status = struct.unpack("<HHhHBBQ", firmware.handle(fw.GET_STATUS, b"", 42)[1])
    assert status[2] == 6500 and status[3] == fw.F_OVERTEMP and status[6] == 42
