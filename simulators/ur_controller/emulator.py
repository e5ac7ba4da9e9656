"""Emulation of the uploaded ``rtde_control`` script's register protocol (docs/ur-rtde-protocol.md 3.5).

The real script is a loop over RTDE registers: it writes *ready* (1) to the handshake word, reads a command
id from ``input_int_register_0`` (+ offset), runs the command once, writes *done* (2) and waits for the client
to clear the command. Blocking moves keep the loop inside ``movej``/``movel`` until the motion ends; async
moves run in a thread and report through the progress word. This class reproduces exactly that, once per
controller cycle, against the simulated arm. It never interprets URScript text.
"""

from __future__ import annotations

import logging
from typing import Protocol

import numpy as np

from simulators.ur_controller.arm import Arm, matrix_to_pose_m, pose_m_to_matrix
from simulators.ur_controller.motion import PathWaypoint
from simulators.ur_controller.script_upload import UploadedProgram
from station import kinematics
from station.geometry import compose

log = logging.getLogger(__name__)

READY = 1
DONE = 2
RT_COMMANDS = frozenset({6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
CMD_MOVE_J, CMD_MOVE_J_IK, CMD_MOVE_L, CMD_MOVE_L_FK = 1, 2, 3, 4
CMD_SPEED_STOP, CMD_SERVO_STOP, CMD_SET_PAYLOAD = 15, 16, 17
CMD_SET_TCP, CMD_IK_ARGS, CMD_PROTECTIVE_STOP = 29, 30, 31
CMD_STOP_L, CMD_STOP_J, CMD_WATCHDOG = 33, 34, 35
CMD_POSE_TRANS, CMD_GET_TCP_OFFSET, CMD_FK, CMD_FK_ARGS = 39, 40, 43, 44
CMD_MOVE_PATH, CMD_IK, CMD_IS_STEADY = 45, 46, 47
CMD_IK_HAS_SOLUTION, CMD_IK_HAS_SOLUTION_ARGS = 60, 61
CMD_STOP_SCRIPT = 255
MOVE_COMMANDS = frozenset({CMD_MOVE_J, CMD_MOVE_J_IK, CMD_MOVE_L, CMD_MOVE_L_FK, CMD_MOVE_PATH})


class Host(Protocol):
    """What the emulator needs from the controller it runs in."""

    arm: Arm
    in_int: list[int]
    in_double: list[float]
    out_int: list[int]
    out_double: list[float]

    @property
    def never_ready(self) -> bool: ...

    def trigger_protective_stop(self, reason: str) -> None: ...

    def end_program(self, reason: str) -> None: ...


class ScriptEmulator:
    """One running instance of the uploaded control script."""

    def __init__(self, host: Host, program: UploadedProgram) -> None:
        self.host = host
        self.oi = program.int_register_offset
        self.od = program.float_register_offset
        self.path: list[PathWaypoint] = list(program.path)
        self.executing = False
        self.blocked = False  # inside a blocking movej/movel/stop
        self.async_move = False
        self.async_stop = False
        self.path_queue: list[tuple[int, PathWaypoint]] = []
        self.op_id = 0
        self.counter = 0
        self.watchdog_hz = 0.0
        self.commands_seen: list[int] = []

    # ------------------------------------------------------------------ registers
    def _handshake(self, value: int) -> None:
        self.host.out_int[self.oi] = 0 if self.host.never_ready else value

    def _arg(self, k: int) -> float:
        return float(self.host.in_double[self.od + k])

    def _args(self, first: int, count: int) -> list[float]:
        return [float(v) for v in self.host.in_double[self.od + first : self.od + first + count]]

    def _iarg(self, k: int) -> int:
        return int(self.host.in_int[self.oi + k])

    def _result(self, values: list[float]) -> None:
        for k, v in enumerate(values):
            self.host.out_double[self.od + k] = float(v)

    def _result_int(self, value: int) -> None:
        self.host.out_int[self.oi + 1] = int(value)

    def _progress(self, running: bool, value: int = 0, new_operation: bool = False) -> None:
        if new_operation:
            self.op_id = (self.op_id + 1) & 0x7F
        self.counter = (self.counter + 1) & 0x7F
        word = (self.op_id << 24) | (self.counter << 16) | (int(running) << 15) | (value & 0x7FFF)
        self.host.out_int[self.oi + 2] = word

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._progress(running=False)
        self._handshake(READY)

    def tick(self) -> None:
        """One pass of the script's main loop (called only while the program is PLAYING)."""
        arm = self.host.arm
        if self.path_queue and not arm.moving:
            index, wp = self.path_queue.pop(0)
            if not self._start_waypoint(wp):
                return
            if self.async_move:
                self._progress(running=True, value=index)
        motion_over = not arm.moving and not self.path_queue
        if self.async_move and motion_over:
            self.async_move = False
            self._progress(running=False)
        if self.async_stop and not arm.moving:
            self.async_stop = False
            self._progress(running=False)
        if self.blocked:
            if motion_over:
                self.blocked = False
                self._handshake(DONE)
                self.executing = True
            return
        cmd = int(self.host.in_int[self.oi])
        if cmd in RT_COMMANDS:
            self._realtime(cmd)
            self._handshake(READY)
        elif cmd == 0:
            self.executing = False
            self._handshake(READY)
        elif not self.executing:
            self.commands_seen.append(cmd)
            self._execute(cmd)

    # ------------------------------------------------------------------ commands
    def _finish(self) -> None:
        self._handshake(DONE)
        self.executing = True

    def _kill_async_move(self) -> None:
        if self.async_move or self.path_queue:
            self.path_queue.clear()
            self.async_move = False
            self._progress(running=False)

    def _start_waypoint(self, wp: PathWaypoint) -> bool:
        arm = self.host.arm
        if wp.kind == "movej":
            arm.move_joint(np.array(wp.target), wp.speed, wp.accel)
            return True
        target = pose_m_to_matrix(wp.target)
        if arm.ik(target) is None:
            self.host.end_program("movel: inverse kinematics failed for the target pose")
            return False
        arm.move_linear(target, wp.speed * 1000.0, wp.accel * 1000.0)
        return True

    def _move(self, cmd: int) -> None:
        arm = self.host.arm
        asynchronous = self._iarg(1) == 1
        self._kill_async_move()
        if cmd == CMD_MOVE_PATH:
            if not self.path:
                self._finish()
                return
            self.path_queue = list(enumerate(self.path))
            index, wp = self.path_queue.pop(0)
            if not self._start_waypoint(wp):
                return
            if asynchronous:
                self.async_move = True
                self._progress(running=True, value=index, new_operation=True)
                self._finish()
            else:
                self.blocked = True
            return
        target6 = self._args(0, 6)
        speed, accel = self._arg(6), self._arg(7)
        if cmd in (CMD_MOVE_J, CMD_MOVE_J_IK):
            if cmd == CMD_MOVE_J_IK:
                q = arm.ik(pose_m_to_matrix(target6))
                if q is None:
                    self.host.end_program("movej: inverse kinematics failed for the target pose")
                    return
            else:
                q = np.array(target6)
            arm.move_joint(q, speed, accel)
        else:
            target = arm.tcp2base(np.array(target6)) if cmd == CMD_MOVE_L_FK else pose_m_to_matrix(target6)
            if arm.ik(target) is None:
                self.host.end_program("movel: inverse kinematics failed for the target pose")
                return
            arm.move_linear(target, speed * 1000.0, accel * 1000.0)
        if asynchronous:
            self.async_move = True
            self._progress(running=True, value=0, new_operation=True)
            self._finish()
        else:
            self.blocked = True

    def _stop(self, cmd: int) -> None:
        arm = self.host.arm
        decel = self._arg(0)
        asynchronous = self._iarg(1) == 1
        if self.async_stop:
            self.async_stop = False
        self._kill_async_move()
        if arm.move is not None:
            # stopL decelerates in m/s^2 along a linear path (mm inside); stopJ in rad/s^2
            scale = 1000.0 if arm.move.kind == "linear" and cmd == CMD_STOP_L else 1.0
            arm.request_stop(decel * scale)
        if asynchronous:
            self.async_stop = arm.moving
            self._progress(running=arm.moving, new_operation=True)
            self._finish()
        elif arm.moving:
            self.blocked = True
        else:
            self._finish()

    def _execute(self, cmd: int) -> None:
        arm = self.host.arm
        if cmd in MOVE_COMMANDS:
            self._move(cmd)
            return
        if cmd in (CMD_STOP_L, CMD_STOP_J):
            self._stop(cmd)
            return
        if cmd == CMD_STOP_SCRIPT:
            self._kill_async_move()
            arm.request_stop(None)
            self.host.end_program("stopScript")
            return
        if cmd == CMD_PROTECTIVE_STOP:
            self.host.trigger_protective_stop("triggerProtectiveStop")
            return
        if cmd == CMD_SET_TCP:
            arm.set_tcp(self._args(0, 6))
        elif cmd == CMD_SET_PAYLOAD:
            mass, cog = self._arg(0), self._args(1, 3)
            arm.payload_kg = mass
            if any(abs(c) > 0 for c in cog):
                arm.payload_cog_m = cog
        elif cmd == CMD_GET_TCP_OFFSET:
            self._result(arm.tcp_offset_m)
        elif cmd == CMD_FK:
            self._result(matrix_to_pose_m(arm.tcp2base()))
        elif cmd == CMD_FK_ARGS:
            q, tcp = np.array(self._args(0, 6)), pose_m_to_matrix(self._args(6, 6))
            self._result(matrix_to_pose_m(kinematics.forward(arm.model, q) @ tcp))
        elif cmd in (CMD_IK, CMD_IK_ARGS, CMD_IK_HAS_SOLUTION, CMD_IK_HAS_SOLUTION_ARGS):
            with_args = cmd in (CMD_IK_ARGS, CMD_IK_HAS_SOLUTION_ARGS)
            q_near = np.array(self._args(6, 6)) if with_args else arm.q
            q_sol = arm.ik(pose_m_to_matrix(self._args(0, 6)), q_near)
            if cmd in (CMD_IK_HAS_SOLUTION, CMD_IK_HAS_SOLUTION_ARGS):
                self._result_int(int(q_sol is not None))
            elif q_sol is None:
                self.host.end_program("get_inverse_kin: no solution")
                return
            else:
                self._result([float(v) for v in q_sol])
        elif cmd == CMD_POSE_TRANS:
            a, b = pose_m_to_matrix(self._args(0, 6)), pose_m_to_matrix(self._args(6, 6))
            self._result(matrix_to_pose_m(compose(a, b)))
        elif cmd == CMD_IS_STEADY:
            self._result_int(int(not arm.moving and float(np.abs(arm.qd).max()) < 1e-4))
        elif cmd == CMD_WATCHDOG:
            self.watchdog_hz = self._arg(0)
        elif cmd in (CMD_SPEED_STOP, CMD_SERVO_STOP):
            arm.request_stop(self._arg(0) if self._arg(0) > 0 else None)
        else:
            log.debug("control script command %d accepted as a no-op", cmd)
        self._finish()

    def _realtime(self, cmd: int) -> None:
        """Real-time commands stay in the register and run every cycle; only the cheap queries act."""
        arm = self.host.arm
        if cmd == 26:  # getStepTime
            self._result([0.002])
        elif cmd == 58:  # getActualToolFlangePose
            self._result(matrix_to_pose_m(arm.flange2base()))
        elif cmd == 38:  # getJointTorques
            self._result([0.0] * 6)
        elif cmd == 27:  # getActualJointPositionsHistory: the current q stands in for the past
            self._result([float(v) for v in arm.q])
