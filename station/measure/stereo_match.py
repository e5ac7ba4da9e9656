"""Stereo matching of two stripe images: epipolar crossings, triangulation, the laser plane, the stripe cloud.

Both cameras see the same 3D laser curve: a stripe point of one image corresponds to where the epipolar line
of that point crosses the stripe of the other image. The crossing is the intersection of the epipolar line
with a line fitted to the other image's centres near it, so no ordering of the centres is needed.

Speed: undistortion and projection go through OpenCV (checked against the geometry's own model), epipolar
matching looks only at the centres in a window around each line (:func:`near_line_pairs`), and the
distortion-free twin rig (:class:`IdealRig`) skips the identity distortion steps. Each fast path gives the
plain form's result to rounding, and the unit tests compare them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from station.geometry import FloatArray, PinholeCamera, StereoRig
from station.measure.stripe import StripeCurve, median_f64

# OpenCV's iterative undistortion, stopped when converged (or after 20 steps): on the lenses the station
# calibrates it agrees with the geometry's Newton solve to ~1e-12 px; each camera is checked once.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12)
_UNDISTORT_AGREE_PX = 1e-9
_FAST_UNDISTORT: dict[int, tuple[PinholeCamera, bool]] = {}


def _cv2_undistort(cam: PinholeCamera, pts: FloatArray) -> FloatArray:
    out = cv2.undistortPoints(
        pts.reshape(-1, 1, 2), cam.K, cam.dist, R=None, P=cam.K, criteria=_UNDISTORT_CRITERIA
    )
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def _fast_undistort_ok(cam: PinholeCamera) -> bool:
    """Whether OpenCV's loop solves this camera's distortion equation, over a grid reaching beyond the image
    edges: its answers, distorted again by the geometry's own model, must land on the grid points (the
    equation the Newton solve solves; distortion is smooth, so the grid covers the image)."""
    hit = _FAST_UNDISTORT.get(id(cam))
    if hit is not None and hit[0] is cam:
        return hit[1]
    w, h = cam.image_size_px
    gx, gy = np.meshgrid(np.linspace(-0.1 * w, 1.1 * w, 17), np.linspace(-0.1 * h, 1.1 * h, 17))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    with np.errstate(all="ignore"):
        und = _cv2_undistort(cam, grid)
        k = cam.K
        ny = (und[:, 1] - k[1, 2]) / k[1, 1]
        nx = (und[:, 0] - k[0, 2] - k[0, 1] * ny) / k[0, 0]
        diff = np.abs(cam.normalized_to_pixels(np.column_stack([nx, ny])) - grid)
    ok = bool(np.all(diff <= _UNDISTORT_AGREE_PX))
    if len(_FAST_UNDISTORT) > 16:
        _FAST_UNDISTORT.clear()
    _FAST_UNDISTORT[id(cam)] = (cam, ok)
    return ok


def undistort_px(cam: PinholeCamera, points_px: FloatArray) -> FloatArray:
    """``cam.undistort_points(points_px)`` (distorted -> ideal pixels) at a fraction of the cost.

    The geometry's Newton solve is ~30 array operations per step, a fixed cost that dominates for the few
    hundred stripe centres or ten key points the pipeline undistorts per image; OpenCV's loop runs in C.
    A camera on which the two disagree (checked once over the image) keeps the Newton solve.
    """
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0 or not np.any(cam.dist) or not _fast_undistort_ok(cam):
        return cam.undistort_points(pts)
    return _cv2_undistort(cam, pts)


def project_px(rig: StereoRig, points_cam_mm: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``rig.project(points)`` (left camera frame, mm -> distorted pixels in both images), by OpenCV's
    projection: the same distortion model in C instead of ~20 array operations per camera. A camera with a
    skewed ``K`` (which cv2.projectPoints ignores) keeps the geometry's projection."""
    p = np.asarray(points_cam_mm, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0 or rig.left.K[0, 1] != 0.0 or rig.right.K[0, 1] != 0.0:
        return rig.project(p)
    zero = np.zeros(3)
    out = []
    for cam, pts in ((rig.left, p), (rig.right, p @ rig.R.T + rig.T)):
        proj, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), zero, zero, cam.K, cam.dist)
        out.append(np.asarray(proj, dtype=np.float64).reshape(-1, 2))
    return out[0], out[1]


def _undistorted_to_pixels(rig: StereoRig, side: str, und_px: FloatArray) -> FloatArray:
    cam = rig.camera(side)
    k = cam.K
    ny = (und_px[:, 1] - k[1, 2]) / k[1, 1]
    nx = (und_px[:, 0] - k[0, 2] - k[0, 1] * ny) / k[0, 0]
    if len(und_px) == 0 or k[0, 1] != 0.0 or not np.all(np.isfinite(und_px)):
        return cam.normalized_to_pixels(np.column_stack([nx, ny]))
    # the distortion model in C (cv2.projectPoints of the rays (x, y, 1); it has no skew term)
    rays = np.column_stack([nx, ny, np.ones(len(nx))]).reshape(-1, 1, 3)
    proj, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k, cam.dist)
    return np.asarray(proj, dtype=np.float64).reshape(-1, 2)


