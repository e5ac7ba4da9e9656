"""render_pair_at for the simulated cell: calibration boards from robot poses, poses and occlusion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from simulators.optics import Effects, default_rig, head_pose_at, render_pair_at, write_cell_files
from simulators.world import (
    Bead,
    Blob,
    CalibrationBoard,
    LineSegment,
    Part,
    Seam,
    Substrate,
    World,
    board_facing,
)
from simulators.world import charuco_board as make_charuco
from station.calibration.files import load_hand_eye, load_stereo
from station.geometry import compose, invert, make_transform, transform_points


def test_chessboard_corners_match_the_truth() -> None:
    rig = default_rig()
    cam2base = make_transform(np.array([0.1, -0.2, 0.05]), [400.0, 50.0, 300.0])
    board = board_facing(cam2base, CalibrationBoard(kind="chessboard"), 205.0, (0.3, -0.2, 0.4))
    p = render_pair_at(World(boards=(board,)), cam2base, rig, 3, laser_on=False, ambient_fullwell=0.6)
    view = p.boards[0]
    assert view.visible_left.all() and view.visible_right.all()
    # the true board pose: board2cam == base2cam . board2base
    assert np.allclose(view.board2cam, compose(invert(cam2base), board.board2base))
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.001)
    for img, truth in ((p.left, view.corners_left_px), (p.right, view.corners_right_px)):
        ok, corners = cv2.findChessboardCorners(img, board.pattern_size(), flags=flags)
        assert ok
        c = cv2.cornerSubPix(img, corners, (6, 6), (-1, -1), crit).reshape(-1, 2)
        if np.linalg.norm(c[0] - truth[0]) > np.linalg.norm(c[0] - truth[-1]):
            c = c[::-1]  # the detector may start from the opposite corner
        err = np.linalg.norm(c - truth, axis=1)
        assert np.sqrt(np.mean(err**2)) < 0.15


def test_charuco_corners_and_ids_match_the_truth() -> None:
    rig = default_rig()
    cam2base = make_transform(np.array([0.0, 0.3, 0.0]), [300.0, -80.0, 250.0])
    board = board_facing(cam2base, CalibrationBoard(kind="charuco"), 195.0, (-0.25, 0.3, -0.5))
    p = render_pair_at(World(boards=(board,)), cam2base, rig, 4, laser_on=False, ambient_fullwell=0.6)
    detector = cv2.aruco.CharucoDetector(make_charuco(board))  # type: ignore[arg-type]
    view = p.boards[0]
    for img, truth in ((p.left, view.corners_left_px), (p.right, view.corners_right_px)):
        corners, ids, _, _ = detector.detectBoard(img)
        assert ids is not None and len(ids) >= 40
        err = np.linalg.norm(corners.reshape(-1, 2) - truth[ids.ravel()], axis=1)
        assert np.sqrt(np.mean(err**2)) < 0.15


def test_stripe_follows_the_rig_pose_in_the_base_frame() -> None:
    """Moving the part and the rig together by the same transform leaves the images' truth unchanged."""
    rig = default_rig()
    bead = Bead(glue="blue", family="parabolic", width_mm=6.0, height_mm=2.0)
    seam = Seam((LineSegment((0.0, 0.0), (200.0, 0.0)),))
    part_a = Part(Substrate(texture_contrast=0.0), seam, bead)
    move = make_transform(np.array([0.2, -0.4, 1.1]), [650.0, -210.0, 35.0])
    part_b = Part(Substrate(texture_contrast=0.0), seam, bead, move)
    head2part = head_pose_at(part_a, 80.0, 200.0, np.array([0.05, 0.02, 0.01, 2.0, -5.0]))
    cam2part = compose(head2part, rig.cam2head)
    quiet = Effects().without_noise()
    a = render_pair_at(World(parts=(part_a,)), cam2part, rig, 0, effects=quiet)
    b = render_pair_at(World(parts=(part_b,)), compose(move, cam2part), rig, 0, effects=quiet)
    assert np.allclose(a.truth["keypoints_cam_mm"], b.truth["keypoints_cam_mm"], atol=1e-6)
    assert np.allclose(a.truth["keypoints_left_px"], b.truth["keypoints_left_px"], atol=1e-5)
    assert a.truth["width_mm"] == pytest.approx(b.truth["width_mm"], abs=1e-6)


