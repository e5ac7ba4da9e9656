"""The child process that holds the ur_rtde client (``python -m drivers.ur.worker --host H``).

ur_rtde 1.6.5 can crash its process (SIGSEGV) in its own reconnect logic after a connection drop
(docs/ur-rtde-protocol.md 6.4), so the station never loads it: this worker does, and speaks JSON lines
with the parent (``drivers.ur.robot.URRobot``) over stdin/stdout. Requests ``{"id", "op", "args"}`` get one
reply ``{"id", "ok", "result"|"error"}``; unsolicited ``{"samples": [...]}`` lines carry the receive stream
(host time seen, controller time, pose in m, q, safety mode, status bits, runtime state, robot mode).

Units here are the vendor's (m, rad, s); the parent converts at its boundary. Vendor exceptions never leave
this process as exceptions: they become ``error`` objects with a ``kind`` (comm, device, input).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

RUNNING_BIT = 1 << 15
PLAYING = 2
RECEIVE_VARIABLES = [
    "timestamp",
    "actual_q",
    "actual_TCP_pose",
    "robot_mode",
    "safety_mode",
    "safety_status_bits",
    "runtime_state",
    "actual_digital_output_bits",
    "target_speed_fraction",
]
PROTECTIVE_BIT = 1 << 2
EMERGENCY_BITS = (1 << 5) | (1 << 6) | (1 << 7)
SAFEGUARD_BIT = 1 << 4


class WorkerError(Exception):
    def __init__(self, kind: str, message: str, **detail: Any) -> None:
        super().__init__(message)
        self.kind = kind
        self.message = message
        self.detail = detail


class Worker:
    def __init__(self, host: str, frequency_hz: float, use_io: bool, poll_s: float) -> None:
        self.host = host
        self.frequency_hz = frequency_hz
        self.use_io = use_io
        self.poll_s = poll_s
        self._out_lock = threading.Lock()
        self._ctrl_lock = threading.Lock()
        self._stop_event = threading.Event()
        self.r: Any = None
        self.c: Any = None
        self.io: Any = None
        self.last_move_kind = "linear"
        self._move_thread: threading.Thread | None = None

    # ------------------------------------------------------------------ output
    def send(self, doc: dict[str, Any]) -> None:
        line = json.dumps(doc, separators=(",", ":"))
        with self._out_lock:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    def reply(self, req_id: int, result: Any = None, error: WorkerError | None = None) -> None:
        if error is None:
            self.send({"id": req_id, "ok": True, "result": result})
        else:
            self.send(
                {
                    "id": req_id,
                    "ok": False,
                    "error": {"kind": error.kind, "message": error.message, "detail": error.detail},
                }
            )

    # ------------------------------------------------------------------ connection
    def connect(self) -> dict[str, Any]:
        import rtde_control
        import rtde_receive

        try:
            self.r = rtde_receive.RTDEReceiveInterface(self.host, self.frequency_hz, RECEIVE_VARIABLES)
        except RuntimeError as exc:
            raise WorkerError("comm", f"RTDE receive interface: {exc}") from exc
        if not self.r.isConnected():
            raise WorkerError("comm", "RTDE receive interface connected but no data arrived")
        try:
            self.c = rtde_control.RTDEControlInterface(self.host, self.frequency_hz)
        except RuntimeError as exc:
            raise WorkerError("comm", f"RTDE control interface: {exc}") from exc
        if self.use_io:
            import rtde_io

            try:
                self.io = rtde_io.RTDEIOInterface(self.host)
            except RuntimeError as exc:
                raise WorkerError("comm", f"RTDE IO interface: {exc}") from exc
        return {"program_running": bool(self.c.isProgramRunning())}

    def _dashboard(self, commands: list[str], timeout_s: float = 3.0) -> list[str]:
        """Send dashboard commands on a plain socket (the ur_rtde DashboardClient can block forever)."""
        import socket

        answers: list[str] = []
        try:
            with socket.create_connection((self.host, 29999), timeout=timeout_s) as s:
                s.settimeout(timeout_s)
                f = s.makefile("rwb")
                f.readline()  # greeting
                for cmd in commands:
                    f.write((cmd + "\n").encode())
                    f.flush()
                    answers.append(f.readline().decode(errors="replace").strip())
        except OSError as exc:
            raise WorkerError("comm", f"dashboard: {exc}") from exc
        return answers

    # ------------------------------------------------------------------ state
    def _safety(self) -> tuple[int, int]:
        return int(self.r.getSafetyMode()), int(self.r.getSafetyStatusBits())

    def _stop_reason(self) -> str | None:
        mode, bits = self._safety()
        if bits & EMERGENCY_BITS or mode in (6, 7):
            return "emergency_stop"
        if bits & PROTECTIVE_BIT or mode == 3:
            return "protective_stop"
        if bits & SAFEGUARD_BIT or mode in (5, 12, 13):
            return "safeguard_stop"
        if mode in (4, 8, 9):
            return "fault"
        return None

    def _reason_after_program_end(self) -> str:
        """Why the script stopped: the receive stream may show the safety stop a cycle or two after the
        control stream showed the program end (separate connections), so look for up to 50 ms."""
        deadline = time.monotonic() + 0.05
        while time.monotonic() < deadline:
            reason = self._stop_reason()
            if reason is not None:
                return reason
            time.sleep(0.002)
        return "not_running"

    def _require_ready(self) -> None:
        if self.c is None or self.r is None:
            raise WorkerError("comm", "not connected")
        if not self.r.isConnected():
            raise WorkerError("comm", "RTDE receive stream lost")
        if not self.c.isConnected():
            raise WorkerError("comm", "RTDE control connection lost")
        reason = self._stop_reason()
        if reason is not None:
            raise WorkerError("device", f"robot is in {reason}", reason=reason)
        if not self.c.isProgramRunning():
            raise WorkerError(
                "device", "control script is not running on the controller", reason="not_running"
            )

    # ------------------------------------------------------------------ sampling
    def sample_loop(self) -> None:
        """Poll the receive interface and forward each new state in small batches."""
        last_t = None
        batch: list[list[float]] = []
        last_flush = time.monotonic()
        last_conn_check = 0.0
        connected = True
        while not self._stop_event.is_set():
            now = time.monotonic()
            try:
                t_ctrl = self.r.getTimestamp()
                if t_ctrl != last_t:
                    # stamped after the read: the state had arrived by then. A stamp from before it (the
                    # loop's ``now``) can precede the state's arrival, and the offset estimate (the fastest
                    # latency) then put pose_at up to a poll period into the future
                    t_seen = time.monotonic()
                    last_t = t_ctrl
                    pose = self.r.getActualTCPPose()
                    q = self.r.getActualQ()
                    if len(pose) == 6 and len(q) == 6:
                        batch.append(
                            [
                                t_seen,
                                t_ctrl,
                                *pose,
                                *q,
                                self.r.getSafetyMode(),
                                self.r.getSafetyStatusBits(),
                                self.r.getRuntimeState(),
                                self.r.getRobotMode(),
                                self.r.getActualDigitalOutputBits(),
                            ]
                        )
                if now - last_conn_check > 0.1:
                    last_conn_check = now
                    ok = bool(self.r.isConnected()) and bool(self.c is None or self.c.isConnected())
                    if ok != connected:
                        connected = ok
                        self.send({"event": "connected" if ok else "disconnected"})
            except RuntimeError as exc:
                self.send({"event": "sample_error", "message": str(exc)})
                time.sleep(0.05)
            if batch and now - last_flush >= 0.01:
                self.send({"samples": batch})
                batch = []
                last_flush = now
            time.sleep(self.poll_s)

    # ------------------------------------------------------------------ operations
    def op_move(self, args: dict[str, Any]) -> dict[str, Any]:
        self._require_ready()
        kind = args["kind"]
        target = [float(v) for v in args["target"]]
        speed, accel = float(args["speed"]), float(args["accel"])
        timeout_s = float(args["timeout_s"])
        with self._ctrl_lock:
            self.last_move_kind = kind
            if kind == "linear":
                ok = self.c.moveL(target, speed, accel, True)
            else:
                ok = self.c.moveJ(target, speed, accel, True)
        if not ok:
            why = self._stop_reason() or ("not_running" if not self.c.isProgramRunning() else "rejected")
            raise WorkerError("device", f"controller rejected the {kind} move", reason=why)
        deadline = time.monotonic() + timeout_s
        started = time.monotonic()
        while True:
            progress = self.c.getAsyncOperationProgress()
            if progress < 0 and time.monotonic() - started > 0.004:
                break
            stop = self._stop_reason()
            if stop is not None:
                raise WorkerError("device", f"move interrupted by {stop}", reason=stop)
            if not self.c.isProgramRunning():
                stop = self._reason_after_program_end()
                raise WorkerError("device", f"move interrupted: control script stopped ({stop})", reason=stop)
            if not self.r.isConnected() or not self.c.isConnected():
                raise WorkerError("comm", "connection lost during the move")
            if time.monotonic() > deadline:
                with self._ctrl_lock:
                    self.c.stopL(2.0) if kind == "linear" else self.c.stopJ(2.0)
                raise WorkerError("comm", f"move did not finish within {timeout_s:.1f} s", reason="timeout")
            time.sleep(0.002)
        stop = self._stop_reason()
        if stop is not None:
            raise WorkerError("device", f"move interrupted by {stop}", reason=stop)
        return self._final_state(kind, target)

    def _final_state(self, kind: str, target: list[float]) -> dict[str, Any]:
        """The state after a move. The receive stream is a separate connection and can lag the control
        stream that reported the end, so give it up to 0.25 s to show the target (a stopped move simply
        never does, and is reported short by the parent)."""
        deadline = time.monotonic() + 0.25
        while True:
            pose, q = list(self.r.getActualTCPPose()), list(self.r.getActualQ())
            if kind == "linear":
                err = max(abs(a - b) for a, b in zip(pose[:3], target[:3], strict=True))
                reached = err < 1e-5
            else:
                reached = max(abs(a - b) for a, b in zip(q, target, strict=True)) < 1e-5
            if reached or time.monotonic() > deadline:
                return {"pose": pose, "q": q}
            time.sleep(0.002)

    def op_stop(self, args: dict[str, Any]) -> dict[str, Any]:
        decel_linear = float(args.get("decel_m_s2", 1.0))
        decel_joint = float(args.get("decel_rad_s2", 2.0))
        if self.c is None or not self.c.isProgramRunning():
            return {"stopped": False}
        with self._ctrl_lock:  # stopL/stopJ return None in the Python binding
            if self.last_move_kind == "linear":
                self.c.stopL(decel_linear)
            else:
                self.c.stopJ(decel_joint)
        return {"stopped": True}

    def op_set_tcp(self, args: dict[str, Any]) -> dict[str, Any]:
        self._require_ready()
        with self._ctrl_lock:
            ok = self.c.setTcp([float(v) for v in args["pose"]])
            offset = list(self.c.getTCPOffset()) if ok else []
        if not ok:
            raise WorkerError("device", "setTcp failed")
        return {"tcp_offset": offset}

    def op_set_digital_out(self, args: dict[str, Any]) -> dict[str, Any]:
        if self.io is None:
            raise WorkerError("input", "the IO interface is disabled (use_io=False)")
        ok = self.io.setStandardDigitalOut(int(args["index"]), bool(args["level"]))
        return {"ok": bool(ok)}

    def op_set_speed_slider(self, args: dict[str, Any]) -> dict[str, Any]:
        if self.io is None:
            raise WorkerError("input", "the IO interface is disabled (use_io=False)")
        return {"ok": bool(self.io.setSpeedSlider(float(args["fraction"])))}

    def op_acknowledge(self, args: dict[str, Any]) -> dict[str, Any]:
        """Operator acknowledge: unlock a protective stop or power the arm up again, restart the script."""
        timeout_s = float(args.get("timeout_s", 10.0))
        mode, bits = self._safety()
        answers: list[str] = []
        if bits & PROTECTIVE_BIT or mode == 3:
            answers += self._dashboard(["unlock protective stop"])
        robot_mode = int(self.r.getRobotMode())
        if robot_mode in (3, 4, 5):  # POWER_OFF / POWER_ON / IDLE
            answers += self._dashboard(["close safety popup", "power on"])
            self._wait(lambda: int(self.r.getRobotMode()) in (5, 7), timeout_s, "power on")
            answers += self._dashboard(["brake release"])
            self._wait(lambda: int(self.r.getRobotMode()) == 7, timeout_s, "brake release")
        self._wait(lambda: self._stop_reason() is None, 1.0, "the safety stop to clear")
        self._restart_script(timeout_s)
        return {"dashboard": answers}

    def _restart_script(self, timeout_s: float) -> None:
        with self._ctrl_lock:
            if self.c.isProgramRunning():
                return
            if not self.c.reuploadScript():
                raise WorkerError("device", "reuploadScript failed")
        self._wait(lambda: bool(self.c.isProgramRunning()), timeout_s, "the control script to start")

    def _wait(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise WorkerError("device", f"timed out after {timeout_s:.1f} s waiting for {what}")
            time.sleep(0.01)

    def op_close(self, args: dict[str, Any]) -> dict[str, Any]:
        """Stop sampling; the process exits right after this reply, which closes every socket.

        No client calls here on purpose: ``stopScript`` blocks for seconds on a hung script and the
        interfaces' ``disconnect()`` sleep 500 ms each. The controller keeps an idle control script, which the
        next connect replaces (docs/ur-rtde-protocol.md 3.2).
        """
        self._stop_event.set()
        return {}

    # ------------------------------------------------------------------ dispatch
    def handle(self, req: dict[str, Any]) -> None:
        req_id = int(req.get("id", 0))
        op = str(req.get("op", ""))
        args = req.get("args") or {}
        handlers: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
            "move": self.op_move,
            "stop": self.op_stop,
            "set_tcp": self.op_set_tcp,
            "set_digital_out": self.op_set_digital_out,
            "set_speed_slider": self.op_set_speed_slider,
            "acknowledge": self.op_acknowledge,
            "close": self.op_close,
            "ping": lambda _a: {"t": time.monotonic()},
        }
        fn = handlers.get(op)
        if fn is None:
            self.reply(req_id, error=WorkerError("input", f"unknown op {op!r}"))
            return
        try:
            result = fn(args)
        except WorkerError as exc:
            self.reply(req_id, error=exc)
        except (RuntimeError, ValueError, TypeError, KeyError) as exc:
            self.reply(req_id, error=WorkerError("comm", f"{type(exc).__name__}: {exc}"))
        else:
            self.reply(req_id, result)

    def serve(self) -> int:
        """Read requests until stdin closes; moves run on their own thread so stop can overtake them."""
        for line in sys.stdin:
            line = line.strip()
            if not line:
                continue
            try:
                req = json.loads(line)
            except json.JSONDecodeError:
                continue
            if req.get("op") == "move":
                if self._move_thread is not None and self._move_thread.is_alive():
                    self.reply(int(req.get("id", 0)), error=WorkerError("input", "a move is already running"))
                    continue
                self._move_thread = threading.Thread(target=self.handle, args=(req,), daemon=True)
                self._move_thread.start()
            elif req.get("op") in ("stop", "ping"):
                threading.Thread(target=self.handle, args=(req,), daemon=True).start()
            else:
                self.handle(req)
                if req.get("op") == "close":
                    return 0
        self._stop_event.set()
        return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drivers.ur.worker")
    parser.add_argument("--host", required=True)
    parser.add_argument("--frequency", type=float, default=500.0)
    parser.add_argument("--no-io", action="store_true")
    parser.add_argument("--poll-s", type=float, default=0.0007)
    args = parser.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; the child ends when stdin closes
    worker = Worker(args.host, args.frequency, not args.no_io, args.poll_s)
    try:
        info = worker.connect()
    except WorkerError as exc:
        worker.send(
            {"ready": False, "error": {"kind": exc.kind, "message": exc.message, "detail": exc.detail}}
        )
        return 3
    worker.send({"ready": True, **info})
    threading.Thread(target=worker.sample_loop, daemon=True).start()
    rc = worker.serve()
    # the client's destructors can hang on a dead controller; exit without running them
    sys.stdout.flush()
    os._exit(rc)


if __name__ == "__main__":
    raise SystemExit(main())
