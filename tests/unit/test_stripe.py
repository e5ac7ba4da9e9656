"""Sub-pixel stripe centres (Steger), the paper's block centroid, epipolar crossings, stripe triangulation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from station.bench.synthetic import render_synthetic, synthetic_rig
from station.geometry import invert, transform_points
from station.measure.stereo_match import epipolar_crossings, triangulate_stripes
from station.measure.stripe import (
    block_centroid_px,
    block_centroids_px,
    extract_centres,
    run_ends,
    subpixel_run_ends,
)


def line_image(
    angle_deg: float,
    offset_px: float,
    *,
    sigma_px: float = 1.5,
    peak: float = 180.0,
    size: tuple[int, int] = (120, 160),
    noise: float = 0.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, float]:
    """A straight Gaussian stripe through (80, 60 + offset) at ``angle_deg`` from the x axis."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    c = np.array([80.0, 60.0 + offset_px])
    t = np.radians(angle_deg)
    n = np.array([-np.sin(t), np.cos(t)])
    dist = (xx - c[0]) * n[0] + (yy - c[1]) * n[1]
    img = 10.0 + peak * np.exp(-0.5 * dist**2 / sigma_px**2)
    img += np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), n, float(c @ n)


def distances_to_line(pts: np.ndarray, n: np.ndarray, c: float) -> np.ndarray:
    return np.abs(pts @ n - c)


@pytest.mark.parametrize("angle_deg", [0.0, 25.0, 60.0, 85.0])
@pytest.mark.parametrize("offset_px", [0.0, 0.3, 0.5])
def test_centres_lie_on_the_line_at_any_angle(angle_deg: float, offset_px: float) -> None:
    img, n, c = line_image(angle_deg, offset_px)
    curve = extract_centres(img, (20, 20, 140, 100), axis="columns")
    assert len(curve) > 40
    d = distances_to_line(curve.points_px, n, c)
    assert float(np.median(d)) < 0.03
    assert float(np.max(d)) < 0.15


def test_centres_with_noise_stay_sub_pixel() -> None:
    img, n, c = line_image(10.0, 0.27, noise=3.0, seed=4)
    curve = extract_centres(img, (10, 10, 150, 110))
    d = distances_to_line(curve.points_px, n, c)
    assert float(np.median(d)) < 0.1


def test_saturated_flat_top_stripe_is_unbiased() -> None:
    img, n, c = line_image(5.0, 0.4, sigma_px=2.0, peak=700.0)  # clipped at 255: a flat top
    assert np.mean(img == 255) > 0.01
    curve = extract_centres(img, (20, 20, 140, 100))
    assert curve.saturated_fraction > 0.5
    assert float(np.median(distances_to_line(curve.points_px, n, c))) < 0.05


def test_black_or_empty_images_give_no_centres() -> None:
    assert len(extract_centres(np.zeros((100, 100), np.uint8))) == 0
    assert len(extract_centres(np.full((100, 100), 255, np.uint8))) == 0
    assert len(extract_centres(np.zeros((0, 0), np.uint8))) == 0
    assert len(extract_centres(np.zeros((100, 100), np.uint8), (50, 50, 51, 51))) == 0


def test_block_centroid_interpolates_between_columns_on_a_sloping_stripe() -> None:
    img, _, _ = line_image(30.0, 0.0)
    for x in (70.0, 70.25, 70.5, 70.8):
        k = block_centroid_px(img, np.array([x, 60.0 + np.tan(np.radians(30.0)) * (x - 80.0) + 2.0]), 8)
        assert k is not None
        assert k[0] == pytest.approx(x)
        expected_y = 60.0 + np.tan(np.radians(30.0)) * (x - 80.0)
        # the 3-column average of a sloping line is centred on the middle column: exact to < 0.1 px
        assert abs(k[1] - expected_y) < 0.1


def test_block_centroid_is_none_without_stripe_and_vectorised_form_agrees() -> None:
    img, _, _ = line_image(0.0, 0.0)
    assert block_centroid_px(img, np.array([80.0, 20.0]), 5) is None  # block far from the stripe
    assert block_centroid_px(img, np.array([0.2, 60.0]), 5) is None  # block leaves the image
    pts = np.array([[50.0, 61.0], [90.5, 58.0], [80.0, 20.0]])
    many = block_centroids_px(img, pts, 8)
    assert np.all(np.isfinite(many[:2])) and np.all(np.isnan(many[2]))
    for p, m in zip(pts[:2], many[:2], strict=True):
        single = block_centroid_px(img, p, 8)
        assert single is not None
        np.testing.assert_allclose(single, m)