class IdealRig(StereoRig):
    """A distortion-free rig (:func:`ideal_rig`) whose pixel operations skip the distortion model.

    With zero distortion, undistorting is the identity and projecting is ``K``: the epipolar lines,
    triangulation and projection below are the :class:`StereoRig` ones without the round trips through
    normalised coordinates, and with the fundamental matrix computed once.
    """

    def __post_init__(self) -> None:
        super().__post_init__()
        if np.any(self.left.dist) or np.any(self.right.dist):
            raise ValueError("IdealRig: both cameras must be distortion-free")
        f = StereoRig.fundamental.fget(self)  # type: ignore[attr-defined]
        m1, m2 = self.projection_matrices()
        m = np.stack([m1, m1, m2, m2])  # the rows of eq. (5): (u m3 - m1), (v m3 - m2) per view
        rows = np.arange(4) % 2
        object.__setattr__(self, "_f", f)
        object.__setattr__(self, "_m3", m[:, 2, :])  # 4 x 4
        object.__setattr__(self, "_mrow", m[np.arange(4), rows, :])  # 4 x 4

    @property
    def fundamental(self) -> FloatArray:
        out: FloatArray = self._f  # type: ignore[attr-defined]
        return out

    def epipolar_lines(self, pts_px: ArrayLike, from_side: str = "left") -> FloatArray:
        self.camera(from_side)  # validates the side
        p = np.asarray(pts_px, dtype=np.float64).reshape(-1, 2)
        f = self._f if from_side == "left" else self._f.T  # type: ignore[attr-defined]
        lines = p @ f[:, :2].T + f[:, 2]
        out: FloatArray = lines / np.sqrt(lines[:, 0:1] ** 2 + lines[:, 1:2] ** 2)
        return out

    def triangulate(self, pts_left_px: ArrayLike, pts_right_px: ArrayLike) -> FloatArray:
        ul = np.asarray(pts_left_px, dtype=np.float64).reshape(-1, 2)
        ur = np.asarray(pts_right_px, dtype=np.float64).reshape(-1, 2)
        if len(ul) != len(ur):
            raise ValueError(f"triangulate: {len(ul)} left points but {len(ur)} right points")
        c = np.concatenate([ul, ur], axis=1)  # n x 4: u_l, v_l, u_r, v_r
        m3, mrow = self._m3, self._mrow  # type: ignore[attr-defined]
        a = c[:, :, None] * m3[None, :, :3] - mrow[None, :, :3]  # n x 4 x 3
        b = mrow[None, :, 3] - c * m3[None, :, 3]  # n x 4
        ata = a.transpose(0, 2, 1) @ a
        atb = np.einsum("nij,ni->nj", a, b)
        return _solve_sym3(ata, atb)

    def project(self, points_cam_mm: ArrayLike) -> tuple[FloatArray, FloatArray]:
        p = np.asarray(points_cam_mm, dtype=np.float64).reshape(-1, 3)
        pr = p @ self.R.T + self.T
        return _pinhole(self.left.K, p), _pinhole(self.right.K, pr)

    def rays_to_plane(
        self, pts_px: FloatArray, side: str, origin: FloatArray, normal: FloatArray
    ) -> FloatArray:
        """:func:`ray_plane_points` for this rig's (undistorted) pixels: the same intersection, with the
        ray directions left unnormalised (the length cancels in the intersection)."""
        k = self.camera(side).K
        p = np.asarray(pts_px, dtype=np.float64).reshape(-1, 2)
        yn = (p[:, 1] - k[1, 2]) / k[1, 1]
        xn = (p[:, 0] - k[0, 2] - k[0, 1] * yn) / k[0, 0]
        if side == "left":
            centre = np.zeros(3)
            dirs = np.column_stack([xn, yn, np.ones(len(p))])
        else:
            r_t = self.R.T
            centre = -r_t @ self.T
            dirs = np.column_stack([xn, yn, np.ones(len(p))]) @ r_t.T
        return _plane_hits(centre, dirs, origin, normal)


