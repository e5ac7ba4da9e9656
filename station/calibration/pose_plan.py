"""Hand-eye pose planning (docs/calibration.md 1.6): viewpoints on a spherical cap around the board.

Planned in camera space from the nominal ``cam2tcp``: working distance +-15 %, tilt of the viewing
direction from the board normal 10-35 degrees with area-uniform density, azimuth over 360 degrees, roll
about the optical axis. Each candidate must be reachable (inverse kinematics, same branch as the start,
clear of the wrist singularity), show the whole board inside both images with a margin, and view it at a
slant between the head-on flip and heavy foreshortening. The accepted set is checked for rotation
diversity and ordered by nearest neighbour in joint space.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from station.calibration.boards import BoardSpec
from station.calibration.hand_eye_solve import (
    MIN_AXIS_SCATTER,
    MIN_RELATIVE_ROTATION_DEG,
    MotionDiversity,
    motion_diversity,
)
from station.errors import CalibrationError
from station.geometry import FloatArray, StereoRig, invert, make_transform, transform_points

# (tcp2base, q_near_rad) -> joint solution near q_near, or None when the pose is not reachable
IKSolver = Callable[[FloatArray, FloatArray | None], FloatArray | None]

JOINT_STEP_LIMIT_RAD = np.radians([90.0, 90.0, 90.0, 90.0, 180.0, 350.0])  # easy_handeye's "crazy plan"
WRIST_SINGULAR_DEG = 10.0  # |q5| (mod pi) closer than this to 0 is near the wrist singularity


@dataclass(frozen=True)
class PlanSettings:
    count: int = 15
    distance_mm: float | None = None  # left camera to board centre; default: the rig's convergence distance
    distance_spread: float = 0.15
    tilt_deg: tuple[float, float] = (10.0, 35.0)
    roll_deg: float = 60.0  # roll about the viewing direction within +-roll_deg
    margin_px: float = 12.0
    slant_deg: tuple[float, float] = (8.0, 60.0)
    max_candidates: int = 600
    seed: int = 0


@dataclass(frozen=True)
class PlannedPose:
    index: int
    tcp2base: FloatArray
    cam2base: FloatArray
    q_rad: FloatArray | None
    tilt_deg: float
    azimuth_deg: float
    roll_deg: float
    distance_mm: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "tcp2base": self.tcp2base,
            "q_rad": self.q_rad,
            "tilt_deg": self.tilt_deg,
            "azimuth_deg": self.azimuth_deg,
            "roll_deg": self.roll_deg,
            "distance_mm": self.distance_mm,
        }


@dataclass
class PosePlan:
    poses: list[PlannedPose]
    diversity: MotionDiversity
    rejected: dict[str, int]
    warnings: list[str] = field(default_factory=list)
    reachability_checked: bool = True

    def to_dict(self) -> dict[str, Any]:
        return {
            "poses": [p.to_dict() for p in self.poses],
            "motion": self.diversity.to_dict(),
            "rejected": self.rejected,
            "warnings": self.warnings,
            "reachability_checked": self.reachability_checked,
        }


def rig_aim_cam(rig: StereoRig, distance_mm: float | None = None) -> FloatArray:
    """The point (left camera frame) the rig should centre on the board: between the two camera centres,
    out along the mean optical axis to the convergence distance (or ``distance_mm`` from the left camera)."""
    c_r = -rig.R.T @ rig.T
    z_l = np.array([0.0, 0.0, 1.0])
    z_r = rig.R.T @ z_l
    axis = (z_l + z_r) / np.linalg.norm(z_l + z_r)
    mid = 0.5 * c_r
    if distance_mm is None:
        # closest approach of the two optical axes; a parallel rig has none, use 1 m
        w0 = -c_r
        b = float(z_l @ z_r)
        d, e = float(z_l @ w0), float(z_r @ w0)
        denom = 1.0 - b * b
        if denom > 1e-9:
            s_l, s_r = (b * e - d) / denom, (e - b * d) / denom
            if s_l > 0 and s_r > 0:
                conv: FloatArray = 0.5 * (s_l * z_l + c_r + s_r * z_r)
                return conv
        out: FloatArray = mid + 1000.0 * axis
        return out
    # solve |mid + s axis| = distance_mm for s > 0
    b = float(mid @ axis)
    c = float(mid @ mid) - distance_mm**2
    s = -b + np.sqrt(max(b * b - c, 0.0))
    at: FloatArray = mid + s * axis
    return at


def _halton(index: int, base: int) -> float:
    f, r = 1.0, 0.0
    i = index
    while i > 0:
        f /= base
        r += f * (i % base)
        i //= base
    return r


def _rot_between(a: FloatArray, b: FloatArray) -> Rotation:
    """The smallest rotation taking unit vector a onto unit vector b."""
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    c = float(a @ b)
    if s < 1e-12:
        return Rotation.identity() if c > 0 else Rotation.from_rotvec(np.pi * np.array([1.0, 0.0, 0.0]))
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c))


def camera_pose_on_cap(
    board: BoardSpec, aim_cam: FloatArray, tilt_deg: float, azimuth_deg: float, roll_deg: float, scale: float
) -> FloatArray:
    """``cam2board`` putting the rig's aim point on the board centre, the aim direction tilted from the board
    normal (board +z, into the board) by ``tilt_deg`` towards ``azimuth_deg``, rolled by ``roll_deg``."""
    t, a = np.radians(tilt_deg), np.radians(azimuth_deg)
    w = np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])
    d = float(np.linalg.norm(aim_cam)) * scale
    v = aim_cam / np.linalg.norm(aim_cam)
    z = np.array([0.0, 0.0, 1.0])
    r = _rot_between(z, w) * Rotation.from_rotvec(z * np.radians(roll_deg)) * _rot_between(v, z)
    return make_transform(r.as_matrix(), board.centre_mm() - d * w)


def _board_visible(board: BoardSpec, rig: StereoRig, board2cam: FloatArray, margin_px: float) -> bool:
    pts = np.vstack([board.outline_mm(), board.object_points()])
    for cam, pose in ((rig.left, board2cam), (rig.right, rig.cam2cam_r @ board2cam)):
        p = transform_points(pose, pts)
        if np.any(p[:, 2] <= 1.0) or not np.all(cam.contains(cam.project(p), margin_px)):
            return False
    return True


def _slant_deg(board2cam: FloatArray) -> float:
    """Angle between a camera's optical axis and the board normal."""
    return float(np.degrees(np.arccos(np.clip(board2cam[2, 2], -1.0, 1.0))))