def test_rows_axis_is_the_transpose_of_columns() -> None:
    img, _, _ = line_image(80.0, 0.0)
    k_rows = block_centroid_px(img, np.array([81.0, 60.0]), 8, axis="rows")
    k_cols = block_centroid_px(img.T.copy(), np.array([60.0, 81.0]), 8, axis="columns")
    assert k_rows is not None and k_cols is not None
    np.testing.assert_allclose(k_rows, k_cols[::-1])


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


# ------------------------------------------------------------------ the fast paths against the plain forms


def _reference_centres(image: np.ndarray, roi: tuple[int, int, int, int], axis: str) -> np.ndarray:
    """Steger on every pixel of the padded ROI with cv2.filter2D and np.median (the straightforward form
    of extract_centres, which evaluates the Hessian only at candidate pixels)."""
    import cv2

    from station.measure.stripe import _D1, _D2, _DXY, clip_roi, stripe_width_px

    x1, y1, x2, y2 = clip_roi(roi, image.shape)
    fwhm, _, noise = stripe_width_px(image[y1 : y2 + 1, x1 : x2 + 1].astype(np.float32), axis)
    sigma = float(np.clip(fwhm / 2.355, 1.0, 4.0))
    pad = int(np.ceil(3.0 * sigma)) + 2
    rx1, ry1, rx2, ry2 = x1, y1, x2, y2
    x1, y1 = max(0, x1 - pad), max(0, y1 - pad)
    x2, y2 = min(image.shape[1] - 1, x2 + pad), min(image.shape[0] - 1, y2 + pad)
    g = cv2.GaussianBlur(image[y1 : y2 + 1, x1 : x2 + 1].astype(np.float32), (0, 0), sigma)
    gx, gy = cv2.filter2D(g, -1, _D1), cv2.filter2D(g, -1, _D1.T)
    gxx, gyy, gyx = cv2.filter2D(g, -1, _D2), cv2.filter2D(g, -1, _D2.T), cv2.filter2D(g, -1, _DXY)
    lam = 0.5 * (gxx + gyy) - np.sqrt((0.5 * (gxx - gyy)) ** 2 + gyx**2)
    nx, ny = gyx, lam - gxx
    alt = np.abs(nx) + np.abs(ny) < 1e-9
    nx, ny = np.where(alt, lam - gyy, nx), np.where(alt, gyx, ny)
    norm = np.hypot(nx, ny)
    norm = np.where(norm > 0, norm, 1.0)
    nx, ny = nx / norm, ny / norm
    curv = gxx * nx * nx + 2.0 * gyx * nx * ny + gyy * ny * ny
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -(gx * nx + gy * ny) / curv
    line_bg = np.median(g, axis=0)[None, :] if axis == "columns" else np.median(g, axis=1)[:, None]
    contrast = g - np.minimum(line_bg, float(np.median(g)))
    st2 = (fwhm / 2.355) ** 2 + sigma**2
    reach = int(np.ceil(1.5 * np.sqrt(st2)))
    local_max = cv2.dilate(contrast, np.ones((2 * reach + 1, 2 * reach + 1), np.uint8))
    ok = (lam < -np.maximum(contrast, 0.0) / (3.0 * st2)) & (curv < 0) & (np.abs(t * nx) <= 0.5)
    ok &= (
        (np.abs(t * ny) <= 0.5)
        & (contrast >= 3.0)
        & (contrast >= 2.0 * noise)
        & (contrast >= 0.55 * local_max)
    )
    ok[:2, :] = ok[-2:, :] = False
    ok[:, :2] = ok[:, -2:] = False
    inside = np.zeros_like(ok)
    inside[ry1 - y1 : ry2 - y1 + 1, rx1 - x1 : rx2 - x1 + 1] = True
    rows, cols = np.nonzero(ok & inside)
    pts = np.column_stack(
        [cols + t[rows, cols] * nx[rows, cols] + x1, rows + t[rows, cols] * ny[rows, cols] + y1]
    )
    return pts[np.argsort(pts[:, 0] if axis == "columns" else pts[:, 1], kind="stable")]


