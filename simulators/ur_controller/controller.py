"""The simulated UR controller: one object that owns the arm, the registers, the modes and the ports.

``URControllerSim(SimConfig(host=...)).start()`` listens on RTDE (30004), dashboard (29999) and script
(30003) ports of one loopback address (the ur_rtde client cannot change ports, so several simulators run
side by side on 127.0.0.x), plus an optional JSON-lines control port for fault injection. A single cycle
thread at 500 Hz (125 Hz for a 3.x version) steps the arm and the script emulator under one lock, takes one
consistent copy of the state and hands it to every streaming RTDE connection. In process, the simulated
cell reads ``tcp2base_now()`` and ``tcp_pose_at(t_s)`` (host monotonic time) from the pose history.
"""

from __future__ import annotations

import contextlib
import json
import logging
import random
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from simulators.control_port import serve_json_lines
from simulators.ur_controller.arm import Arm, matrix_to_pose_m
from simulators.ur_controller.dashboard import DashboardConnection, dashboard_answer
from simulators.ur_controller.emulator import ScriptEmulator
from simulators.ur_controller.faults import (
    DROP_TARGETS,
    FaultError,
    FaultState,
    check_kind,
    duration_param,
)
from simulators.ur_controller.listener import Listener
from simulators.ur_controller.modes import (
    IDLE,
    NORMAL,
    PAUSED,
    PLAYING,
    POWER_OFF,
    POWER_ON,
    PROTECTIVE_STOP,
    ROBOT_EMERGENCY_STOP,
    RUNNING,
    SAFEGUARD_STOP,
    SAFETY_BITS,
    STOPPED,
)
from simulators.ur_controller.rtde_server import RtdeConnection
from simulators.ur_controller.script_upload import ProgramAssembler, UploadedProgram
from station import kinematics
from station.geometry import interpolate_transform

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

# inputs the control interface and the IO interface write, for IN_USE ownership
_OWNED_PREFIXES = ("input_", "standard_", "configurable_", "tool_", "speed_slider", "external_force")


@dataclass
class SimConfig:
    """Everything that makes one simulated controller differ from another."""

    host: str = "127.0.0.1"
    model: str = "ur5e"
    version: tuple[int, int, int, int] = (5, 15, 0, 0)
    rtde_port: int = 30004
    dashboard_port: int = 29999
    script_port: int = 30003
    control_port: int | None = None
    script_start_delay_s: float = 0.05
    protective_stop_ends_program: bool = True
    unlock_delay_s: float = 0.0
    history_s: float = 60.0
    q0_rad: tuple[float, ...] | None = None
    serial_number: str = "20235500001"

    @property
    def frequency_hz(self) -> float:
        return 500.0 if self.version[0] > 3 else 125.0


@dataclass
class _History:
    """Ring buffer of (host monotonic time, tcp2base) at the controller's cycle rate."""

    capacity: int
    t_s: FloatArray = field(init=False)
    pose: FloatArray = field(init=False)
    count: int = 0

    def __post_init__(self) -> None:
        self.t_s = np.zeros(self.capacity)
        self.pose = np.zeros((self.capacity, 4, 4))

    def append(self, t_s: float, tcp2base: FloatArray) -> None:
        i = self.count % self.capacity
        self.t_s[i] = t_s
        self.pose[i] = tcp2base
        self.count += 1

    def ordered(self) -> tuple[FloatArray, FloatArray]:
        n = min(self.count, self.capacity)
        if self.count <= self.capacity:
            return self.t_s[:n], self.pose[:n]
        i = self.count % self.capacity
        return np.concatenate([self.t_s[i:], self.t_s[:i]]), np.concatenate([self.pose[i:], self.pose[:i]])


