"""Sub-pixel laser-stripe centres inside a region of interest (stereo matching: stereo_match.py).

Centres: Steger's ridge detector (Steger 1998). The ROI is smoothed with a Gaussian matched to the stripe's
own width; at every pixel the Hessian's most negative eigenvalue gives the direction across the stripe, and a
second-order Taylor step along it gives the sub-pixel centre; a pixel contributes a centre when that step
stays inside the pixel. Unlike a column-wise centroid this follows the stripe in any direction, which is what
the bead's steep flanks (and the toes on them) need, and it stays unbiased on a saturated, flat-topped
stripe because the smoothing scale follows the measured width. Everything is vectorised over the ROI: a few
milliseconds for a bead-sized region.

Speed (the measurement budget is ~20 ms per pair with the cascade): with a few hundred values per array,
NumPy's fixed cost per call dominates, so the hot paths count calls. The Hessian is evaluated only at the
candidate pixels, and medians come from sorts of contiguous scan lines (or one partition). Each fast path
gives the plain form's result to rounding, and the unit tests compare them."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from station.geometry import FloatArray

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
    # n x 4 where a run ends at a centre: the run's sub-pixel end (x, y) and the unit direction out of the
    # run (dx, dy); NaN elsewhere (subpixel_run_ends)
    run_end_px: FloatArray | None = None

    def __len__(self) -> int:
        return len(self.points_px)

    @property
    def saturated_fraction(self) -> float:
        return float(np.mean(self.saturated)) if len(self) else 0.0

    @property
    def median_contrast(self) -> float:
        return median_f64(self.contrast) if len(self) else 0.0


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


def _median_along_axis0(a: NDArray[np.generic]) -> NDArray[np.float32]:
    """``np.median(a, axis=0)`` as float32 (the same values) for 8-bit or float32 data, by a sort of each
    scan line made a contiguous float32 row (NumPy's SIMD sort): several times faster than the partition
    ``np.median`` runs along a strided axis."""
    lines = np.ascontiguousarray(a.T, dtype=np.float32)
    srt = np.sort(lines, axis=1)
    n = a.shape[0]
    if n % 2:
        return srt[:, n // 2].astype(np.float32)
    lower, upper = srt[:, n // 2 - 1].astype(np.float32), srt[:, n // 2].astype(np.float32)
    out: NDArray[np.float32] = (lower + upper) / np.float32(2.0)
    return out


def _median_all(a: NDArray[np.float32]) -> float:
    """``float(np.median(a))`` of a float32 array without NaN (the same value), by one partition."""
    flat = a.ravel()
    n = int(flat.size)
    k = n // 2
    part = np.partition(flat, k)
    if n % 2:
        return float(part[k])
    # the rank k - 1 value is the largest below rank k: one partition and a max, several times faster than
    # partitioning at both ranks (NumPy's fast selection takes a single rank)
    return float((part[:k].max() + part[k]) / np.float32(2.0))


def median_f64(a: FloatArray) -> float:
    """``float(np.median(a))`` of a non-empty float array without NaN (the same value), by one partition
    (``np.median`` costs ten times more on the few hundred values the pipeline takes medians of)."""
    flat = np.asarray(a, dtype=np.float64).ravel()
    n = int(flat.size)
    k = n // 2
    part = np.partition(flat, k)
    if n % 2:
        return float(part[k])
    return float((part[:k].max() + part[k]) / 2.0)  # rank k - 1: the largest below rank k


def _median_u8(values: NDArray[np.uint8]) -> np.float32:
    """``np.median`` of 8-bit values as float32 (the same value), from their histogram."""
    data = np.ascontiguousarray(values)
    hist = cv2.calcHist([data.reshape(-1, 1)], [0], None, [256], [0, 256]).ravel()
    cum = np.cumsum(hist.astype(np.float64))  # exact counts
    n = int(data.size)
    upper = int(np.searchsorted(cum, n // 2, side="right"))  # the value of rank n // 2 (0-based)
    if n % 2:
        return np.float32(upper)
    lower = int(np.searchsorted(cum, n // 2 - 1, side="right"))
    return (np.float32(lower) + np.float32(upper)) / np.float32(2.0)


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
    return _fwhm(across, background, noise), background, noise


def _fwhm(across: NDArray[np.generic], background: NDArray[np.floating], noise: float) -> float:
    peak = across.max(axis=0).astype(np.float32)
    strong = peak - background > max(10.0, 5.0 * noise)
    if not np.any(strong):
        return 0.0
    half = background[strong] + 0.5 * (peak[strong] - background[strong])
    return float(np.median(np.sum(across[:, strong] >= half[None, :], axis=0)))


def _stripe_width_u8(sub_u8: NDArray[np.uint8], axis: str) -> tuple[float, float]:
    """:func:`stripe_width_px` (FWHM, noise) of an 8-bit ROI: the same values, from one sort of the scan
    lines (each made a contiguous float32 row: the SIMD sort) and a histogram of the neighbour differences."""
    across = sub_u8 if axis == "columns" else sub_u8.T
    lines_u8 = np.ascontiguousarray(across.T)  # one scan line (across the stripe) per row
    lines = lines_u8.astype(np.float32)
    srt = np.sort(lines, axis=1)
    n = lines.shape[1]
    background = srt[:, n // 2] if n % 2 else (srt[:, n // 2 - 1] + srt[:, n // 2]) / np.float32(2.0)
    diffs: NDArray[np.uint8] = np.asarray(cv2.absdiff(lines_u8[:, 1:], lines_u8[:, :-1]), dtype=np.uint8)
    noise = float(1.4826 * _median_u8(diffs) / np.sqrt(2.0)) + 0.5
    peak = srt[:, -1]
    strong = peak - background > max(10.0, 5.0 * noise)
    if not np.any(strong):
        return 0.0, noise
    half = background[strong] + 0.5 * (peak[strong] - background[strong])
    return median_f64(np.sum(lines[strong] >= half[:, None], axis=1)), noise


def _line_background(g: NDArray[np.float32], axis: str) -> NDArray[np.float32]:
    """The median of every scan line of ``g``, shaped to broadcast against it."""
    if axis == "columns":
        return _median_along_axis0(g)[None, :]
    return _median_along_axis0(g.T)[:, None]


def extract_centres(
    image: NDArray[np.uint8],
    roi_px: tuple[float, float, float, float] | None = None,
    *,
    axis: str = "columns",
    min_contrast_grey: float = 3.0,
    min_snr: float = 2.0,
    sigma_px: float | None = None,
    subpixel_ends: bool = True,
) -> StripeCurve:
    """Sub-pixel stripe centres (Steger) inside ``roi_px`` (x1, y1, x2, y2 inclusive; None = all).

    A centre counts when the smoothed stripe stands ``min_contrast_grey`` above its scan line's background
    and ``min_snr`` times above the ROI's noise. ``sigma_px`` (the smoothing scale) defaults to the
    stripe's own Gaussian sigma estimated from its full width at half maximum, clipped to 1..4 px.

    The cheap tests (contrast, local brightness, inside the ROI) run on every pixel; the Hessian's
    eigen-analysis and the Taylor step only on the pixels that pass them, a few percent of the ROI.
    """
    if axis not in ("columns", "rows"):
        raise ValueError(f"axis must be 'columns' or 'rows', got {axis!r}")
    if image.ndim != 2 or image.size == 0:
        return empty_curve(axis)
    x1, y1, x2, y2 = clip_roi(roi_px or (0, 0, image.shape[1] - 1, image.shape[0] - 1), image.shape)
    if x2 - x1 < 4 or y2 - y1 < 4:
        return empty_curve(axis)
    fwhm, noise = _stripe_width_u8(image[y1 : y2 + 1, x1 : x2 + 1], axis)
    if fwhm <= 0.0:
        return empty_curve(axis)
    sigma = min(max(fwhm / 2.355, 1.0), 4.0) if sigma_px is None else float(sigma_px)
    # Smooth a margin beyond the ROI so the centres near its edges see real pixels, not a replicated border.
    pad = int(np.ceil(3.0 * sigma)) + 2
    roi_x1, roi_y1, roi_x2, roi_y2 = x1, y1, x2, y2
    x1, y1 = max(0, x1 - pad), max(0, y1 - pad)
    x2, y2 = min(image.shape[1] - 1, x2 + pad), min(image.shape[0] - 1, y2 + pad)
    raw = image[y1 : y2 + 1, x1 : x2 + 1]
    sub = raw.astype(np.float32)
    g: NDArray[np.float32] = np.asarray(
        cv2.GaussianBlur(sub, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE), dtype=np.float32
    )
    # Background per scan line (its median across the stripe), on the smoothed, padded ROI; never above the
    # ROI's median, for scan lines that run along a stretch of stripe (a steep flank scanned by columns).
    line_bg = _line_background(g, axis)
    contrast = g - np.minimum(line_bg, _median_all(g))
    sigma_total2 = (fwhm / 2.355) ** 2 + sigma**2
    # Junction artefacts (where the stripe bends sharply at a toe) sit on the flank of the real ridge: a
    # centre must be at least 55 % as bright as the brightest smoothed pixel within 1.5 sigma_total of it.
    reach = int(np.ceil(1.5 * np.sqrt(sigma_total2)))
    local_max = cv2.dilate(contrast, np.ones((2 * reach + 1, 2 * reach + 1), np.uint8))
    # candidates: inside the ROI, not within 2 px of the padded ROI's border, bright enough
    wy1, wy2 = max(2, roi_y1 - y1), min(g.shape[0] - 2, roi_y2 - y1 + 1)
    wx1, wx2 = max(2, roi_x1 - x1), min(g.shape[1] - 2, roi_x2 - x1 + 1)
    if wy2 <= wy1 or wx2 <= wx1:
        return empty_curve(axis)
    window = contrast[wy1:wy2, wx1:wx2]
    cand = (window >= max(min_contrast_grey, min_snr * noise)) & (
        window >= 0.55 * local_max[wy1:wy2, wx1:wx2]
    )
    w_rows, w_cols = np.nonzero(cand)
    if len(w_rows) == 0:
        return empty_curve(axis)
    # Derivatives at the candidates only: the same stencils as cv2.filter2D would apply (no candidate lies
    # within 2 px of the padded ROI's border, so no border handling is involved).
    width = g.shape[1]
    rows, cols = w_rows + wy1, w_cols + wx1
    flat = rows * width + cols
    gf = g.ravel()
    c = contrast.ravel()[flat]
    g_c = gf[flat]
    g_l, g_r = gf[flat - 1], gf[flat + 1]
    g_u, g_d = gf[flat - width], gf[flat + width]
    gx = _D1[0, 0] * g_l + _D1[0, 2] * g_r
    gy = _D1[0, 0] * g_u + _D1[0, 2] * g_d
    gxx = g_l + _D2[0, 1] * g_c + g_r
    gyy = g_u + _D2[0, 1] * g_c + g_d
    gyx = (
        _DXY[0, 0] * gf[flat - width - 1]
        + _DXY[0, 2] * gf[flat - width + 1]
        + _DXY[2, 0] * gf[flat + width - 1]
        + _DXY[2, 2] * gf[flat + width + 1]
    )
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
    # a true centre is curved across like the stripe itself: -g'' >= a third of contrast / sigma_total^2
    ok = (
        (lam < -np.maximum(c, 0.0) / (3.0 * sigma_total2))
        & (curv < 0)
        & (np.abs(t * nx) <= 0.5)
        & (np.abs(t * ny) <= 0.5)
    )
    if not np.any(ok):
        return empty_curve(axis)
    rows, cols, tt, nx, ny = rows[ok], cols[ok], t[ok], nx[ok], ny[ok]
    px = cols + tt * nx + x1
    py = rows + tt * ny + y1
    pts = np.column_stack([px, py]).astype(np.float64)
    normals = np.column_stack([nx, ny]).astype(np.float64)
    ends = None
    if subpixel_ends:
        offset = np.array([x1, y1], dtype=np.float64)
        end_px, end_dir = subpixel_run_ends(sub, pts - offset, normals, fwhm, noise, pixels=(rows, cols))
        ends = np.hstack([end_px + offset, end_dir])
    order = np.argsort(pts[:, 0] if axis == "columns" else pts[:, 1], kind="stable")
    return StripeCurve(
        pts[order],
        c[ok].astype(np.float64)[order],
        (raw[rows, cols] >= SATURATION_LEVEL)[order],
        normals[order],
        axis,
        noise,
        sigma,
        None if ends is None else ends[order],
    )


_NEAR_DR, _NEAR_DC = (a.ravel() for a in np.mgrid[-2:3, -2:3])
_NEAR_DR, _NEAR_DC = _NEAR_DR[(_NEAR_DR != 0) | (_NEAR_DC != 0)], _NEAR_DC[(_NEAR_DR != 0) | (_NEAR_DC != 0)]


@functools.lru_cache(maxsize=8)
def _window_offsets(reach: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Row and column offsets of the (2 reach + 1)^2 pixels around a pixel, row by row."""
    dr, dc = np.mgrid[-reach : reach + 1, -reach : reach + 1]
    return dr.ravel().astype(np.int64), dc.ravel().astype(np.int64)


def run_ends(
    points_px: FloatArray,
    normals_px: FloatArray,
    pixels: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None,
    *,
    link_px: float = 1.6,
    line_px: float = 6.0,
) -> tuple[NDArray[np.int64], FloatArray]:
    """The centres where a run of the stripe stops, and the unit direction out of the run at each.

    A centre ends a run in direction ``t`` (along the stripe, perpendicular to its normal) when no other
    centre within ``link_px`` lies ahead of it along ``t`` (by more than a third of a pixel) and one lies
    behind it. A centre without neighbours on either side is a speck, not a run, and is left out.
    ``pixels`` (row, column of the pixel each centre came from, at most one centre per pixel, as
    :func:`extract_centres` makes them) lets the neighbours come from the 5 x 5 pixels around each centre
    (a centre lies within half a pixel of its own): a few dozen array operations instead of a distance
    matrix or a tree.
    """
    n = len(points_px)
    none = (np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
    if n < 3:
        return none
    tangent = np.column_stack([-normals_px[:, 1], normals_px[:, 0]])
    if pixels is None:
        pixels = (np.round(points_px[:, 1]).astype(np.int64), np.round(points_px[:, 0]).astype(np.int64))
    # the run-end axis below looks up to line_px away: a centre within line_px of another lies at most
    # floor(line_px) + 1 pixels from its pixel in each coordinate (each is within half a pixel of its own)
    reach = math.floor(line_px) + 1
    pad = max(2, reach)
    rows, cols = pixels[0] - pixels[0].min() + pad, pixels[1] - pixels[1].min() + pad
    grid = np.full((int(rows.max()) + pad + 1, int(cols.max()) + pad + 1), -1, dtype=np.int32)
    grid_w = grid.shape[1]
    flat = rows * grid_w + cols  # each centre's cell in the raveled grid
    grid_flat = grid.ravel()
    grid_flat[flat] = np.arange(n, dtype=np.int32)
    # else two centres share a pixel: the grid cannot hold them
    grid_ok = np.count_nonzero(grid_flat >= 0) == n
    third = 1.0 / 3.0
    pts_x, pts_y = np.ascontiguousarray(points_px.T)
    if grid_ok:
        # every centre against the centres on the 24 pixels around its own, as a list of the pairs found;
        # gathered one coordinate at a time (1-D gathers: the same values as the n x 2 rows, at half the cost)
        j = grid_flat[flat[:, None] + (_NEAR_DR * grid_w + _NEAR_DC)[None, :]]
        found = j >= 0
        i = np.nonzero(found)[0]
        jf = j[found]
        tan_x, tan_y = np.ascontiguousarray(tangent.T)
        d0 = pts_x[jf] - pts_x[i]
        d1 = pts_y[jf] - pts_y[i]
        near = d0 * d0 + d1 * d1 <= link_px**2
        ahead = d0 * tan_x[i] + d1 * tan_y[i]
        fwd = np.zeros(n, dtype=bool)
        back = np.zeros(n, dtype=bool)
        fwd[i[near & (ahead > third)]] = True
        back[i[near & (ahead < -third)]] = True
    else:
        from scipy.spatial import cKDTree

        pairs = cKDTree(points_px).query_pairs(link_px, output_type="ndarray")
        if len(pairs) == 0:
            return none
        fwd = np.zeros(n, dtype=bool)
        back = np.zeros(n, dtype=bool)
        i, j = pairs[:, 0], pairs[:, 1]
        d = points_px[j] - points_px[i]
        ahead_i = np.einsum("kj,kj->k", d, tangent[i])  # j ahead of i along i's tangent
        ahead_j = -np.einsum("kj,kj->k", d, tangent[j])  # i ahead of j along j's tangent
        fwd[i[ahead_i > third]] = True
        back[i[ahead_i < -third]] = True
        fwd[j[ahead_j > third]] = True
        back[j[ahead_j < -third]] = True
    idx_f = np.nonzero(back & ~fwd)[0]
    idx_b = np.nonzero(fwd & ~back)[0]
    idx = np.concatenate([idx_f, idx_b]).astype(np.int64)
    if len(idx) == 0:
        return idx, np.zeros((0, 2))
    out = np.vstack([tangent[idx_f], -tangent[idx_b]])
    # At a run's tip the Hessian's axes turn (the blob's curvature along the stripe competes with the one
    # across it), so the direction out of the run is the principal axis of its last centres instead: those
    # within line_px behind the end. The candidates are the centres on the pixels around each end's own
    # (every centre where the grid cannot hold them), so the sums run over a few dozen pairs per end.
    n_e = len(idx)
    if grid_ok:
        dr, dc = _window_offsets(reach)
        jw = grid_flat[flat[idx][:, None] + (dr * grid_w + dc)[None, :]]
        found = jw >= 0
        e_i, j_i = np.nonzero(found)[0], jw[found]
    else:
        e_i, j_i = np.repeat(np.arange(n_e), n), np.tile(np.arange(n), n_e)
    own = idx[e_i]
    rx = pts_x[j_i] - pts_x[own]
    ry = pts_y[j_i] - pts_y[own]
    out_x, out_y = np.ascontiguousarray(out.T)
    behind = (rx * rx + ry * ry <= line_px**2) & (rx * out_x[e_i] + ry * out_y[e_i] < 0.0)
    e_b, rx, ry = e_i[behind], rx[behind], ry[behind]
    count = np.bincount(e_b, minlength=n_e) + 1.0  # with the end itself (at rel = 0)
    mx, my = np.bincount(e_b, rx, n_e) / count, np.bincount(e_b, ry, n_e) / count
    sxx = np.bincount(e_b, rx * rx, n_e) / count - mx * mx
    syy = np.bincount(e_b, ry * ry, n_e) / count - my * my
    sxy = np.bincount(e_b, rx * ry, n_e) / count - mx * my
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # the principal axis of the 2 x 2 scatter
    axis = np.column_stack([np.cos(theta), np.sin(theta)])
    axis *= np.where(axis[:, 0] * out[:, 0] + axis[:, 1] * out[:, 1] < 0.0, -1.0, 1.0)[:, None]
    use = count >= 4.0
    out[use] = axis[use]
    return idx, out


# Phi^-1(1 - 0.2): how far past a Gaussian-blurred edge (in blur sigmas) its light falls to 20 %
_EDGE_Z_20 = 0.8416212335729143


def subpixel_run_ends(
    raw: NDArray[np.float32],
    points_px: FloatArray,
    normals_px: FloatArray,
    fwhm_px: float,
    noise_grey: float,
    *,
    pixels: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None,
    level_from_px: float = 4.0,
    tail_blurs: float = 1.0,
    tail_px: float = 0.25,
    max_shift_px: float = 3.0,
    bias_px: float = 0.17,
) -> tuple[FloatArray, FloatArray]:
    """Where each run of the stripe really ends, to sub-pixel, from the light along it: (n x 2 end
    positions, NaN where a centre ends no run or no end was found; n x 2 unit directions out of the run).

    Why: a run's last centre is the last pixel whose smoothed ridge passes the detector's tests, and the
    speckle decides which pixel that is (a dim speckle blob next to a bright or saturated stretch fails the
    junction test for two or three pixels, so the run stops short). Every end is on the pixel grid, and the
    two cameras' pixel footprints nearly coincide on the section, so a gap's toe jumped by a footprint
    (0.06 mm) between re-renders in both cameras at once. Here the unsmoothed light across the stripe
    (``raw``, background beside it removed) is summed at quarter-pixel steps along the run's line, from
    ``level_from_px`` inside the last centre to ``max_shift_px`` past it, against its mean over the run's
    last pixels (the level). The end is where that sum first falls under 20 % of the level, moved back by
    0.84 blur sigmas (where a Gaussian-blurred edge falls to 20 %; the blur is the stripe's own across
    sigma there, as the lens and sheet blur it both ways); low on the edge the speckle moves the crossing
    least. Where the light falls from 50 % to 20 % more slowly than such an edge (by more than
    ``tail_blurs`` x 0.84 sigmas + ``tail_px``), the tail is the glow of translucent glue past the edge and
    the 50 % crossing is the end. ``bias_px`` moves every end that far back into its run: the mean offset
    of these ends from the true toes on rendered gap toes of the three glues (white and blue glue's lit thin
    film at the toe carries the light a little past it). At the gap toes of 5 beads x 10 renders per glue the
    spread of one camera's end fell from 0.70 to 0.59 px (black glue; blue 1.0 to 0.87 px) and of the two
    cameras' mean from 0.51 to 0.45 px (blue 0.70 to 0.60 px); the two cameras' errors are independent
    (correlation 0.1), so their mean is the toe (toes.substrate_end_toe).
    """
    out = np.full((len(points_px), 2), np.nan)
    out_dir = np.full((len(points_px), 2), np.nan)
    idx, t_out = run_ends(points_px, normals_px, pixels)
    if len(idx) == 0:
        return out, out_dir
    out_dir[idx] = t_out
    h = max(2, int(np.ceil(fwhm_px)))
    v = np.arange(-h, h + 1, dtype=np.float64)
    vb = np.concatenate([np.arange(-h - 3, -h), np.arange(h + 1, h + 4)]).astype(np.float64)
    u = np.arange(-level_from_px, max_shift_px + 0.76, 0.25)
    n_e, n_u = len(idx), len(u)
    p = points_px[idx]
    nrm = np.column_stack([-t_out[:, 1], t_out[:, 0]])
    # the sample points, ends x u x offsets, one coordinate at a time: along the run's line (u), then across
    # it, on the stripe (v) and beside it, three pixels out each side (vb); all in one remap
    offsets = np.concatenate([v, vb])
    maps = []
    for c in (0, 1):
        base = p[:, c : c + 1] + u[None, :] * t_out[:, c : c + 1]  # ends x u
        q = base[:, :, None] + offsets[None, None, :] * nrm[:, c, None, None]
        maps.append(q.astype(np.float32).ravel())
    vals = _remap_points(raw, maps[0], maps[1]).reshape(n_e, n_u, -1)
    bg = vals[:, :, len(v) :].sum(axis=2) / np.float32(len(vb))
    across = vals[:, :, : len(v)] - bg[:, :, None]  # ends x u x v: the light across, background removed
    light = across.sum(axis=2)  # ends x u
    inside = u <= -1.0
    n_in = float(np.count_nonzero(inside))
    level = light[:, inside].sum(axis=1) / n_in
    prof = np.maximum(across[:, inside, :].sum(axis=1) / n_in, 0.0)  # the across profile inside the end
    tot = np.maximum(prof.sum(axis=1), 1e-9)
    mean_v = (prof @ v) / tot
    blur = np.sqrt(np.maximum((prof @ (v * v)) / tot - mean_v**2, 0.0))
    start = int(np.searchsorted(u, -1.0))
    bright = level > max(5.0 * noise_grey * np.sqrt(len(v)), 1.0)
    rows_e = np.arange(n_e)
    # per end, where the light first falls under 20 % and under 50 % of its level (u), and whether it does
    thr = np.array([0.2, 0.5], dtype=level.dtype)[:, None] * level[None, :]  # 2 x ends, as level (float32)
    below = light[None, :, start:] < thr[:, :, None]
    k = start + np.argmax(below, axis=2)
    hit = np.any(below, axis=2) & (k > 0)
    k0 = np.maximum(k - 1, 0)
    a0, a1 = light[rows_e[None, :], k0], light[rows_e[None, :], k]
    frac = np.where(a0 != a1, (a0 - thr) / np.where(a0 != a1, a0 - a1, 1.0), 0.0)
    u_cross = u[k0] + frac * (u[k] - u[k0])
    u20, u50, hit20, hit50 = u_cross[0], u_cross[1], hit[0], hit[1]
    z_blur = _EDGE_Z_20 * blur
    # a Gaussian-blurred edge falls from 50 % to 20 % within 0.84 blur sigmas; a longer tail is the glow of
    # translucent glue beyond the edge, under which a 20 % threshold runs on into the bead
    sharp = u20 - u50 <= tail_blurs * z_blur + tail_px
    u_e = np.where(sharp, u20 - z_blur, u50) - bias_px
    good = bright & hit20 & hit50 & (np.abs(u_e) <= max_shift_px)
    out[idx[good]] = p[good] + u_e[good, None] * t_out[good]
    return out, out_dir


_REMAP_SIDE = 4096  # cv2.remap takes maps under 32767 (SHRT_MAX) rows and columns


def _remap_points(
    raw: NDArray[np.float32], xs: NDArray[np.float32], ys: NDArray[np.float32]
) -> NDArray[np.float32]:
    """Bilinear samples of ``raw`` at the points (xs, ys) (edge pixels replicated), as float32.

    The points go to OpenCV as rows of at most ``_REMAP_SIDE``: as one map row per run end and step, a ROI
    with over a thousand run ends (a noisy frame) passed 32,767 rows and OpenCV refused it.
    """
    n = len(xs)
    if n == 0:
        return np.zeros(0, dtype=np.float32)
    rows = -(-n // _REMAP_SIDE)
    width = min(n, _REMAP_SIDE)
    pad = rows * width - n
    mx = np.concatenate([xs, np.zeros(pad, np.float32)]).reshape(rows, width)
    my = np.concatenate([ys, np.zeros(pad, np.float32)]).reshape(rows, width)
    out = np.empty((rows, width), dtype=np.float32)
    for r0 in range(0, rows, _REMAP_SIDE):
        r1 = min(r0 + _REMAP_SIDE, rows)
        out[r0:r1] = cv2.remap(
            raw, mx[r0:r1], my[r0:r1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        ).reshape(r1 - r0, width)
    return out.ravel()[:n]


def _line_centroids(
    img: NDArray[np.uint8], s0: NDArray[np.int64], r0: NDArray[np.int64], half_height_px: int
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Per block (scan-line index ``s0``, centre row ``r0``, both inside ``img``): the stripe centroid's
    offset from ``r0`` on the two 3-line windows starting at ``s0 - 1`` and ``s0`` (k x 2), and whether the
    block holds a stripe."""
    offs = np.arange(-half_height_px, half_height_px + 1)
    rows = r0[:, None] + offs[None, :]  # k x L
    block = img[rows[:, :, None], s0[:, None, None] + np.arange(-1, 3)[None, None, :]].astype(np.float64)
    mid3 = block[:, :, 1] + block[:, :, 2]
    lines = np.stack([block[:, :, 0] + mid3, mid3 + block[:, :, 3]], axis=1) / 3.0  # k x 2 x L
    half = lines.shape[2] // 2
    bg = np.partition(lines, half, axis=2)[:, :, half : half + 1]  # the median (odd length)
    peak = lines.max(axis=2, keepdims=True)
    weights = np.maximum(lines - (bg + 0.3 * (peak - bg)), 0.0)
    total = weights.sum(axis=2)
    ok = ((total > 0) & (peak[:, :, 0] - bg[:, :, 0] >= 1.0)).all(axis=1)
    centre_idx: FloatArray = (weights @ offs.astype(np.float64)) / np.where(total > 0, total, 1.0)  # k x 2
    return centre_idx, ok


class BlockCentroids:
    """:func:`block_centroids_px` on one image, remembering every block it has evaluated.

    A block's two per-scan-line centroids depend only on its integer cell (the scan line below the point
    and the rounded row across); the point's fractional position only interpolates between them. The
    refinement's left/right loop asks again and again for points that stay in the same cell, so each cell
    is evaluated once per image and every later call is the interpolation alone.
    """

    def __init__(self, image: NDArray[np.uint8], half_height_px: int, *, axis: str = "columns") -> None:
        self._img = image if axis == "columns" else image.T
        self._half = int(half_height_px)
        self._axis = axis
        self._cells: dict[tuple[int, int], tuple[float, float, bool]] = {}

    def __call__(self, points_px: FloatArray) -> FloatArray:
        pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        out = np.full((len(pts), 2), np.nan)
        for i, c in enumerate(self.centres([(x, y) for x, y in pts.tolist()])):
            if c is not None:
                out[i] = c
        return out

    def centres(self, points_px: list[tuple[float, float]]) -> list[tuple[float, float] | None]:
        """The centroids of a few points as plain floats (None: no stripe in the block)."""
        columns = self._axis == "columns"
        n_across, n_along = self._img.shape[:2]
        h_l = self._half
        cells = self._cells
        out: list[tuple[float, float] | None] = [None] * len(points_px)
        # A handful of points per call: plain Python per point beats two dozen array operations.
        todo: list[tuple[int, float, int, int]] = []
        for i, (x, y) in enumerate(points_px):
            along, across = (x, y) if columns else (y, x)
            if not (math.isfinite(along) and math.isfinite(across)):
                continue
            s0, r0 = math.floor(along), round(across)  # round() is half-to-even, as np.round
            # rows clipped at the image edge would shift the offsets: such blocks are refused
            if s0 < 1 or s0 + 2 > n_along - 1 or r0 - h_l < 0 or r0 + h_l > n_across - 1:
                continue
            todo.append((i, along, s0, r0))
        missing = [(s0, r0) for _, _, s0, r0 in todo if (s0, r0) not in cells]
        if missing:
            self._evaluate(missing)
        for i, along, s0, r0 in todo:
            c0, c1, good = cells[(s0, r0)]
            if not good:
                continue
            frac = along - s0
            centre = r0 + (1.0 - frac) * c0 + frac * c1
            out[i] = (along, centre) if columns else (centre, along)
        return out

    def _evaluate(self, missing: list[tuple[int, int]]) -> None:
        new = list(dict.fromkeys(missing))
        cell = np.array(new, dtype=np.int64)
        centre_new, ok_new = _line_centroids(self._img, cell[:, 0], cell[:, 1], self._half)
        for key, (c0, c1), good in zip(new, centre_new.tolist(), ok_new.tolist(), strict=True):
            self._cells[key] = (c0, c1, good)


def block_centroids_px(
    image: NDArray[np.uint8], points_px: FloatArray, half_height_px: int, *, axis: str = "columns"
) -> FloatArray:
    """The paper's grey centroid of the stripe in a 3 x H_l block centred on each point (n x 2, NaN: none).

    Each block is 3 scan lines along the stripe and ``2 * half_height_px + 1`` pixels across it, centred on
    the point's row (for ``axis="columns"``; its column for ``"rows"``). The block's median is the
    background; the profile is thresholded at 30 % of its peak over background before the centroid is
    taken, which keeps it unbiased on a saturated stripe. The centroid is interpolated between the two
    scan lines that bracket the point, so a sloping stripe gives no half-pixel rounding error. A block
    without stripe (flat) or outside the image gives NaN. (:class:`BlockCentroids` is the same, for many
    calls on one image.)
    """
    return BlockCentroids(image, half_height_px, axis=axis)(points_px)


def block_centroid_px(
    image: NDArray[np.uint8], point_px: FloatArray, half_height_px: int, *, axis: str = "columns"
) -> FloatArray | None:
    """:func:`block_centroids_px` for one point; None where the block holds no stripe."""
    c = block_centroids_px(
        image, np.asarray(point_px, dtype=np.float64).reshape(1, 2), half_height_px, axis=axis
    )
    return None if not np.all(np.isfinite(c[0])) else c[0]


def stripe_roi(
    box: tuple[float, float, float, float],
    axis: str,
    along: float,
    across: float,
    min_along_px: float = 0.0,
    drift: float = 0.0,
) -> tuple[float, float, float, float]:
    """The stripe ROI: the detected box widened along the stripe (substrate for the line fit on both sides,
    at least ``min_along_px``) and across it, by ``across`` of its size plus ``drift`` times the along
    widening (a stripe rising at that slope beyond the box stays inside)."""
    x1, y1, x2, y2 = (float(v) for v in box)
    w, h = x2 - x1, y2 - y1
    if axis == "columns":
        mx = max(along * w, min_along_px)
        my = across * h + drift * mx
    else:
        my = max(along * h, min_along_px)
        mx = across * w + drift * my
    return x1 - mx, y1 - my, x2 + mx, y2 + my


def stripe_axis(direction_px: FloatArray) -> str:
    """Scan by columns when the stripe runs closer to horizontal than vertical, else by rows."""
    return "columns" if abs(float(direction_px[0])) >= abs(float(direction_px[1])) else "rows"
