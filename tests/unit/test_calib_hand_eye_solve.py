"""Offline hand-eye solve on synthetic pose sets (corners projected through the true chain)."""

from __future__ import annotations

import numpy as np
import pytest

from station.calibration.boards import BoardSpec, BoardView, parse_board
from station.calibration.hand_eye_solve import (
    HandEyeSample,
    MethodResult,
    _consensus,
    board_pose_stereo,
    motion_diversity,
    residuals,
    solve_hand_eye,
    solve_method,
    transform_error,
)
from station.errors import CalibrationError
from station.geometry import FloatArray, StereoRig, invert, make_transform, transform_points
from tests.unit.test_calib_synth import look_at_board, small_rig

X_TRUE = make_transform(np.radians([10.0, -20.0, 25.0]), [40.0, -30.0, 90.0])  # docs 2.2's X
BOARD2BASE = make_transform(np.radians([180.0, 0.0, 0.0]), [600.0, 50.0, 20.0])
BOARD = parse_board("chessboard:9x6:15")


def synthetic_samples(
    board2cams: list[FloatArray],
    rig: StereoRig,
    board: BoardSpec = BOARD,
    *,
    seed: int = 0,
    robot_noise: tuple[float, float] = (0.0, 0.0),
    pixel_noise: float = 0.0,
) -> list[HandEyeSample]:
    rng = np.random.default_rng(seed)
    out = []
    for i, b2c in enumerate(board2cams):
        tcp2base = BOARD2BASE @ invert(b2c) @ invert(X_TRUE)
        if robot_noise[0] or robot_noise[1]:
            err = make_transform(
                rng.normal(0, np.radians(robot_noise[1]), 3), rng.normal(0, robot_noise[0], 3)
            )
            tcp2base = tcp2base @ err
        views = []
        for cam, pose in ((rig.left, b2c), (rig.right, rig.cam2cam_r @ b2c)):
            px = cam.project(transform_points(pose, board.object_points()))
            px = px + rng.normal(0.0, pixel_noise, px.shape) if pixel_noise else px
            views.append(BoardView(f"p{i}", cam.image_size_px, px, np.arange(len(px)), 3, 20.0))
        est = board_pose_stereo(views[0], views[1], rig, board)
        out.append(HandEyeSample(f"p{i}", tcp2base, est, views[0], views[1]))
    return out


def cap_views(count: int, seed: int = 1) -> list[FloatArray]:
    rng = np.random.default_rng(seed)
    return [
        look_at_board(
            BOARD, rng.uniform(300, 400), rng.uniform(10, 35), rng.uniform(0, 360), rng.uniform(-60, 60)
        )
        for _ in range(count)
    ]


def test_noise_free_poses_recover_x_exactly_with_every_method() -> None:
    rig = small_rig()
    samples = synthetic_samples(cap_views(10), rig)
    for method in ("tsai", "park", "horaud", "daniilidis"):
        mm, deg = transform_error(X_TRUE, solve_method(samples, method))
        assert mm < 1e-6 and deg < 1e-6, method
    res = solve_hand_eye(samples, BOARD, rig, refine=True, truth_cam2tcp=X_TRUE)
    err = res.error_vs_truth()
    assert err is not None and err[0] < 1e-6 and err[1] < 1e-6
    assert res.residuals.rms_mm < 1e-6 and res.residuals.chain_px_rms < 1e-6
    assert res.status == "pass"


def test_realistic_noise_gives_x_within_the_acceptance_values() -> None:
    rig = small_rig()
    samples = synthetic_samples(cap_views(15, seed=4), rig, seed=4, robot_noise=(0.1, 0.01), pixel_noise=0.1)
    res = solve_hand_eye(samples, BOARD, rig, truth_cam2tcp=X_TRUE)
    mm, deg = transform_error(X_TRUE, res.cam2tcp)
    assert mm < 0.5 and deg < 0.1
    assert res.status == "pass"
    assert res.spread_mm <= 0.5 and len(res.loo_mm) == 15 and float(res.loo_mm.max()) < 0.5
    doc = res.to_dict()
    assert len(doc["residuals"]["per_pose"]) == 15
    assert set(doc["methods_vs_truth"]) == {"tsai", "park", "horaud", "daniilidis"}


