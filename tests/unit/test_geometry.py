"""Geometry core: poses, camera model, epipolar geometry and triangulation (property-based)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from station.geometry import (
    PinholeCamera,
    StereoRig,
    compose,
    interpolate_transform,
    invert,
    is_rotation,
    make_transform,
    matrix_to_pose,
    pose_to_matrix,
    transform_points,
)
from tests.conftest import converging_rig

finite = st.floats(-1000.0, 1000.0, allow_nan=False, allow_infinity=False)
translations = arrays(np.float64, 3, elements=finite)


@st.composite
def rotvecs(draw: st.DrawFn) -> np.ndarray:
    axis = draw(arrays(np.float64, 3, elements=st.floats(-1.0, 1.0)))
    norm = float(np.linalg.norm(axis))
    if norm < 1e-3:
        axis, norm = np.array([0.0, 0.0, 1.0]), 1.0
    angle = draw(st.floats(0.0, np.pi - 1e-3))
    return np.asarray(axis / norm * angle)


@st.composite
def poses(draw: st.DrawFn) -> np.ndarray:
    return np.concatenate([draw(translations), draw(rotvecs())])


@st.composite
def rigs(draw: st.DrawFn) -> tuple[StereoRig, float]:
    """A plausible converging rig and its working distance (where the optical axes cross), mm."""
    baseline_mm = draw(st.floats(40.0, 250.0))
    working_distance_mm = draw(st.floats(150.0, 350.0))
    rig = converging_rig(
        focal_px=draw(st.floats(800.0, 5000.0)),
        baseline_mm=baseline_mm,
        convergence_deg=float(np.degrees(np.arctan2(baseline_mm, working_distance_mm))),
        dist=(
            draw(st.floats(-0.25, 0.25)),
            draw(st.floats(-0.2, 0.2)),
            draw(st.floats(-2e-3, 2e-3)),
            draw(st.floats(-2e-3, 2e-3)),
            draw(st.floats(-0.05, 0.05)),
        ),
    )
    return rig, working_distance_mm


# ------------------------------------------------------------------------------------------------- poses


@given(poses())
def test_pose_round_trip(pose: np.ndarray) -> None:
    m = pose_to_matrix(pose)
    assert is_rotation(m[:3, :3], 1e-9)
    back = matrix_to_pose(m)
    np.testing.assert_allclose(pose_to_matrix(back), m, atol=1e-9)
    np.testing.assert_allclose(back[:3], pose[:3], atol=1e-9)


@given(poses(), poses(), arrays(np.float64, (5, 3), elements=finite))
def test_compose_and_invert_follow_a2b_naming(
    p_a2b: np.ndarray, p_b2c: np.ndarray, pts_a: np.ndarray
) -> None:
    a2b, b2c = pose_to_matrix(p_a2b), pose_to_matrix(p_b2c)
    a2c = compose(b2c, a2b)
    np.testing.assert_allclose(
        transform_points(a2c, pts_a), transform_points(b2c, transform_points(a2b, pts_a)), atol=1e-8
    )
    np.testing.assert_allclose(compose(invert(a2b), a2b), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(invert(a2b), np.linalg.inv(a2b), atol=1e-9)


def test_rotation_vector_near_pi_stays_the_same_rotation() -> None:
    m = pose_to_matrix([1.0, 2.0, 3.0, 0.0, np.pi - 1e-9, 0.0])
    np.testing.assert_allclose(pose_to_matrix(matrix_to_pose(m)), m, atol=1e-8)


def test_interpolation_is_rigid_and_hits_the_ends() -> None:
    a = pose_to_matrix([0, 0, 0, 0, 0, 0])
    b = pose_to_matrix([100, 0, 0, 0, 0, np.pi / 2])
    np.testing.assert_allclose(interpolate_transform(a, b, 0.0), a, atol=1e-12)
    np.testing.assert_allclose(interpolate_transform(a, b, 1.0), b, atol=1e-12)
    mid = interpolate_transform(a, b, 0.5)
    np.testing.assert_allclose(mid[:3, 3], [50, 0, 0], atol=1e-12)
    np.testing.assert_allclose(matrix_to_pose(mid)[3:], [0, 0, np.pi / 4], atol=1e-12)


# ------------------------------------------------------------------------------------------------ camera


def test_projection_matches_opencv(rig: StereoRig) -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform([-30, -25, 150], [30, 25, 300], (200, 3))
    cam = rig.left
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    np.testing.assert_allclose(cam.project(pts), ref.reshape(-1, 2), atol=1e-9)


def test_undistortion_matches_opencv_and_inverts_distortion(rig: StereoRig) -> None:
    rng = np.random.default_rng(2)
    cam = rig.right
    px = rng.uniform([0, 0], [1279, 1023], (300, 2))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    ref = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.dist, None, None, criteria=crit).reshape(-1, 2)
    ours = cam.pixels_to_normalized(px)
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    np.testing.assert_allclose(cam.normalized_to_pixels(ours), px, atol=1e-8)


def test_contains_uses_pixel_centre_convention() -> None:
    cam = PinholeCamera(
        np.array([[1000.0, 0, 639.5], [0, 1000.0, 511.5], [0, 0, 1]]), np.zeros(5), (1280, 1024)
    )
    inside = cam.contains(np.array([[0, 0], [1279, 1023], [-0.5, -0.5], [-0.6, 10], [10, 1023.6]]))
    assert inside.tolist() == [True, True, True, False, False]


# ------------------------------------------------------------------------------------------------ stereo


def _points_in_view(
    rig: StereoRig, rng: np.random.Generator, n: int, working_distance_mm: float = 200.0
) -> np.ndarray:
    """Random points in the common field of view within +-20 % of the working distance."""
    out: list[np.ndarray] = []
    for _attempt in range(200):
        if len(out) >= n:
            break
        z = rng.uniform(0.8 * working_distance_mm, 1.2 * working_distance_mm, 4 * n)
        px = rng.uniform([100, 100], [1180, 924], (4 * n, 2))
        rays = rig.left.pixels_to_normalized(px)
        pts = np.column_stack([rays * z[:, None], z])
        pl, pr = rig.project(pts)
        in_right = transform_points(rig.cam2cam_r, pts)
        ok = rig.right.contains(pr, margin_px=20) & (in_right[:, 2] > 50)
        # A strong barrel model folds back beyond its monotonic radius: pixels beyond the lens's image
        # circle have no preimage, and points far outside the view land inside the image again. No lens
        # images there; keep only points that project and undistort consistently in both cameras.
        ok &= np.linalg.norm(pl - px, axis=1) < 1e-6
        true_normalized = in_right[:, :2] / in_right[:, 2:3]
        ok &= np.linalg.norm(rig.right.pixels_to_normalized(pr) - true_normalized, axis=1) < 1e-9
        out.extend(pts[ok])
    assert len(out) >= n, f"rig has too small a common field of view: {len(out)} of {n} points"
    return np.asarray(out[:n])


@settings(max_examples=60, deadline=None)
@given(rigs(), st.integers(0, 2**31 - 1))
def test_triangulation_recovers_points_exactly_without_noise(
    rig_and_distance: tuple[StereoRig, float], seed: int
) -> None:
    rig, working_distance_mm = rig_and_distance
    pts = _points_in_view(rig, np.random.default_rng(seed), 50, working_distance_mm)
    pl, pr = rig.project(pts)
    back = rig.triangulate(pl, pr)
    assert np.max(np.abs(back - pts)) < 1e-6
    assert np.max(rig.reprojection_error(back, pl, pr)) < 1e-6


@settings(max_examples=60, deadline=None)
@given(rigs(), st.integers(0, 2**31 - 1))
def test_true_correspondences_have_zero_epipolar_distance(
    rig_and_distance: tuple[StereoRig, float], seed: int
) -> None:
    rig, working_distance_mm = rig_and_distance
    pts = _points_in_view(rig, np.random.default_rng(seed), 50, working_distance_mm)
    pl, pr = rig.project(pts)
    assert np.max(rig.epipolar_distance(pl, pr, "right")) < 1e-7
    assert np.max(rig.epipolar_distance(pl, pr, "left")) < 1e-7


def test_epipolar_distance_measures_offset_across_the_line(rig: StereoRig) -> None:
    pts = _points_in_view(rig, np.random.default_rng(5), 20)
    pl, pr = rig.project(pts)
    lines = rig.epipolar_lines(pl, "left")
    shifted_ideal = rig.right.undistort_points(pr) + 2.5 * lines[:, :2]  # 2.5 px along the line normal
    shifted = rig.right.normalized_to_pixels(
        np.linalg.solve(rig.right.K, np.column_stack([shifted_ideal, np.ones(20)]).T).T[:, :2]
    )
    np.testing.assert_allclose(rig.epipolar_distance(pl, shifted, "right"), 2.5, atol=1e-6)


def test_fundamental_matches_opencv_from_correspondences(rig: StereoRig) -> None:
    pts = _points_in_view(rig, np.random.default_rng(6), 60)
    pl, pr = rig.project(pts)
    f_cv, _ = cv2.findFundamentalMat(
        rig.left.undistort_points(pl), rig.right.undistort_points(pr), cv2.FM_8POINT
    )
    f_cv = f_cv / np.linalg.norm(f_cv)
    f = rig.fundamental
    assert min(np.linalg.norm(f - f_cv), np.linalg.norm(f + f_cv)) < 1e-5


def test_triangulation_with_noise_matches_opencv(rig: StereoRig) -> None:
    rng = np.random.default_rng(7)
    pts = _points_in_view(rig, rng, 100)
    pl, pr = rig.project(pts)
    pl += rng.normal(0, 0.3, pl.shape)
    pr += rng.normal(0, 0.3, pr.shape)
    ours = rig.triangulate(pl, pr)
    m1, m2 = rig.projection_matrices()
    h = cv2.triangulatePoints(m1, m2, rig.left.undistort_points(pl).T, rig.right.undistort_points(pr).T)
    ref = (h[:3] / h[3]).T
    # Both are linear least squares on the same rows; they differ only in the homogeneous weighting.
    assert np.median(np.linalg.norm(ours - ref, axis=1)) < 0.01
    assert np.median(np.linalg.norm(ours - pts, axis=1)) < 0.2


def test_triangulate_rejects_unequal_point_counts(rig: StereoRig) -> None:
    with pytest.raises(ValueError, match="3 left points but 2 right"):
        rig.triangulate(np.zeros((3, 2)), np.zeros((2, 2)))


def test_make_transform_accepts_matrix_or_rotation_vector() -> None:
    a = make_transform([0.0, 0.0, np.pi / 2], [1, 2, 3])
    b = make_transform(a[:3, :3], [1, 2, 3])
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(transform_points(a, [[1, 0, 0]]), [[1, 3, 3]], atol=1e-12)


# --- the fast paths give the straightforward formulas' bits ------------------------------------------------


def _random_transform(rng: np.random.Generator) -> np.ndarray:
    return make_transform(rng.normal(0.0, 1.5, 3), rng.normal(0.0, 300.0, 3))


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal shape, dtype and bytes (so -0.0 differs from 0.0, and NaNs must match bit for bit)."""
    a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def test_transform_helpers_are_bit_identical_to_plain_numpy() -> None:
    rng = np.random.default_rng(20261213)
    for _ in range(300):
        a, b, c = (_random_transform(rng) for _ in range(3))
        pts = rng.normal(0.0, 200.0, (int(rng.integers(1, 40)), 3))
        ref_inv = np.eye(4)
        ref_inv[:3, :3] = a[:3, :3].T
        ref_inv[:3, 3] = -a[:3, :3].T @ a[:3, 3]
        assert _same_bits(invert(a), ref_inv)
        assert _same_bits(compose(a), np.eye(4) @ a)
        assert _same_bits(compose(a, b, c), ((np.eye(4) @ a) @ b) @ c)
        assert _same_bits(transform_points(a, pts), pts @ a[:3, :3].T + a[:3, 3])
        # other input types take the conversion path, to the same values
        assert _same_bits(invert(a.tolist()), ref_inv)
        assert _same_bits(compose(a.astype(np.float32), b), (np.eye(4) @ a.astype(np.float32)) @ b)
        assert _same_bits(transform_points(a.ravel(), pts.ravel().tolist()), transform_points(a, pts))
        assert _same_bits(transform_points(a, pts[0]), transform_points(a, pts[:1]))


