"""Stereo matching of the two stripes: epipolar crossings, triangulation into the laser plane, single-camera
continuation of a run the other camera lost, and the fast geometry paths (station.measure.stereo_match)."""

from __future__ import annotations

import numpy as np
import pytest

from station.bench.synthetic import render_synthetic, synthetic_rig
from station.geometry import invert, transform_points
from station.measure.stereo_match import epipolar_crossings, triangulate_stripes
from station.measure.stripe import (
    extract_centres,
)


def occluded_toe_pair(pair, occluded_px: float):  # type: ignore[no-untyped-def]
    """Black glue beside the right toe E (no stripe on the flank next to it, in both images), and the bead
    hiding ``occluded_px`` of the substrate next to E from the right camera only."""
    kl = np.asarray(pair.truth["keypoints_left_px"])
    kr = np.asarray(pair.truth["keypoints_right_px"])
    left, right = pair.left.copy(), pair.right.copy()
    background = int(np.median(pair.left))
    for img, k in ((left, kl), (right, kr)):
        img[:, int(k[4, 0]) - 25 : round(float(k[4, 0]))] = background
    right[:, round(float(kr[4, 0])) : round(float(kr[4, 0]) + occluded_px)] = background

    def box(k: np.ndarray) -> tuple[float, float, float, float]:
        return (k[:, 0].min() - 60, k[:, 1].min() - 20, k[:, 0].max() + 60, k[:, 1].max() + 20)

    return extract_centres(left, box(kl)), extract_centres(right, box(kr))


@pytest.fixture(scope="module")
def pair():  # type: ignore[no-untyped-def]
    return render_synthetic(11, width_mm=5.0, height_mm=1.2, noise_grey=1.5)


def test_epipolar_crossing_finds_the_partner_of_a_stripe_point(pair) -> None:  # type: ignore[no-untyped-def]
    rig = pair.stereo.rig
    kl = np.asarray(pair.truth["keypoints_left_px"])
    kr = np.asarray(pair.truth["keypoints_right_px"])
    box_r = (kr[:, 0].min() - 40, kr[:, 1].min() - 20, kr[:, 0].max() + 40, kr[:, 1].max() + 20)
    right = extract_centres(pair.right, box_r)
    hits, counts = epipolar_crossings(rig, kl[:1], "left", right)  # the apex
    assert counts[0] == 1
    assert float(np.linalg.norm(hits[0] - kr[0])) < 0.3


def test_triangulated_stripe_lies_on_the_laser_plane(pair) -> None:  # type: ignore[no-untyped-def]
    rig, w2l = synthetic_rig()
    kl = np.asarray(pair.truth["keypoints_left_px"])
    kr = np.asarray(pair.truth["keypoints_right_px"])

    def box(k: np.ndarray) -> tuple[float, float, float, float]:
        return (k[:, 0].min() - 60, k[:, 1].min() - 20, k[:, 0].max() + 60, k[:, 1].max() + 20)

    cloud = triangulate_stripes(
        rig, extract_centres(pair.left, box(kl)), extract_centres(pair.right, box(kr))
    )
    assert len(cloud.points_mm) > 200
    assert cloud.coverage_left > 0.8 and cloud.coverage_right > 0.8
    world = transform_points(invert(w2l), cloud.points_mm)
    assert float(np.percentile(np.abs(world[:, 1]), 95)) < 0.02  # the laser plane is world y = 0
    assert cloud.plane_normal is not None and abs(float(cloud.plane_normal @ w2l[:3, 1])) > 0.999


def test_triangulation_needs_two_curves(pair) -> None:  # type: ignore[no-untyped-def]
    rig = pair.stereo.rig
    empty = extract_centres(np.zeros((10, 10), np.uint8))
    assert len(triangulate_stripes(rig, empty, empty).points_mm) == 0


