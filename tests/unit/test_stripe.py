"""Sub-pixel stripe centres (Steger), the paper's block centroid, and the sub-pixel ends of stripe runs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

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