def test_compose_and_invert_return_fresh_writable_arrays() -> None:
    a = make_transform([0.1, 0.2, 0.3], [1.0, 2.0, 3.0])
    for out in (compose(), compose(a), invert(a)):
        out[0, 3] += 1.0  # must not raise, nor change the identity the helpers start from
    assert _same_bits(compose(), np.eye(4))
    assert _same_bits(invert(np.eye(4)), np.eye(4))


def _plain_projection(cam: PinholeCamera, p: np.ndarray) -> np.ndarray:
    """The pinhole model with OpenCV distortion written out directly (reference for ``project``)."""
    k1, k2, p1, p2, k3 = cam.dist
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    k = cam.K
    return np.column_stack([k[0, 0] * xd + k[0, 1] * yd + k[0, 2], k[1, 1] * yd + k[1, 2]])


def test_project_is_bit_identical_to_the_plain_formula_and_the_two_step_path() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        k = np.array(
            [[rng.uniform(500, 4000), rng.normal(0, 2), rng.uniform(300, 900)], [0, 0, 0], [0, 0, 1]]
        )
        k[1, 1], k[1, 2] = k[0, 0] * rng.uniform(0.98, 1.02), rng.uniform(200, 700)
        cam = PinholeCamera(k, rng.normal(0.0, [0.2, 0.2, 1e-3, 1e-3, 0.05]))
        p = rng.normal(0.0, 60.0, (int(rng.integers(1, 50)), 3))
        p[:, 2] = rng.uniform(50.0, 400.0, len(p))
        ours = cam.project(p)
        assert _same_bits(ours, _plain_projection(cam, p))
        assert _same_bits(ours, cam.normalized_to_pixels(p[:, :2] / p[:, 2:3]))
    assert cam.project(np.zeros((0, 3))).shape == (0, 2)
