"""The paper's key-point refinement: the three formulations, the box constraint and the left/right loop."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from station.bench.synthetic import render_synthetic
from station.measure.refine import (
    LocalUndistortion,
    PointProblem,
    RefineSettings,
    _box_qp,
    refine_keypoints,
    solve_point,
)

# A horizontal stripe y = 0 and a vertical epipolar line x = 0: the true point is the origin.
VERTICAL_LINE = np.array([1.0, 0.0, 0.0])


def problem(k0: tuple[float, float], centroid: tuple[float, float] | None, h_l: float = 8.0) -> PointProblem:
    k = np.array(k0, dtype=float)
    return PointProblem(
        k, VERTICAL_LINE, None if centroid is None else np.array(centroid, float), k - h_l, k + h_l
    )


def weighted_cost(p: PointProblem, k: np.ndarray, cfg: RefineSettings, s_epi: float) -> float:
    c = 0.0 if p.centroid is None else float(p.across @ (k - p.centroid)) ** 2 / cfg.sigma_centroid_px**2
    return (
        float(np.sum((k - p.k0) ** 2)) / cfg.sigma_cnn_px**2
        + (float(p.line[:2] @ k) + p.line[2]) ** 2 / s_epi**2
        + c
    )


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-5, 5),
    st.floats(-5, 5),
    st.floats(0.2, 3),
    st.floats(-0.9, 0.9),
    st.floats(0.2, 3),
    st.floats(-3, 3),
    st.floats(-3, 3),
)
def test_box_qp_is_exact(
    b0: float, b1: float, q00: float, r: float, q11: float, lo0: float, lo1: float
) -> None:
    q = np.array([[q00, r * np.sqrt(q00 * q11)], [r * np.sqrt(q00 * q11), q11]])
    b = np.array([b0, b1])
    lo, hi = np.array([lo0, lo1]), np.array([lo0 + 1.5, lo1 + 0.7])
    k = _box_qp(q, b, lo, hi)
    assert np.all(k >= lo - 1e-12) and np.all(k <= hi + 1e-12)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 151), np.linspace(lo[1], hi[1], 151))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    costs = 0.5 * np.einsum("ni,ij,nj->n", grid, q, grid) - grid @ b
    assert 0.5 * k @ q @ k - b @ k <= costs.min() + 1e-9


def test_weighted_solution_is_the_stationary_point() -> None:
    cfg = RefineSettings()
    p = problem((1.5, 0.8), (1.2, 0.1))
    k = solve_point(p, cfg, 0.3)
    eps = 1e-4
    base = weighted_cost(p, k, cfg, 0.3)
    for d in ([eps, 0], [-eps, 0], [0, eps], [0, -eps]):
        assert weighted_cost(p, k + np.array(d), cfg, 0.3) >= base


def test_lexicographic_lies_on_the_epipolar_line_at_the_centroid() -> None:
    k = solve_point(problem((2.0, 1.0), (2.0, 0.2)), RefineSettings(formulation="lexicographic"), 0.3)
    np.testing.assert_allclose(k, [0.0, 0.2], atol=1e-12)  # the epipolar line meets the stripe centre


def test_minimax_balances_the_active_distances() -> None:
    cfg = RefineSettings(formulation="minimax")
    p = problem((3.0, 0.0), (3.0, 0.0))
    k = solve_point(p, cfg, 0.3)
    d = [np.linalg.norm(k - p.k0) / cfg.sigma_cnn_px, abs(k[0]) / 0.3]
    assert d[0] == pytest.approx(d[1], rel=1e-3)  # the two competing terms end equal


def test_weighted_beats_minimax_when_the_cascade_point_is_off_along_the_stripe() -> None:
    # Cascade 3 px off along the stripe; stripe centroid exact. The true point is the origin.
    p = problem((3.0, 0.0), (3.0, 0.0))
    w = solve_point(p, RefineSettings(formulation="weighted"), 0.3)
    m = solve_point(p, RefineSettings(formulation="minimax"), 0.3)
    assert abs(w[0]) < 0.2  # the precise epipolar term dominates
    assert abs(m[0]) > 2 * abs(w[0])  # minimax lets the cascade drag the point off the epipolar line


def test_the_box_constraint_holds() -> None:
    p = problem((10.0, 0.0), (10.0, 0.0), h_l=4.0)  # the line is 10 px away, farther than H_l
    for form in ("weighted", "minimax", "lexicographic"):
        k = solve_point(p, RefineSettings(formulation=form), 0.3)
        assert np.all(np.abs(k - p.k0) <= 4.0 + 1e-9), form


def test_missing_centroid_drops_the_term() -> None:
    k = solve_point(problem((2.0, 1.0), None), RefineSettings(), 0.3)
    assert abs(k[0]) < 0.1 and k[1] == pytest.approx(1.0, abs=1e-9)


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="formulation"):
        RefineSettings(formulation="fuzzy")
    with pytest.raises(ValueError, match="max_iterations"):
        RefineSettings(max_iterations=0)


def test_local_undistortion_matches_the_camera_near_its_base() -> None:
    pair = render_synthetic(3, half_length_mm=4.0)
    cam = pair.stereo.rig.left
    base = np.array([[100.0, 900.0], [640.0, 512.0]])
    lu = LocalUndistortion(cam, base)
    p = base + np.array([[5.0, -6.0], [-7.0, 3.0]])
    np.testing.assert_allclose(lu.to_undistorted(p), cam.undistort_points(p), atol=2e-3)
    np.testing.assert_allclose(lu.to_distorted(lu.to_undistorted(p)), p, atol=1e-9)


@pytest.fixture(scope="module")
def synthetic():  # type: ignore[no-untyped-def]
    return render_synthetic(21, width_mm=6.0, height_mm=1.8, noise_grey=2.0)


def test_refinement_moves_cascade_points_onto_the_true_correspondence(synthetic) -> None:  # type: ignore[no-untyped-def]
    rig = synthetic.stereo.rig
    kl = np.asarray(synthetic.truth["keypoints_left_px"])
    kr = np.asarray(synthetic.truth["keypoints_right_px"])
    rng = np.random.default_rng(5)
    cnn_l, cnn_r = kl + rng.normal(0, 2.0, kl.shape), kr + rng.normal(0, 2.0, kr.shape)
    res = refine_keypoints(synthetic.left, synthetic.right, rig, cnn_l, cnn_r, rms_px=0.2)
    assert 1 <= res.iterations <= RefineSettings().max_iterations
    assert res.converged
    assert float(np.max(res.epipolar_px)) < res.stop_threshold_px
    truth_mm = np.asarray(synthetic.truth["keypoints_cam_mm"])
    err_raw = np.linalg.norm(rig.triangulate(cnn_l, cnn_r) - truth_mm, axis=1)
    err_ref = np.linalg.norm(rig.triangulate(res.left_px, res.right_px) - truth_mm, axis=1)
    assert float(np.mean(err_ref)) < 0.5 * float(np.mean(err_raw))
    # across the stripe the refined points sit on the stripe centre
    assert float(np.nanmax(res.centroid_px)) < res.stop_threshold_px


def test_iteration_count_is_bounded_and_reported(synthetic) -> None:  # type: ignore[no-untyped-def]
    rig = synthetic.stereo.rig
    kl = np.asarray(synthetic.truth["keypoints_left_px"]) + 3.0
    kr = np.asarray(synthetic.truth["keypoints_right_px"]) - 3.0
    res = refine_keypoints(
        synthetic.left,
        synthetic.right,
        rig,
        kl,
        kr,
        rms_px=0.0,
        settings=RefineSettings(max_iterations=1, stop_floor_px=1e-9),
    )
    assert res.iterations == 1 and not res.converged
    assert res.stop_threshold_px == pytest.approx(1e-9)


def test_scalar_box_solver_equals_the_exact_one() -> None:
    from station.measure.refine import _box_qp_point

    rng = np.random.default_rng(3)
    qs, bs, los, his = [], [], [], []
    for _ in range(300):
        a = rng.normal(size=(2, 2))
        q = a @ a.T + 0.2 * np.eye(2)
        b = rng.normal(0.0, 4.0, 2)
        lo = rng.normal(0.0, 2.0, 2)
        qs.append(q)
        bs.append(b)
        los.append(lo)
        his.append(lo + rng.uniform(0.1, 3.0, 2))
    q, b, lo, hi = (np.array(v) for v in (qs, bs, los, his))
    for i in range(len(q)):
        exact = _box_qp(q[i], b[i], lo[i], hi[i])
        k = np.linalg.solve(q[i], b[i])
        if np.any((k < lo[i]) | (k > hi[i])):
            qq = (q[i, 0, 0], q[i, 0, 1], q[i, 1, 0], q[i, 1, 1])
            point = _box_qp_point(qq, (b[i, 0], b[i, 1]), tuple(lo[i]), tuple(hi[i]), (k[0], k[1]))
            np.testing.assert_allclose(point, exact, atol=1e-9)


def _reference_refine(left, right, rig, cnn_l, cnn_r, rms_px, cfg):  # type: ignore[no-untyped-def]
    """The left/right loop in its plain array form: every line, centroid and point solved afresh."""
    from station.measure.refine import _lines
    from station.measure.stripe import block_centroids_px

    sigma = max(cfg.sigma_epipolar_px if cfg.sigma_epipolar_px is not None else rms_px, 0.1)
    stop = max(rms_px, cfg.stop_floor_px)
    images, cnn = {"left": left, "right": right}, {"left": cnn_l, "right": cnn_r}
    local = {s: LocalUndistortion(rig.camera(s), cnn[s]) for s in images}
    k0 = {s: local[s].base_und for s in images}
    und = {s: k0[s].copy() for s in images}
    px = {s: cnn[s].copy() for s in images}
    fund = {"right": rig.fundamental, "left": rig.fundamental.T}
    across = np.array([0.0, 1.0])

    def cents(s: str) -> np.ndarray:
        c = block_centroids_px(images[s], px[s], cfg.half_height_px)
        out = np.full_like(c, np.nan)
        good = np.all(np.isfinite(c), axis=1)
        out[good] = local[s].to_undistorted(np.where(good[:, None], c, px[s]))[good]
        return out

    iterations = 0
    for iterations in range(1, cfg.max_iterations + 1):  # noqa: B007
        moved = 0.0
        for s, o in (("left", "right"), ("right", "left")):
            lines, c = _lines(fund[s], und[o]), cents(s)
            w, h = rig.camera(s).image_size_px
            lo = np.maximum(k0[s] - cfg.half_height_px, [-0.5, -0.5])
            hi = np.maximum(np.minimum(k0[s] + cfg.half_height_px, [w - 0.5, h - 0.5]), lo)
            new = np.array(
                [
                    solve_point(
                        PointProblem(
                            k0[s][i],
                            lines[i],
                            c[i] if np.all(np.isfinite(c[i])) else None,
                            lo[i],
                            hi[i],
                            across,
                        ),
                        cfg,
                        sigma,
                    )
                    for i in range(len(c))
                ]
            )
            moved = max(moved, float(np.max(np.linalg.norm(new - und[s], axis=1))))
            und[s], px[s] = new, local[s].to_distorted(new)
        epi = [
            np.abs(np.sum(_lines(fund[s], und[o])[:, :2] * und[s], axis=1) + _lines(fund[s], und[o])[:, 2])
            for s, o in (("left", "right"), ("right", "left"))
        ]
        cen = [np.abs((cents(s) - und[s]) @ across) for s in ("left", "right")]
        if max(float(np.max(epi)), float(np.nanmax(cen, initial=0.0))) < stop or moved < cfg.move_tol_px:
            break
    return px["left"], px["right"], iterations


@pytest.mark.parametrize("half_height_px", [8, 2])  # 2: the box binds for most points
def test_the_loop_equals_its_plain_array_form(synthetic, half_height_px: int) -> None:  # type: ignore[no-untyped-def]
    rig = synthetic.stereo.rig
    kl = np.asarray(synthetic.truth["keypoints_left_px"])
    kr = np.asarray(synthetic.truth["keypoints_right_px"])
    rng = np.random.default_rng(8)
    cnn_l, cnn_r = kl + rng.normal(0, 2.5, kl.shape), kr + rng.normal(0, 2.5, kr.shape)
    cfg = RefineSettings(half_height_px=half_height_px)
    res = refine_keypoints(synthetic.left, synthetic.right, rig, cnn_l, cnn_r, rms_px=0.1, settings=cfg)
    ref_l, ref_r, iterations = _reference_refine(synthetic.left, synthetic.right, rig, cnn_l, cnn_r, 0.1, cfg)
    assert res.iterations == iterations
    np.testing.assert_allclose(res.left_px, ref_l, atol=1e-7)
    np.testing.assert_allclose(res.right_px, ref_r, atol=1e-7)


def test_local_undistortion_keeps_the_array_form() -> None:
    """The plain-float Jacobians are the array arithmetic's: finite differences and closed-form inverses."""
    from station.measure.stereo_match import undistort_px

    cam = render_synthetic(3, half_length_mm=4.0).stereo.rig.right
    base = np.array([[12.0, 30.0], [640.0, 512.0], [1200.0, 1000.0]])
    lu = LocalUndistortion(cam, base, step_px=0.5)
    n = len(base)
    und = undistort_px(cam, np.vstack([base, base + np.array([0.5, 0.0]), base + np.array([0.0, 0.5])]))
    jac = np.stack([(und[n : 2 * n] - und[:n]) / 0.5, (und[2 * n :] - und[:n]) / 0.5], axis=2)
    np.testing.assert_array_equal(lu.base_und, und[:n])
    np.testing.assert_array_equal(lu.jac, jac)
    np.testing.assert_allclose(lu.jac_inv, np.linalg.inv(jac), rtol=1e-12)
    assert lu.jac_list == lu.jac.tolist() and lu.jac_inv_list == lu.jac_inv.tolist()