def _branch(q: FloatArray) -> tuple[bool, bool]:
    """Elbow and wrist branch of a UR solution (sign of q3, sign of sin q5)."""
    return bool(np.sin(q[2]) >= 0), bool(np.sin(q[4]) >= 0)


def order_joint_space(poses: list[PlannedPose], q_start: FloatArray | None) -> list[PlannedPose]:
    """Greedy nearest neighbour in joint space from the start configuration (poses without q keep order)."""
    if not poses or any(p.q_rad is None for p in poses):
        return poses
    left = list(poses)
    current = q_start if q_start is not None else left[0].q_rad
    out = []
    while left:
        assert current is not None
        dists = [float(np.linalg.norm(np.asarray(p.q_rad) - current)) for p in left]
        k = int(np.argmin(dists))
        nxt = left.pop(k)
        out.append(nxt)
        current = nxt.q_rad
    return out


def plan_poses(
    board: BoardSpec,
    board2base: FloatArray,
    rig: StereoRig,
    cam2tcp_nominal: FloatArray,
    settings: PlanSettings | None = None,
    *,
    ik: IKSolver | None = None,
    q_start: FloatArray | None = None,
) -> PosePlan:
    """Plan ``settings.count`` calibration poses; raises ``CalibrationError`` when too few are feasible."""
    s = settings or PlanSettings()
    aim = rig_aim_cam(rig, s.distance_mm)
    rng = np.random.default_rng(s.seed)
    shift = rng.random(4)
    cos_lo, cos_hi = np.cos(np.radians(s.tilt_deg[1])), np.cos(np.radians(s.tilt_deg[0]))
    start_branch = _branch(q_start) if q_start is not None else None
    rejected = {"not_visible": 0, "slant": 0, "unreachable": 0, "branch": 0, "wrist_singular": 0}
    poses: list[PlannedPose] = []
    for k in range(1, s.max_candidates + 1):
        if len(poses) >= s.count:
            break
        u = (np.array([_halton(k, b) for b in (2, 3, 5, 7)]) + shift) % 1.0
        tilt = float(np.degrees(np.arccos(cos_hi - u[0] * (cos_hi - cos_lo))))
        azimuth = 360.0 * float(u[1])
        roll = s.roll_deg * (2.0 * float(u[2]) - 1.0)
        scale = 1.0 + s.distance_spread * (2.0 * float(u[3]) - 1.0)
        cam2board = camera_pose_on_cap(board, aim, tilt, azimuth, roll, scale)
        board2cam = invert(cam2board)
        if not _board_visible(board, rig, board2cam, s.margin_px):
            rejected["not_visible"] += 1
            continue
        slants = (_slant_deg(board2cam), _slant_deg(rig.cam2cam_r @ board2cam))
        if min(slants) < s.slant_deg[0] or max(slants) > s.slant_deg[1]:
            rejected["slant"] += 1
            continue
        cam2base = board2base @ cam2board
        tcp2base = cam2base @ invert(cam2tcp_nominal)
        q = None
        if ik is not None:
            q = ik(tcp2base, q_start)
            if q is None:
                rejected["unreachable"] += 1
                continue
            if start_branch is not None and _branch(q) != start_branch:
                rejected["branch"] += 1
                continue
            if abs(np.sin(q[4])) < np.sin(np.radians(WRIST_SINGULAR_DEG)):
                rejected["wrist_singular"] += 1
                continue
        poses.append(
            PlannedPose(
                len(poses), tcp2base, cam2base, q, tilt, azimuth, roll, scale * float(np.linalg.norm(aim))
            )
        )
    if len(poses) < s.count:
        raise CalibrationError(
            f"pose planning found only {len(poses)} of {s.count} feasible poses in {s.max_candidates} "
            "candidates "
            f"(rejected: {rejected}); move the start pose closer to the board centre, change the working "
            "distance, use a smaller board or lower the pose count",
            detail={"rejected": rejected, "found": len(poses)},
        )
    ordered = order_joint_space(poses, q_start)
    ordered = [
        PlannedPose(i, p.tcp2base, p.cam2base, p.q_rad, p.tilt_deg, p.azimuth_deg, p.roll_deg, p.distance_mm)
        for i, p in enumerate(ordered)
    ]
    diversity = motion_diversity([p.tcp2base for p in ordered])
    warnings = []
    if diversity.min_consecutive_rotation_deg < MIN_RELATIVE_ROTATION_DEG:
        warnings.append(
            f"two consecutive poses differ by only {diversity.min_consecutive_rotation_deg:.1f} deg of "
            f"rotation (want >= {MIN_RELATIVE_ROTATION_DEG:g})"
        )
    if diversity.axis_scatter_min < MIN_AXIS_SCATTER:
        raise CalibrationError(
            f"planned poses rotate about too few axes (axis scatter {diversity.axis_scatter_min:.3f}, want > "
            f"{MIN_AXIS_SCATTER}); widen the tilt or roll range",
            detail=diversity.to_dict(),
        )
    q_prev = q_start
    for p in ordered:
        if p.q_rad is not None and q_prev is not None:
            step = np.abs(p.q_rad - q_prev)
            if np.any(step > JOINT_STEP_LIMIT_RAD):
                warnings.append(
                    f"pose {p.index}: joint step {np.degrees(step).round(0).tolist()} deg is large"
                )
        q_prev = p.q_rad
    return PosePlan(ordered, diversity, rejected, warnings, reachability_checked=ik is not None)


class KinematicIK:
    """The IK check through ``station.kinematics`` (UR analytic inverse, nearest solution to ``q_near``)."""

    def __init__(self, model: str = "ur5e", tcp2flange: FloatArray | None = None) -> None:
        from station import kinematics

        self._kin = kinematics
        self.model = kinematics.get_model(model)
        self.tcp2flange = np.eye(4) if tcp2flange is None else np.asarray(tcp2flange, dtype=np.float64)

    def __call__(self, tcp2base: FloatArray, q_near: FloatArray | None) -> FloatArray | None:
        sols = self._kin.inverse_tcp(self.model, tcp2base, self.tcp2flange, q_near)
        if len(sols) == 0:
            return None
        out: FloatArray = np.asarray(sols[0], dtype=np.float64)
        return out

    def forward(self, q_rad: FloatArray) -> FloatArray:
        out: FloatArray = self._kin.forward_tcp(self.model, q_rad, self.tcp2flange)
        return out
