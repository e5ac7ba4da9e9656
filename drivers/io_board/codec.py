"""Pure codec of the laser/IO board protocol (docs/io-board-protocol.md), version 1.

No I/O here: byte strings in, typed values out, so every rule of the wire format is tested with golden
byte vectors. A frame on the wire is ``COBS(seq | type | payload | crc16_le) 0x00``.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

PROTOCOL_VERSION = 1
SUPPORTED_VERSIONS = (1, 1)  # (min, max) this driver speaks
MAX_FRAME_BYTES = 256  # decoded seq + type + payload + crc; longer runs are discarded as noise
REPLY_FLAG = 0x80
POWER_FULL_PERMILLE = 1000


class Msg(enum.IntEnum):
    """Message types: commands 0x01-0x3F, their replies ``cmd | 0x80``, events 0x40-0x4F, error 0x7F."""

    HELLO = 0x01
    IDENTIFY = 0x02
    HEARTBEAT = 0x03
    SET_LASER = 0x10
    ARM = 0x11
    FIRE = 0x12
    LAST_TRIGGER = 0x13
    GET_STATUS = 0x20
    CLEAR_FAULTS = 0x21
    SET_WATCHDOG = 0x30
    SET_OUTPUTS = 0x31
    GET_INPUTS = 0x32
    EVT_BOOT = 0x40
    EVT_INTERLOCK = 0x41
    EVT_WATCHDOG = 0x42
    EVT_FAULT = 0x43
    EVT_INPUTS = 0x44
    ERROR = 0x7F


IDEMPOTENT = frozenset(
    {
        Msg.HELLO,
        Msg.IDENTIFY,
        Msg.HEARTBEAT,
        Msg.SET_LASER,
        Msg.ARM,
        Msg.LAST_TRIGGER,
        Msg.GET_STATUS,
        Msg.CLEAR_FAULTS,
        Msg.SET_WATCHDOG,
        Msg.SET_OUTPUTS,
        Msg.GET_INPUTS,
    }
)
"""Commands the driver may repeat after a lost reply; FIRE is absent (a repeat fires a second pulse)."""


class ErrorCode(enum.IntEnum):
    UNKNOWN_COMMAND = 1
    BAD_LENGTH = 2
    BAD_VALUE = 3
    INTERLOCK_OPEN = 4
    FAULT_LATCHED = 5
    UNSUPPORTED_VERSION = 6
    BUSY = 7
    NOT_ARMED = 8


FAULT_BITS = {"watchdog": 0, "interlock": 1, "overtemp": 2, "laser": 3}
INPUT_BITS = {"part_present": 0, "start": 1}
OUTPUT_BITS = {"part_ok": 0, "part_nok": 1, "busy": 2}
STATUS_INTERLOCK_CLOSED = 1 << 0
STATUS_LASER_ON = 1 << 1
STATUS_ARMED = 1 << 2
STATUS_WATCHDOG_ENABLED = 1 << 3
LINE_LEFT = 1 << 0
LINE_RIGHT = 1 << 1


class CodecError(ValueError):
    """A frame or payload that does not follow the protocol (bad CRC, COBS, length or value)."""


# --- CRC and COBS -----------------------------------------------------------------------------------


def crc16_ccitt(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor (check 0x29B1)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def cobs_encode(data: bytes) -> bytes:
    """Consistent-overhead byte stuffing: the result holds no 0x00, so 0x00 can delimit frames."""
    out = bytearray()
    block = bytearray()
    for byte in data:
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(data):
        code = data[i]
        if code == 0:
            raise CodecError("COBS: zero byte inside a frame")
        end = i + code
        if end > len(data):
            raise CodecError("COBS: block runs past the end of the frame")
        out += data[i + 1 : end]
        i = end
        if code != 255 and i < len(data):
            out.append(0)
    return bytes(out)


# --- frames -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Frame:
    seq: int
    msg_type: int
    payload: bytes = b""


def encode_frame(frame: Frame) -> bytes:
    if not 0 <= frame.seq <= 255 or not 0 <= frame.msg_type <= 255:
        raise CodecError(f"seq and type must be bytes, got {frame.seq}, {frame.msg_type}")
    body = bytes((frame.seq, frame.msg_type)) + frame.payload
    if len(body) + 2 > MAX_FRAME_BYTES:
        raise CodecError(f"frame of {len(body) + 2} bytes exceeds {MAX_FRAME_BYTES}")
    body += struct.pack("<H", crc16_ccitt(body))
    return cobs_encode(body) + b"\x00"


def decode_frame(stuffed: bytes) -> Frame:
    """Decode one frame without its 0x00 delimiter."""
    body = cobs_decode(stuffed)
    if len(body) < 4:
        raise CodecError(f"frame of {len(body)} bytes is shorter than seq + type + crc")
    (crc,) = struct.unpack("<H", body[-2:])
    if crc != crc16_ccitt(body[:-2]):
        raise CodecError("CRC mismatch")
    return Frame(body[0], body[1], bytes(body[2:-2]))


class FrameDecoder:
    """Splits a byte stream at 0x00 delimiters; counts discarded (garbled) frames instead of raising."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.bad_frames = 0

    def feed(self, data: bytes) -> list[Frame]:
        frames: list[Frame] = []
        self._buf += data
        while True:
            end = self._buf.find(0)
            if end < 0:
                if len(self._buf) > 2 * MAX_FRAME_BYTES:  # noise without delimiter: drop it
                    self._buf.clear()
                    self.bad_frames += 1
                break
            chunk = bytes(self._buf[:end])
            del self._buf[: end + 1]
            if not chunk:
                continue  # empty frames are allowed as line-idle padding
            try:
                frames.append(decode_frame(chunk))
            except CodecError:
                self.bad_frames += 1
        return frames