def test_a_blob_occludes_the_stripe_in_one_camera() -> None:
    """A tall blob beside the stripe hides part of it from the camera behind it (per-camera visibility)."""
    rig = default_rig()
    bead = Bead(glue="white", family="parabolic", width_mm=5.0, height_mm=1.5)
    seam = Seam((LineSegment((0.0, 0.0), (200.0, 0.0)),))
    blob = Blob(centre_xy=(103.2, -6.0), radius_mm=3.0, height_mm=8.0)  # beside the stripe, along the seam
    part = Part(Substrate(texture_contrast=0.0), seam, bead, blobs=(blob,))
    head2part = head_pose_at(part, 100.0, 200.0)
    cam2base = compose(head2part, rig.cam2head)
    quiet = Effects().without_noise()
    with_blob = render_pair_at(World(parts=(part,)), cam2base, rig, 0, effects=quiet)
    plain = Part(Substrate(texture_contrast=0.0), seam, bead)
    without = render_pair_at(World(parts=(plain,)), cam2base, rig, 0, effects=quiet)
    lost = [
        int(np.sum(without.left > 60)) - int(np.sum(with_blob.left > 60)),
        int(np.sum(without.right > 60)) - int(np.sum(with_blob.right > 60)),
    ]
    assert max(lost) > 50  # one camera loses a visible piece of stripe behind the blob
    assert with_blob.truth["width_mm"] == pytest.approx(without.truth["width_mm"], abs=1e-9)


def test_cell_files_are_the_true_rig(tmp_path) -> None:  # type: ignore[no-untyped-def]
    paths = write_cell_files(tmp_path)
    rig = default_rig()
    st = load_stereo(paths["stereo"])
    he = load_hand_eye(paths["hand_eye"])
    assert np.allclose(st.rig.R, rig.stereo_rig.R) and np.allclose(st.rig.T, rig.stereo_rig.T)
    assert np.allclose(he.cam2tcp, rig.cam2tcp)
    # a point seen by the left camera maps into the base through tcp2base . cam2tcp
    tcp2base = make_transform(np.array([3.1, 0.1, -0.2]), [500.0, 100.0, 400.0])
    p_cam = np.array([[1.0, 2.0, 200.0]])
    cam2base = compose(tcp2base, he.cam2tcp)
    assert np.allclose(
        transform_points(cam2base, p_cam), transform_points(compose(tcp2base, rig.cam2tcp), p_cam)
    )
    # regenerating gives byte-identical files (they are committed)
    again = write_cell_files(tmp_path / "again")
    for key in ("rig", "stereo", "hand_eye"):
        assert paths[key].read_bytes() == again[key].read_bytes()


def test_cli_render_writes_a_reproducible_dataset(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from simulators.optics.cli import main

    assert (
        main(["render", "--out", str(tmp_path / "a"), "--count", "1", "--seed", "4", "--glue", "black"]) == 0
    )
    assert main(["render", "--out", str(tmp_path / "b"), "--n", "1", "--seed", "4", "--glue", "black"]) == 0
    for name in ("0000_L.png", "0000_R.png", "0000.json", "stereo.yaml"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert '"count": 1' in capsys.readouterr().out
    assert (
        main(
            ["render", "--out", str(tmp_path / "c"), "--count", "1", "--config", str(tmp_path / "nope.yaml")]
        )
        == 2
    )


def test_demo_cell_sections_see_the_seeded_defects() -> None:
    from simulators.optics import aim_cam2base, aim_tcp2base
    from simulators.world import demo_cell_world

    world = demo_cell_world()
    part = world.parts[0]
    rig = default_rig()
    quiet = Effects().without_noise()
    normal = render_pair_at(world, aim_cam2base(part, 30.0, rig), rig, 0, effects=quiet)
    neck = render_pair_at(world, aim_cam2base(part, 60.0, rig), rig, 0, effects=quiet)
    gap = render_pair_at(world, aim_cam2base(part, 120.0, rig), rig, 0, effects=quiet)
    assert normal.truth["bead_present"] and not gap.truth["bead_present"]
    assert neck.truth["width_mm"] < 0.6 * normal.truth["width_mm"]
    assert np.allclose(compose(aim_tcp2base(part, 30.0, rig), rig.cam2tcp), aim_cam2base(part, 30.0, rig))


def test_renderer_for_is_deterministic_per_trigger_and_follows_laser_power() -> None:
    from simulators.optics import aim_cam2base, renderer_for
    from simulators.world import demo_cell_world

    world = demo_cell_world()
    render = renderer_for(world, seed=3)
    cam2base = aim_cam2base(world.parts[0], 30.0)
    a, b, c = render(cam2base, 7), render(cam2base, 7), render(cam2base, 8)
    assert np.array_equal(a.left, b.left) and not np.array_equal(a.left, c.left)
    dim = render(cam2base, 7, laser_power=0.3)
    assert dim.truth == a.truth
    assert np.percentile(dim.left, 99.9) < np.percentile(a.left, 99.9)