def test_a_camera_s_own_stripe_is_continued_where_the_other_camera_lost_it(pair) -> None:  # type: ignore[no-untyped-def]
    rig, w2l = synthetic_rig()
    curve_l, curve_r = occluded_toe_pair(pair, 10.0)
    toe_x = float(transform_points(invert(w2l), np.asarray(pair.truth["keypoints_cam_mm"]))[4, 0])

    def first_past_toe(world: np.ndarray) -> float:
        past = (world[:, 0] > toe_x - 0.02) & (world[:, 0] < toe_x + 2.0)
        return float(world[past, 0].min() - toe_x)

    before = transform_points(
        invert(w2l), triangulate_stripes(rig, curve_l, curve_r, continue_runs=False).points_mm
    )
    after = transform_points(invert(w2l), triangulate_stripes(rig, curve_l, curve_r).points_mm)
    # the stereo stripe resumes where the right camera sees the substrate again (~0.6 mm out); the left
    # camera's own stripe, placed on the laser plane, brings it back towards the toe
    assert first_past_toe(before) > 0.5
    assert first_past_toe(after) < first_past_toe(before) - 0.2
    # every point it adds lies in the laser plane (world y = 0) and on the substrate (world z = 0)
    added = after[[not np.any(np.all(np.isclose(before, p), axis=1)) for p in after]]
    assert len(added) >= 3
    assert float(np.max(np.abs(added[:, 1]))) < 0.01
    assert float(np.max(np.abs(added[:, 2]))) < 0.03
    assert float(np.min(added[:, 0])) > toe_x - 0.02  # beyond the toe, never onto the bead


def test_single_camera_points_that_the_other_image_contradicts_are_refused() -> None:
    from station.measure.stereo_match import _consistent_with_other

    # the other image's stripe: a horizontal run of centres from x = 100 to 140 at y = 50
    xs = np.arange(100.0, 141.0)
    other = np.column_stack([xs, np.full_like(xs, 50.0)])
    normals = np.tile([0.0, 1.0], (len(xs), 1))
    proj = np.array(
        [
            [120.2, 50.1],  # on a centre: the other image sees the point
            [120.5, 52.0],  # 2 px beside its stripe: the other image sees the stripe elsewhere
            [120.5, 58.0],  # far from any centre (the bead hides it from the other camera)
            [150.0, 50.0],  # past the end of the other image's stripe: not searched there
        ]
    )
    ok = _consistent_with_other(proj, other, normals, 0.7)
    assert ok.tolist() == [True, False, True, False]
    # a gap in the other stripe that the point lines up with: the other camera's run stops just short
    gap = np.abs(xs - 120.0) > 3
    assert _consistent_with_other(np.array([[122.0, 50.2]]), other[gap], normals[gap], 0.7).tolist() == [True]


def test_near_line_pairs_equal_the_dense_distance_matrix() -> None:
    from station.measure.stereo_match import near_line_pairs

    rng = np.random.default_rng(7)
    for n, m, spread in ((300, 250, 0.02), (200, 400, 0.3), (40, 30, 0.05), (150, 150, 3.0)):
        angle = rng.uniform(0.0, np.pi) + rng.normal(0.0, spread, n)
        normals = np.column_stack([np.cos(angle), np.sin(angle)])
        pts = np.column_stack([rng.uniform(0, 400, m), rng.uniform(0, 60, m)])
        lines = np.column_stack([normals, -np.sum(normals * rng.uniform(0, 400, (n, 2)), axis=1)])
        rows, cols, d = near_line_pairs(lines, pts, 1.5)
        assert np.all(np.diff(rows) >= 0)  # grouped by line
        srt = np.lexsort((cols, rows))
        dense = (lines[:, :2] @ pts.T + lines[:, 2:3]).astype(np.float32)
        r2, c2 = np.nonzero(np.abs(dense) < 1.5)
        np.testing.assert_array_equal(rows[srt], r2)
        np.testing.assert_array_equal(cols[srt], c2)
        np.testing.assert_allclose(d[srt], dense[r2, c2], atol=1e-4)