class URControllerSim:
    """A wire-level UR e-Series controller on loopback, for the unmodified ur_rtde client."""

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self.model = kinematics.get_model(self.config.model)
        self.frequency_hz = self.config.frequency_hz
        self.lock = threading.RLock()
        q0 = None if self.config.q0_rad is None else np.array(self.config.q0_rad)
        self.arm = Arm(self.model, q0)
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.robot_mode = RUNNING
        self.safety_mode = NORMAL
        self.runtime_state = STOPPED
        self.digital_out_bits = 0
        self.digital_in_bits = 0
        self.analog_out = [0.0, 0.0]
        self.faults = FaultState()
        self.emulator: ScriptEmulator | None = None
        self.program: UploadedProgram | None = None
        self._program_start_at: float | None = None
        self._protective_stop_at = 0.0
        self._owners: dict[str, RtdeConnection] = {}
        self._conn_numbers: dict[RtdeConnection, int] = {}
        self.setup_log: list[tuple[int, str, list[str]]] = []
        self._rtde: list[RtdeConnection] = []
        self._others: list[DashboardConnection | _ScriptConnection] = []
        self._conn_lock = threading.Lock()
        self._history = _History(max(16, int(self.config.history_s * self.frequency_hz)))
        self._history_lock = threading.Lock()
        self._t0 = time.monotonic()
        self.cycle_count = 0
        self.events: list[str] = []
        self.stopping = False
        self._thread: threading.Thread | None = None
        self._listeners: list[Listener] = []
        self._record(time.monotonic())

    # ================================================================== lifecycle
    def start(self) -> URControllerSim:
        """Bind every port and start the cycle thread (OSError if an address is taken)."""
        c = self.config
        refusing = self._refusing
        specs = [
            ("rtde", c.rtde_port, self._serve_rtde),
            ("dashboard", c.dashboard_port, self._serve_dashboard),
            ("script", c.script_port, self._serve_script),
        ]
        try:
            for name, port, handler in specs:
                lst = Listener(name, c.host, port, handler, refusing)
                lst.start()
                self._listeners.append(lst)
            if c.control_port is not None:
                lst = Listener("control", c.host, c.control_port, self._serve_control)
                lst.start()
                self._listeners.append(lst)
        except OSError:
            self.stop()
            raise
        self._thread = threading.Thread(target=self._run, name="ursim-cycle", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 3.0) -> None:
        self.stopping = True
        for conn in self._connections():
            conn.close()
        for lst in self._listeners:
            lst.close()
        for lst in self._listeners:
            lst.stop(timeout_s)
        if self._thread is not None:
            self._thread.join(timeout_s)

    def __enter__(self) -> URControllerSim:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def port(self, name: str) -> int:
        """Bound port of "rtde", "dashboard", "script" or "control" (useful with port 0)."""
        for lst in self._listeners:
            if lst.name == name:
                return lst.port
        raise KeyError(name)

    # ================================================================== cycle
    def _run(self) -> None:
        """Fixed-period cycle, like the real controller: the state for cycle time t_k is computed ahead,
        published (history + stream) the moment t_k arrives, then the state for t_k+1 is computed. So each
        state is exactly the motion integrated to its stamp, and it leaves with almost no delay after it
        (the stream latency does not include this cycle's IK)."""
        period = 1.0 / self.frequency_hz
        t_k = time.monotonic()
        with self.lock:
            self._step(0.0, t_k)
            prepared = self._prepare(t_k)
        while not self.stopping:
            delay = t_k - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            snapshot, tcp = prepared
            self._record(t_k, tcp)
            if snapshot is not None and not self.faults.frozen(t_k):
                extra = self.faults.slow_divider(t_k, self.frequency_hz)
                for conn in list(self._rtde):
                    conn.on_cycle(snapshot, self.cycle_count, extra)
            self.cycle_count += 1
            t_next = t_k + period
            now = time.monotonic()
            if now > t_next + 0.1:  # fell far behind (machine overloaded): restart the grid from now
                t_next = now
            with self.lock:
                self._step(min(t_next - t_k, 0.02), t_next)
                prepared = self._prepare(t_next)
            t_k = t_next

    def _prepare(self, t_s: float) -> tuple[dict[str, Any] | None, FloatArray]:
        snapshot = self._snapshot(t_s) if self._rtde else None
        return snapshot, self.arm.tcp2base().copy()

    def _step(self, dt: float, now: float) -> None:
        event = self.arm.step(dt)
        if event == "ik_failed":
            self.end_program("the linear path left the reachable workspace")
        if self._program_start_at is not None and now >= self._program_start_at:
            self._program_start_at = None
            self._start_emulator()
        if self.emulator is not None and self.runtime_state == PLAYING:
            self.emulator.tick()

    def _record(self, now: float, tcp: FloatArray | None = None) -> None:
        with self._history_lock:
            self._history.append(now, self.arm.tcp2base() if tcp is None else tcp)

    def _snapshot(self, now: float) -> dict[str, Any]:
        arm = self.arm
        q = [float(v) for v in arm.q]
        qd = [float(v) for v in arm.qd]
        pose = matrix_to_pose_m(arm.tcp2base())
        zeros6 = [0.0] * 6
        playing = self.runtime_state == PLAYING
        status_bits = (1 if self.robot_mode in (IDLE, RUNNING, POWER_ON) else 0) | (2 if playing else 0)
        return {
            "timestamp": now - self._t0,
            "target_q": q,
            "target_qd": qd,
            "target_qdd": zeros6,
            "target_current": zeros6,
            "target_moment": zeros6,
            "actual_q": q,
            "actual_qd": qd,
            "actual_current": zeros6,
            "joint_control_output": zeros6,
            "actual_TCP_pose": pose,
            "actual_TCP_speed": list(arm.tcp_speed),
            "actual_TCP_force": zeros6,
            "target_TCP_pose": pose,
            "target_TCP_speed": list(arm.tcp_speed),
            "actual_digital_input_bits": self.digital_in_bits,
            "actual_digital_output_bits": self.digital_out_bits,
            "joint_temperatures": [32.0] * 6,
            "actual_execution_time": 0.2,
            "robot_mode": self.robot_mode,
            "joint_mode": [253] * 6 if self.robot_mode == RUNNING else [236] * 6,
            "safety_mode": self.safety_mode,
            "actual_tool_accelerometer": [0.0, 0.0, 9.81],
            "speed_scaling": 1.0,
            "target_speed_fraction": arm.speed_fraction,
            "speed_slider_fraction": arm.speed_fraction,
            "actual_momentum": 0.0,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0 if self.robot_mode != POWER_OFF else 0.0,
            "actual_robot_current": 0.6,
            "actual_joint_voltage": [48.0] * 6,
            "runtime_state": self.runtime_state,
            "standard_analog_input0": 0.0,
            "standard_analog_input1": 0.0,
            "standard_analog_output0": self.analog_out[0],
            "standard_analog_output1": self.analog_out[1],
            "standard_analog_output_0": self.analog_out[0],
            "standard_analog_output_1": self.analog_out[1],
            "robot_status_bits": status_bits,
            "safety_status_bits": SAFETY_BITS.get(self.safety_mode, 0),
            "ft_raw_wrench": zeros6,
            "payload": arm.payload_kg,
            "payload_cog": list(arm.payload_cog_m),
            "payload_inertia": zeros6,
            "tcp_offset": list(arm.tcp_offset_m),
            "elbow_position": [0.0, 0.0, 0.0],
            "elbow_velocity": [0.0, 0.0, 0.0],
            "output_bit_registers0_to_31": 0,
            "output_bit_registers32_to_63": 0,
            "external_force_torque": zeros6,
            "speed_slider_mask": 0,
            "standard_digital_output_mask": 0,
            "standard_digital_output": self.digital_out_bits & 0xFF,
            "configurable_digital_output_mask": 0,
            "configurable_digital_output": (self.digital_out_bits >> 8) & 0xFF,
            "tool_digital_output_mask": 0,
            "tool_digital_output": (self.digital_out_bits >> 16) & 0x3,
            "standard_analog_output_mask": 0,
            "standard_analog_output_type": 0,
            "out_int": list(self.out_int),
            "out_double": list(self.out_double),
            "in_int": list(self.in_int),
            "in_double": list(self.in_double),
        }

    # ================================================================== poses for the simulated cell
    def tcp2base_now(self) -> FloatArray:
        """The TCP pose right now (4 x 4, mm): the last published cycle, for in-process consumers such as
        the virtual camera (the cycle being prepared, up to one period ahead, is not visible yet)."""
        with self._history_lock:
            i = (self._history.count - 1) % self._history.capacity
            out: FloatArray = self._history.pose[i].copy()
            return out

    def q_now(self) -> FloatArray:
        with self.lock:
            out: FloatArray = self.arm.q.copy()
            return out

    @property
    def clock_origin_s(self) -> float:
        """Host monotonic time of the controller clock's zero: a state stamped ``timestamp`` was computed at
        host time ``clock_origin_s + timestamp`` (what a driver can only estimate, from arrival times)."""
        return self._t0

    def tcp_pose_at(self, t_s: float) -> FloatArray:
        """``tcp2base`` at host monotonic time ``t_s``, interpolated from the cycle history.

        Raises ValueError when ``t_s`` is older than the history or newer than the last cycle by more than
        one period (the caller asked about a moment the controller has not computed yet).
        """
        with self._history_lock:
            ts, poses = self._history.ordered()
            ts, poses = ts.copy(), poses.copy()
        if t_s < ts[0] - 1e-9:
            raise ValueError(f"t_s={t_s:.6f} is older than the pose history (starts {ts[0]:.6f})")
        if t_s > ts[-1] + 1.0 / self.frequency_hz:
            raise ValueError(f"t_s={t_s:.6f} is newer than the last controller cycle ({ts[-1]:.6f})")
        if t_s >= ts[-1]:
            out: FloatArray = poses[-1]
            return out
        i = int(np.searchsorted(ts, t_s, side="right"))
        i = max(1, min(i, len(ts) - 1))
        t_a, t_b = ts[i - 1], ts[i]
        frac = 0.0 if t_b <= t_a else float((t_s - t_a) / (t_b - t_a))
        return interpolate_transform(poses[i - 1], poses[i], frac)

    # ================================================================== RTDE inputs
    def claim_inputs(self, conn: RtdeConnection, names: list[str]) -> set[str]:
        """Claim input fields for ``conn``; returns those another live connection owns (IN_USE)."""
        taken: set[str] = set()
        with self.lock:
            for n in names:
                if not n.startswith(_OWNED_PREFIXES):
                    continue
                owner = self._owners.get(n)
                if owner is not None and owner is not conn and not owner.closed:
                    taken.add(n)
            if not taken:
                for n in names:
                    if n.startswith(_OWNED_PREFIXES):
                        self._owners[n] = conn
        return taken

    def log_setup(self, conn: RtdeConnection, request: str, names: list[str]) -> None:
        """Record every recipe request (connection number, "O"/"I", names): the client's wire contract."""
        with self.lock:
            if conn not in self._conn_numbers:
                self._conn_numbers[conn] = len(self._conn_numbers) + 1
            self.setup_log.append((self._conn_numbers[conn], request, list(names)))

    def release_inputs(self, conn: RtdeConnection) -> None:
        with self.lock:
            for n in [n for n, owner in self._owners.items() if owner is conn]:
                del self._owners[n]
        with self._conn_lock:
            if conn in self._rtde:
                self._rtde.remove(conn)

    def apply_inputs(self, values: dict[str, Any]) -> None:
        with self.lock:
            for name, v in values.items():
                if name.startswith("input_int_register_"):
                    self.in_int[int(name.rsplit("_", 1)[1])] = int(v)
                elif name.startswith("input_double_register_"):
                    self.in_double[int(name.rsplit("_", 1)[1])] = float(v)
            self._apply_io(values)

    def _apply_io(self, values: dict[str, Any]) -> None:
        for field_name, shift, width in (
            ("standard_digital_output", 0, 0xFF),
            ("configurable_digital_output", 8, 0xFF),
            ("tool_digital_output", 16, 0x3),
        ):
            mask = values.get(field_name + "_mask")
            if mask is None:
                continue
            level = int(values.get(field_name, 0))
            m = (int(mask) & width) << shift
            self.digital_out_bits = (self.digital_out_bits & ~m) | ((level << shift) & m)
        if int(values.get("speed_slider_mask", 0)) & 1:
            self.arm.speed_fraction = max(0.0, min(1.0, float(values.get("speed_slider_fraction", 1.0))))
        amask = int(values.get("standard_analog_output_mask", 0))
        for k in (0, 1):
            if amask & (1 << k):
                self.analog_out[k] = float(values.get(f"standard_analog_output_{k}", 0.0))

    # ================================================================== program and safety
    @property
    def never_ready(self) -> bool:
        return self.faults.never_ready

    def load_program(self, program: UploadedProgram) -> None:
        """A complete program arrived on the script port: replace any running one and start it."""
        with self.lock:
            self.events.append(f"upload {program.name} offset={program.int_register_offset}")
            if self.runtime_state in (PLAYING, PAUSED):
                self.end_program("replaced by a new upload")
            self.program = program
            if self.faults.never_playing:
                return
            if self.robot_mode != RUNNING or self.safety_mode != NORMAL:
                log.info(
                    "program not started: robot mode %s, safety mode %s", self.robot_mode, self.safety_mode
                )
                return
            self._program_start_at = time.monotonic() + self.config.script_start_delay_s

    def _start_emulator(self) -> None:
        if self.program is None or self.faults.never_playing:
            return
        if self.robot_mode != RUNNING or self.safety_mode != NORMAL:
            return
        self.emulator = ScriptEmulator(self, self.program)
        self.runtime_state = PLAYING
        self.emulator.start()

    def end_program(self, reason: str) -> None:
        """The program stops (script end, stop, fault): the arm decelerates, runtime_state -> STOPPED."""
        with self.lock:
            self.events.append(f"program end: {reason}")
            self.arm.request_stop(None)
            self.emulator = None
            self._program_start_at = None
            self.runtime_state = STOPPED

    def trigger_protective_stop(self, reason: str) -> None:
        with self.lock:
            self.events.append(f"protective stop: {reason}")
            self.arm.request_stop(None)
            self.safety_mode = PROTECTIVE_STOP
            self._protective_stop_at = time.monotonic()
            if self.config.protective_stop_ends_program:
                self.end_program("protective stop")

    def _emergency_stop(self) -> None:
        self.events.append("emergency stop")
        self.faults.estop_pressed = True
        self.arm.halt()
        self.safety_mode = ROBOT_EMERGENCY_STOP
        self.robot_mode = POWER_OFF
        self.end_program("emergency stop")

    def _safeguard_stop(self) -> None:
        self.events.append("safeguard stop")
        self.faults.safeguard_open = True
        self.arm.request_stop(None)
        self.safety_mode = SAFEGUARD_STOP
        if self.runtime_state == PLAYING:
            self.runtime_state = PAUSED

    # ================================================================== fault injection
    def inject(self, kind: str, **params: Any) -> dict[str, Any]:
        """Inject a fault (see simulators.ur_controller.faults.FAULT_KINDS); FaultError on bad input."""
        check_kind(kind)
        now = time.monotonic()
        with self.lock:
            f = self.faults
            if kind == "protective_stop":
                self.trigger_protective_stop("injected")
            elif kind == "emergency_stop":
                self._emergency_stop()
            elif kind == "safeguard_stop":
                self._safeguard_stop()
            elif kind == "script_crash":
                self.end_program("script crash (injected)")
            elif kind == "never_playing":
                f.never_playing = True
            elif kind == "never_ready":
                f.never_ready = True
                if self.emulator is not None:
                    self.out_int[self.emulator.oi] = 0
            elif kind == "freeze_stream":
                f.freeze_until_s = now + duration_param(params)
            elif kind == "slow_stream":
                rate = params.get("rate_hz", 10.0)
                try:
                    f.slow_rate_hz = max(0.1, float(rate))
                except (TypeError, ValueError) as exc:
                    raise FaultError(f"rate_hz must be a number, got {rate!r}") from exc
                f.slow_until_s = now + duration_param(params)
            elif kind == "drop_connection":
                return self._drop(params, now)
            elif kind == "refuse_connections":
                f.refuse_until_s = now + duration_param(params, default=3.0)
            elif kind == "remote_control_off":
                f.remote_control = False
            elif kind == "not_found":
                variable = params.get("variable")
                if not isinstance(variable, str) or not variable:
                    raise FaultError("not_found needs a 'variable' name")
                f.not_found.add(variable)
            elif kind == "clear":
                self._clear()
        return {"ok": True}

    def _clear(self) -> None:
        f = self.faults
        was_estop, was_safeguard = f.estop_pressed, f.safeguard_open
        f.clear()
        if was_estop and self.safety_mode == ROBOT_EMERGENCY_STOP:
            self.safety_mode = (
                NORMAL  # button released; the arm stays powered off until power on + brake release
            )
        if was_safeguard and self.safety_mode == SAFEGUARD_STOP:
            self.safety_mode = NORMAL  # safeguard reset; a paused program waits for "play"

    def _drop(self, params: dict[str, Any], now: float) -> dict[str, Any]:
        target = params.get("target", "control")
        if target not in DROP_TARGETS:
            raise FaultError(
                f"drop_connection target must be one of {', '.join(DROP_TARGETS)}, got {target!r}"
            )
        refuse_s = duration_param(params, "refuse_s", default=0.0)
        if refuse_s > 0:
            self.faults.refuse_until_s = now + refuse_s
        dropped = 0
        for conn in self._connections():
            if target == "all" or conn.kind == target:
                conn.close()
                dropped += 1
        return {"ok": True, "dropped": dropped}

    def _refusing(self) -> bool:
        return self.faults.refusing(time.monotonic())

    def _connections(self) -> list[Any]:
        with self._conn_lock:
            return [*self._rtde, *self._others]

    def forget_connection(self, conn: Any) -> None:
        with self._conn_lock:
            if conn in self._others:
                self._others.remove(conn)

    # ================================================================== dashboard
    def dashboard_command(self, cmd: str) -> tuple[str, bool]:
        """The answer line to one dashboard command, and whether to close the connection after it."""
        with self.lock:
            return dashboard_answer(self, cmd)

    # ================================================================== port handlers
    def _serve_rtde(self, sock: socket.socket) -> None:
        conn = RtdeConnection(self, sock)
        with self._conn_lock:
            self._rtde.append(conn)
        conn.serve()

    def _serve_dashboard(self, sock: socket.socket) -> None:
        conn = DashboardConnection(self, sock)
        with self._conn_lock:
            self._others.append(conn)
        conn.serve()

    def _serve_script(self, sock: socket.socket) -> None:
        conn = _ScriptConnection(self, sock)
        with self._conn_lock:
            self._others.append(conn)
        try:
            conn.serve()
        finally:
            self.forget_connection(conn)

    def _serve_control(self, sock: socket.socket) -> None:
        serve_json_lines(sock, self.control_request, lambda: self.stopping)

    def control_request(self, line: str) -> dict[str, Any]:
        """One JSON-lines control request: ``{"inject": KIND, ...}`` or ``{"query": "state"}``."""
        try:
            doc = json.loads(line)
        except json.JSONDecodeError as exc:
            return {"ok": False, "error": f"not JSON: {exc.msg}"}
        if not isinstance(doc, dict):
            return {"ok": False, "error": "expected a JSON object"}
        if "query" in doc:
            if doc["query"] != "state":
                return {"ok": False, "error": f"unknown query {doc['query']!r}"}
            return {"ok": True, "state": self.state_summary()}
        if "inject" not in doc:
            return {"ok": False, "error": "expected an 'inject' or 'query' key"}
        params = {k: v for k, v in doc.items() if k != "inject"}
        try:
            return self.inject(doc["inject"], **params)
        except FaultError as exc:
            return {"ok": False, "error": str(exc)}

    def state_summary(self) -> dict[str, Any]:
        with self.lock:
            return {
                "q_rad": [float(v) for v in self.arm.q],
                "tcp_pose_m": matrix_to_pose_m(self.arm.tcp2base()),
                "robot_mode": self.robot_mode,
                "safety_mode": self.safety_mode,
                "runtime_state": self.runtime_state,
                "moving": self.arm.moving,
                "digital_out_bits": self.digital_out_bits,
                "speed_fraction": self.arm.speed_fraction,
                "connections": [c.kind for c in self._connections()],
                "events": list(self.events[-20:]),
            }