# --- payloads -------------------------------------------------------------------------------------------


def _unpack(fmt: str, payload: bytes, what: str) -> tuple[int, ...]:
    if len(payload) != struct.calcsize(fmt):
        raise CodecError(f"{what}: payload of {len(payload)} bytes, expected {struct.calcsize(fmt)}")
    return struct.unpack(fmt, payload)


def power_to_permille(power_pct: float) -> int:
    if not 0.0 <= power_pct <= 100.0:
        raise CodecError(f"laser power {power_pct} % outside 0..100")
    return round(power_pct * 10.0)


def pack_hello(min_version: int = SUPPORTED_VERSIONS[0], max_version: int = SUPPORTED_VERSIONS[1]) -> bytes:
    return struct.pack("<BB", min_version, max_version)


def pack_set_laser(on: bool, power_pct: float) -> bytes:
    return struct.pack("<BH", int(on), power_to_permille(power_pct))


def pack_arm(pulse_width_us: int, strobe_us: int, lines: int = LINE_LEFT | LINE_RIGHT) -> bytes:
    if not 1 <= pulse_width_us <= 1_000_000 or not 0 <= strobe_us <= 1_000_000:
        raise CodecError(f"pulse {pulse_width_us} us / strobe {strobe_us} us outside 1..1e6 / 0..1e6")
    return struct.pack("<IIB", pulse_width_us, strobe_us, lines)


def pack_clear_faults(names: frozenset[str] | set[str]) -> bytes:
    return struct.pack("<H", bits_of(names, FAULT_BITS))


def pack_set_watchdog(timeout_ms: int) -> bytes:
    if not 0 <= timeout_ms <= 65535:
        raise CodecError(f"watchdog {timeout_ms} ms outside 0..65535")
    return struct.pack("<H", timeout_ms)


def pack_set_outputs(outputs: dict[str, bool]) -> bytes:
    unknown = set(outputs) - set(OUTPUT_BITS)
    if unknown:
        raise CodecError(f"unknown outputs {sorted(unknown)}; known: {sorted(OUTPUT_BITS)}")
    mask = bits_of(set(outputs), OUTPUT_BITS)
    values = bits_of({k for k, v in outputs.items() if v}, OUTPUT_BITS)
    return struct.pack("<BB", mask, values)


def bits_of(names: set[str] | frozenset[str], table: dict[str, int]) -> int:
    return sum(1 << table[n] for n in names)


def names_of(bits: int, table: dict[str, int]) -> frozenset[str]:
    known = {n for n, b in table.items() if bits & (1 << b)}
    unknown = {f"bit{b}" for b in range(16) if bits & (1 << b) and b not in table.values()}
    return frozenset(known | unknown)


@dataclass(frozen=True)
class Hello:
    version: int
    board_min: int
    board_max: int


@dataclass(frozen=True)
class Identity:
    protocol_version: int
    firmware: tuple[int, int, int]
    serial: str
    model: str


@dataclass(frozen=True)
class LaserState:
    on: bool
    power_pct: float


@dataclass(frozen=True)
class ArmState:
    pulse_width_us: int
    strobe_us: int
    lines: int


@dataclass(frozen=True)
class TriggerReply:
    trigger_id: int  # 0 in a LAST_TRIGGER reply means no trigger since boot
    t_board_us: int
    pulse_width_us: int
    laser_power_pct: float
    lines: int