def test_fast_undistortion_projection_and_ideal_rig_match_the_geometry() -> None:
    from station.geometry import PinholeCamera, StereoRig
    from station.measure.stereo_match import ideal_rig, project_px, undistort_px

    rig, _ = synthetic_rig()
    k = rig.left.K
    lens = PinholeCamera(k, np.array([-0.2, 0.1, 1e-3, -5e-4, 0.02]), rig.left.image_size_px)
    distorted = StereoRig(lens, PinholeCamera(rig.right.K, lens.dist, rig.right.image_size_px), rig.R, rig.T)
    rng = np.random.default_rng(9)
    w, h = lens.image_size_px
    px = rng.uniform([0.0, 0.0], [w, h], (200, 2))
    from station.measure.stereo_match import _fast_undistort_ok

    wide = PinholeCamera(
        np.array([[600.0, 0.0, 640.0], [0.0, 600.0, 512.0], [0.0, 0.0, 1.0]]), np.array([-0.1, 0.1])
    )
    assert _fast_undistort_ok(distorted.left) and not _fast_undistort_ok(wide)  # OpenCV's loop, checked
    for cam in (distorted.left, distorted.right, rig.left, wide):
        np.testing.assert_allclose(undistort_px(cam, px), cam.undistort_points(px), atol=1e-8)
    depth = float(np.linalg.norm(rig.T)) * 3.0
    pts = np.column_stack(
        [rng.uniform(-20, 20, 50), rng.uniform(-20, 20, 50), rng.uniform(0.8, 1.2, 50) * depth]
    )
    for r in (rig, distorted):
        for fast, expected in zip(project_px(r, pts), r.project(pts), strict=True):
            np.testing.assert_allclose(fast, expected, atol=1e-8)
    ideal = ideal_rig(distorted)
    plain = StereoRig(ideal.left, ideal.right, ideal.R, ideal.T)
    ul, ur = plain.project(pts)
    np.testing.assert_allclose(ideal.triangulate(ul, ur), plain.triangulate(ul, ur), atol=1e-8)
    for side in ("left", "right"):
        np.testing.assert_allclose(ideal.epipolar_lines(ul, side), plain.epipolar_lines(ul, side), atol=1e-10)
    for fast, slow in zip(ideal.project(pts), plain.project(pts), strict=True):
        np.testing.assert_allclose(fast, slow, atol=1e-9)
    origin, normal = pts[0], np.array([0.0, 0.6, 0.8])
    from station.measure.stereo_match import ray_plane_points

    for side, uv in (("left", ul), ("right", ur)):
        plain_rays = plain.camera(side).rays(uv)
        centre = np.zeros(3) if side == "left" else -plain.R.T @ plain.T
        dirs = plain_rays if side == "left" else plain_rays @ plain.R
        t = ((origin - centre) @ normal) / (dirs @ normal)
        np.testing.assert_allclose(
            ray_plane_points(ideal, uv, side, origin, normal), centre + t[:, None] * dirs, atol=1e-8
        )


def test_crossings_both_ways_equal_the_two_one_way_calls(pair) -> None:  # type: ignore[no-untyped-def]
    from station.measure.stereo_match import (
        crossings_both_ways,
        crossings_undistorted,
        ideal_rig,
        undistort_px,
    )

    rig = pair.stereo.rig
    left, right = extract_centres(pair.left), extract_centres(pair.right)
    und_l, und_r = undistort_px(rig.left, left.points_px), undistort_px(rig.right, right.points_px)
    ideal = ideal_rig(rig)
    (hits_r, n_l), (hits_l, n_r) = crossings_both_ways(ideal, und_l, und_r)
    one_r, c_l = crossings_undistorted(ideal, und_l, "left", und_r)
    one_l, c_r = crossings_undistorted(ideal, und_r, "right", und_l)
    assert np.sum(n_l == 1) > 20
    np.testing.assert_array_equal(n_l, c_l)
    np.testing.assert_array_equal(n_r, c_r)
    np.testing.assert_allclose(hits_r, one_r, atol=1e-9)
    np.testing.assert_allclose(hits_l, one_l, atol=1e-9)


