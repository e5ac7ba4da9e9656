"""RTDE wire format: message framing, the variable-type table and packing of data packages.

Pure functions and small classes, no sockets, so the framing and the encodings can be tested with byte
strings. The layout follows docs/ur-rtde-protocol.md section 1: big-endian ``uint16 size`` (including the
3-byte header), ``uint8 type``, payload.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

HEADER = struct.Struct(">HB")

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
SETUP_OUTPUTS = ord("O")
SETUP_INPUTS = ord("I")
START = ord("S")
PAUSE = ord("P")
DATA_PACKAGE = ord("U")

NOT_FOUND = "NOT_FOUND"
IN_USE = "IN_USE"

TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "INT32": "i",
    "UINT64": "Q",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

_FIXED_TYPES: dict[str, str] = {}
for _name in [
    "timestamp",
    "actual_execution_time",
    "speed_scaling",
    "target_speed_fraction",
    "actual_momentum",
    "actual_main_voltage",
    "actual_robot_voltage",
    "actual_robot_current",
    "standard_analog_input0",
    "standard_analog_input1",
    "standard_analog_output0",
    "standard_analog_output1",
    "payload",
    "speed_slider_fraction",
    "standard_analog_output_0",
    "standard_analog_output_1",
]:
    _FIXED_TYPES[_name] = "DOUBLE"
for _name in [
    "target_q",
    "target_qd",
    "target_qdd",
    "target_current",
    "target_moment",
    "actual_q",
    "actual_qd",
    "actual_current",
    "joint_control_output",
    "actual_TCP_pose",
    "actual_TCP_speed",
    "actual_TCP_force",
    "target_TCP_pose",
    "target_TCP_speed",
    "joint_temperatures",
    "actual_joint_voltage",
    "ft_raw_wrench",
    "payload_inertia",
    "tcp_offset",
    "external_force_torque",
]:
    _FIXED_TYPES[_name] = "VECTOR6D"
for _name in ["actual_tool_accelerometer", "payload_cog", "elbow_position", "elbow_velocity"]:
    _FIXED_TYPES[_name] = "VECTOR3D"
for _name in ["actual_digital_input_bits", "actual_digital_output_bits"]:
    _FIXED_TYPES[_name] = "UINT64"
for _name in [
    "runtime_state",
    "robot_status_bits",
    "safety_status_bits",
    "output_bit_registers0_to_31",
    "output_bit_registers32_to_63",
    "speed_slider_mask",
]:
    _FIXED_TYPES[_name] = "UINT32"
for _name in ["robot_mode", "safety_mode"]:
    _FIXED_TYPES[_name] = "INT32"
_FIXED_TYPES["joint_mode"] = "VECTOR6INT32"
for _name in [
    "standard_digital_output_mask",
    "standard_digital_output",
    "configurable_digital_output_mask",
    "configurable_digital_output",
    "tool_digital_output_mask",
    "tool_digital_output",
    "standard_analog_output_mask",
    "standard_analog_output_type",
]:
    _FIXED_TYPES[_name] = "UINT8"

_REGISTER = re.compile(r"^(input|output)_(int|double)_register_(\d+)$")


def variable_type(name: str) -> str | None:
    """The RTDE type name of a variable, or None when the controller does not know it."""
    if name in _FIXED_TYPES:
        return _FIXED_TYPES[name]
    m = _REGISTER.match(name)
    if m and int(m.group(3)) < 48:
        return "INT32" if m.group(2) == "int" else "DOUBLE"
    return None


def encode(msg_type: int, payload: bytes = b"") -> bytes:
    """One framed message."""
    return HEADER.pack(len(payload) + HEADER.size, msg_type) + payload


class Framer:
    """Re-frames a TCP byte stream into (type, payload) messages; one recv may hold several or a part."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buf.extend(data)
        out: list[tuple[int, bytes]] = []
        while len(self._buf) >= HEADER.size:
            size, msg_type = HEADER.unpack_from(self._buf, 0)
            if size < HEADER.size:
                raise ValueError(f"RTDE frame size {size} shorter than its header")
            if len(self._buf) < size:
                break
            out.append((msg_type, bytes(self._buf[HEADER.size : size])))
            del self._buf[:size]
        return out


def parse_names(payload: bytes) -> list[str]:
    """Comma-separated variable names (ur_rtde appends a trailing comma)."""
    return [n.strip() for n in payload.decode("ascii", errors="replace").split(",") if n.strip()]


def struct_for(types: list[str]) -> struct.Struct:
    return struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in types))


@dataclass
class Recipe:
    """A set-up output or input recipe: names, types and the packing for its values."""

    recipe_id: int
    names: list[str]
    types: list[str]

    def __post_init__(self) -> None:
        self.packer = struct_for(self.types)
        self.widths = [int(TYPE_FORMATS[t][0]) if TYPE_FORMATS[t][0].isdigit() else 1 for t in self.types]

    def pack(self, values: list[Any]) -> bytes:
        """A DATA_PACKAGE payload (recipe id + values) from one value (scalar or sequence) per field."""
        flat: list[Any] = []
        for v, w in zip(values, self.widths, strict=True):
            if w == 1:
                flat.append(v)
            else:
                flat.extend(v)
        return bytes([self.recipe_id]) + self.packer.pack(*flat)

    def unpack(self, payload: bytes) -> dict[str, Any]:
        """Field values of an incoming DATA_PACKAGE payload (without the recipe id byte)."""
        flat = self.packer.unpack(payload[: self.packer.size])
        out: dict[str, Any] = {}
        i = 0
        for name, w in zip(self.names, self.widths, strict=True):
            out[name] = flat[i] if w == 1 else list(flat[i : i + w])
            i += w
        return out


def setup_reply(recipe_id: int, types: list[str]) -> bytes:
    """Answer payload of an O or I request: the recipe id and the comma-separated types."""
    return bytes([recipe_id]) + ",".join(types).encode("ascii")


def version_reply(major: int, minor: int, bugfix: int, build: int) -> bytes:
    return struct.pack(">IIII", major, minor, bugfix, build)


def text_message(message: str, source: str = "simulator", level: int = 3) -> bytes:
    """A protocol-v2 TEXT_MESSAGE payload (level 3 = info)."""
    m = message.encode("utf-8")[:255]
    s = source.encode("utf-8")[:255]
    return bytes([len(m)]) + m + bytes([len(s)]) + s + bytes([level])


Getter = Callable[[dict[str, Any]], Any]