def test_residuals_tell_a_wrong_x_from_the_right_one() -> None:
    rig = small_rig()
    samples = synthetic_samples(cap_views(8), rig)
    good = residuals(X_TRUE, samples, BOARD, rig)
    bad = residuals(
        X_TRUE @ make_transform(np.radians([0.5, 0.0, 0.0]), [1.0, 0.0, 0.0]), samples, BOARD, rig
    )
    assert good.rms_mm < 1e-6 and good.axxb_mm_rms < 1e-6 and good.chain_px_rms < 1e-6
    assert bad.rms_mm > 1.0 and bad.axxb_deg_rms > 0.1 and bad.chain_px_rms > 1.0


def test_a_bad_robot_pose_is_dropped_and_the_solve_repeated() -> None:
    rig = small_rig()
    samples = synthetic_samples(
        cap_views(15, seed=2), rig, seed=2, robot_noise=(0.05, 0.005), pixel_noise=0.05
    )
    s = samples[6]
    samples[6] = HandEyeSample(
        s.name, s.tcp2base @ make_transform(np.zeros(3), [4.0, 0.0, 0.0]), s.board2cam, s.left, s.right
    )
    res = solve_hand_eye(samples, BOARD, rig, truth_cam2tcp=X_TRUE)
    assert list(res.dropped) == ["p6"]
    assert "p6" not in res.residuals.names
    mm, deg = transform_error(X_TRUE, res.cam2tcp)
    assert mm < 0.5 and deg < 0.1


def test_pure_translations_are_refused() -> None:
    rig = small_rig()
    base = look_at_board(BOARD, 350.0, 20.0, 30.0, 0.0)
    views = [
        make_transform(np.zeros(3), [dx, dy, 0.0]) @ base
        for dx, dy in ((0, 0), (30, 0), (0, 30), (-30, 0), (0, -30))
    ]
    with pytest.raises(CalibrationError, match="translations only"):
        solve_hand_eye(synthetic_samples(views, rig), BOARD, rig)


def test_rotations_too_small_are_refused() -> None:
    rig = small_rig()
    views = [look_at_board(BOARD, 350.0, 3.0, az, 0.0) for az in (0.0, 90.0, 180.0, 270.0, 45.0)]
    with pytest.raises(CalibrationError, match="rotations are too small"):
        solve_hand_eye(synthetic_samples(views, rig), BOARD, rig)


def test_rotations_about_one_axis_only_are_refused() -> None:
    rig = small_rig()
    views = [look_at_board(BOARD, 350.0, 20.0, 0.0, roll) for roll in (-40.0, -20.0, 0.0, 20.0, 40.0, 60.0)]
    # all views differ by a roll about the same viewing direction: one rotation axis in the base frame
    with pytest.raises(CalibrationError, match="one axis"):
        solve_hand_eye(synthetic_samples(views, rig), BOARD, rig)


def test_too_few_poses_are_refused() -> None:
    rig = small_rig()
    with pytest.raises(CalibrationError, match="too few usable poses: 3"):
        solve_hand_eye(synthetic_samples(cap_views(3), rig), BOARD, rig)


def test_diversity_measures_rotation_size_and_axis_spread() -> None:
    rig = small_rig()
    samples = synthetic_samples(cap_views(12), rig)
    div = motion_diversity([s.tcp2base for s in samples])
    assert div.axis_scatter_min > 0.05 and div.max_relative_rotation_deg > 20.0
    assert sum(div.axis_scatter_eigenvalues) == pytest.approx(1.0)


def test_the_consensus_ignores_one_method_that_failed_badly() -> None:
    far = X_TRUE @ make_transform(np.radians([5.0, 0.0, 0.0]), [50.0, 0.0, 0.0])
    near = X_TRUE @ make_transform(np.radians([0.01, 0.0, 0.0]), [0.1, 0.0, 0.0])
    results = {
        "tsai": MethodResult("tsai", X_TRUE),
        "park": MethodResult("park", near),
        "horaud": MethodResult("horaud", X_TRUE),
        "daniilidis": MethodResult("daniilidis", far),
    }
    assert transform_error(_consensus(results), X_TRUE)[0] < 0.2