def test_run_ends_in_the_cloud_lie_on_the_laser_plane_next_to_their_points(pair) -> None:  # type: ignore[no-untyped-def]
    rig, w2l = synthetic_rig()
    curve_l, curve_r = occluded_toe_pair(pair, 0.0)  # black glue's dark flank beside E in both images
    cloud = triangulate_stripes(rig, curve_l, curve_r)
    assert cloud.run_end_mm is not None and cloud.run_end_mm.shape == cloud.points_mm.shape
    has = np.all(np.isfinite(cloud.run_end_mm), axis=1)
    assert 2 <= int(np.sum(has)) < len(has) // 4  # a few run ends, not every point
    world_end = transform_points(invert(w2l), cloud.run_end_mm[has])
    assert float(np.max(np.abs(world_end[:, 1]))) < 0.02  # in the laser plane (world y = 0)
    gap = np.linalg.norm(cloud.run_end_mm[has] - cloud.points_mm[has], axis=1)
    assert float(np.max(gap)) < 0.3  # at most a few pixels from the point it ends
    # both cameras end their substrate run at the dark flank's edge, beside the true toe E
    toe_x = float(transform_points(invert(w2l), np.asarray(pair.truth["keypoints_cam_mm"]))[4, 0])
    near_toe = np.abs(world_end[:, 0] - toe_x) < 0.15
    sides = set(cloud.from_left[has][near_toe].tolist())
    assert sides == {True, False}
    assert float(np.max(np.abs(world_end[near_toe, 0] - toe_x))) < 0.1


def test_a_run_end_whose_only_stand_in_is_too_far_moves_no_centre() -> None:
    """The last centre refused and the nearest placed one 2.5 px back (more than a stand-in may move):
    nothing moves, and an empty result is no error (a 300-section bench run once raised here)."""
    from station.measure.stereo_match import _ends_to_move
    from station.measure.stripe import StripeCurve

    n = 11
    points = np.column_stack([np.arange(n, dtype=np.float64), np.zeros(n)])
    ends = np.full((n, 4), np.nan)
    ends[n - 1] = [10.5, 0.0, 1.0, 0.0]
    curve = StripeCurve(
        points_px=points,
        contrast=np.full(n, 50.0),
        saturated=np.zeros(n, dtype=bool),
        normal_px=np.tile([0.0, 1.0], (n, 1)),
        axis="columns",
        noise_grey=2.0,
        sigma_px=1.0,
        run_end_px=ends,
    )
    placed = np.zeros(n, dtype=bool)
    placed[8] = True
    moved, target = _ends_to_move(curve, placed)
    assert moved.shape == (0,) and target.shape == (0, 2)
    placed[9] = True  # 1.5 px back: a stand-in that may move, to the end
    moved, target = _ends_to_move(curve, placed)
    assert moved.tolist() == [9]
    np.testing.assert_allclose(target, [[10.5, 0.0]], atol=1e-12)


def test_continuations_from_the_step_1b_plane_points_equal_their_own_ray_plane_points(  # type: ignore[no-untyped-def]
    pair, monkeypatch
) -> None:
    import station.measure.stereo_match as stripe_mod

    rig, _ = synthetic_rig()
    curve_l, curve_r = occluded_toe_pair(pair, 10.0)
    plain = stripe_mod._own_run_continuations
    calls: list[int] = []

    def both(*args, **kwargs):  # type: ignore[no-untyped-def]
        given = plain(*args, **kwargs)
        kwargs.pop("on_plane_mm")
        own = plain(*args, **kwargs)
        assert np.array_equal(given[0], own[0])
        np.testing.assert_allclose(given[1], own[1], rtol=0.0, atol=1e-12)
        calls.append(len(own[0]))
        return given

    monkeypatch.setattr(stripe_mod, "_own_run_continuations", both)
    triangulate_stripes(rig, curve_l, curve_r)
    assert len(calls) == 2 and sum(calls) >= 3  # both cameras looked, and the occluded side added points


def test_nearest_distances_are_the_same_by_tree_and_by_all_pairs() -> None:
    from station.measure.stereo_match import NEAREST_BRUTE_MAX, _nearest_px

    rng = np.random.default_rng(7)
    b = rng.random((1200, 2)) * 400.0
    a = np.vstack([b[:300] + rng.normal(0.0, 0.3, (300, 2)), rng.random((800, 2)) * 400.0])
    assert len(a) * len(b) > NEAREST_BRUTE_MAX  # the tree path
    brute = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2).min(axis=1))
    assert np.array_equal(_nearest_px(a, b), brute)
    small = _nearest_px(a[:3], b[:5])  # the all-pairs path
    assert np.array_equal(small, np.sqrt(((a[:3, None, :] - b[None, :5, :]) ** 2).sum(axis=2).min(axis=1)))
    assert np.all(np.isinf(_nearest_px(a[:4], b[:0]))) and len(_nearest_px(a[:0], b)) == 0
