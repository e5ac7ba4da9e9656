"""Sub-pixel laser-stripe centres inside a region of interest, and stereo matching of two stripe images.

Centres: Steger's ridge detector (Steger 1998). The ROI is smoothed with a Gaussian matched to the stripe's
own width; at every pixel the Hessian's most negative eigenvalue gives the direction across the stripe, and a
second-order Taylor step along it gives the sub-pixel centre; a pixel contributes a centre when that step
stays inside the pixel. Unlike a column-wise centroid this follows the stripe in any direction, which is what
the bead's steep flanks (and the toes on them) need, and it stays unbiased on a saturated, flat-topped
stripe because the smoothing scale follows the measured width.

Matching uses the fact that both cameras see the same 3D laser curve: a stripe point of one image
corresponds to where the epipolar line of that point crosses the stripe of the other image. The crossing is
the intersection of the epipolar line with a line fitted to the other image's centres near it, so no ordering
of the centres is needed. Everything is vectorised over the ROI: a few milliseconds for a bead-sized region.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from station.geometry import FloatArray, PinholeCamera, StereoRig

SATURATION_LEVEL = 250
# finite-difference stencils: first, second and mixed derivative (cv2.filter2D correlates: d/dx is [-1, 0, 1])
_D1 = np.array([[-0.5, 0.0, 0.5]], dtype=np.float32)
_D2 = np.array([[1.0, -2.0, 1.0]], dtype=np.float32)
_DXY = np.array([[0.25, 0.0, -0.25], [0.0, 0.0, 0.0], [-0.25, 0.0, 0.25]], dtype=np.float32)


@dataclass(frozen=True)
class StripeCurve:
    """Stripe centres found in one image (image pixels, distorted), sorted along the main scan axis.

    ``contrast`` is the smoothed peak minus its scan line's background (grey levels) per centre, ``saturated``
    whether the raw pixel under it touched the top of the 8-bit range, ``normal_px`` the unit direction
    across the stripe there.
    """

    points_px: FloatArray
    contrast: FloatArray
    saturated: NDArray[np.bool_]
    normal_px: FloatArray
    axis: str
    noise_grey: float
    sigma_px: float = 0.0

    def __len__(self) -> int:
        return len(self.points_px)

    @property
    def saturated_fraction(self) -> float:
        return float(np.mean(self.saturated)) if len(self) else 0.0

    @property
    def median_contrast(self) -> float:
        return float(np.median(self.contrast)) if len(self) else 0.0


def empty_curve(axis: str = "columns") -> StripeCurve:
    return StripeCurve(np.zeros((0, 2)), np.zeros(0), np.zeros(0, dtype=bool), np.zeros((0, 2)), axis, 0.0)


def clip_roi(roi_px: tuple[float, float, float, float], shape: tuple[int, ...]) -> tuple[int, int, int, int]:
    """(x1, y1, x2, y2) float box -> integer inclusive box inside an image of ``shape`` (h, w)."""
    h, w = int(shape[0]), int(shape[1])
    x1 = max(0, int(np.floor(roi_px[0])))
    y1 = max(0, int(np.floor(roi_px[1])))
    x2 = min(w - 1, int(np.ceil(roi_px[2])))
    y2 = min(h - 1, int(np.ceil(roi_px[3])))
    return x1, y1, x2, y2


def stripe_width_px(sub: FloatArray, axis: str) -> tuple[float, FloatArray, float]:
    """(median FWHM across the stripe, background per scan line, noise) of an ROI.

    The background of each scan line is its median (the stripe is a few pixels of it), so a dark bead
    between bright substrate does not hide its own faint stripe. The noise comes from differences between
    neighbouring pixels across the stripe (robust to the stripe, to texture and to uneven lighting).
    """
    across = sub if axis == "columns" else sub.T
    background = np.median(across, axis=0)
    diffs = np.abs(np.diff(across, axis=0))
    noise = float(1.4826 * np.median(diffs) / np.sqrt(2.0)) + 0.5
    peak = across.max(axis=0)
    strong = peak - background > max(10.0, 5.0 * noise)
    if not np.any(strong):
        return 0.0, background, noise
    half = background[strong] + 0.5 * (peak[strong] - background[strong])
    fwhm = float(np.median(np.sum(across[:, strong] >= half[None, :], axis=0)))
    return fwhm, background, noise


def extract_centres(
    image: NDArray[np.uint8],
    roi_px: tuple[float, float, float, float] | None = None,
    *,
    axis: str = "columns",
    min_contrast_grey: float = 3.0,
    min_snr: float = 2.0,
    sigma_px: float | None = None,
) -> StripeCurve:
    """Sub-pixel stripe centres (Steger) inside ``roi_px`` (x1, y1, x2, y2 inclusive; None = all).

    A centre counts when the smoothed stripe stands ``min_contrast_grey`` above its scan line's background
    and ``min_snr`` times above the ROI's noise. ``sigma_px`` (the smoothing scale) defaults to the
    stripe's own Gaussian sigma estimated from its full width at half maximum, clipped to 1..4 px.
    """
    if axis not in ("columns", "rows"):
        raise ValueError(f"axis must be 'columns' or 'rows', got {axis!r}")
    if image.ndim != 2 or image.size == 0:
        return empty_curve(axis)
    x1, y1, x2, y2 = clip_roi(roi_px or (0, 0, image.shape[1] - 1, image.shape[0] - 1), image.shape)
    if x2 - x1 < 4 or y2 - y1 < 4:
        return empty_curve(axis)
    fwhm, _, noise = stripe_width_px(image[y1 : y2 + 1, x1 : x2 + 1].astype(np.float32), axis)
    if fwhm <= 0.0:
        return empty_curve(axis)
    sigma = float(np.clip(fwhm / 2.355, 1.0, 4.0)) if sigma_px is None else float(sigma_px)
    # Smooth a margin beyond the ROI so the centres near its edges see real pixels, not a replicated border.
    pad = int(np.ceil(3.0 * sigma)) + 2
    roi_x1, roi_y1, roi_x2, roi_y2 = x1, y1, x2, y2
    x1, y1 = max(0, x1 - pad), max(0, y1 - pad)
    x2, y2 = min(image.shape[1] - 1, x2 + pad), min(image.shape[0] - 1, y2 + pad)
    raw = image[y1 : y2 + 1, x1 : x2 + 1]
    sub = raw.astype(np.float32)
    g = cv2.GaussianBlur(sub, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    gx = cv2.filter2D(g, -1, _D1, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.filter2D(g, -1, _D1.T, borderType=cv2.BORDER_REPLICATE)
    gxx = cv2.filter2D(g, -1, _D2, borderType=cv2.BORDER_REPLICATE)
    gyy = cv2.filter2D(g, -1, _D2.T, borderType=cv2.BORDER_REPLICATE)
    gyx = cv2.filter2D(g, -1, _DXY, borderType=cv2.BORDER_REPLICATE)
    # Hessian [[gxx, gxy], [gxy, gyy]]: its most negative eigenvalue and eigenvector (across the ridge)
    half_tr = 0.5 * (gxx + gyy)
    root = np.sqrt((0.5 * (gxx - gyy)) ** 2 + gyx**2)
    lam = half_tr - root
    nx = gyx
    ny = lam - gxx
    alt = np.abs(nx) + np.abs(ny) < 1e-9
    nx = np.where(alt, lam - gyy, nx)
    ny = np.where(alt, gyx, ny)
    norm = np.hypot(nx, ny)
    norm = np.where(norm > 0, norm, 1.0)
    nx, ny = nx / norm, ny / norm
    curv = gxx * nx * nx + 2.0 * gyx * nx * ny + gyy * ny * ny
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -(gx * nx + gy * ny) / curv
    # Background per scan line (its median across the stripe), on the smoothed, padded ROI; never above the
    # ROI's median, for scan lines that run along a stretch of stripe (a steep flank scanned by columns).
    line_bg = np.median(g, axis=0)[None, :] if axis == "columns" else np.median(g, axis=1)[:, None]
    contrast = g - np.minimum(line_bg, float(np.median(g)))
    # a true centre is curved across like the stripe itself: -g'' >= a third of contrast / sigma_total^2
    sigma_total2 = (fwhm / 2.355) ** 2 + sigma**2
    ok = (
        (lam < -np.maximum(contrast, 0.0) / (3.0 * sigma_total2))
        & (curv < 0)
        & (np.abs(t * nx) <= 0.5)
        & (np.abs(t * ny) <= 0.5)
        & (contrast >= min_contrast_grey)
        & (contrast >= min_snr * noise)
    )
    # Junction artefacts (where the stripe bends sharply at a toe) sit on the flank of the real ridge: a
    # centre must be at least 55 % as bright as the brightest smoothed pixel within 1.5 sigma_total of it.
    reach = int(np.ceil(1.5 * np.sqrt(sigma_total2)))
    local_max = cv2.dilate(contrast, np.ones((2 * reach + 1, 2 * reach + 1), np.uint8))
    ok &= contrast >= 0.55 * local_max
    ok[:2, :] = ok[-2:, :] = False
    ok[:, :2] = ok[:, -2:] = False
    inside = np.zeros_like(ok)
    inside[roi_y1 - y1 : roi_y2 - y1 + 1, roi_x1 - x1 : roi_x2 - x1 + 1] = True
    ok &= inside
    rows, cols = np.nonzero(ok)
    if len(rows) == 0:
        return empty_curve(axis)
    tt = t[rows, cols]
    px = cols + tt * nx[rows, cols] + x1
    py = rows + tt * ny[rows, cols] + y1
    pts = np.column_stack([px, py]).astype(np.float64)
    order = np.argsort(pts[:, 0] if axis == "columns" else pts[:, 1], kind="stable")
    normals = np.column_stack([nx[rows, cols], ny[rows, cols]]).astype(np.float64)
    return StripeCurve(
        pts[order],
        contrast[rows, cols].astype(np.float64)[order],
        (raw[rows, cols] >= SATURATION_LEVEL)[order],
        normals[order],
        axis,
        noise,
        sigma,
    )


def block_centroids_px(
    image: NDArray[np.uint8], points_px: FloatArray, half_height_px: int, *, axis: str = "columns"
) -> FloatArray:
    """The paper's grey centroid of the stripe in a 3 x H_l block centred on each point (n x 2, NaN: none).

    Each block is 3 scan lines along the stripe and ``2 * half_height_px + 1`` pixels across it, centred on
    the point's row (for ``axis="columns"``; its column for ``"rows"``). The block's median is the
    background; the profile is thresholded at 30 % of its peak over background before the centroid is
    taken, which keeps it unbiased on a saturated stripe. The centroid is interpolated between the two
    scan lines that bracket the point, so a sloping stripe gives no half-pixel rounding error. A block
    without stripe (flat) or outside the image gives NaN.
    """
    img = image if axis == "columns" else image.T
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    along = pts[:, 0] if axis == "columns" else pts[:, 1]
    across = pts[:, 1] if axis == "columns" else pts[:, 0]
    n_across, n_along = img.shape[:2]
    out = np.full((len(pts), 2), np.nan)
    finite = np.isfinite(along) & np.isfinite(across)
    s0 = np.floor(np.where(finite, along, 0.0)).astype(np.int64)
    r0 = np.round(np.where(finite, across, 0.0)).astype(np.int64)
    # rows clipped at the image edge would shift the offsets: such blocks are refused
    inside = (
        finite
        & (s0 >= 1)
        & (s0 + 2 <= n_along - 1)
        & (r0 - half_height_px >= 0)
        & (r0 + half_height_px <= n_across - 1)
    )
    idx = np.nonzero(inside)[0]
    if len(idx) == 0:
        return out
    offs = np.arange(-half_height_px, half_height_px + 1)
    rows = r0[idx, None] + offs[None, :]  # k x L
    block = img[rows[:, :, None], s0[idx, None, None] + np.arange(-1, 3)[None, None, :]].astype(np.float64)
    mid3 = block[:, :, 1] + block[:, :, 2]
    lines = np.stack([block[:, :, 0] + mid3, mid3 + block[:, :, 3]], axis=1) / 3.0  # k x 2 x L
    half = lines.shape[2] // 2
    bg = np.partition(lines, half, axis=2)[:, :, half : half + 1]  # the median (odd length)
    peak = lines.max(axis=2, keepdims=True)
    weights = np.maximum(lines - (bg + 0.3 * (peak - bg)), 0.0)
    total = weights.sum(axis=2)
    ok = ((total > 0) & (peak[:, :, 0] - bg[:, :, 0] >= 1.0)).all(axis=1)
    centre_idx = (weights @ offs.astype(np.float64)) / np.where(total > 0, total, 1.0)  # k x 2
    frac = along[idx] - s0[idx]
    centre = r0[idx] + (1.0 - frac) * centre_idx[:, 0] + frac * centre_idx[:, 1]
    good = idx[ok]
    if axis == "columns":
        out[good, 0], out[good, 1] = along[good], centre[ok]
    else:
        out[good, 0], out[good, 1] = centre[ok], along[good]
    return out


def block_centroid_px(
    image: NDArray[np.uint8], point_px: FloatArray, half_height_px: int, *, axis: str = "columns"
) -> FloatArray | None:
    """:func:`block_centroids_px` for one point; None where the block holds no stripe."""
    c = block_centroids_px(
        image, np.asarray(point_px, dtype=np.float64).reshape(1, 2), half_height_px, axis=axis
    )
    return None if not np.all(np.isfinite(c[0])) else c[0]


def stripe_axis(direction_px: FloatArray) -> str:
    """Scan by columns when the stripe runs closer to horizontal than vertical, else by rows."""
    return "columns" if abs(float(direction_px[0])) >= abs(float(direction_px[1])) else "rows"


# ------------------------------------------------------------------------------------------- stereo matching


def _undistorted_to_pixels(rig: StereoRig, side: str, und_px: FloatArray) -> FloatArray:
    cam = rig.camera(side)
    k = cam.K
    ny = (und_px[:, 1] - k[1, 2]) / k[1, 1]
    nx = (und_px[:, 0] - k[0, 2] - k[0, 1] * ny) / k[0, 0]
    return cam.normalized_to_pixels(np.column_stack([nx, ny]))


_IDEAL: dict[int, tuple[StereoRig, StereoRig]] = {}


def ideal_rig(rig: StereoRig) -> StereoRig:
    """The rig's distortion-free twin: same K, R, T, zero distortion, for undistorted pixel coordinates.

    Matching runs in undistorted pixels; undistorting every stripe centre once and then using this twin for
    epipolar lines, triangulation, rays and projection avoids the iterative undistortion at every step.
    """
    hit = _IDEAL.get(id(rig))
    if hit is not None and hit[0] is rig:
        return hit[1]
    twin = StereoRig(
        PinholeCamera(rig.left.K, np.zeros(5), rig.left.image_size_px),
        PinholeCamera(rig.right.K, np.zeros(5), rig.right.image_size_px),
        rig.R,
        rig.T,
    )
    if len(_IDEAL) > 16:
        _IDEAL.clear()
    _IDEAL[id(rig)] = (rig, twin)
    return twin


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
    out = np.full((n, 2), np.nan)
    counts = np.zeros(n, dtype=np.int64)
    if n == 0 or len(und) < 2:
        return out, counts
    lines = ideal.epipolar_lines(src_und, from_side)  # n x 3, unit normals
    # Signed distances of every centre to every line, kept sparse: only centres within radius_px count.
    d = (lines[:, :2] @ und.T + lines[:, 2:3]).astype(np.float32)  # n x m (px)
    rows, cols = np.nonzero(np.abs(d) < radius_px)
    wv = 1.0 - np.abs(d[rows, cols]).astype(np.float64) / radius_px
    if prior_und is not None:
        near = np.sum((und[cols] - prior_und[rows]) ** 2, axis=1) <= prior_radius_px**2
        rows, cols, wv = rows[near], cols[near], wv[near]
    ux, uy = und[cols, 0], und[cols, 1]

    def acc(values: FloatArray) -> FloatArray:
        out_: FloatArray = np.bincount(rows, weights=values, minlength=n).astype(np.float64)
        return out_

    total = acc(wv)
    has = total > 0
    safe = np.where(has, total, 1.0)
    mx = acc(wv * ux) / safe
    my = acc(wv * uy) / safe
    sxx = acc(wv * ux * ux) / safe - mx * mx
    syy = acc(wv * uy * uy) / safe - my * my
    sxy = acc(wv * ux * uy) / safe - mx * my
    support = np.bincount(rows, minlength=n)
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
    hit = np.column_stack([mx + tau * tx, my + tau * ty])
    enough = support >= 2
    good = has & enough & single & well & (np.abs(tau) <= 2.0 * radius_px + 2.0)
    counts = np.where(good, 1, np.where(has & enough & ~single, 2, 0)).astype(np.int64)
    out[good] = hit[good]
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
        rig.camera(from_side).undistort_points(pts),
        from_side,
        cam_other.undistort_points(other.points_px),
        prior_und=None if prior_px is None else cam_other.undistort_points(prior_px),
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


def empty_cloud() -> StripeCloud:
    z2, zb = np.zeros((0, 2)), np.zeros(0, dtype=bool)
    return StripeCloud(np.zeros((0, 3)), z2, z2, zb, zb, None, None, 0.0, 0.0, 0.0)


def ray_plane_points(
    rig: StereoRig, pts_px: FloatArray, side: str, origin: FloatArray, normal: FloatArray
) -> FloatArray:
    """Where the viewing rays of ``side``'s pixels meet the plane (left camera frame, mm).

    ``rig`` may be the distortion-free twin (:func:`ideal_rig`) with undistorted pixels.
    """
    rays = rig.camera(side).rays(pts_px)
    if side == "left":
        centre = np.zeros(3)
        dirs = rays
    else:
        r_t = rig.R.T
        centre = -r_t @ rig.T
        dirs = rays @ r_t.T
    denom = dirs @ normal
    denom = np.where(np.abs(denom) < 1e-9, 1e-9, denom)
    t = ((origin - centre) @ normal) / denom
    out: FloatArray = centre[None, :] + t[:, None] * dirs
    return out


def _nearest_px(a: FloatArray, b: FloatArray) -> FloatArray:
    """For each point of a, the distance to the nearest point of b (px)."""
    if len(b) == 0 or len(a) == 0:
        return np.full(len(a), np.inf)
    d2 = (a[:, None, 0] - b[None, :, 0]) ** 2 + (a[:, None, 1] - b[None, :, 1]) ** 2
    out: FloatArray = np.sqrt(d2.min(axis=1))
    return out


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
) -> tuple[NDArray[np.int64], FloatArray]:
    """One camera's centres that continue its own accepted stripe, placed on the laser plane along their rays.

    Stereo needs the stripe in both images, so where one camera loses it first (the bead hides the substrate
    next to a toe from it, or the speckle of the frame ends its run a pixel or two earlier) the stereo stripe
    stops where the later of the two cameras stops. A centre not yet placed is added when it is linked to
    the camera's accepted centres through its own centres (each within ``link_px`` of the next, at most
    ``reach_px`` from an accepted one), and its ray meets the laser plane within ``tol_mm`` of the straight
    line through the ``neighbours`` nearest accepted points of the same camera, beyond their span. Returns
    (indices into ``und``, points mm).
    """
    none = (np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
    acc_idx = np.nonzero(accepted)[0]
    cand = np.nonzero(~accepted)[0]
    if len(acc_idx) < neighbours or len(cand) == 0:
        return none
    # squared distances, candidates x placed centres (float32: a few hundred x a few hundred)
    diff = und[cand, None, :].astype(np.float32) - und[None, acc_idx, :].astype(np.float32)
    d_ca = np.min(diff[:, :, 0] ** 2 + diff[:, :, 1] ** 2, axis=1)
    keep = d_ca <= reach_px**2
    cand, d_ca = cand[keep], d_ca[keep]
    if len(cand) == 0:
        return none
    # linked through the camera's own centres: grow from the placed ones, one link at a time
    dcc = und[cand, None, :] - und[None, cand, :]
    d_cc = dcc[:, :, 0] ** 2 + dcc[:, :, 1] ** 2 <= link_px**2
    linked = d_ca <= link_px**2
    for _ in range(int(np.ceil(reach_px / 0.5))):
        grown = linked | np.any(d_cc[:, linked], axis=1)
        if np.array_equal(grown, linked):
            break
        linked = grown
    cand = cand[linked]
    if len(cand) == 0:
        return none
    placed = ray_plane_points(ideal, und[cand], side, origin, normal)
    acc_pts = pts_mm[acc_idx]
    dist = np.linalg.norm(placed[:, None, :] - acc_pts[None, :, :], axis=2)
    near = acc_pts[np.argpartition(dist, neighbours - 1, axis=1)[:, :neighbours]]  # k x neighbours x 3
    centre = near.mean(axis=1)
    _, _, vt = np.linalg.svd(near - centre[:, None, :], full_matrices=False)
    direction = vt[:, 0, :]
    rel = placed - centre
    along = np.einsum("kj,kj->k", rel, direction)
    off = np.linalg.norm(rel - along[:, None] * direction, axis=1)
    span = np.einsum("knj,kj->kn", near - centre[:, None, :], direction)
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
    offsets = proj_px[:, None, :] - other_und[None, :, :]  # n x m x 2
    dist = np.linalg.norm(offsets, axis=2)
    seen = dist.min(axis=1) <= agree_px
    across = np.abs(np.einsum("nmk,mk->nm", offsets, other_normals))
    near = dist <= near_px
    along = np.any(near & (across <= line_px), axis=1)
    return out & (seen | ~np.any(near, axis=1) | along)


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
    und_l = rig.left.undistort_points(left.points_px)
    und_r = rig.right.undistort_points(right.points_px)
    n_left = len(left)
    hits_r, n_l = crossings_undistorted(ideal, und_l, "left", und_r)
    hits_l, n_r = crossings_undistorted(ideal, und_r, "right", und_l)
    ul = np.vstack([und_l, hits_l])
    ur = np.vstack([hits_r, und_r])
    counts = np.concatenate([n_l, n_r])
    from_left = np.arange(len(ul)) < n_left
    ok = counts == 1
    if np.sum(ok) < 3:
        return empty_cloud()
    pts = np.full((len(ul), 3), np.nan)
    pts[ok] = ideal.triangulate(ul[ok], ur[ok])
    origin, normal, inl = fit_plane(pts[ok], plane_tol_mm)
    dist_inl = np.abs((pts[ok][inl] - origin) @ normal)
    sigma = float(1.4826 * np.median(dist_inl)) if len(dist_inl) else plane_tol_mm
    tol = float(np.clip(4.0 * sigma, 0.01, plane_tol_mm))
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
        keep &= np.linalg.norm(partner - predicted, axis=1) <= agree_px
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
                ideal, side, und_s, final[lo_i:hi_i], pts[lo_i:hi_i], origin, normal, tol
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
    return StripeCloud(
        pts[final],
        _undistorted_to_pixels(rig, "left", ul[final]),
        _undistorted_to_pixels(rig, "right", ur[final]),
        from_left[final],
        mono[final],
        origin,
        normal,
        sigma,
        float(np.mean(final[:n_left])),
        float(np.mean(final[n_left:])),
    )
