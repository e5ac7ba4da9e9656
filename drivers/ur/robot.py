"""``URRobot``: the station's ``Robot`` on a UR e-Series arm, through ur_rtde in a supervised child process.

The ur_rtde client runs in ``drivers.ur.worker`` so that its known crash on a connection drop kills only the
child: the station gets a ``CommError`` and may call ``reconnect()`` (bounded by ``max_attempts``). Every
call has a deadline; move deadlines follow from distance, speed and acceleration. Poses are mm here and
metres only inside the worker (conversion in ``drivers.ur.convert``). A protective, emergency or safeguard
stop latches: moves raise ``DeviceError`` until ``acknowledge_stop()``; the driver never resumes motion.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import json
import logging
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from drivers.ur.convert import mm_to_m, pose_m_to_tcp2base, tcp2base_to_pose_m
from drivers.ur.history import PoseHistory
from drivers.ur.safety import is_latching, safety_state
from station import kinematics
from station.errors import CommError, DeviceError, InputError, StationError
from station.geometry import rotation_angle_rad
from station.interfaces import SafetyState, TimedPose

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
DEVICE = "robot"
_PROJECT_ROOT = Path(__file__).resolve().parents[2]
_CLIENT_READY_WAIT_S = 4.5  # ur_rtde's sendCommand waits "more than 3 s" in whole seconds for ready


class WorkerFailure(Exception):
    """The worker's own description of a failure (the wrapped cause of the StationError raised here)."""


def _trapezoid_s(length: float, v_max: float, accel: float) -> float:
    if length <= 0.0 or v_max <= 0.0 or accel <= 0.0:
        return 0.0
    if v_max * v_max / accel >= length:
        return 2.0 * math.sqrt(length / accel)
    return length / v_max + v_max / accel