class _ScriptConnection:
    """Script port (30003): collects program text and starts it; never answers."""

    kind = "script"

    def __init__(self, sim: URControllerSim, sock: socket.socket) -> None:
        self.sim = sim
        self.sock = sock
        self.closed = False
        self.assembler = ProgramAssembler()

    def close(self) -> None:
        self.closed = True
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)

    def serve(self) -> None:
        self.sock.settimeout(0.2)
        while not self.closed and not self.sim.stopping:
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            program = self.assembler.feed(data)
            if program is not None:
                self.sim.load_program(program)
            else:
                for line in self.assembler.pending_lines():
                    log.info("script line (not run): %s", line[:200])


def free_loopback_host(prefix: str = "127.0.6.", ports: tuple[int, ...] = (30004, 29999, 30003)) -> str:
    """A 127.x address whose fixed UR ports are free right now (several simulators run side by side).

    The search starts at a random address so parallel test workers rarely probe the same one; a caller
    that then fails to bind should simply ask again.
    """
    start = random.randrange(2, 255)
    for k in range(253):
        host = f"{prefix}{2 + (start - 2 + k) % 253}"
        socks: list[socket.socket] = []
        try:
            for port in ports:
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind((host, port))
            return host
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no free {prefix}x address with ports {ports}")
