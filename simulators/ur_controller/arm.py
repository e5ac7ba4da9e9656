"""The simulated arm's kinematic state: joint angles, TCP offset, the active move and the stop logic.

No timing and no protocol here: the controller calls ``step(dt)`` once per cycle and reads the result.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from simulators.ur_controller.motion import JointMove, LinearMove, Move
from station import kinematics
from station.geometry import pose_to_matrix

FloatArray = NDArray[np.float64]

# A plausible start: elbow up, tool pointing down, in front of the base
HOME_Q_RAD = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])


def pose_m_to_matrix(pose_m: list[float] | FloatArray) -> FloatArray:
    """RTDE pose (m, rotation vector) -> 4 x 4 (mm)."""
    p = np.asarray(pose_m, dtype=np.float64).reshape(6).copy()
    p[:3] *= 1000.0
    return pose_to_matrix(p)


def matrix_to_pose_m(a2b: FloatArray) -> list[float]:
    """4 x 4 (mm) -> RTDE pose (m, rotation vector, angle in [0, pi]); pure floats, it runs every cycle."""
    m = a2b.tolist()
    vx, vy, vz = m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]  # 2 sin(angle) k
    cos_a = (m[0][0] + m[1][1] + m[2][2] - 1.0) / 2.0
    sin_a = 0.5 * math.sqrt(vx * vx + vy * vy + vz * vz)
    angle = math.atan2(sin_a, cos_a)
    pos = [m[0][3] / 1000.0, m[1][3] / 1000.0, m[2][3] / 1000.0]
    if angle < 1e-9:
        return [*pos, vx / 2.0, vy / 2.0, vz / 2.0]
    if angle < math.pi - 1e-3:
        k = angle / (2.0 * sin_a)
        return [*pos, vx * k, vy * k, vz * k]
    # near pi the antisymmetric part vanishes: the axis comes from the symmetric part k k^T
    one_minus = 1.0 - cos_a
    kk = [
        [((m[i][j] + m[j][i]) / 2.0 - (cos_a if i == j else 0.0)) / one_minus for j in range(3)]
        for i in range(3)
    ]
    i = max(range(3), key=lambda n: kk[n][n])
    ki = math.sqrt(max(kk[i][i], 0.0))
    axis = [kk[i][j] / ki for j in range(3)]
    if axis[0] * vx + axis[1] * vy + axis[2] * vz < 0.0:
        axis = [-a for a in axis]
    return [*pos, axis[0] * angle, axis[1] * angle, axis[2] * angle]


class Arm:
    """Joint state plus at most one active move; reports how the last step ended."""

    def __init__(self, model: kinematics.URModel, q0_rad: FloatArray | None = None) -> None:
        self.model = model
        self.q = np.array(HOME_Q_RAD if q0_rad is None else q0_rad, dtype=np.float64)
        self.qd = np.zeros(6)
        self.tcp_offset_m = [0.0] * 6
        self.tcp2flange = np.eye(4)
        self.payload_kg = 0.0
        self.payload_cog_m = [0.0, 0.0, 0.0]
        self.move: Move | None = None
        self.speed_fraction = 1.0
        self._tcp_cache: FloatArray | None = None
        self._prev_tcp = self.tcp2base()
        self.tcp_speed = [0.0] * 6
        self._at_rest_since_step = False

    # ------------------------------------------------------------------ kinematics
    def flange2base(self, q: FloatArray | None = None) -> FloatArray:
        return kinematics.forward(self.model, self.q if q is None else q)

    def tcp2base(self, q: FloatArray | None = None) -> FloatArray:
        if q is None and self._tcp_cache is not None:
            return self._tcp_cache
        out: FloatArray = self.flange2base(q) @ self.tcp2flange
        if q is None:
            self._tcp_cache = out
        return out

    def set_tcp(self, pose_m: list[float]) -> None:
        self.tcp_offset_m = [float(v) for v in pose_m]
        self.tcp2flange = pose_m_to_matrix(pose_m)
        self._tcp_cache = None
        self._prev_tcp = self.tcp2base()
        self._at_rest_since_step = False

    def ik(self, tcp2base: FloatArray, q_near: FloatArray | None = None) -> FloatArray | None:
        """Nearest joint solution for a TCP pose with the active TCP, or None when unreachable."""
        flange2base = tcp2base @ np.linalg.inv(self.tcp2flange)
        return kinematics.inverse_nearest(self.model, flange2base, self.q if q_near is None else q_near)

    # ------------------------------------------------------------------ moves
    def move_joint(self, q_target: FloatArray, speed_rad_s: float, accel_rad_s2: float) -> JointMove:
        move = JointMove(self.q, q_target, speed_rad_s, accel_rad_s2)
        self.move = move
        return move

    def move_linear(self, target_tcp2base: FloatArray, speed_mm_s: float, accel_mm_s2: float) -> LinearMove:
        move = LinearMove(
            self.model, self.tcp2flange, self.tcp2base(), target_tcp2base, speed_mm_s, accel_mm_s2
        )
        self.move = move
        return move

    def request_stop(self, decel: float | None = None) -> None:
        """Decelerate the active move along its path (``decel`` in its path units, default: protective)."""
        if self.move is not None and not self.move.done:
            self.move.profile.request_stop(self.move.protective_decel if decel is None else decel)

    def halt(self) -> None:
        """Hard stop (emergency stop category 1 approximated as a very fast ramp)."""
        if self.move is not None and not self.move.done:
            self.move.profile.request_stop(self.move.protective_decel * 5.0)

    @property
    def moving(self) -> bool:
        return self.move is not None and not self.move.done

    def step(self, dt_s: float) -> str | None:
        """Advance one cycle: "finished" when a move ended in it, "ik_failed" when the path left reach."""
        if self.move is None or self.move.done:
            if self._at_rest_since_step:
                return None
            self.qd = np.zeros(6)
            self.tcp_speed = [0.0] * 6
            self._prev_tcp = self.tcp2base()
            self._at_rest_since_step = True
            return None
        self._at_rest_since_step = False
        event: str | None = None
        q_prev = self.q
        q_new = self.move.step(dt_s, self.speed_fraction, q_prev)
        if q_new is None:
            self.move = None
            event = "ik_failed"
        else:
            self.q = q_new
            self._tcp_cache = None
            if self.move.done:
                event = "finished"
        tcp = self.tcp2base()
        if dt_s > 0:
            self.qd = (self.q - q_prev) / dt_s
            lin = (tcp[:3, 3] - self._prev_tcp[:3, 3]) / dt_s / 1000.0
            # small-angle rotation between cycles: the skew part of R_prev^T R, expressed in base
            dr = self._prev_tcp[:3, :3].T @ tcp[:3, :3]
            w_tool = np.array([dr[2, 1] - dr[1, 2], dr[0, 2] - dr[2, 0], dr[1, 0] - dr[0, 1]]) / 2.0
            w = self._prev_tcp[:3, :3] @ w_tool / dt_s
            self.tcp_speed = [
                float(lin[0]),
                float(lin[1]),
                float(lin[2]),
                float(w[0]),
                float(w[1]),
                float(w[2]),
            ]
        self._prev_tcp = tcp
        if event is not None:
            self.qd = np.zeros(6)  # a profile ends at rest
            self.tcp_speed = [0.0] * 6
        return event