def _solve_sym3(m: FloatArray, v: FloatArray) -> FloatArray:
    """Solve n symmetric 3 x 3 systems m x = v (upper triangles read) by their adjugates: ~25 array
    operations for all of them instead of a LAPACK call per system; a singular one goes to LAPACK, which
    says so."""
    a00, a01, a02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    a11, a12, a22 = m[:, 1, 1], m[:, 1, 2], m[:, 2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    if not np.all(np.isfinite(det) & (det != 0.0)):
        return np.asarray(np.linalg.solve(m, v[..., None])[..., 0], dtype=np.float64)
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
    out: FloatArray = np.column_stack(
        [
            (c00 * v0 + c01 * v1 + c02 * v2) / det,
            (c01 * v0 + c11 * v1 + c12 * v2) / det,
            (c02 * v0 + c12 * v1 + c22 * v2) / det,
        ]
    )
    return out


def _pinhole(k: FloatArray, p: FloatArray) -> FloatArray:
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    return np.column_stack([k[0, 0] * x + k[0, 1] * y + k[0, 2], k[1, 1] * y + k[1, 2]])


_IDEAL: dict[int, tuple[StereoRig, IdealRig]] = {}


def ideal_rig(rig: StereoRig) -> IdealRig:
    """The rig's distortion-free twin: same K, R, T, zero distortion, for undistorted pixel coordinates.

    Matching runs in undistorted pixels; undistorting every stripe centre once and then using this twin for
    epipolar lines, triangulation, rays and projection avoids the iterative undistortion at every step.
    """
    hit = _IDEAL.get(id(rig))
    if hit is not None and hit[0] is rig:
        return hit[1]
    twin = IdealRig(
        PinholeCamera(rig.left.K, np.zeros(5), rig.left.image_size_px),
        PinholeCamera(rig.right.K, np.zeros(5), rig.right.image_size_px),
        rig.R,
        rig.T,
    )
    if len(_IDEAL) > 16:
        _IDEAL.clear()
    _IDEAL[id(rig)] = (rig, twin)
    return twin


def near_line_pairs(
    lines: FloatArray, pts: FloatArray, radius_px: float
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float32]]:
    """Every (line, point) pair closer than ``radius_px``: (line index, point index, float32 signed
    distance), grouped by line (ascending), as ``np.nonzero`` of the dense n x m distance matrix finds them.

    Epipolar lines through a small region are nearly parallel, so with the points sorted by their offset
    along one line's normal, each line only needs the few points in a window of that offset: the distance
    to line i differs from the offset by at most |n_i - n_ref| times the points' reach.
    """
    n, m = len(lines), len(pts)
    normals = lines[:, :2]
    if n * m > 4096:
        ref, centre = normals[n // 2], pts[m // 2]
        rel = pts - centre
        dev = normals - ref
        reach = math.sqrt(float(np.max(np.einsum("ij,ij->i", rel, rel))))
        tilt = math.sqrt(float(np.max(np.einsum("ij,ij->i", dev, dev))))
        slack = (tilt * reach + radius_px) * (1.0 + 1e-6) + 1e-3  # rounding and float32 stay inside
        if math.isfinite(slack):
            offset = rel @ ref
            order = np.argsort(offset)
            sorted_offset = offset[order]
            centre_off = normals @ centre + lines[:, 2]  # the line's own offset, negated
            lo = np.searchsorted(sorted_offset, -slack - centre_off, side="left")
            counts = np.searchsorted(sorted_offset, slack - centre_off, side="right") - lo
            total = int(counts.sum())
            if total <= n * m // 4:
                rows = np.repeat(np.arange(n, dtype=np.int64), counts)
                cols = order[np.repeat(lo - (np.cumsum(counts) - counts), counts) + np.arange(total)]
                line_x, line_y, line_c = np.ascontiguousarray(lines.T)
                pts_x, pts_y = np.ascontiguousarray(pts.T)
                d64 = line_x[rows] * pts_x[cols] + line_y[rows] * pts_y[cols] + line_c[rows]
                d = d64.astype(np.float32)
                keep = np.abs(d) < radius_px
                return rows[keep], cols[keep].astype(np.int64), d[keep]
    d_all = (normals @ pts.T + lines[:, 2:3]).astype(np.float32)  # n x m (px)
    r_all, c_all = np.nonzero(np.abs(d_all) < radius_px)
    return r_all.astype(np.int64), c_all.astype(np.int64), d_all[r_all, c_all]


def crossings_undistorted(
    ideal: StereoRig,
    src_und: FloatArray,
    from_side: str,
    und: FloatArray,
    *,
    prior_und: FloatArray | None = None,
    radius_px: float = 1.5,
    prior_radius_px: float = 4.0,
    cluster_px: float = 5.0,
) -> tuple[FloatArray, NDArray[np.int64]]:
    """:func:`epipolar_crossings` on undistorted pixels: ``src_und`` in ``from_side``, centres ``und`` in the
    other image, all through the distortion-free ``ideal`` rig. Returns undistorted crossings."""
    n = len(src_und)
    if n == 0 or len(und) < 2:
        return np.full((n, 2), np.nan), np.zeros(n, dtype=np.int64)
    pairs = _crossing_pairs(ideal, src_und, from_side, und, prior_und, radius_px, prior_radius_px)
    return _crossings_from_pairs(*pairs, radius_px, cluster_px)


def crossings_both_ways(
    ideal: StereoRig, und_l: FloatArray, und_r: FloatArray, *, radius_px: float = 1.5, cluster_px: float = 5.0
) -> tuple[tuple[FloatArray, NDArray[np.int64]], tuple[FloatArray, NDArray[np.int64]]]:
    """(``crossings_undistorted(und_l -> right)``, ``crossings_undistorted(und_r -> left)``): the same
    results, the per-line arithmetic of both directions done in one pass."""
    if min(len(und_l), len(und_r)) < 2:
        return (
            crossings_undistorted(ideal, und_l, "left", und_r, radius_px=radius_px, cluster_px=cluster_px),
            crossings_undistorted(ideal, und_r, "right", und_l, radius_px=radius_px, cluster_px=cluster_px),
        )
    lines_a, rows_a, wv_a, ux_a, uy_a = _crossing_pairs(ideal, und_l, "left", und_r, None, radius_px, 0.0)
    lines_b, rows_b, wv_b, ux_b, uy_b = _crossing_pairs(ideal, und_r, "right", und_l, None, radius_px, 0.0)
    n_a = len(lines_a)
    out, counts = _crossings_from_pairs(
        np.vstack([lines_a, lines_b]),
        np.concatenate([rows_a, rows_b + n_a]),
        np.concatenate([wv_a, wv_b]),
        np.concatenate([ux_a, ux_b]),
        np.concatenate([uy_a, uy_b]),
        radius_px,
        cluster_px,
    )
    return (out[:n_a], counts[:n_a]), (out[n_a:], counts[n_a:])


def _crossing_pairs(
    ideal: StereoRig,
    src_und: FloatArray,
    from_side: str,
    und: FloatArray,
    prior_und: FloatArray | None,
    radius_px: float,
    prior_radius_px: float,
) -> tuple[FloatArray, NDArray[np.int64], FloatArray, FloatArray, FloatArray]:
    """The epipolar lines of ``src_und`` and the centres near each: (lines, line index, weight, u, v)."""
    lines = ideal.epipolar_lines(src_und, from_side)  # n x 3, unit normals
    # Signed distances of the centres to the lines, kept sparse: only centres within radius_px count.
    rows, cols, d = near_line_pairs(lines, und, radius_px)
    wv = 1.0 - np.abs(d).astype(np.float64) / radius_px
    if prior_und is not None:
        near = np.sum((und[cols] - prior_und[rows]) ** 2, axis=1) <= prior_radius_px**2
        rows, cols, wv = rows[near], cols[near], wv[near]
    return lines, rows, wv, und[cols, 0], und[cols, 1]


def _crossings_from_pairs(
    lines: FloatArray,
    rows: NDArray[np.int64],
    wv: FloatArray,
    ux: FloatArray,
    uy: FloatArray,
    radius_px: float,
    cluster_px: float,
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Each line's crossing with the line fitted to its centres (``rows`` grouped by line): (crossings,
    counts) as :func:`crossings_undistorted` returns them."""
    n = len(lines)
    # the weighted moments of each line's centres: one grouped sum over the (sorted) line indices
    terms = np.empty((len(rows), 6))
    terms[:, 0] = wv
    terms[:, 1] = wv * ux
    terms[:, 2] = wv * uy
    terms[:, 3] = terms[:, 1] * ux
    terms[:, 4] = terms[:, 2] * uy
    terms[:, 5] = terms[:, 1] * uy
    sums = np.zeros((n, 6))
    support = np.zeros(n, dtype=np.int64)
    if len(rows):
        starts = np.flatnonzero(np.concatenate([[True], rows[1:] != rows[:-1]]))
        sums[rows[starts]] = np.add.reduceat(terms, starts, axis=0)
        support[rows[starts]] = np.diff(np.append(starts, len(rows)))
    total = sums[:, 0]
    has = total > 0
    safe = np.where(has, total, 1.0)
    mx = sums[:, 1] / safe
    my = sums[:, 2] / safe
    sxx = sums[:, 3] / safe - mx * mx
    syy = sums[:, 4] / safe - my * my
    sxy = sums[:, 5] / safe - mx * my
    # the spread of the centres along the epipolar line tells one crossing from two
    along_x, along_y = -lines[:, 1], lines[:, 0]
    var_along = sxx * along_x**2 + 2 * sxy * along_x * along_y + syy * along_y**2
    single = var_along <= (cluster_px / 2.0) ** 2
    # principal axis of the local centres = the stripe's tangent
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    tx, ty = np.cos(theta), np.sin(theta)
    dot = lines[:, 0] * tx + lines[:, 1] * ty
    well = np.abs(dot) > 0.2  # the epipolar line must cut the stripe at more than ~12 degrees
    tau = -(lines[:, 0] * mx + lines[:, 1] * my + lines[:, 2]) / np.where(well, dot, 1.0)
    enough = support >= 2
    good = has & enough & single & well & (np.abs(tau) <= 2.0 * radius_px + 2.0)
    counts = np.where(good, 1, np.where(has & enough & ~single, 2, 0)).astype(np.int64)
    # the crossings where good, NaN elsewhere, filled in place
    out = np.empty((n, 2))
    out[:, 0] = mx + tau * tx
    out[:, 1] = my + tau * ty
    out[~good] = np.nan
    return out, counts


def epipolar_crossings(
    rig: StereoRig,
    points_px: FloatArray,
    from_side: str,
    other: StripeCurve,
    *,
    prior_px: FloatArray | None = None,
    radius_px: float = 1.5,
    prior_radius_px: float = 4.0,
    cluster_px: float = 5.0,
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Where each point's epipolar line crosses the other image's stripe (distorted pixels there).

    The other image's centres within ``radius_px`` of the line are fitted by a line (weighted principal
    axis) and intersected with the epipolar line, in undistorted pixels. Returns (crossings, counts):
    ``counts`` 0 means no crossing (row NaN), 2 an ambiguous one (centres near the line spread over more
    than ``cluster_px`` along it: the line meets the stripe twice; row NaN) unless ``prior_px`` (a predicted
    position, e.g. from the laser plane) selects the centres within ``prior_radius_px`` of it.
    """
    other_side = "right" if from_side == "left" else "left"
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0 or len(other) < 2:
        return np.full((len(pts), 2), np.nan), np.zeros(len(pts), dtype=np.int64)
    cam_other = rig.camera(other_side)
    hits, counts = crossings_undistorted(
        ideal_rig(rig),
        undistort_px(rig.camera(from_side), pts),
        from_side,
        undistort_px(cam_other, other.points_px),
        prior_und=None if prior_px is None else undistort_px(cam_other, prior_px),
        radius_px=radius_px,
        prior_radius_px=prior_radius_px,
        cluster_px=cluster_px,
    )
    good = counts == 1
    if np.any(good):
        hits[good] = _undistorted_to_pixels(rig, other_side, hits[good])
    return hits, counts


@dataclass
class StripeCloud:
    """Triangulated stripe points (left camera frame, mm) with where they came from.

    ``from_left`` marks points seeded by a left stripe centre, the others were seeded on the right;
    ``monocular`` marks points placed by intersecting one camera's ray with the laser plane: where the stripe
    runs along the epipolar lines and stereo is ill-conditioned (verified by a stripe centre in the other
    image at its projection), or where one camera's stripe goes on after the other's stopped (verified by
    continuity with that camera's own placed stripe). ``coverage_left`` / ``coverage_right``: the fraction
    of each image's centres that ended up as a point.
    """

    points_mm: FloatArray
    left_px: FloatArray
    right_px: FloatArray
    from_left: NDArray[np.bool_]
    monocular: NDArray[np.bool_]
    plane_origin_mm: FloatArray | None
    plane_normal: FloatArray | None
    plane_sigma_mm: float
    coverage_left: float
    coverage_right: float
    # per point: where its camera's run of stripe ends, on the laser plane (mm), when the point is the last
    # placed one of a run with a sub-pixel end (StripeCurve.run_end_px); NaN elsewhere
    run_end_mm: FloatArray | None = None


def empty_cloud() -> StripeCloud:
    z2, zb = np.zeros((0, 2)), np.zeros(0, dtype=bool)
    return StripeCloud(np.zeros((0, 3)), z2, z2, zb, zb, None, None, 0.0, 0.0, 0.0)


def ray_plane_points(
    rig: StereoRig, pts_px: FloatArray, side: str, origin: FloatArray, normal: FloatArray
) -> FloatArray:
    """Where the viewing rays of ``side``'s pixels meet the plane (left camera frame, mm).

    ``rig`` may be the distortion-free twin (:func:`ideal_rig`) with undistorted pixels.
    """
    if isinstance(rig, IdealRig):
        return rig.rays_to_plane(pts_px, side, origin, normal)
    rays = rig.camera(side).rays(pts_px)
    if side == "left":
        centre = np.zeros(3)
        dirs = rays
    else:
        r_t = rig.R.T
        centre = -r_t @ rig.T
        dirs = rays @ r_t.T
    return _plane_hits(centre, dirs, origin, normal)


def _plane_hits(centre: FloatArray, dirs: FloatArray, origin: FloatArray, normal: FloatArray) -> FloatArray:
    """Where the rays from ``centre`` along ``dirs`` meet the plane (near-parallel rays kept finite)."""
    denom = dirs @ normal
    denom = np.where(np.abs(denom) < 1e-9, 1e-9, denom)
    t = ((origin - centre) @ normal) / denom
    out: FloatArray = centre[None, :] + t[:, None] * dirs
    return out


NEAREST_BRUTE_MAX = 4096  # point pairs up to which all distances are cheaper than a k-d tree


def _nearest_px(a: FloatArray, b: FloatArray) -> FloatArray:
    """For each point of a, the distance to the nearest point of b (px).

    A k-d tree above NEAREST_BRUTE_MAX pairs: a stripe left unmatched over its whole length gives 1,100 x
    1,200 points, where all the distances took 34-42 ms; the tree gives the same values in under 1 ms.
    """
    if len(b) == 0 or len(a) == 0:
        return np.full(len(a), np.inf)
    if len(a) * len(b) > NEAREST_BRUTE_MAX:
        from scipy.spatial import cKDTree

        tree_out: FloatArray = np.asarray(cKDTree(b).query(a, k=1)[0], dtype=np.float64)
        return tree_out
    d2 = (a[:, None, 0] - b[None, :, 0]) ** 2 + (a[:, None, 1] - b[None, :, 1]) ** 2
    out: FloatArray = np.sqrt(d2.min(axis=1))
    return out


def _grow_links(seed: NDArray[np.bool_], adjacent: NDArray[np.bool_], steps: int) -> NDArray[np.bool_]:
    """The nodes within ``steps`` links of the ``seed`` nodes (``adjacent``: k x k), breadth first over the
    few candidates in plain Python."""
    neighbours: list[list[int]] = [[] for _ in range(len(adjacent))]
    for i, j in zip(*(idx.tolist() for idx in np.nonzero(adjacent)), strict=True):
        neighbours[i].append(j)
    linked = seed.copy()
    frontier = np.flatnonzero(seed).tolist()
    for _ in range(steps):
        grown = []
        for i in frontier:
            for j in neighbours[i]:
                if not linked[j]:
                    linked[j] = True
                    grown.append(j)
        if not grown:
            break
        frontier = grown
    return linked


def _own_run_continuations(
    ideal: StereoRig,
    side: str,
    und: FloatArray,
    accepted: NDArray[np.bool_],
    pts_mm: FloatArray,
    origin: FloatArray,
    normal: FloatArray,
    tol_mm: float,
    *,
    link_px: float = 1.6,
    reach_px: float = 6.0,
    neighbours: int = 8,
    on_plane_mm: FloatArray | None = None,
) -> tuple[NDArray[np.int64], FloatArray]:
    """One camera's centres that continue its own accepted stripe, placed on the laser plane along their rays.

    Stereo needs the stripe in both images, so where one camera loses it first (the bead hides the substrate
    next to a toe from it, or the speckle of the frame ends its run a pixel or two earlier) the stereo stripe
    stops where the later of the two cameras stops. A centre not yet placed is added when it is linked to
    the camera's accepted centres through its own centres (each within ``link_px`` of the next, at most
    ``reach_px`` from an accepted one), and its ray meets the laser plane within ``tol_mm`` of the straight
    line through the ``neighbours`` nearest accepted points of the same camera, beyond their span.
    ``on_plane_mm`` (per centre of ``und``: where its ray meets the plane, as :func:`ray_plane_points` gives
    it), when the caller has it, saves computing the candidates' again. Returns (indices into ``und``,
    points mm).
    """
    none = (np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
    acc_idx = np.nonzero(accepted)[0]
    cand = np.nonzero(~accepted)[0]
    if len(acc_idx) < neighbours or len(cand) == 0:
        return none
    # squared distances, candidates x placed centres (float32: a few hundred x a few hundred)
    und32 = und.astype(np.float32)
    cand32, acc32 = und32[cand], und32[acc_idx]
    dx = cand32[:, 0:1] - acc32[None, :, 0]
    dy = cand32[:, 1:2] - acc32[None, :, 1]
    d_ca = np.min(dx**2 + dy**2, axis=1)
    keep = d_ca <= reach_px**2
    cand, d_ca = cand[keep], d_ca[keep]
    if len(cand) == 0:
        return none
    # linked through the camera's own centres: grow from the placed ones, one link at a time
    cand_x, cand_y = np.ascontiguousarray(und[cand].T)
    d_cc = (cand_x[:, None] - cand_x[None, :]) ** 2 + (cand_y[:, None] - cand_y[None, :]) ** 2 <= link_px**2
    linked = _grow_links(d_ca <= link_px**2, d_cc, int(np.ceil(reach_px / 0.5)))
    cand = cand[linked]
    if len(cand) == 0:
        return none
    if on_plane_mm is None:
        placed = ray_plane_points(ideal, und[cand], side, origin, normal)
    else:
        placed = on_plane_mm[cand]
    acc_pts = pts_mm[acc_idx]
    # squared distances, placed x accepted, one coordinate at a time (rows of the accepted points' length,
    # not a k x n x 3 array with its short inner loops); squared: the same nearest neighbours
    acc_x, acc_y, acc_z = np.ascontiguousarray(acc_pts.T)
    dx3 = placed[:, 0:1] - acc_x[None, :]
    dy3 = placed[:, 1:2] - acc_y[None, :]
    dz3 = placed[:, 2:3] - acc_z[None, :]
    dist2 = dx3 * dx3 + dy3 * dy3 + dz3 * dz3
    near = acc_pts[np.argpartition(dist2, neighbours - 1, axis=1)[:, :neighbours]]  # k x neighbours x 3
    centre = near.mean(axis=1)
    spread = near - centre[:, None, :]
    # the principal axis: the top eigenvector of the 3 x 3 scatter (the first right singular vector of the
    # spread, at half the cost of the SVD; its sign does not matter below)
    direction = np.linalg.eigh(spread.transpose(0, 2, 1) @ spread)[1][:, :, -1]
    rel = placed - centre
    along = np.einsum("kj,kj->k", rel, direction)
    off = np.linalg.norm(rel - along[:, None] * direction, axis=1)
    span = np.einsum("knj,kj->kn", spread, direction)
    beyond = (along > span.max(axis=1)) | (along < span.min(axis=1))
    ok = (off <= tol_mm) & beyond
    return cand[ok], placed[ok]


def _consistent_with_other(
    proj_px: FloatArray,
    other_und: FloatArray,
    other_normals: FloatArray,
    agree_px: float,
    *,
    near_px: float = 2.5,
    line_px: float = 0.7,
) -> NDArray[np.bool_]:
    """Whether single-camera points are consistent with the other image at their projections (undistorted).

    The projection must lie within the other image's stripe (between its first and last centres along the
    stripe): past its end the other image was not searched, which says nothing. There, a point the other
    camera cannot see (the bead hides it, or the stripe is too dark there) images where the other camera
    sees no stripe: its ray to the point crosses the laser plane only at the point, so whatever hides it is
    not lit. A point is therefore consistent when the other image has a centre within ``agree_px`` (it sees
    it), or no centre within ``near_px``, or a centre within ``near_px`` whose own stripe runs through the
    projection (within ``line_px`` across it: the other image's run stops just short of the point). Centres
    nearby that all pass beside the projection (another stripe) contradict the point.
    """
    if len(other_und) < 2 or len(proj_px) == 0:
        return np.zeros(len(proj_px), dtype=bool)
    lo, hi = other_und.min(axis=0), other_und.max(axis=0)
    axis = int(np.argmax(hi - lo))
    out = (proj_px[:, axis] > lo[axis] + 1.0) & (proj_px[:, axis] < hi[axis] - 1.0)
    # n x m, one coordinate at a time
    other_x, other_y = np.ascontiguousarray(other_und.T)
    ox = proj_px[:, 0:1] - other_x[None, :]
    oy = proj_px[:, 1:2] - other_y[None, :]
    dist = np.sqrt(ox * ox + oy * oy)
    seen = dist.min(axis=1) <= agree_px
    across = np.abs(ox * other_normals[None, :, 0] + oy * other_normals[None, :, 1])
    near = dist <= near_px
    along = np.any(near & (across <= line_px), axis=1)
    return out & (seen | ~np.any(near, axis=1) | along)


def _ends_to_move(
    curve: StripeCurve,
    placed: NDArray[np.bool_],
    *,
    reach_px: float = 3.0,
    across_px: float = 1.0,
    stand_in_px: float = 2.0,
) -> tuple[NDArray[np.int64], FloatArray]:
    """Which placed centres of one camera move to a sub-pixel run end, and where (distorted pixels).

    For every run end of the curve (``StripeCurve.run_end_px``), the outermost placed centre of the run (not
    past its last centre) within ``reach_px`` of the end and within ``across_px`` of its line goes to the
    end along the line. It is the last centre itself where that was placed; where the matching refused it
    (a dim centre next to the bead, pulled across the stripe by the corner it sits in, fails the
    continuation's line test), the last placed one before it stands in, so the run still ends at its edge.
    """
    none = (np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
    ends = curve.run_end_px
    if ends is None or len(ends) != len(curve):
        return none
    has = np.nonzero(np.all(np.isfinite(ends), axis=1))[0]
    cand = np.nonzero(placed)[0]
    if len(has) == 0 or len(cand) == 0:
        return none
    end_px, t_out = ends[has, :2], ends[has, 2:]
    # ends x placed, one coordinate at a time
    cand_x, cand_y = np.ascontiguousarray(curve.points_px[cand].T)
    tx, ty = t_out[:, 0:1], t_out[:, 1:2]
    rx = cand_x[None, :] - end_px[:, 0:1]
    ry = cand_y[None, :] - end_px[:, 1:2]
    along = rx * tx + ry * ty
    across = np.abs(rx * -ty + ry * tx)
    # not past the run's own last centre (a centre ahead of it belongs to the next run)
    own_rel = curve.points_px[has] - end_px
    own = own_rel[:, 0] * t_out[:, 0] + own_rel[:, 1] * t_out[:, 1]
    near = (np.hypot(rx, ry) <= reach_px) & (across <= across_px) & (along <= own[:, None] + 0.5)
    ok = np.any(near, axis=1)
    if not np.any(ok):
        return none
    pick = np.argmax(np.where(near, along, -np.inf), axis=1)[ok]
    which = cand[pick]
    shift = -along[ok, pick]
    # a stand-in (the run's last centre was refused) moves at most stand_in_px: a refused end of more is
    # the bead's glow or a junction beside the stripe, which the matching refused rightly
    keep = (which == has[ok]) | (np.abs(shift) <= stand_in_px)
    which, shift, t_ok = which[keep], shift[keep], t_out[ok][keep]
    if which.size == 0:
        return none
    # the moved centre keeps its place across the stripe and takes the end's place along it
    target = curve.points_px[which] + shift[:, None] * t_ok
    # np.unique(which, return_index=True) (each centre once, at its first entry), without its overhead
    order = np.argsort(which, kind="stable")
    srt = which[order]
    first = order[np.concatenate([[True], srt[1:] != srt[:-1]])]
    return which[first].astype(np.int64), target[first]


def triangulate_stripes(
    rig: StereoRig,
    left: StripeCurve,
    right: StripeCurve,
    *,
    plane_tol_mm: float = 0.08,
    agree_px: float = 1.5,
    monocular: bool = True,
    mono_agree_px: float = 0.7,
    continue_runs: bool = True,
    run_ends_mm: bool = True,
) -> StripeCloud:
    """Stereo-match two stripes along their epipolar lines, triangulate, and complete them by the laser plane.

    1. Unambiguous crossings (both directions) are triangulated and fix the laser plane (trimmed fit).
    2. Ambiguous crossings are re-matched with the crossing nearest to the plane's prediction.
    3. A stereo point is kept when it lies within 4 sigma of the plane (at most ``plane_tol_mm``) and its
       crossing agrees with the plane's prediction within ``agree_px`` (glints, secondary reflections and
       crossings along a stripe that runs with the epipolar line fail one of the two).
    4. With ``monocular``, every remaining centre is placed on the plane along its own ray, if the other
       image has a stripe centre within ``mono_agree_px`` of where that point projects.
    5. With ``continue_runs``, a camera's centres that continue its own placed stripe beyond where the other
       camera lost it (occlusion by the bead next to a toe, or a run that the other image's speckle ended
       earlier) are placed on the plane along their rays, when they stay on the line of that stripe and the
       other image does not contradict them (:func:`_own_run_continuations`, :func:`_consistent_with_other`).

    All of it runs in undistorted pixels: each image's centres are undistorted once.
    """
    from station.measure.toes import fit_plane  # toes -> bead only; imported here to keep layers flat

    if len(left) < 2 or len(right) < 2:
        return empty_cloud()
    ideal = ideal_rig(rig)
    und_l = undistort_px(rig.left, left.points_px)
    und_r = undistort_px(rig.right, right.points_px)
    n_left = len(left)
    (hits_r, n_l), (hits_l, n_r) = crossings_both_ways(ideal, und_l, und_r)
    ul = np.vstack([und_l, hits_l])
    ur = np.vstack([hits_r, und_r])
    counts = np.concatenate([n_l, n_r])
    from_left = np.arange(len(ul)) < n_left
    ok = counts == 1
    if np.count_nonzero(ok) < 3:
        return empty_cloud()
    pts = np.full((len(ul), 3), np.nan)
    pts[ok] = ideal.triangulate(ul[ok], ur[ok])
    origin, normal, inl = fit_plane(pts[ok], plane_tol_mm)
    dist_inl = np.abs((pts[ok][inl] - origin) @ normal)
    sigma = float(1.4826 * median_f64(dist_inl)) if len(dist_inl) else plane_tol_mm
    tol = min(max(4.0 * sigma, 0.01), float(plane_tol_mm))  # np.clip of one value
    # 1b. the plane's prediction of every centre's partner (ray -> plane -> other camera)
    seed_und = np.where(from_left[:, None], ul, ur)
    plane_pts = np.vstack(
        [
            ray_plane_points(ideal, seed_und[:n_left], "left", origin, normal),
            ray_plane_points(ideal, seed_und[n_left:], "right", origin, normal),
        ]
    )
    pred_l, pred_r = ideal.project(plane_pts)
    # 2. ambiguous crossings, with the plane's prediction as the prior
    for side, amb, base in (("left", np.nonzero(n_l > 1)[0], 0), ("right", np.nonzero(n_r > 1)[0], n_left)):
        if len(amb) == 0:
            continue
        idx = base + amb
        src, other_und = (und_l, und_r) if side == "left" else (und_r, und_l)
        prior = pred_r[idx] if side == "left" else pred_l[idx]
        hits, found = crossings_undistorted(ideal, src[amb], side, other_und, prior_und=prior)
        if side == "left":
            ur[idx] = hits
        else:
            ul[idx] = hits
        fix = idx[found == 1]
        counts[fix] = 1
        if len(fix):
            pts[fix] = ideal.triangulate(ul[fix], ur[fix])
    # 3. keep the stereo points that agree with the plane
    keep = counts == 1
    partner = np.where(from_left[:, None], ur, ul)
    predicted = np.where(from_left[:, None], pred_r, pred_l)
    with np.errstate(invalid="ignore"):
        keep &= np.all(np.isfinite(pts), axis=1)
        keep &= np.abs((pts - origin) @ normal) <= tol
        miss = partner - predicted
        keep &= np.sqrt(miss[:, 0] * miss[:, 0] + miss[:, 1] * miss[:, 1]) <= agree_px
    mono = np.zeros(len(ul), dtype=bool)
    if monocular:
        # 4. the rest along their own rays, verified in the other image
        rest_l = np.nonzero(~keep & from_left)[0]
        rest_r = np.nonzero(~keep & ~from_left)[0]
        if len(rest_l):
            idx = rest_l[_nearest_px(pred_r[rest_l], und_r) <= mono_agree_px]
            pts[idx], ur[idx], mono[idx] = plane_pts[idx], pred_r[idx], True
        if len(rest_r):
            idx = rest_r[_nearest_px(pred_l[rest_r], und_l) <= mono_agree_px]
            pts[idx], ul[idx], mono[idx] = plane_pts[idx], pred_l[idx], True
    final = keep | mono
    if continue_runs:
        # 5. single-camera points that continue a camera's own stripe past where the other camera lost it
        for side, lo_i, hi_i, und_s in (("left", 0, n_left, und_l), ("right", n_left, len(ul), und_r)):
            add, add_pts = _own_run_continuations(
                ideal,
                side,
                und_s,
                final[lo_i:hi_i],
                pts[lo_i:hi_i],
                origin,
                normal,
                tol,
                on_plane_mm=plane_pts[lo_i:hi_i],  # each centre's ray on the plane, from step 1b
            )
            if len(add):
                proj_l, proj_r = ideal.project(add_pts)
                # the other camera must not see the stripe near, but off, where the point would image
                other, other_und = (right, und_r) if side == "left" else (left, und_l)
                clear = _consistent_with_other(
                    proj_r if side == "left" else proj_l, other_und, other.normal_px, mono_agree_px
                )
                add, add_pts, proj_l, proj_r = add[clear], add_pts[clear], proj_l[clear], proj_r[clear]
            if len(add):
                idx = lo_i + add
                pts[idx] = add_pts
                if side == "left":
                    ur[idx] = proj_r
                else:
                    ul[idx] = proj_l
                mono[idx] = True
                final[idx] = True
    end_mm = np.full((len(ul), 3), np.nan)
    if run_ends_mm:
        for side, lo_i, hi_i, curve in (("left", 0, n_left, left), ("right", n_left, len(ul), right)):
            moved, end_px = _ends_to_move(curve, final[lo_i:hi_i])
            if len(moved) == 0:
                continue
            end_und = undistort_px(rig.camera(side), end_px)
            end_mm[lo_i + moved] = ray_plane_points(ideal, end_und, side, origin, normal)
    return StripeCloud(
        pts[final],
        _undistorted_to_pixels(rig, "left", ul[final]),
        _undistorted_to_pixels(rig, "right", ur[final]),
        from_left[final],
        mono[final],
        origin,
        normal,
        sigma,
        np.count_nonzero(final[:n_left]) / n_left,  # the mean of the flags, exactly
        np.count_nonzero(final[n_left:]) / (len(final) - n_left),
        end_mm[final],
    )