def test_search_box_is_the_array_form_with_nan_kept() -> None:
    from station.measure.refine import _search_box

    cam = render_synthetic(3, half_length_mm=4.0).stereo.rig.left
    w, h = cam.image_size_px
    base = np.array([[3.0, 4.0], [w - 2.0, h - 1.0], [640.0, 512.0], [np.nan, 100.0]])
    lu = LocalUndistortion(cam, base)
    lo, hi = _search_box(lu, cam, 8)
    with np.errstate(invalid="ignore"):
        lo_a = np.maximum(lu.base_und - 8, [-0.5, -0.5])
        hi_a = np.maximum(np.minimum(lu.base_und + 8, [w - 0.5, h - 0.5]), lo_a)
    np.testing.assert_array_equal(np.array(lo), lo_a)
    np.testing.assert_array_equal(np.array(hi), hi_a)
    assert np.isnan(lo[3][0]) and np.isnan(hi[3][0])


@pytest.mark.parametrize(
    "values",
    [[0.1, 3.0, 2.0], [np.nan, 1.0], [1.0, np.nan], [np.inf, 1.0], [np.nan, np.nan], [0.0]],
)
def test_loop_maxima_are_numpys(values: list[float]) -> None:
    from station.measure.refine import _max_finite, _max_or_nan

    expected = float(np.max(values))
    got = _max_or_nan(list(values))
    assert got == expected or (np.isnan(got) and np.isnan(expected))
    assert _max_finite(list(values)) == float(np.nanmax(np.array(values), initial=0.0))