@pytest.mark.parametrize(("angle_deg", "axis"), [(5.0, "columns"), (35.0, "columns"), (70.0, "rows")])
def test_candidate_only_hessian_gives_the_full_image_centres(angle_deg: float, axis: str) -> None:
    img, _, _ = line_image(angle_deg, 0.3, noise=3.0, seed=5)
    roi = (20, 15, 140, 105)
    curve = extract_centres(img, roi, axis=axis)
    ref = _reference_centres(img, roi, axis)
    assert len(curve) == len(ref) > 20
    np.testing.assert_allclose(curve.points_px, ref, atol=1e-4)


def test_fast_width_and_medians_equal_numpy() -> None:
    from station.measure.stripe import (
        _median_all,
        _median_along_axis0,
        _median_u8,
        _stripe_width_u8,
        median_f64,
        stripe_width_px,
    )

    rng = np.random.default_rng(2)
    for shape in ((9, 31), (10, 40), (33, 8)):
        img, _, _ = line_image(10.0, 0.0, noise=4.0, seed=shape[0], size=(max(shape[0], 40), 160))
        sub = img[: shape[0], : shape[1]]
        for axis in ("columns", "rows"):
            fwhm, _, noise = stripe_width_px(sub.astype(np.float32), axis)
            assert _stripe_width_u8(sub, axis) == (fwhm, noise)
        f32 = rng.random(shape).astype(np.float32)
        assert np.array_equal(_median_along_axis0(f32), np.median(f32, axis=0))
        assert np.array_equal(_median_along_axis0(sub), np.median(sub.astype(np.float32), axis=0))
        assert _median_all(f32) == float(np.median(f32))
        assert median_f64(f32.astype(np.float64)) == float(np.median(f32.astype(np.float64)))
        small = rng.integers(0, 256, shape).astype(np.uint8)
        assert _median_u8(small) == np.median(small.astype(np.float32))
        assert _median_u8(small[:, 1:]) == np.median(small[:, 1:].astype(np.float32))


def test_block_centroids_remember_cells_without_changing_results() -> None:
    from station.measure.stripe import BlockCentroids

    img, _, _ = line_image(20.0, 0.0, noise=2.0)
    rng = np.random.default_rng(4)
    for axis in ("columns", "rows"):
        cached = BlockCentroids(img, 8, axis=axis)
        for _ in range(30):
            pts = rng.uniform([-3.0, -3.0], [163.0, 123.0], (6, 2))
            pts[0] = np.nan
            pts[1] = np.round(pts[1]) + 0.5  # half-integers round to even, as np.round
            fresh = BlockCentroids(img, 8, axis=axis)(pts)
            np.testing.assert_array_equal(cached(pts), fresh)
            np.testing.assert_array_equal(block_centroids_px(img, pts, 8, axis=axis), fresh)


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


# --------------------------------------------------------------------------- sub-pixel ends of stripe runs


def _phi(x: np.ndarray) -> np.ndarray:
    from scipy.special import ndtr

    return np.asarray(ndtr(x), dtype=np.float64)


def ending_stripe(
    x_end: float,
    *,
    sigma_px: float = 1.3,
    peak: float = 200.0,
    tail: float = 0.0,
    tail_px: float = 8.0,
    speckle_seed: int | None = None,
    noise: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """A horizontal Gaussian stripe (row 30.3) lit from x = 15 to ``x_end``: the lit surface ends in a step,
    blurred like the stripe itself (the renderer's spots are round). ``tail`` adds a glow past the end (that
    fraction of the level, fading over ``tail_px``: translucent glue); ``speckle_seed`` multiplies the light
    by laser speckle as the optics simulator makes it (std/mean 0.45, grain 2.2 px)."""
    h, w = 60, 120
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    lit = _phi((x_end - xx) / sigma_px)
    along = lit + tail * (1.0 - lit) * np.exp(-np.maximum(xx - x_end, 0.0) / tail_px)
    img = peak * np.exp(-0.5 * (yy - 30.3) ** 2 / sigma_px**2) * along * _phi((xx - 15.0) / sigma_px)
    if speckle_seed is not None:
        import cv2

        rng = np.random.default_rng(speckle_seed)
        re = cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), 1.1)
        im = cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), 1.1)
        field = re * re + im * im
        img = img * (0.55 + 0.45 * field / field.mean())
    img = 8.0 + img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def right_end(curve) -> tuple[float, float, np.ndarray]:  # type: ignore[no-untyped-def]
    """(x of the last centre, x of the sub-pixel end, direction) of the run's right end."""
    ends = curve.run_end_px
    assert ends is not None
    found = np.all(np.isfinite(ends), axis=1) & (ends[:, 2] > 0.5)
    assert np.any(found)
    i = int(np.flatnonzero(found)[np.argmax(curve.points_px[found, 0])])
    return float(curve.points_px[:, 0].max()), float(ends[i, 0]), ends[i, 2:]


