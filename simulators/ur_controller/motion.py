"""Motion of the simulated arm: trapezoidal profiles along a path, for moveJ, moveL and path moves.

Each move is a geometric path parameterised by its length ``s`` (rad for joint moves, mm for linear moves)
and a speed profile along it, integrated once per controller cycle. Integrating (rather than evaluating a
closed-form profile) lets the speed slider and a stop act in the middle of a move: a stop keeps following
the original path while the speed ramps down, so the arm ends short of the target (docs/ur-rtde-protocol.md
7.3), never at a jumped-to end point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from station import kinematics

FloatArray = NDArray[np.float64]


@dataclass
class Profile:
    """Trapezoidal speed along a path of ``length``; ``v_max``/``accel`` in path units per s and s^2."""

    length: float
    v_max: float
    accel: float
    s: float = 0.0
    v: float = 0.0
    stop_decel: float | None = None
    done: bool = False

    def __post_init__(self) -> None:
        self.v_max = max(float(self.v_max), 1e-9)
        self.accel = max(float(self.accel), 1e-9)
        if self.length <= 1e-12:
            self.done = True

    def request_stop(self, decel: float) -> None:
        """Decelerate at ``decel`` along the same path (a second, harder stop wins)."""
        d = max(float(decel), 1e-9)
        self.stop_decel = d if self.stop_decel is None else max(self.stop_decel, d)

    def step(self, dt_s: float, speed_fraction: float) -> None:
        """Advance one cycle; ``speed_fraction`` (speed slider) scales the cruise speed."""
        if self.done:
            return
        if self.stop_decel is not None:
            v_new = max(0.0, self.v - self.stop_decel * dt_s)
        else:
            v_target = self.v_max * max(0.0, min(1.0, speed_fraction))
            if self.v < v_target:
                v_new = min(v_target, self.v + self.accel * dt_s)
            else:
                v_new = max(v_target, self.v - self.accel * dt_s)
            remaining = self.length - self.s
            v_new = min(v_new, math.sqrt(2.0 * self.accel * max(remaining, 0.0)))
        s_new = self.s + 0.5 * (self.v + v_new) * dt_s
        if s_new >= self.length - 1e-12:
            self.s, self.v, self.done = self.length, 0.0, True
        elif self.stop_decel is not None and v_new <= 0.0:
            self.s, self.v, self.done = s_new, 0.0, True
        else:
            self.s, self.v = s_new, v_new

    @property
    def fraction(self) -> float:
        return 1.0 if self.length <= 1e-12 else self.s / self.length


def trapezoid_duration_s(length: float, v_max: float, accel: float) -> float:
    """Closed-form duration of a rest-to-rest trapezoidal (or triangular) profile."""
    if length <= 0.0:
        return 0.0
    if v_max * v_max / accel >= length:  # never reaches cruise speed
        return 2.0 * math.sqrt(length / accel)
    return length / v_max + v_max / accel


class Move:
    """A path in joint space with a profile; subclasses map the path parameter to joint angles."""

    kind = "move"
    protective_decel = 10.0

    def __init__(self, profile: Profile) -> None:
        self.profile = profile

    @property
    def done(self) -> bool:
        return self.profile.done

    def q_at_current(self, q_prev: FloatArray) -> FloatArray | None:
        raise NotImplementedError

    def step(self, dt_s: float, speed_fraction: float, q_prev: FloatArray) -> FloatArray | None:
        """Advance and return the new joint angles (None when the path left the reachable space)."""
        self.profile.step(dt_s, speed_fraction)
        return self.q_at_current(q_prev)


class JointMove(Move):
    """moveJ: every joint moves by its share of the leading joint's trapezoid (synchronised joints)."""

    kind = "joint"
    protective_decel = 10.0  # rad/s^2 on the leading joint

    def __init__(self, q0: FloatArray, q1: FloatArray, speed_rad_s: float, accel_rad_s2: float) -> None:
        self.q0 = np.array(q0, dtype=np.float64)
        self.q1 = np.array(q1, dtype=np.float64)
        self.delta = self.q1 - self.q0
        length = float(np.abs(self.delta).max())
        super().__init__(Profile(length, speed_rad_s, accel_rad_s2))

    def q_at_current(self, q_prev: FloatArray) -> FloatArray | None:
        out: FloatArray = self.q0 + self.delta * self.profile.fraction
        return out


def _rotvec_to_matrix(w: FloatArray) -> FloatArray:
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    out: FloatArray = np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)
    return out


def _matrix_to_rotvec(r: FloatArray) -> FloatArray:
    from scipy.spatial.transform import Rotation

    out: FloatArray = Rotation.from_matrix(r).as_rotvec()
    return out


class LinearMove(Move):
    """moveL: the TCP moves on a straight line (linear position, slerp orientation) with IK each cycle.

    The path length is the translation in mm; a pure reorientation uses the rotation angle (rad) instead,
    with the same numbers taken as rad/s and rad/s^2.
    """

    kind = "linear"
    protective_decel = 5000.0  # mm/s^2

    def __init__(
        self,
        model: kinematics.URModel,
        tcp2flange: FloatArray,
        start_tcp2base: FloatArray,
        target_tcp2base: FloatArray,
        speed_mm_s: float,
        accel_mm_s2: float,
    ) -> None:
        self.model = model
        self.flange2tcp = np.linalg.inv(tcp2flange)
        self.t0 = np.array(start_tcp2base, dtype=np.float64)
        self.t1 = np.array(target_tcp2base, dtype=np.float64)
        self.dp = self.t1[:3, 3] - self.t0[:3, 3]
        self.w = _matrix_to_rotvec(self.t0[:3, :3].T @ self.t1[:3, :3])
        dist_mm = float(np.linalg.norm(self.dp))
        angle = float(np.linalg.norm(self.w))
        if dist_mm < 1e-3 and angle > 1e-9:
            length, v, a = angle, speed_mm_s / 1000.0, accel_mm_s2 / 1000.0
        else:
            length, v, a = dist_mm, speed_mm_s, accel_mm_s2
            if dist_mm < 1e-3:
                self.protective_decel = 5.0
        super().__init__(Profile(length, v, a))

    def tcp_at(self, fraction: float) -> FloatArray:
        out = np.eye(4)
        out[:3, :3] = self.t0[:3, :3] @ _rotvec_to_matrix(self.w * fraction)
        out[:3, 3] = self.t0[:3, 3] + self.dp * fraction
        return out

    def q_at_current(self, q_prev: FloatArray) -> FloatArray | None:
        flange2base = self.tcp_at(self.profile.fraction) @ self.flange2tcp
        return kinematics.inverse_nearest(self.model, flange2base, q_prev)


@dataclass
class PathWaypoint:
    """One entry of an injected path: ``movel`` (pose, m + rotvec) or ``movej`` (joint angles)."""

    kind: str
    target: list[float]
    accel: float
    speed: float
    blend_m: float = 0.0


@dataclass
class PathPlan:
    """The waypoints parsed from an uploaded script's ``# inject move path`` block."""

    waypoints: list[PathWaypoint] = field(default_factory=list)
