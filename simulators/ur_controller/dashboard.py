"""Dashboard server (port 29999): a greeting line, then one answer line per command line.

Answers are the strings the ur_rtde client checks (docs/ur-rtde-protocol.md 4); the exact ones (``Stopped``,
``Protective stop releasing``, ``Starting program``, ``Pausing program``) are kept exact.
"""

from __future__ import annotations

import contextlib
import socket
import time
from typing import TYPE_CHECKING

from simulators.ur_controller.modes import (
    IDLE,
    NORMAL,
    PAUSED,
    PLAYING,
    POWER_OFF,
    PROTECTIVE_STOP,
    ROBOT_MODE_NAMES,
    RUNNING,
    SAFETY_MODE_NAMES,
)

if TYPE_CHECKING:
    from simulators.ur_controller.controller import URControllerSim

GREETING = "Connected: Universal Robots Dashboard Server"


class DashboardConnection:
    def __init__(self, sim: URControllerSim, sock: socket.socket) -> None:
        self.sim = sim
        self.sock = sock
        self.closed = False
        self.kind = "dashboard"

    def close(self) -> None:
        self.closed = True
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)

    def _send(self, line: str) -> None:
        self.sock.sendall((line + "\n").encode("utf-8"))

    def serve(self) -> None:
        self.sock.settimeout(0.2)
        buf = b""
        try:
            self._send(GREETING)
            while not self.closed and not self.sim.stopping:
                try:
                    data = self.sock.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    break
                if not data:
                    break
                buf += data
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    cmd = raw.decode("utf-8", errors="replace").strip()
                    if not cmd:
                        continue
                    answer, close_after = self.sim.dashboard_command(cmd)
                    self._send(answer)
                    if close_after:
                        return
        except OSError:
            pass
        finally:
            self.closed = True
            self.sim.forget_connection(self)


def dashboard_answer(sim: URControllerSim, cmd: str) -> tuple[str, bool]:
    """The answer line to one dashboard command (caller holds sim.lock), and whether to close after it."""
    low = cmd.lower()
    v = sim.config.version
    if low == "polyscopeversion":
        return f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Dec 01 2023)", False
    if low == "get serial number":
        return sim.config.serial_number, False
    if low == "is in remote control":
        return ("true" if sim.faults.remote_control else "false"), False
    if low == "stop":
        if sim.runtime_state in (PLAYING, PAUSED):
            sim.end_program("dashboard stop")
        return "Stopped", False
    if low == "play":
        return _play(sim), False
    if low == "pause":
        if sim.runtime_state == PLAYING:
            sim.arm.request_stop(None)
            sim.runtime_state = PAUSED
        return "Pausing program", False
    if low == "unlock protective stop":
        return _unlock(sim), False
    if low == "running":
        return f"Program running: {str(sim.runtime_state == PLAYING).lower()}", False
    if low == "programstate":
        state = {PLAYING: "PLAYING", PAUSED: "PAUSED"}.get(sim.runtime_state, "STOPPED")
        name = sim.program.name if sim.program else "<unnamed>"
        return f"{state} {name}", False
    if low == "robotmode":
        return f"Robotmode: {ROBOT_MODE_NAMES.get(sim.robot_mode, 'RUNNING')}", False
    if low == "safetymode":
        return f"Safetymode: {SAFETY_MODE_NAMES.get(sim.safety_mode, 'NORMAL')}", False
    if low == "safetystatus":
        return f"Safetystatus: {SAFETY_MODE_NAMES.get(sim.safety_mode, 'NORMAL')}", False
    if low == "power on":
        if sim.robot_mode == POWER_OFF and not sim.faults.estop_pressed:
            sim.robot_mode = IDLE
        return "Powering on", False
    if low == "power off":
        sim.end_program("power off")
        sim.robot_mode = POWER_OFF
        return "Powering off", False
    if low == "brake release":
        if sim.robot_mode == IDLE:
            sim.robot_mode = RUNNING
        return "Brake releasing", False
    if low == "close safety popup":
        return "closing safety popup", False
    if low == "restart safety":
        if sim.safety_mode not in (NORMAL, PROTECTIVE_STOP) and not sim.faults.estop_pressed:
            sim.safety_mode = NORMAL
            sim.robot_mode = POWER_OFF
        return "Restarting safety", False
    if low == "get robot model":
        return sim.model.name.upper().rstrip("E"), False
    if low == "get loaded program":
        return f"Loaded program: {sim.program.name if sim.program else '<none>'}", False
    if low.startswith("load "):
        return f"Loading program: {cmd[5:].strip()}", False
    if low == "isprogramsaved":
        return "true rtde_control", False
    if low.startswith("popup"):
        return "showing popup", False
    if low == "close popup":
        return "closing popup", False
    if low.startswith("addtolog"):
        return "Added log message", False
    if low == "quit":
        return "Disconnected", True
    if low == "shutdown":
        return "Shutting down", True
    return f"could not understand: '{cmd}'", False


def _play(sim: URControllerSim) -> str:
    if sim.safety_mode != NORMAL or sim.robot_mode != RUNNING or sim.program is None:
        return "Failed to execute: play"
    if sim.runtime_state == PAUSED and sim.emulator is not None:
        sim.runtime_state = PLAYING
        sim.emulator.blocked = False
        sim.emulator.executing = False
        sim.emulator.start()
    elif sim.runtime_state != PLAYING:
        sim._program_start_at = time.monotonic() + sim.config.script_start_delay_s
    return "Starting program"


def _unlock(sim: URControllerSim) -> str:
    if sim.safety_mode == PROTECTIVE_STOP:
        if time.monotonic() - sim._protective_stop_at < sim.config.unlock_delay_s:
            return (
                "Cannot unlock protective stop until 5s after occurrence. "
                "Always inspect cause of protective stop before unlocking"
            )
        sim.safety_mode = NORMAL
        sim.events.append("protective stop unlocked")
    return "Protective stop releasing"