def test_run_ends_are_the_ends_of_each_run_with_the_direction_out_of_it() -> None:
    xs = np.concatenate([np.arange(10.0, 31.0), np.arange(36.0, 51.0)])
    pts = np.vstack([np.column_stack([xs, np.full(len(xs), 50.2)]), [[80.0, 80.0]]])  # and a lone speck
    normals = np.tile([0.0, 1.0], (len(pts), 1))
    idx, out = run_ends(pts, normals)
    got = {(float(pts[i, 0]), float(np.sign(d[0]))) for i, d in zip(idx, out, strict=True)}
    assert got == {(10.0, -1.0), (30.0, 1.0), (36.0, -1.0), (50.0, 1.0)}
    np.testing.assert_allclose(np.abs(out[:, 0]), 1.0, atol=1e-9)  # along the run's line
    # the pixel grid and the tree (the fallback when two centres share a pixel) find the same ends
    pixels = (np.round(pts[:, 1]).astype(np.int64), np.round(pts[:, 0]).astype(np.int64))
    same = np.zeros(len(pts), dtype=np.int64)
    for pix in (pixels, (same, same)):
        idx2, _ = run_ends(pts, normals, pix)
        assert sorted(idx2.tolist()) == sorted(idx.tolist())


@pytest.mark.parametrize("x_end", [70.0, 70.25, 70.5, 70.75])
def test_the_sub_pixel_end_follows_where_the_light_ends(x_end: float) -> None:
    curve = extract_centres(ending_stripe(x_end), (5, 10, 110, 50))
    last, end, direction = right_end(curve)
    assert abs(float(direction[1])) < 0.05  # along the run, not the Hessian's turned axis at the tip
    # the end sits bias_px (0.17) inside the lit edge; the last centre is a pixel's guess
    assert end == pytest.approx(x_end - 0.17, abs=0.2)
    # without subpixel_ends the centres are the same and no ends are marked
    plain = extract_centres(ending_stripe(x_end), (5, 10, 110, 50), subpixel_ends=False)
    assert plain.run_end_px is None
    np.testing.assert_array_equal(plain.points_px, curve.points_px)
    assert last == pytest.approx(float(plain.points_px[:, 0].max()))


def test_the_sub_pixel_end_is_steadier_than_the_last_centre_under_speckle() -> None:
    err_last, err_end = [], []
    for k in range(24):
        x_end = 70.0 + 0.25 * (k % 4)
        last, end, _ = right_end(
            extract_centres(ending_stripe(x_end, speckle_seed=100 + k, noise=1.0, seed=k), (5, 10, 110, 50))
        )
        err_last.append(last - x_end)
        err_end.append(end - x_end)
    rms_last = float(np.sqrt(np.mean(np.square(err_last))))
    rms_end = float(np.sqrt(np.mean(np.square(err_end))))
    assert rms_end < 0.75 * rms_last
    assert rms_end < 0.5


