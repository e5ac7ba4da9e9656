"""Hand-eye pose planning: what every planned pose must satisfy, and infeasible requests."""

from __future__ import annotations

import numpy as np
import pytest

from station.calibration.boards import parse_board
from station.calibration.pose_plan import (
    KinematicIK,
    PlannedPose,
    PlanSettings,
    order_joint_space,
    plan_poses,
    rig_aim_cam,
)
from station.errors import CalibrationError
from station.geometry import FloatArray, invert, make_transform, transform_points
from tests.unit.test_calib_synth import small_rig

Q_START = np.radians([0.0, -100.0, -110.0, -60.0, 90.0, 0.0])
X0 = make_transform(np.radians([0.0, 0.0, 90.0]), [40.0, -30.0, 90.0])
BOARD = parse_board("chessboard:9x6:15")


def board_in_front(ik: KinematicIK, distance_mm: float = 350.0) -> FloatArray:
    rig = small_rig()
    cam0 = ik.forward(Q_START) @ X0
    b2b = cam0.copy()
    b2b[:3, 3] = (
        transform_points(cam0, rig_aim_cam(rig, distance_mm)[None])[0] - cam0[:3, :3] @ BOARD.centre_mm()
    )
    return b2b


def test_every_planned_pose_sees_the_whole_board_reachably_and_within_the_cap() -> None:
    rig, ik = small_rig(), KinematicIK("ur5e")
    b2b = board_in_front(ik)
    plan = plan_poses(BOARD, b2b, rig, X0, PlanSettings(count=15, distance_mm=350.0), ik=ik, q_start=Q_START)
    assert len(plan.poses) == 15 and plan.reachability_checked
    pts = np.vstack([BOARD.outline_mm(), BOARD.object_points()])
    for p in plan.poses:
        assert 10.0 - 1e-9 <= p.tilt_deg <= 35.0 + 1e-9 and abs(p.roll_deg) <= 60.0
        assert 0.85 * 350.0 - 1e-6 <= p.distance_mm <= 1.15 * 350.0 + 1e-6
        assert p.q_rad is not None
        assert np.allclose(ik.forward(p.q_rad), p.tcp2base, atol=1e-6)  # IK solution really reaches it
        b2c = invert(p.tcp2base @ X0) @ b2b
        for cam, pose in ((rig.left, b2c), (rig.right, rig.cam2cam_r @ b2c)):
            assert np.all(cam.contains(cam.project(transform_points(pose, pts)), 10.0))
    assert plan.diversity.axis_scatter_min > 0.05
    assert plan.diversity.min_consecutive_rotation_deg >= 10.0


def test_poses_are_ordered_by_nearest_neighbour_in_joint_space() -> None:
    rig, ik = small_rig(), KinematicIK("ur5e")
    plan = plan_poses(
        BOARD, board_in_front(ik), rig, X0, PlanSettings(count=12, distance_mm=350.0), ik=ik, q_start=Q_START
    )

    def path(poses: list[PlannedPose]) -> float:
        qs = np.array([Q_START] + [np.asarray(p.q_rad) for p in poses])
        return float(np.sum(np.linalg.norm(np.diff(qs, axis=0), axis=1)))

    shuffled = [plan.poses[i] for i in np.random.default_rng(0).permutation(len(plan.poses))]
    assert path(plan.poses) < path(shuffled)
    assert [p.index for p in plan.poses] == list(range(12))
    assert path(order_joint_space(shuffled, Q_START)) == pytest.approx(path(plan.poses))


def test_a_board_too_big_for_the_images_is_refused_with_the_reason() -> None:
    rig, ik = small_rig(), KinematicIK("ur5e")
    big = parse_board("chessboard:9x6:40")
    with pytest.raises(CalibrationError, match="not_visible") as info:
        plan_poses(
            big,
            board_in_front(ik),
            rig,
            X0,
            PlanSettings(count=15, distance_mm=350.0, max_candidates=100),
            ik=ik,
            q_start=Q_START,
        )
    assert info.value.detail["rejected"]["not_visible"] == 100


def test_a_board_out_of_reach_is_refused() -> None:
    rig, ik = small_rig(), KinematicIK("ur5e")
    far = make_transform(np.radians([180.0, 0.0, 0.0]), [3000.0, 0.0, 0.0])
    with pytest.raises(CalibrationError, match="unreachable"):
        plan_poses(
            BOARD,
            far,
            rig,
            X0,
            PlanSettings(count=15, distance_mm=350.0, max_candidates=60),
            ik=ik,
            q_start=Q_START,
        )
