"""RTDE connections (port 30004): handshake, recipes, input ownership and output streaming.

Requests are answered on the connection's reader thread; data packages are written by the controller's
cycle thread. Both go through one ordered, non-blocking write buffer, so an answer is never overtaken by a
data package and a client that stops reading cannot stall the controller.
"""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import struct
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from simulators.ur_controller import rtde_codec as rc

if TYPE_CHECKING:
    from simulators.ur_controller.controller import URControllerSim

log = logging.getLogger(__name__)

_REGISTER_SNAPSHOT_KEYS = {
    ("output", "int"): "out_int",
    ("output", "double"): "out_double",
    ("input", "int"): "in_int",
    ("input", "double"): "in_double",
}
MAX_PENDING_BYTES = 2_000_000


def _getter(name: str) -> Callable[[dict[str, Any]], Any]:
    m = rc._REGISTER.match(name)
    if m:
        key, index = _REGISTER_SNAPSHOT_KEYS[(m.group(1), m.group(2))], int(m.group(3))
        return lambda snap: snap[key][index]
    return lambda snap: snap[name]


class RtdeConnection:
    """One client connection; ``kind`` says which ur_rtde interface it is (for targeted drops)."""

    def __init__(self, sim: URControllerSim, sock: socket.socket) -> None:
        self.sim = sim
        self.sock = sock
        self.sock.setblocking(False)
        self.framer = rc.Framer()
        self._wlock = threading.Lock()
        self._pending = bytearray()
        self.closed = False
        self.started = False
        self.output: rc.Recipe | None = None
        self._getters: list[Callable[[dict[str, Any]], Any]] = []
        self.divider = 1
        self.inputs: dict[int, rc.Recipe] = {}
        self.owned: set[str] = set()
        self.packages_sent = 0

    # ------------------------------------------------------------------ classification
    @property
    def kind(self) -> str:
        """control | receive | io | unknown, from the recipes the client set up."""
        inputs = {n for r in self.inputs.values() for n in r.names}
        if inputs & {"input_int_register_23", "input_int_register_47", "standard_digital_output_mask"}:
            return "io"
        if inputs & {"input_int_register_0", "input_int_register_24"}:
            return "control"
        if self.output is not None:
            return "receive"
        return "unknown"

    # ------------------------------------------------------------------ writing
    def write(self, data: bytes) -> None:
        with self._wlock:
            if self.closed:
                return
            self._pending.extend(data)
            self._flush_locked()

    def flush(self) -> None:
        with self._wlock:
            if self._pending and not self.closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        while self._pending:
            try:
                n = self.sock.send(self._pending)
            except BlockingIOError:
                break
            except OSError:
                self._close_locked()
                return
            del self._pending[:n]
        if len(self._pending) > MAX_PENDING_BYTES:
            log.warning("RTDE client stopped reading; dropping its connection")
            self._close_locked()

    def close(self) -> None:
        with self._wlock:
            self._close_locked()

    def _close_locked(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.started = False
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)

    # ------------------------------------------------------------------ streaming
    def on_cycle(self, snapshot: dict[str, Any], cycle: int, extra_divider: int) -> None:
        """Called by the controller once per cycle with one consistent state copy."""
        if self._pending:
            self.flush()
        if not self.started or self.output is None or self.closed:
            return
        if cycle % max(self.divider, extra_divider) != 0:
            return
        values = [g(snapshot) for g in self._getters]
        self.write(rc.encode(rc.DATA_PACKAGE, self.output.pack(values)))
        self.packages_sent += 1

    # ------------------------------------------------------------------ reading
    def serve(self) -> None:
        try:
            while not self.closed and not self.sim.stopping:
                try:
                    ready, _, _ = select.select([self.sock], [], [], 0.2)
                except (OSError, ValueError):
                    break
                if not ready:
                    continue
                try:
                    data = self.sock.recv(65536)
                except BlockingIOError:
                    continue
                except OSError:
                    break
                if not data:
                    break
                for msg_type, payload in self.framer.feed(data):
                    self._handle(msg_type, payload)
        finally:
            self.close()
            self.sim.release_inputs(self)

    def _handle(self, msg_type: int, payload: bytes) -> None:
        if msg_type == rc.REQUEST_PROTOCOL_VERSION:
            self.write(rc.encode(msg_type, b"\x01"))
        elif msg_type == rc.GET_URCONTROL_VERSION:
            self.write(rc.encode(msg_type, rc.version_reply(*self.sim.config.version)))
        elif msg_type == rc.SETUP_OUTPUTS:
            self._setup_outputs(payload)
        elif msg_type == rc.SETUP_INPUTS:
            self._setup_inputs(payload)
        elif msg_type == rc.START:
            self.started = self.output is not None
            self.write(rc.encode(msg_type, b"\x01" if self.started else b"\x00"))
        elif msg_type == rc.PAUSE:
            self.started = False
            self.write(rc.encode(msg_type, b"\x01"))
        elif msg_type == rc.DATA_PACKAGE:
            if not payload:
                return
            recipe = self.inputs.get(payload[0])
            if recipe is None:
                log.debug("data package for unknown input recipe %d", payload[0])
                return
            try:
                values = recipe.unpack(payload[1:])
            except struct.error:
                log.warning("short data package for input recipe %d", payload[0])
                return
            self.sim.apply_inputs(values)
        elif msg_type == rc.TEXT_MESSAGE:
            pass
        else:
            log.debug("unknown RTDE message type %d", msg_type)

    def _types_for(self, names: list[str]) -> list[str]:
        out: list[str] = []
        for n in names:
            t = None if n in self.sim.faults.not_found else rc.variable_type(n)
            out.append(t if t is not None else rc.NOT_FOUND)
        return out

    def _setup_outputs(self, payload: bytes) -> None:
        (frequency_hz,) = struct.unpack(">d", payload[:8])
        names = rc.parse_names(payload[8:])
        self.sim.log_setup(self, "O", names)
        types = self._types_for(names)
        if rc.NOT_FOUND not in types:
            self.output = rc.Recipe(1, names, types)
            self._getters = [_getter(n) for n in names]
            base = self.sim.frequency_hz
            self.divider = max(1, round(base / frequency_hz)) if frequency_hz > 0 else 1
        self.write(rc.encode(rc.SETUP_OUTPUTS, rc.setup_reply(1, types)))

    def _setup_inputs(self, payload: bytes) -> None:
        names = rc.parse_names(payload)
        self.sim.log_setup(self, "I", names)
        types = self._types_for(names)
        recipe_id = len(self.inputs) + 1
        if rc.NOT_FOUND not in types:
            taken = self.sim.claim_inputs(self, names)
            types = [rc.IN_USE if n in taken else t for n, t in zip(names, types, strict=True)]
        if rc.NOT_FOUND not in types and rc.IN_USE not in types:
            self.inputs[recipe_id] = rc.Recipe(recipe_id, names, types)
        else:
            # the client numbers its recipes itself, so keep the count in step even for a refused one
            self.inputs[recipe_id] = rc.Recipe(recipe_id, [], [])
        self.write(rc.encode(rc.SETUP_INPUTS, rc.setup_reply(recipe_id, types)))