class URRobot:
    """A UR arm over RTDE. Implements ``station.interfaces.Robot``."""

    def __init__(
        self,
        host: str,
        model: str = "ur5e",
        frequency_hz: float = 500.0,
        *,
        timeout_s: float = 5.0,
        connect_timeout_s: float = 20.0,
        max_attempts: int = 2,
        use_io: bool = True,
        position_tolerance_mm: float = 0.1,
        stop_decel_mm_s2: float = 1000.0,
        stop_decel_rad_s2: float = 3.0,
        history_s: float = 30.0,
        stale_after_s: float = 0.5,
        python: str | None = None,
    ) -> None:
        if max_attempts < 1:
            raise InputError(
                "max_attempts must be >= 1", device=DEVICE, detail={"max_attempts": max_attempts}
            )
        self.host = host
        self.model = kinematics.get_model(model)
        self.frequency_hz = float(frequency_hz)
        self.timeout_s = float(timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.max_attempts = int(max_attempts)
        self.use_io = use_io
        self.position_tolerance_mm = float(position_tolerance_mm)
        self.stop_decel_mm_s2 = float(stop_decel_mm_s2)
        self.stop_decel_rad_s2 = float(stop_decel_rad_s2)
        self.stale_after_s = float(stale_after_s)
        self.python = python or sys.executable
        self.tcp2flange = np.eye(4)
        self.speed_fraction = 1.0
        self.history = PoseHistory(retention_s=history_s)
        self._ids = itertools.count(1)
        self._pending: dict[int, tuple[threading.Event, list[dict[str, Any]]]] = {}
        self._pending_lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None
        self._ready = threading.Event()
        self._ready_doc: dict[str, Any] = {}
        self._stderr_tail: collections.deque[str] = collections.deque(maxlen=40)
        self._latest_raw: list[float] | None = None
        self._connected = False
        self._latched: SafetyState | None = None
        self._stop_requested = False
        self._closed = False
        self.restarts = 0
        self._start_with_attempts()

    # ================================================================== child process
    def _start_with_attempts(self) -> None:
        last: StationError | None = None
        for attempt in range(1, self.max_attempts + 1):
            try:
                self._spawn()
                return
            except StationError as exc:
                last = exc
                log.warning("robot driver start attempt %d/%d failed: %s", attempt, self.max_attempts, exc)
                self._kill_child()
        assert last is not None
        raise CommError(
            f"could not connect to the UR controller at {self.host} after {self.max_attempts} attempt(s)",
            device=DEVICE,
            detail={"host": self.host, "max_attempts": self.max_attempts, **last.detail},
        ) from last

    def _spawn(self) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(_PROJECT_ROOT), env.get("PYTHONPATH", "")]))
        cmd = [
            self.python,
            "-m",
            "drivers.ur.worker",
            "--host",
            self.host,
            "--frequency",
            str(self.frequency_hz),
        ]
        if not self.use_io:
            cmd.append("--no-io")
        self._ready.clear()
        self._ready_doc = {}
        self.history.clear()
        self._latest_raw = None
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
            env=env,
            cwd=str(_PROJECT_ROOT),
            # own session: a Ctrl-C at the terminal reaches the station (which then stops the arm through
            # this child), not the child itself; the child ends when its stdin closes
            start_new_session=True,
        )
        self._proc = proc
        assert proc.stdout is not None and proc.stderr is not None
        self._reader = threading.Thread(
            target=self._read_loop, args=(proc,), name="ur-driver-reader", daemon=True
        )
        self._reader.start()
        threading.Thread(target=self._drain_stderr, args=(proc.stderr,), daemon=True).start()
        if not self._ready.wait(self.connect_timeout_s):
            raise CommError(
                f"UR driver process did not connect within {self.connect_timeout_s:.1f} s",
                device=DEVICE,
                detail={"host": self.host, "stderr": list(self._stderr_tail)[-5:]},
            )
        if not self._ready_doc.get("ready"):
            err = self._ready_doc.get("error") or {}
            raise CommError(
                str(err.get("message") or "UR driver process exited during connect"),
                device=DEVICE,
                detail={"host": self.host, "returncode": proc.poll(), "stderr": list(self._stderr_tail)[-5:]},
            ) from WorkerFailure(str(err.get("message")))
        self._connected = True
        # wait for the first states so pose() works as soon as the constructor returns
        deadline = time.monotonic() + self.timeout_s
        while len(self.history) == 0:
            if time.monotonic() > deadline:
                raise CommError("no robot state arrived after connecting", device=DEVICE)
            time.sleep(0.005)

    def _drain_stderr(self, stream: IO[str]) -> None:
        for line in stream:
            self._stderr_tail.append(line.rstrip())

    def _read_loop(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            try:
                doc = json.loads(line)
            except json.JSONDecodeError:
                self._stderr_tail.append(line.rstrip())
                continue
            if "samples" in doc:
                self._on_samples(doc["samples"])
            elif "id" in doc:
                with self._pending_lock:
                    slot = self._pending.get(int(doc["id"]))
                if slot is not None:
                    slot[1].append(doc)
                    slot[0].set()
            elif "ready" in doc:
                self._ready_doc = doc
                self._ready.set()
            elif doc.get("event") == "disconnected":
                self._connected = False
            elif doc.get("event") == "connected":
                self._connected = True
        # the child is gone: fail everything that waits on it
        rc = proc.wait()
        if proc is self._proc:
            self._connected = False
        self._ready.set()
        failure = {
            "ok": False,
            "error": {
                "kind": "comm",
                "message": f"UR driver process exited (rc {rc})",
                "detail": {"returncode": rc},
            },
        }
        with self._pending_lock:
            for event, box in self._pending.values():
                box.append(failure)
                event.set()

    def _on_samples(self, rows: list[list[float]]) -> None:
        for row in rows:
            t_host, t_ctrl = float(row[0]), float(row[1])
            tcp2base = pose_m_to_tcp2base(row[2:8])
            state = safety_state(int(row[14]), int(row[15]))
            if is_latching(state):  # latch before the history wakes anyone waiting for this state
                self._latch(state)
            self._latest_raw = row
            self.history.add(t_host, t_ctrl, tcp2base, np.asarray(row[8:14], dtype=np.float64))

    def _latch(self, state: SafetyState) -> None:
        if self._latched is None or state == SafetyState.EMERGENCY_STOP:
            if self._latched != state:
                log.warning("robot safety stop latched: %s", state.value)
            self._latched = state

    def _kill_child(self) -> None:
        proc = self._proc
        if proc is None:
            return
        if proc.poll() is None:
            proc.kill()
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                log.error("UR driver process %d did not exit after SIGKILL", proc.pid)
        for stream in (proc.stdin, proc.stdout, proc.stderr):
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()
        self._connected = False

    @property
    def child_pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    # ================================================================== requests
    def _call(self, op: str, args: dict[str, Any] | None, timeout_s: float) -> dict[str, Any]:
        if self._closed:
            raise CommError("robot driver is closed", device=DEVICE)
        proc = self._proc
        if proc is None or proc.poll() is not None or proc.stdin is None:
            rc = None if proc is None else proc.poll()
            raise CommError(
                f"UR driver process is not running (rc {rc}); call reconnect()",
                device=DEVICE,
                detail={"returncode": rc, "op": op},
            )
        req_id = next(self._ids)
        event = threading.Event()
        box: list[dict[str, Any]] = []
        with self._pending_lock:
            self._pending[req_id] = (event, box)
        try:
            line = json.dumps({"id": req_id, "op": op, "args": args or {}}) + "\n"
            try:
                with self._write_lock:
                    proc.stdin.write(line)
                    proc.stdin.flush()
            except (OSError, ValueError) as exc:
                raise CommError(f"UR driver process pipe closed during {op}", device=DEVICE) from exc
            if not event.wait(timeout_s):
                raise CommError(
                    f"robot {op} got no answer within {timeout_s:.1f} s",
                    device=DEVICE,
                    detail={"op": op, "timeout_s": timeout_s, "client_log": list(self._stderr_tail)[-8:]},
                )
        finally:
            with self._pending_lock:
                self._pending.pop(req_id, None)
        doc = box[0]
        if doc.get("ok"):
            result: dict[str, Any] = doc.get("result") or {}
            return result
        raise self._error_from(op, doc.get("error") or {})

    def _error_from(self, op: str, err: dict[str, Any]) -> StationError:
        kind = err.get("kind", "comm")
        message = f"{op}: {err.get('message', 'failed')}"
        detail = {"op": op, **(err.get("detail") or {})}
        reason = detail.get("reason")
        if reason in ("protective_stop", "emergency_stop", "safeguard_stop", "fault"):
            self._latch(SafetyState(reason))
            detail["safety_state"] = reason
        cls: type[StationError] = {"device": DeviceError, "input": InputError}.get(kind, CommError)
        exc = cls(message, device=DEVICE, detail=detail)
        exc.__cause__ = WorkerFailure(str(err.get("message")))
        return exc

    # ================================================================== Robot protocol
    def pose(self) -> TimedPose:
        if self._proc is not None and self._proc.poll() is not None:
            raise CommError(
                f"UR driver process exited (rc {self._proc.returncode}); call reconnect()",
                device=DEVICE,
                detail={"returncode": self._proc.returncode},
            )
        latest = self.history.latest()
        if latest is None:
            raise CommError("no robot state received yet", device=DEVICE)
        if time.monotonic() - self.history.last_host_s > self.stale_after_s or not self._connected:
            raise CommError(
                "robot state stream is stale",
                device=DEVICE,
                detail={"age_s": time.monotonic() - self.history.last_host_s, "connected": self._connected},
            )
        t_host, sample = latest
        return TimedPose(t_s=t_host, tcp2base=sample.tcp2base.copy(), q_rad=sample.q_rad.copy())

    def pose_at(self, t_s: float, timeout_s: float | None = None) -> FloatArray:
        """``tcp2base`` at host monotonic time ``t_s``; waits (bounded) for the stream to reach ``t_s``."""
        wait_s = self.stale_after_s if timeout_s is None else timeout_s
        if not self.history.wait_covering(t_s, wait_s):
            raise CommError(
                f"no robot state at t={t_s:.4f} s within {wait_s:.2f} s",
                device=DEVICE,
                detail={"t_s": t_s, "span": self.history.span_host_s()},
            )
        pose = self.history.pose_at(t_s)
        if pose is None:
            raise InputError(
                f"t={t_s:.4f} s is older than the stored pose history",
                device=DEVICE,
                detail={"t_s": t_s, "span": self.history.span_host_s()},
            )
        return pose

    def safety_state(self) -> SafetyState:
        if self._latched is not None:
            return self._latched
        raw = self._latest_raw
        if raw is None or not self.alive:
            return SafetyState.UNKNOWN
        return safety_state(int(raw[14]), int(raw[15]))

    def _check_can_move(self) -> None:
        if self._closed:
            raise CommError("robot driver is closed", device=DEVICE)
        if self._latched is not None:
            raise DeviceError(
                f"robot {self._latched.value} is latched; acknowledge_stop() is required before moving",
                device=DEVICE,
                detail={"safety_state": self._latched.value},
            )

    def move_linear(self, tcp2base: FloatArray, speed_mm_s: float, accel_mm_s2: float) -> None:
        target = np.asarray(tcp2base, dtype=np.float64).reshape(4, 4)
        self._check_args(speed_mm_s, accel_mm_s2)
        self._check_can_move()
        if not kinematics.reachable(self.model, target, self.tcp2flange):
            raise InputError(
                "move_linear target is out of reach of the arm",
                device=DEVICE,
                detail={"model": self.model.name, "target_mm": target[:3, 3].tolist()},
            )
        start = self.pose().tcp2base
        dist_mm = float(np.linalg.norm(target[:3, 3] - start[:3, 3]))
        angle = rotation_angle_rad(start[:3, :3].T @ target[:3, :3])
        if dist_mm < 1e-3:
            duration = _trapezoid_s(angle, speed_mm_s / 1000.0, accel_mm_s2 / 1000.0)
        else:
            duration = _trapezoid_s(dist_mm, speed_mm_s, accel_mm_s2)
        args = {
            "kind": "linear",
            "target": tcp2base_to_pose_m(target),
            "speed": mm_to_m(speed_mm_s),
            "accel": mm_to_m(accel_mm_s2),
        }
        result = self._run_move(args, duration)
        final = pose_m_to_tcp2base(result["pose"])
        self._check_reached(
            float(np.linalg.norm(final[:3, 3] - target[:3, 3])), "mm", self.position_tolerance_mm
        )

    def move_joint(self, q_rad: FloatArray, speed_rad_s: float, accel_rad_s2: float) -> None:
        q = np.asarray(q_rad, dtype=np.float64).reshape(6)
        self._check_args(speed_rad_s, accel_rad_s2)
        self._check_can_move()
        if np.any(q < np.array(self.model.q_min_rad)) or np.any(q > np.array(self.model.q_max_rad)):
            raise InputError(
                "move_joint target is outside the joint limits",
                device=DEVICE,
                detail={"q_rad": q.tolist(), "q_min_rad": list(self.model.q_min_rad)},
            )
        latest = self.pose()
        q_now = latest.q_rad if latest.q_rad is not None else q
        duration = _trapezoid_s(float(np.abs(q - q_now).max()), speed_rad_s, accel_rad_s2)
        args = {"kind": "joint", "target": [float(v) for v in q], "speed": speed_rad_s, "accel": accel_rad_s2}
        result = self._run_move(args, duration)
        err_rad = float(np.abs(np.asarray(result["q"]) - q).max())
        self._check_reached(err_rad, "rad", 1e-4)

    def _check_args(self, speed: float, accel: float) -> None:
        if not (math.isfinite(speed) and math.isfinite(accel) and speed > 0 and accel > 0):
            raise InputError(
                "speed and acceleration must be positive",
                device=DEVICE,
                detail={"speed": speed, "accel": accel},
            )

    def _run_move(self, args: dict[str, Any], duration_s: float) -> dict[str, Any]:
        move_timeout_s = duration_s / max(self.speed_fraction, 0.05) * 1.5 + self.timeout_s
        args["timeout_s"] = move_timeout_s
        self._stop_requested = False
        # the client itself may wait up to 4 s for the script's ready flag before the move starts
        try:
            result = self._call(
                "move", args, timeout_s=move_timeout_s + self.timeout_s + _CLIENT_READY_WAIT_S
            )
        except DeviceError:
            # the control and receive streams are separate: let the state that ended the move arrive, so
            # safety_state() tells why as soon as the error is raised
            self.history.wait_covering(time.monotonic(), timeout_s=0.1)
            raise
        # let the streamed history catch up with the end of the move, so pose() right after is current
        self.history.wait_covering(time.monotonic() - 0.002, timeout_s=0.1)
        return result

    def _check_reached(self, error: float, unit: str, tolerance: float) -> None:
        if error <= tolerance:
            return
        reason = "stopped" if self._stop_requested else "not_reached"
        raise DeviceError(
            f"move ended {error:.4g} {unit} from its target ({reason})",
            device=DEVICE,
            detail={"reason": reason, "error": error, "unit": unit, "tolerance": tolerance},
        )

    def stop(self) -> None:
        """Decelerate to standstill (stopL/stopJ at the configured rates); never resumes motion."""
        self._stop_requested = True
        self._call(
            "stop",
            {"decel_m_s2": mm_to_m(self.stop_decel_mm_s2), "decel_rad_s2": self.stop_decel_rad_s2},
            timeout_s=self.timeout_s,
        )

    def close(self) -> None:
        if self._closed:
            return
        try:
            if self.alive:
                self._call("close", None, timeout_s=min(self.timeout_s, 3.0))
        except StationError as exc:
            log.warning("robot close: %s", exc)
        finally:
            self._closed = True
            proc = self._proc
            if proc is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=2.0)
            self._kill_child()

    # ================================================================== beyond the protocol
    def acknowledge_stop(self) -> None:
        """Operator acknowledge of a latched stop: unlock / power up on the controller, restart the script.

        Does not move the arm. Raises DeviceError when the cause is still present (e.g. e-stop pressed).
        """
        self._call("acknowledge", {"timeout_s": self.timeout_s}, timeout_s=4.0 * self.timeout_s + 5.0)
        self._latched = None
        raw = self._latest_raw
        if raw is not None:
            state = safety_state(int(raw[14]), int(raw[15]))
            if state.is_stopped:
                self._latch(state)
                raise DeviceError(f"robot still reports {state.value} after acknowledge", device=DEVICE)

    def program_running(self) -> bool:
        """Whether the controller reports the control script as playing (latest streamed state)."""
        raw = self._latest_raw
        return raw is not None and self.alive and int(raw[16]) == 2

    def set_tcp(self, tcp2flange: FloatArray) -> None:
        """Set the controller's TCP offset (``tcp2flange``, mm)."""
        t = np.asarray(tcp2flange, dtype=np.float64).reshape(4, 4)
        self._call("set_tcp", {"pose": tcp2base_to_pose_m(t)}, timeout_s=self.timeout_s)
        self.tcp2flange = t.copy()

    def set_digital_out(self, index: int, level: bool) -> None:
        """Set a standard digital output and wait until the controller's stream confirms it.

        The RTDE IO interface is fire-and-forget (a dropped IO connection swallows the write silently), so
        the confirmation is what makes a lost write an error.
        """
        if not 0 <= int(index) <= 7:
            raise InputError(
                "standard digital output index must be 0..7", device=DEVICE, detail={"index": index}
            )
        self._call("set_digital_out", {"index": int(index), "level": bool(level)}, timeout_s=self.timeout_s)
        deadline = time.monotonic() + self.timeout_s
        while bool(self.digital_out_bits() >> int(index) & 1) != bool(level):
            if time.monotonic() > deadline:
                raise CommError(
                    f"digital output {index} not confirmed by the controller within {self.timeout_s:.1f} s",
                    device=DEVICE,
                    detail={"index": int(index), "level": bool(level)},
                )
            time.sleep(0.005)

    def set_speed_slider(self, fraction: float) -> None:
        f = float(fraction)
        if not 0.0 <= f <= 1.0:
            raise InputError("speed slider fraction must be in [0, 1]", device=DEVICE, detail={"fraction": f})
        self._call("set_speed_slider", {"fraction": f}, timeout_s=self.timeout_s)
        self.speed_fraction = f

    def digital_out_bits(self) -> int:
        """The controller's ``actual_digital_output_bits`` from the latest streamed state."""
        raw = self._latest_raw
        if raw is None:
            raise CommError("no robot state received yet", device=DEVICE)
        return int(raw[18])

    def reconnect(self) -> None:
        """Restart the child process and reconnect (bounded by ``max_attempts``); clears no latch."""
        if self._closed:
            raise CommError("robot driver is closed", device=DEVICE)
        self._kill_child()
        self.restarts += 1
        self._start_with_attempts()
        if not np.allclose(self.tcp2flange, np.eye(4)):
            self.set_tcp(self.tcp2flange)

    def __enter__(self) -> URRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