def test_a_glow_past_the_end_takes_the_half_level_crossing() -> None:
    # translucent glue glows past the edge: the 20 % threshold runs on into it by a pixel and more
    image = ending_stripe(70.0, tail=0.4, tail_px=3.0)
    _, end, _ = right_end(extract_centres(image, (5, 10, 110, 50)))
    assert end == pytest.approx(70.0 - 0.17, abs=0.9)
    plain = extract_centres(image, (5, 10, 110, 50), subpixel_ends=False)
    raw = image.astype(np.float32)
    args = (raw, plain.points_px, plain.normal_px, 3.0, plain.noise_grey)
    with_rule, _ = subpixel_run_ends(*args)
    always_20, _ = subpixel_run_ends(*args, tail_blurs=1e9)
    i = int(np.argmax(np.where(np.isfinite(with_rule[:, 0]), with_rule[:, 0], -np.inf)))
    assert always_20[i, 0] > with_rule[i, 0] + 0.4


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


def test_run_end_directions_from_the_pixel_grid_equal_the_all_pairs_fallback() -> None:
    # a bent run two centres thick with jitter: the ends' principal axes come from their last few centres
    # (each centre within half a pixel of its own pixel, one per pixel, as extract_centres makes them)
    rng = np.random.default_rng(7)
    cols = np.tile(np.arange(10, 61), 2)
    rows = np.floor(40.0 + 0.01 * (cols - 35.0) ** 2).astype(np.int64) + np.repeat([0, 1], len(cols) // 2)
    pts = np.column_stack([cols, rows]) + rng.uniform(-0.45, 0.45, (len(cols), 2))
    slope = 0.02 * (pts[:, 0] - 35.0)
    normals = np.column_stack([-slope, np.ones(len(pts))]) / np.hypot(slope, 1.0)[:, None]
    pixels = (rows, cols.astype(np.int64))
    idx, out = run_ends(pts, normals, pixels)
    shared = np.zeros(len(pts), dtype=np.int64)  # every centre on one pixel: the grid cannot hold them
    idx_all, out_all = run_ends(pts, normals, (shared, shared))
    assert len(idx) >= 2
    np.testing.assert_array_equal(idx, idx_all)
    np.testing.assert_allclose(out, out_all, rtol=0.0, atol=1e-12)
    # the principal axis, not the last centre's own tangent, gives the direction at (at least) one end
    tangent = np.column_stack([-normals[idx, 1], normals[idx, 0]])
    assert float(np.max(np.abs(np.abs(np.einsum("ek,ek->e", out, tangent)) - 1.0))) > 1e-4


def test_medians_of_tied_values_equal_numpy() -> None:
    from station.measure.stripe import _median_all, median_f64

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 10, 11, 400, 401):
        values = rng.integers(0, 5, n).astype(np.float64)  # many ties at the two middle ranks
        assert median_f64(values) == float(np.median(values))
        assert _median_all(values.astype(np.float32)) == float(np.median(values.astype(np.float32)))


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


def test_many_run_ends_in_one_roi_give_sub_pixel_ends_not_an_opencv_error() -> None:
    """Over a thousand run ends in one ROI (a false detection on a noisy frame) once passed cv2.remap's
    32,767-row limit in the sub-pixel run ends; the bench stopped on it."""
    from station.measure.stripe import _remap_points, subpixel_run_ends

    raw = np.zeros((120, 1210), np.float32)
    points = []
    for row in range(10, 110, 10):  # 10 rows x 120 runs of 3 centres: 2,400 run ends
        for c0 in range(4, 1204, 10):
            raw[row - 1 : row + 2, c0 : c0 + 3] = np.array([[60.0], [200.0], [60.0]], np.float32)
            points += [(c0 + k, float(row)) for k in range(3)]
    pts = np.array(points)
    normals = np.tile([0.0, 1.0], (len(pts), 1))
    ends, directions = subpixel_run_ends(raw, pts, normals, 3.0, 1.0)
    assert ends.shape == (len(pts), 2) and int(np.count_nonzero(np.isfinite(directions[:, 0]))) >= 2000
    # the chunked sampling equals OpenCV's own, point by point

    rng = np.random.default_rng(0)
    raw = rng.uniform(0, 255, (50, 60)).astype(np.float32)
    xs = rng.uniform(-2, 62, 40000).astype(np.float32)
    ys = rng.uniform(-2, 52, 40000).astype(np.float32)
    want = np.concatenate(
        [
            cv2.remap(
                raw,
                xs[i : i + 1000][None],
                ys[i : i + 1000][None],
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )[0]
            for i in range(0, 40000, 1000)
        ]
    )
    assert np.array_equal(_remap_points(raw, xs, ys), want)
