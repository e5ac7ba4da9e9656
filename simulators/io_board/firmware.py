"""The board's firmware as a state machine, from docs/io-board-protocol.md sections 3-5.

No I/O and no threads: the server feeds it frames and the board time in microseconds, and it returns the
reply frame; events and trigger pulses go out through callbacks. The server owns the clock, the
watchdog timing, and the fault injection.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field

# message types (section 3 and 4)
HELLO, IDENTIFY, HEARTBEAT = 0x01, 0x02, 0x03
SET_LASER, ARM, FIRE, LAST_TRIGGER = 0x10, 0x11, 0x12, 0x13
GET_STATUS, CLEAR_FAULTS = 0x20, 0x21
SET_WATCHDOG, SET_OUTPUTS, GET_INPUTS = 0x30, 0x31, 0x32
EVT_BOOT, EVT_INTERLOCK, EVT_WATCHDOG, EVT_FAULT, EVT_INPUTS = 0x40, 0x41, 0x42, 0x43, 0x44
ERROR = 0x7F

# error codes (section 5)
E_UNKNOWN, E_LENGTH, E_VALUE, E_INTERLOCK, E_FAULT, E_VERSION, E_BUSY, E_NOT_ARMED = range(1, 9)

F_WATCHDOG, F_INTERLOCK, F_OVERTEMP, F_LASER = 0x1, 0x2, 0x4, 0x8
INPUTS = {"part_present": 0x1, "start": 0x2}
OUTPUTS = {"part_ok": 0x1, "part_nok": 0x2, "busy": 0x4}
PROTO_MIN, PROTO_MAX = 1, 1
FW_VERSION = (1, 2, 0)
MODEL = "LIO-2 laser/IO board (emulated)"
OVERTEMP_C = 60.0

_REQUEST_SIZES = {
    HELLO: 2,
    IDENTIFY: 0,
    HEARTBEAT: 0,
    SET_LASER: 3,
    ARM: 9,
    FIRE: 0,
    LAST_TRIGGER: 0,
    GET_STATUS: 0,
    CLEAR_FAULTS: 2,
    SET_WATCHDOG: 2,
    SET_OUTPUTS: 2,
    GET_INPUTS: 0,
}


@dataclass
class BoardState:
    laser_on: bool = False
    power_permille: int = 0
    interlock_closed: bool = True
    faults: int = 0
    watchdog_ms: int = 500
    armed: tuple[int, int, int] | None = None  # pulse_us, strobe_us, lines
    trigger_count: int = 0
    last_trigger: bytes = field(default_factory=lambda: struct.pack("<IQIHB", 0, 0, 0, 0, 0))
    busy_until_us: int = 0
    inputs: int = 0
    outputs: int = 0
    temperature_c: float = 31.5
    version: int = PROTO_MIN


class Firmware:
    """One board: ``emit(type, payload)`` sends events, ``fired(trigger_id, t_board_us)`` pulses lines."""

    def __init__(
        self,
        *,
        watchdog_ms: int,
        serial_number: str,
        emit: Callable[[int, bytes], None],
        fired: Callable[[int, int], None],
        laser_changed: Callable[[bool], None] = lambda on: None,
    ) -> None:
        self.default_watchdog_ms = watchdog_ms
        self.serial_number = serial_number
        self._emit = emit
        self._fired = fired
        self._laser_changed = laser_changed
        self.state = BoardState(watchdog_ms=watchdog_ms)

    def power_up(self, now_us: int) -> None:
        self.state = BoardState(watchdog_ms=self.default_watchdog_ms)
        self._emit(EVT_BOOT, struct.pack("<BBQ", PROTO_MIN, PROTO_MAX, now_us))

    # --- inputs from the world ---------------------------------------------------------------------

    def set_interlock(self, closed: bool, now_us: int) -> None:
        s = self.state
        if s.interlock_closed == closed:
            return
        s.interlock_closed = closed
        if not closed:
            self._laser_off()
            s.faults |= F_INTERLOCK
        self._emit(EVT_INTERLOCK, struct.pack("<BQ", int(closed), now_us))

    def trip_watchdog(self, now_us: int) -> None:
        self._laser_off()
        self.state.faults |= F_WATCHDOG
        self._emit(EVT_WATCHDOG, struct.pack("<HQ", self.state.watchdog_ms, now_us))

    def set_temperature(self, temperature_c: float, now_us: int) -> None:
        self.state.temperature_c = temperature_c
        if temperature_c >= OVERTEMP_C and not self.state.faults & F_OVERTEMP:
            self._laser_off()
            self.state.faults |= F_OVERTEMP
            self._emit(EVT_FAULT, struct.pack("<HQ", self.state.faults, now_us))

    def set_input(self, name: str, value: bool, now_us: int) -> None:
        bit = INPUTS[name]
        new = (self.state.inputs | bit) if value else (self.state.inputs & ~bit)
        if new != self.state.inputs:
            self.state.inputs = new
            self._emit(EVT_INPUTS, struct.pack("<BQ", new, now_us))

    def _laser_off(self) -> None:
        if self.state.laser_on:
            self.state.laser_on = False
            self._laser_changed(False)

    # --- commands --------------------------------------------------------------------------------

    def handle(self, msg_type: int, payload: bytes, now_us: int) -> tuple[int, bytes]:
        """Execute one valid frame; returns the reply (type, payload), or an ERROR reply."""
        size = _REQUEST_SIZES.get(msg_type)
        if size is None:
            return self._error(msg_type, E_UNKNOWN)
        if len(payload) != size:
            return self._error(msg_type, E_LENGTH, size)
        handler = getattr(self, f"_cmd_{msg_type:02x}")
        result: tuple[int, bytes] = handler(payload, now_us)
        return result

    def _error(self, msg_type: int, code: int, detail: int = 0) -> tuple[int, bytes]:
        return ERROR, struct.pack("<BBH", msg_type, code, detail)

    def _ok(self, msg_type: int, payload: bytes) -> tuple[int, bytes]:
        return msg_type | 0x80, payload

    def _cmd_01(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # HELLO
        host_min, host_max = payload
        chosen = min(host_max, PROTO_MAX)
        if chosen < max(host_min, PROTO_MIN):
            return self._error(HELLO, E_VERSION, PROTO_MAX << 8 | PROTO_MIN)
        self.state.version = chosen
        return self._ok(HELLO, bytes([chosen, PROTO_MIN, PROTO_MAX]))

    def _cmd_02(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # IDENTIFY
        serial = self.serial_number.encode("ascii")
        model = MODEL.encode("ascii")
        body = bytes([self.state.version, *FW_VERSION, len(serial)]) + serial + bytes([len(model)]) + model
        return self._ok(IDENTIFY, body)

    def _cmd_03(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # HEARTBEAT
        return self._ok(HEARTBEAT, struct.pack("<Q", now_us))

    def _cmd_10(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # SET_LASER
        on, permille = struct.unpack("<BH", payload)
        s = self.state
        if on > 1:
            return self._error(SET_LASER, E_VALUE, 0)
        if permille > 1000:
            return self._error(SET_LASER, E_VALUE, 1)
        if on:
            if not s.interlock_closed:
                return self._error(SET_LASER, E_INTERLOCK)
            if s.faults:
                return self._error(SET_LASER, E_FAULT, s.faults)
            s.power_permille = permille
            if not s.laser_on:
                s.laser_on = True
                self._laser_changed(True)
        else:
            self._laser_off()
        return self._ok(SET_LASER, struct.pack("<BH", int(s.laser_on), s.power_permille if s.laser_on else 0))

    def _cmd_11(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # ARM
        pulse_us, strobe_us, lines = struct.unpack("<IIB", payload)
        if not 1 <= pulse_us <= 1_000_000:
            return self._error(ARM, E_VALUE, 0)
        if strobe_us > 1_000_000:
            return self._error(ARM, E_VALUE, 1)
        if lines == 0 or lines > 3:
            return self._error(ARM, E_VALUE, 2)
        self.state.armed = (pulse_us, strobe_us, lines)
        return self._ok(ARM, payload)

    def _cmd_12(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # FIRE
        s = self.state
        if s.armed is None:
            return self._error(FIRE, E_NOT_ARMED)
        if now_us < s.busy_until_us:
            return self._error(FIRE, E_BUSY, min(0xFFFF, s.busy_until_us - now_us))
        pulse_us, strobe_us, lines = s.armed
        emits = s.laser_on or strobe_us > 0
        if emits and not s.interlock_closed:
            return self._error(FIRE, E_INTERLOCK)
        if emits and s.faults:
            return self._error(FIRE, E_FAULT, s.faults)
        s.trigger_count += 1
        s.busy_until_us = now_us + max(pulse_us, strobe_us)
        power = s.power_permille if emits else 0
        s.last_trigger = struct.pack("<IQIHB", s.trigger_count, now_us, pulse_us, power, lines)
        self._fired(s.trigger_count, now_us)
        return self._ok(FIRE, s.last_trigger)

    def _cmd_13(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # LAST_TRIGGER
        return self._ok(LAST_TRIGGER, self.state.last_trigger)

    def status_flags(self) -> int:
        s = self.state
        return (
            int(s.interlock_closed)
            | int(s.laser_on) << 1
            | int(s.armed is not None) << 2
            | int(s.watchdog_ms > 0) << 3
        )

    def _cmd_20(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # GET_STATUS
        s = self.state
        body = struct.pack(
            "<HHhHBBQ",
            self.status_flags(),
            s.power_permille if s.laser_on else 0,
            round(s.temperature_c * 100),
            s.faults,
            s.inputs,
            s.outputs,
            now_us,
        )
        return self._ok(GET_STATUS, body)

    def _cmd_21(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # CLEAR_FAULTS
        (mask,) = struct.unpack("<H", payload)
        s = self.state
        keep = 0
        if not s.interlock_closed:
            keep |= F_INTERLOCK
        if s.temperature_c >= OVERTEMP_C:
            keep |= F_OVERTEMP
        s.faults &= ~(mask & ~keep)
        return self._ok(CLEAR_FAULTS, struct.pack("<H", s.faults))

    def _cmd_30(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # SET_WATCHDOG
        (self.state.watchdog_ms,) = struct.unpack("<H", payload)
        return self._ok(SET_WATCHDOG, payload)

    def _cmd_31(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # SET_OUTPUTS
        mask, values = payload
        if mask & ~0x7:
            return self._error(SET_OUTPUTS, E_VALUE, 0)
        self.state.outputs = (self.state.outputs & ~mask) | (values & mask)
        return self._ok(SET_OUTPUTS, bytes([self.state.outputs]))

    def _cmd_32(self, payload: bytes, now_us: int) -> tuple[int, bytes]:  # GET_INPUTS
        return self._ok(GET_INPUTS, bytes([self.state.inputs]))