@dataclass(frozen=True)
class Status:
    interlock_closed: bool
    laser_on: bool
    armed: bool
    watchdog_enabled: bool
    laser_power_pct: float
    temperature_c: float
    faults: frozenset[str]
    inputs: dict[str, bool]
    outputs: dict[str, bool]
    t_board_us: int


@dataclass(frozen=True)
class ErrorReply:
    command: int
    code: int
    detail: int

    @property
    def name(self) -> str:
        try:
            return ErrorCode(self.code).name
        except ValueError:
            return f"ERROR_{self.code}"


@dataclass(frozen=True)
class BoardEvent:
    """An asynchronous event: ``kind`` is boot, interlock, watchdog, fault or inputs."""

    kind: str
    t_board_us: int
    value: int  # closed flag, watchdog ms, fault bits, input bits, or max protocol version (boot)


def parse_hello(payload: bytes) -> Hello:
    return Hello(*_unpack("<BBB", payload, "HELLO reply"))


def parse_identity(payload: bytes) -> Identity:
    if len(payload) < 6:
        raise CodecError("IDENTIFY reply too short")
    proto, major, minor, patch = payload[:4]
    n_serial = payload[4]
    serial = payload[5 : 5 + n_serial]
    rest = payload[5 + n_serial :]
    if len(serial) != n_serial or not rest or len(rest) != 1 + rest[0]:
        raise CodecError("IDENTIFY reply: string lengths do not match the payload")
    return Identity(proto, (major, minor, patch), serial.decode("ascii", "replace"), rest[1:].decode())


def parse_heartbeat(payload: bytes) -> int:
    return _unpack("<Q", payload, "HEARTBEAT reply")[0]


def parse_laser(payload: bytes) -> LaserState:
    on, permille = _unpack("<BH", payload, "SET_LASER reply")
    return LaserState(bool(on), permille / 10.0)


def parse_arm(payload: bytes) -> ArmState:
    return ArmState(*_unpack("<IIB", payload, "ARM reply"))


def parse_trigger(payload: bytes) -> TriggerReply:
    tid, t_us, width_us, permille, lines = _unpack("<IQIHB", payload, "FIRE reply")
    return TriggerReply(tid, t_us, width_us, permille / 10.0, lines)


def parse_status(payload: bytes) -> Status:
    flags, permille, temp_cc, faults, inputs, outputs, t_us = _unpack("<HHhHBBQ", payload, "STATUS reply")
    return Status(
        interlock_closed=bool(flags & STATUS_INTERLOCK_CLOSED),
        laser_on=bool(flags & STATUS_LASER_ON),
        armed=bool(flags & STATUS_ARMED),
        watchdog_enabled=bool(flags & STATUS_WATCHDOG_ENABLED),
        laser_power_pct=permille / 10.0,
        temperature_c=temp_cc / 100.0,
        faults=names_of(faults, FAULT_BITS),
        inputs={n: bool(inputs & (1 << b)) for n, b in INPUT_BITS.items()},
        outputs={n: bool(outputs & (1 << b)) for n, b in OUTPUT_BITS.items()},
        t_board_us=t_us,
    )


def parse_u16(payload: bytes, what: str) -> int:
    return _unpack("<H", payload, what)[0]


def parse_u8(payload: bytes, what: str) -> int:
    return _unpack("<B", payload, what)[0]


def parse_error(payload: bytes) -> ErrorReply:
    return ErrorReply(*_unpack("<BBH", payload, "ERROR reply"))


_EVENT_FORMATS = {
    Msg.EVT_BOOT: ("boot", "<BBQ"),
    Msg.EVT_INTERLOCK: ("interlock", "<BQ"),
    Msg.EVT_WATCHDOG: ("watchdog", "<HQ"),
    Msg.EVT_FAULT: ("fault", "<HQ"),
    Msg.EVT_INPUTS: ("inputs", "<BQ"),
}


def is_event(msg_type: int) -> bool:
    return 0x40 <= msg_type <= 0x4F


def parse_event(frame: Frame) -> BoardEvent:
    try:
        kind, fmt = _EVENT_FORMATS[Msg(frame.msg_type)]
    except (ValueError, KeyError) as exc:
        raise CodecError(f"unknown event type 0x{frame.msg_type:02X}") from exc
    fields = _unpack(fmt, frame.payload, f"{kind} event")
    return BoardEvent(kind, fields[-1], fields[1] if kind == "boot" else fields[0])
