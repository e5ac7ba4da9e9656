"""The bead cross-section from the triangulated stripe: laser plane, substrate line, sub-pixel toes, apex.

Beyond the paper. The cascade and the refinement place B..E where a network learned to put them; here they
follow from the stripe's own geometry. All triangulated stripe points lie in the laser plane, so the
section is two-dimensional: a robust plane fit gives in-plane coordinates (s along the stripe from the left
toe towards the right one, r perpendicular to it towards the cameras). The substrate on both sides of the
bead is fitted by one line (the two sides are collinear on a flat part), the height above it is computed
for every stripe point, and each toe is where the bead flank meets the substrate: the flank band between a
noise-derived floor and 40 % of the height is fitted with s as a quadratic in height, evaluated at height 0
(exact to second order for parabolic, elliptic and circular caps, whose toes have finite contact angles),
where the band shows that curvature above its own scatter, else with a line: the laser speckle makes the
measured flank wavy, and a quadratic fitted to a wave swings its toe by a tenth of a millimetre from frame to
frame (``_fit_toe``).
Where the stripe breaks off between flank and substrate (black glue's dark flank, a flank too steep for the
cameras), the toe is where the stripe resumes on the substrate (``substrate_end_toe``): the substrate's
stripe runs up to the bead's edge, and that is the renderer's and DESIGN.md's toe.
The apex is the top of the profile above the chord D-E: found on a running median (glints on glossy glue
are single points above the crown) and placed by a robust quadratic over the whole crown (``apex_point``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from station.geometry import FloatArray
from station.measure.bead import A, B, C, D, E
from station.measure.stripe import median_f64


@dataclass(frozen=True)
class ToeSettings:
    min_points: int = 12  # fewer stripe points than this: no section
    plane_tol_mm: float = 0.08  # points farther from the laser plane are outliers (reflections, mismatches)
    substrate_degree: int = 1
    band_low_sigmas: float = 4.0  # the flank band starts this many noise sigmas above the substrate ...
    band_low_fraction: float = 0.04  # ... or at this fraction of the bead height, whichever is higher
    band_high_fraction: float = 0.4
    # the flank is fitted as s quadratic in height only where its curvature stands this many standard errors
    # above the fit's noise; else a line (the speckle's waviness makes a quadratic's extrapolation swing)
    curvature_sigmas: float = 5.0
    blur_mm: float = 0.1  # image blur (stripe width + smoothing) in the section plane; the pipeline sets it
    # Inside a gap between flank and substrate: "substrate" (where the stripe resumes on the substrate, the
    # data's own toe), "seed" (the refined cascade point, clamped to the gap) or "flank" (extrapolation).
    gap_toe: str = "substrate"
    gap_min_mm: float = 0.12  # a stretch without stripe longer than this ...
    gap_min_blurs: float = 1.2  # ... and than this many blurs is a gap, if it ends on the substrate
    long_gap_mm: float = 0.25  # longer than this and than ...
    long_gap_blurs: float = 2.5  # ... this many blurs, it may end up to 3 band floors above it (blur)
    # ... and begin as low as this fraction of the band floor: a shallow flank of black glue fades to a thin
    # dim film before its stripe vanishes, so the last point before the hole may be the flank's foot
    long_gap_start_fraction: float = 0.3
    # ... and it ends at most this high (3 band floors are 0.7 mm on a 6 mm bead: a dropout in the middle of
    # a tall flank was taken for the gap to the substrate, and its end for the toe, 0.25 mm inside)
    long_gap_end_mm: float = 0.3
    gap_end_steps: float = 0.5  # the toe lies this many point spacings inward of the substrate end of a gap
    # with per-camera points (analyse_section's from_left): each camera's first substrate point after a gap
    # counts if it lies within this many spacings of the first of all, and its run's sub-pixel end
    # (run_end_mm) replaces it if that lies within gap_run_end_steps spacings of it
    gap_camera_steps: float = 4.0
    gap_run_end_steps: float = 8.0
    steep_landing: bool = True  # a flank that drops through the fit band between two samples lands at its toe
    # ... also when it drops through all but the lowest this fraction of the band: what follows is its foot,
    # or a low tail along the substrate (blooming beside a saturated stripe), not a flank to extrapolate
    steep_drop_fraction: float = 0.3
    exclusion_blurs: float = 1.5  # flank points nearer the toe than this many blurs are rounded by the blur
    min_side_mm: float = 0.4  # a substrate side shorter than this is "not visible"
    noise_floor_mm: float = 0.004
    # a point this much lower than the profile on both sides within ghost_reach_mm is a ghost (ghost_points)
    ghost_drop_mm: float = 0.1
    ghost_reach_mm: float = 0.06
    # a point this much higher than the profile on both sides within ghost_above_reach_mm is a ghost too
    # (0: off); the crown of dim black glue has real points 0.1 mm above their neighbours
    ghost_above_drop_mm: float = 0.3
    ghost_above_reach_mm: float = 0.1
    # a flank's foot (its first point on the substrate) is confirmed only if the flank does not rise again
    # above the band within this distance outward: a short run of low points inside a flank is a reflection
    foot_confirm_mm: float = 0.25
    foot_confirm_points: int = 3  # ... with at least this many points (a spike of one or two is an outlier)
    # the bead: a running median over this much stripe finds it (a narrower cluster of reflections cannot)
    apex_zone_mm: float = 0.3
    apex_zone_reach_mm: float = 1.0  # ... the moving average's highest point within this of it is its top
    # the apex: a running median of this many points finds the crown's top (a glint does not make one) and
    # a quadratic fitted to the crown (the run of points within this fraction of the height of the top, at
    # least apex_reach_mm either side), refitted without points off it by apex_clip_sigmas, places it
    apex_median_points: int = 7
    apex_top_fraction: float = 0.15
    apex_reach_mm: float = 0.5
    apex_clip_sigmas: float = 3.0
    # the seed's bead zone grows over stripe next to it that stands above the substrate line (passes; 0 off)
    zone_growth_passes: int = 3
    zone_growth_margin_mm: float = 0.15  # ... and this much beyond it


@dataclass
class Section:
    """The section found in the stripe points (left camera frame, mm)."""

    keypoints_mm: FloatArray  # 5 x 3, A..E
    plane_origin_mm: FloatArray
    plane_normal: FloatArray
    axis_s: FloatArray  # unit vector along the stripe, in the plane
    axis_r: FloatArray  # unit vector in the plane, perpendicular to axis_s, towards the cameras
    s_mm: FloatArray  # in-plane coordinates of the inlier stripe points, sorted by s
    r_mm: FloatArray
    height_above_substrate_mm: FloatArray
    profile_mm: FloatArray  # inlier stripe points (3D), sorted by s
    noise_mm: float
    plane_rms_mm: float
    inlier_fraction: float
    flags: list[str] = field(default_factory=list)


def fit_plane(
    points_mm: FloatArray, tol_mm: float, iterations: int = 3
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Least-squares plane through the points, refitted on the inliers (distance <= tol_mm) a few times."""
    inl = np.ones(len(points_mm), dtype=bool)
    origin = points_mm.mean(axis=0)
    normal = np.array([0.0, 0.0, 1.0])
    for it in range(iterations):
        # the first pass takes every point: the points and their mean as they are, without copies
        pts = points_mm if it == 0 else points_mm[inl]
        if len(pts) < 3:
            break
        if it:
            origin = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - origin, full_matrices=False)
        normal = vt[2]
        new = np.abs((points_mm - origin) @ normal) <= tol_mm
        if bool((new == inl).all()) or np.count_nonzero(new) < 3:  # np.array_equal, np.sum
            break
        inl = new
    return origin, normal, inl


def _polyfit(x: FloatArray, y: FloatArray, degree: int) -> FloatArray:
    """``np.polyfit`` (highest power first) by the centred normal equations for a line or a parabola.

    The section fits a few dozen to a few hundred points a dozen times; ``np.polyfit``'s scaled SVD costs
    ten times more there, and centring keeps the normal equations as well conditioned as the data.
    """
    deg = min(degree, max(len(x) - 1, 0))
    if len(x) <= deg or deg == 0:
        return np.array([float(np.mean(y))])
    if deg > 2:
        out: FloatArray = np.polyfit(x, y, deg)
        return out
    # np.mean's own arithmetic (one pairwise sum, divided by the count) without its wrapper
    xm, ym = float(x.sum() / len(x)), float(y.sum() / len(y))
    t, v = x - xm, y - ym
    stt = float(t @ t)
    if stt <= 0.0:
        out = np.polyfit(x, y, deg)  # all x equal: np.polyfit's answer (and warning)
        return out
    if deg == 1:
        b = float(t @ v) / stt
        return np.array([b, ym - b * xm])
    t2 = t * t
    m = np.array([[float(t2 @ t2), float(t2 @ t), stt], [float(t2 @ t), stt, 0.0], [stt, 0.0, float(len(t))]])
    rhs = np.array([float(t2 @ v), float(t @ v), 0.0])
    try:
        c2, c1, c0 = np.linalg.solve(m, rhs)
    except np.linalg.LinAlgError:
        out = np.polyfit(x, y, deg)
        return out
    c0 += ym
    return np.array([c2, c1 - 2.0 * c2 * xm, c2 * xm * xm - c1 * xm + c0])


def _inverse_00(m: FloatArray) -> float:
    """``np.linalg.pinv(m)[0, 0]`` of a symmetric 3 x 3 normal matrix, by its cofactor (a third of the cost
    of pinv's SVD; the value only sets a significance test). A near-singular matrix goes to pinv, whose
    cut-off of small singular values then matters."""
    a00, a01, a02 = float(m[0, 0]), float(m[0, 1]), float(m[0, 2])
    a11, a12, a22 = float(m[1, 1]), float(m[1, 2]), float(m[2, 2])
    c00 = a11 * a22 - a12 * a12
    det = a00 * c00 + a01 * (a02 * a12 - a01 * a22) + a02 * (a01 * a12 - a02 * a11)
    scale = max(abs(a00), abs(a11), abs(a22))
    if not (math.isfinite(det) and det > 1e-9 * scale**3):
        return float(np.linalg.pinv(m)[0, 0])
    return c00 / det


def _fit_toe(
    s_band: FloatArray, h_band: FloatArray, floor: float, curvature_sigmas: float = 5.0
) -> float | None:
    """s at height 0 of the flank band: s as a quadratic in h where the band shows its curvature, else a line.

    A cap's flank is curved (the quadratic is exact to second order for parabolic, elliptic and circular
    caps), but the speckle makes the measured flank wavy over a few tenths of a millimetre, and a quadratic
    fitted to a wave extrapolates to the substrate with a swing of a tenth of a millimetre from one frame to
    the next. So the quadratic term is kept only when it stands ``curvature_sigmas`` standard errors clear
    of the band's own scatter; a line through a wavy band is the steadier estimate of where it lands.
    """
    n = len(s_band)
    span = float(h_band.max() - h_band.min()) if n else 0.0  # np.ptp
    if n < 2 or span <= 0.0:
        return None
    if n >= 6 and span > 4.0 * floor:
        design = np.empty((n, 3))
        design[:, 0] = h_band**2
        design[:, 1] = h_band
        design[:, 2] = 1.0
        coef, *_ = np.linalg.lstsq(design, s_band, rcond=None)
        res = s_band - design @ coef
        var = float(res @ res) / max(n - 3, 1)
        se = float(np.sqrt(max(var * _inverse_00(design.T @ design), 1e-30)))
        if abs(float(coef[0])) > curvature_sigmas * se:
            return float(coef[2])
    return float(_polyfit(h_band, s_band, 1)[1])  # s at h = 0


def foot_index(
    s: FloatArray, h: FloatArray, *, floor: float, high: float, confirm_mm: float, confirm_points: int = 3
) -> int | None:
    """The flank's foot: the first point (from the apex outwards) under ``floor`` that the flank does not
    rise back from, with ``confirm_points`` points above ``high`` within ``confirm_mm`` outward.

    Glossy glue's reflections can put a short run of points at about the substrate's height in a hole of
    the flank (the stripe mirrored onto the substrate and triangulated into the laser plane); wider than
    ``ghost_points`` reaches, such a run became the foot and put the toe a millimetre inside the bead in one
    frame of ten. The substrate beyond a real foot stays low.
    """
    under = np.nonzero(h < floor)[0]
    if confirm_mm <= 0.0:
        return int(under[0]) if len(under) else None
    for f in under:
        beyond = np.nonzero(np.abs(s[f:] - s[f]) <= confirm_mm)[0] + f
        if int(np.sum(h[beyond] > high)) < confirm_points:
            return int(f)
    return None


def _flank_toe(
    s: FloatArray,
    h: FloatArray,
    *,
    low: float,
    high: float,
    floor: float,
    blur_mm: float,
    exclusion_blurs: float = 3.0,
    landing: bool = False,
    drop_fraction: float = 0.0,
    curvature_sigmas: float = 5.0,
    confirm_mm: float = 0.0,
    confirm_points: int = 3,
    foot: int | str | None = "search",
) -> float | None:
    """s where the flank reaches height 0, for one side of the apex.

    ``s``/``h`` run from the apex outwards. The foot is the first point under ``floor`` (the substrate
    noise). The image blur rounds the corner between flank and substrate within about 3 ``blur_mm`` of
    it, so the flank is fitted (s as a quadratic in h where the band shows curvature, else a line:
    ``_fit_toe``) on the band between ``low``
    and ``high`` that lies farther than that from the current toe estimate, and extrapolated to h = 0; the
    estimate is iterated from the foot. The toe stays between the fitted band and the foot. ``foot`` is
    :func:`foot_index` of these arguments when the caller has it already ("search": find it here).

    With ``landing``, a flank too steep to sample lands at its toe: when no point lies in the band, and when
    the flank drops from above the band to its lowest ``drop_fraction`` between two samples. In the second
    case the points left in the band are a low tail along the substrate (blooming beside a saturated stripe
    made one, 0.05-0.2 mm high and 0.5 mm long, on 1 of 3 renders of a bead), and a line through them put
    the toe at the tail's end, 0.5 mm out.
    """
    if isinstance(foot, str):
        found = foot_index(s, h, floor=floor, high=high, confirm_mm=confirm_mm, confirm_points=confirm_points)
    else:
        found = foot
    if found is None:
        return None
    foot = found
    s_foot = float(s[foot])
    tops = np.nonzero(h[:foot] > high)[0]
    start = int(tops[-1]) + 1 if len(tops) else 0
    flank = np.arange(start, foot)
    flank = flank[h[flank] >= low]
    if landing and len(flank) >= 2 and float(h[flank].max()) < low + drop_fraction * (high - low):
        return float(s[flank[0]])  # where the steep drop lands
    if len(flank) < 2 and landing:
        # The flank drops from above the band to (almost) the substrate between two samples: too steep to
        # sample (as in a gap), so the toe is where the stripe lands on the substrate.
        below = np.arange(start, foot + 1)
        below = below[h[below] < low]
        if len(below):
            return float(s[below[0]])
    if len(flank) < 2:
        i0 = max(foot - 1, 0)
        h0, h1 = float(h[i0]), float(h[foot])
        t = h0 / (h0 - h1) if h0 != h1 else 0.0
        return float(s[i0] + t * (s[foot] - s[i0]))
    toe = s_foot
    for _ in range(4):
        far = np.hypot(s[flank] - toe, h[flank]) >= exclusion_blurs * blur_mm
        band = flank[far] if np.sum(far) >= 2 else flank[: max(2, len(flank) // 2)]
        new = _fit_toe(s[band], h[band], floor, curvature_sigmas)
        if new is None:
            break
        inner = float(s[band[-1]])
        new = float(np.clip(new, min(inner, s_foot), max(inner, s_foot)))
        if abs(new - toe) < 1e-4:
            toe = new
            break
        toe = new
    return toe


def ghost_points(
    s: FloatArray, h: FloatArray, *, reach_mm: float, drop_mm: float, above: bool = False
) -> NDArray[np.bool_]:
    """Points far under the profile on both sides: reflections of the stripe, not the surface.

    The section of a bead is a single-valued curve over s (the laser meets the surface once at each place
    along the stripe), so a point with higher points on both sides within ``reach_mm`` along s, each more
    than ``drop_mm`` above it, is a secondary stripe: glossy glue reflects the laser onto the substrate under
    it, and where the reflection triangulates into the laser plane it sits under the bead's top, near the
    substrate height, and became the foot of a flank (a toe 1.5 mm inside the bead in 2 of 4 re-renders of
    a bead). A toe has higher points on its inner side only, so it is never one. ``s`` is sorted.

    ``above``: points far *over* the profile on both sides instead. Glossy white glue threw groups of 2-4
    points up to 2.6 mm above its flank, the top one above the crown, where the apex's running median took
    it (a 5.1 mm bead measured 3.7 mm high). Only a peak sharper than any bead's crown has that shape.
    """
    if above:
        return ghost_points(s, -np.asarray(h), reach_mm=reach_mm, drop_mm=drop_mm)
    n = len(s)
    if n < 3:
        return np.zeros(n, dtype=bool)
    idx = np.arange(n)
    lo = np.searchsorted(s, s - reach_mm, side="left")
    hi = np.searchsorted(s, s + reach_mm, side="right")
    reach = int(max((idx - lo).max(), (hi - 1 - idx).max(), 0))
    if reach == 0:
        return np.zeros(n, dtype=bool)
    # the highest point within reach on each side: every point against its ``reach`` neighbours each way at
    # once (a reach x n table over a copy of h padded with -inf, reduced over its short axis), not a loop
    padded = np.concatenate([np.full(reach, -np.inf), h, np.full(reach, -np.inf)])
    steps = np.arange(1, reach + 1)
    before = idx[None, :] - steps[:, None]  # reach x n
    after = idx[None, :] + steps[:, None]
    left = padded[before + reach]
    left[before < lo[None, :]] = -np.inf
    right = padded[after + reach]
    right[after > hi[None, :] - 1] = -np.inf
    left_max, right_max = left.max(axis=0), right.max(axis=0)
    out: NDArray[np.bool_] = (left_max > h + drop_mm) & (right_max > h + drop_mm)
    return out


def substrate_end_toe(
    s: FloatArray,
    g: int,
    *,
    steps: float = 0.5,
    cam: NDArray[np.int64] | None = None,
    end_s: FloatArray | None = None,
    camera_steps: float = 4.0,
    run_end_steps: float = 8.0,
) -> float:
    """The toe of a flank whose stripe breaks off before the substrate: where the stripe resumes on the
    substrate, moved ``steps`` point spacings back towards the bead.

    ``s`` runs from the apex outwards and the gap lies between samples ``g`` and ``g + 1``. The stripe on the
    substrate runs up to the bead's edge (black glue swallows the laser on the flank; a flank too steep for
    the cameras leaves the same hole), so the first substrate point after the gap is the last stripe sample
    before the edge: the edge itself lies between it and the next, unseen, sample. The spacing is the mean
    over the next 16 points (their span over their count): the cloud interleaves the two cameras' centres,
    often in near-coincident pairs, so the median of single steps flips between the pairs' offset and a
    pixel's footprint from one frame to the next, and so did the toe. No seed is needed, so the toe is the
    data's in a one-sided detection too.

    With ``cam`` (per point: 1 left camera, 0 right, -1 unknown) each camera gives its own estimate: its
    first point after the gap (within ``camera_steps`` spacings of the first of all), or where that point's
    run of stripe ends to sub-pixel (``end_s``, the s of ``StripeCloud.run_end_mm``; NaN where none). The
    toe is their mean. The two cameras' pixel footprints nearly coincide on the section, so the first point
    of all jumps by a whole footprint in both at once; the sub-pixel ends do not, and their errors (the
    speckle at each camera's end) are independent (correlation 0.1 on 80 gap toes), so the mean halves
    their variance.
    """
    s_sub = float(s[g + 1])
    after = s[g + 1 : g + 17]
    spacing = float(abs(after[-1] - after[0]) / (len(after) - 1)) if len(after) >= 4 else 0.0
    inward = float(np.sign(s[g] - s[g + 1]))
    if cam is not None and len(after) >= 4:
        cams = cam[g + 1 : g + 17]
        ends = end_s[g + 1 : g + 17] if end_s is not None else np.full(len(after), np.nan)
        estimates = []
        for c in (0, 1):
            mine = np.nonzero(cams == c)[0]
            if len(mine) == 0 or abs(float(after[mine[0]] - after[0])) > camera_steps * spacing:
                continue
            first, end = float(after[mine[0]]), float(ends[mine[0]])
            if np.isfinite(end) and abs(end - first) <= run_end_steps * spacing:
                estimates.append(end)
            else:
                estimates.append(first + inward * steps * spacing)
        if estimates:
            return float(np.mean(estimates))
    return s_sub + inward * steps * spacing


def _substrate(
    s: FloatArray, r: FloatArray, outside: NDArray[np.bool_], seeded: bool, cfg: ToeSettings
) -> tuple[FloatArray, FloatArray, float]:
    """The substrate line fitted to the points near it among ``outside`` (all points near it, unseeded):
    its coefficients, every point's height above it (mm) and the substrate's noise (robust sigma, mm)."""
    noise = cfg.noise_floor_mm
    coef = _polyfit(s[outside], r[outside], cfg.substrate_degree)
    prev_near: NDArray[np.bool_] | None = None
    height: FloatArray | None = None
    for _ in range(4):
        res = r - np.polyval(coef, s)
        res_out = res[outside]
        noise = max(1.4826 * median_f64(np.abs(res_out - median_f64(res_out))), cfg.noise_floor_mm)
        near = np.abs(res) <= max(3.0 * noise, 2 * cfg.noise_floor_mm)
        if seeded:
            near &= outside
        else:
            outside = near
        if prev_near is not None and bool((near == prev_near).all()):
            # the same points as the fit in hand came from: every further pass would repeat this one (the
            # same line, residuals and noise), so the loop has its answer
            height = res
            break
        if np.count_nonzero(near) < 4:
            break
        coef = _polyfit(s[near], r[near], cfg.substrate_degree)
        prev_near = near
    if height is None:
        height = r - np.polyval(coef, s)
    return coef, height, noise


def _grown_zone(
    s: FloatArray, height: FloatArray, zone: tuple[float, float], floor_mm: float, margin_mm: float
) -> tuple[float, float]:
    """The bead zone widened on each side over the stripe next to it that stands above ``floor_mm``
    (a 5-point running mean of the height), plus ``margin_mm``; a side with nothing above stays."""
    smooth = np.convolve(height, np.ones(5) / 5.0, mode="same") if len(height) >= 5 else height
    lo, hi = zone
    left = np.nonzero(s < lo)[0][::-1]  # outward from the zone, s is sorted
    right = np.nonzero(s > hi)[0]
    edges = []
    for idx, side in ((left, -1.0), (right, 1.0)):
        low = np.nonzero(smooth[idx] <= floor_mm)[0]
        n_up = int(low[0]) if low.size else idx.size
        edges.append(float(s[idx[n_up - 1]]) + side * margin_mm if n_up > 0 else None)
    new_lo = lo if edges[0] is None else min(lo, edges[0])
    new_hi = hi if edges[1] is None else max(hi, edges[1])
    return new_lo, new_hi


def analyse_section(
    points_mm: FloatArray,
    *,
    initial_keypoints_mm: FloatArray | None = None,
    settings: ToeSettings | None = None,
    from_left: NDArray[np.bool_] | None = None,
    run_end_mm: FloatArray | None = None,
) -> Section | None:
    """The section from triangulated stripe points (N x 3, left camera frame). None when too few points.

    ``from_left`` and ``run_end_mm`` (``StripeCloud.from_left``, ``.run_end_mm``, per point) let a gap's toe
    come from each camera's own sub-pixel stripe end (:func:`substrate_end_toe`); without them it is the
    first point after the gap.

    ``initial_keypoints_mm`` (A..E, e.g. the refined cascade points) orient the stripe (D before E) and
    seed the bead zone; without them the zone comes from the height profile alone.
    """
    cfg = settings or ToeSettings()
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    # which camera's stripe centre each point came from (StripeCloud.from_left): -1 where unknown
    cam = np.full(len(pts), -1, dtype=np.int64)
    if from_left is not None and len(from_left) == len(pts):
        cam = np.asarray(from_left, dtype=bool).astype(np.int64)
    ends = np.full((len(pts), 3), np.nan)
    if run_end_mm is not None and len(run_end_mm) == len(pts):
        ends = np.asarray(run_end_mm, dtype=np.float64).reshape(-1, 3)
    finite = np.all(np.isfinite(pts), axis=1)
    pts, cam, ends = pts[finite], cam[finite], ends[finite]
    if len(pts) < cfg.min_points:
        return None
    origin, normal, inl = fit_plane(pts, cfg.plane_tol_mm)
    n_inl = int(np.count_nonzero(inl))
    if n_inl < cfg.min_points:
        return None
    inlier_fraction = n_inl / len(inl)  # np.mean of the flags, exactly
    plane_rms = float(np.sqrt(np.mean(((pts[inl] - origin) @ normal) ** 2)))
    pts, cam, ends = pts[inl], cam[inl], ends[inl]
    centred = pts - origin
    centred -= np.outer(centred @ normal, normal)  # project into the plane
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    axis_s = vt[0] - (vt[0] @ normal) * normal
    axis_s /= np.linalg.norm(axis_s)
    if initial_keypoints_mm is not None:
        if float((initial_keypoints_mm[E] - initial_keypoints_mm[D]) @ axis_s) < 0:
            axis_s = -axis_s
    elif axis_s[0] < 0:
        axis_s = -axis_s
    # np.cross, written out (the same products and differences, without its general-shape overhead)
    (n0, n1, n2), (a0, a1, a2) = normal.tolist(), axis_s.tolist()
    axis_r = np.array([n1 * a2 - n2 * a1, n2 * a0 - n0 * a2, n0 * a1 - n1 * a0])
    if float(axis_r @ -origin) < 0:  # towards the cameras (the left camera sits at the origin)
        axis_r = -axis_r
    s = centred @ axis_s
    r = centred @ axis_r
    order = np.argsort(s)
    s, r, pts, cam, ends = s[order], r[order], pts[order], cam[order], ends[order]
    end_s = (ends - origin) @ axis_s  # NaN where the point ends no run
    flags: list[str] = []

    # --- substrate: points outside the bead zone, refitted on those near the line
    seeded = initial_keypoints_mm is not None
    if initial_keypoints_mm is not None:
        k = (initial_keypoints_mm - origin) @ axis_s
        s_left, s_right = float(min(k[D], k[B])), float(max(k[E], k[C]))
        margin = 0.15 * max(s_right - s_left, 0.5) + 0.1
        outside = (s < s_left - margin) | (s > s_right + margin)
        if np.sum(outside) < 4:
            seeded = False
    if not seeded:
        # No seed zone: the bead is what stands up from the line. Fit, keep the lower 60 %, refit, a few
        # times, so the line settles on the substrate however much of the stripe the bead takes.
        outside = np.ones(len(s), dtype=bool)
        for _ in range(4):
            coef = _polyfit(s[outside], r[outside], cfg.substrate_degree)
            res = r - np.polyval(coef, s)
            outside = res <= np.percentile(res[outside], 60.0)
    coef, height, noise = _substrate(s, r, outside, seeded, cfg)
    if seeded and cfg.zone_growth_passes > 0:
        # The seed's zone may end on a long shallow flank (O-Net reads an asymmetric bead as a symmetric one
        # and puts its toe a quarter of the bead inside): its lower part then counts as substrate and tilts
        # the line, and the toe lands on the flank (a 14.3 mm bead measured 12.0 mm). The zone grows over
        # the stripe that still stands up from the line, and the line is fitted again without it.
        zone = (s_left - margin, s_right + margin)
        for _ in range(cfg.zone_growth_passes):
            grown = _grown_zone(s, height, zone, 2.0 * noise, cfg.zone_growth_margin_mm)
            if grown == zone:
                break
            wider = (s < grown[0]) | (s > grown[1])
            if np.count_nonzero(wider) < 4:
                break
            zone, outside = grown, wider
            coef, height, noise = _substrate(s, r, outside, seeded, cfg)
    # Nothing real lies under the substrate: points well below it are corner artefacts or mismatches
    # (expected near every toe, so they are dropped without a flag).
    above_floor = height >= -max(5.0 * noise, 0.03)
    n_above = int(np.count_nonzero(above_floor))
    if cfg.min_points <= n_above < len(above_floor):  # np.sum, not np.all
        s, r, pts, height = s[above_floor], r[above_floor], pts[above_floor], height[above_floor]
        cam, end_s = cam[above_floor], end_s[above_floor]
    if cfg.ghost_drop_mm > 0 or cfg.ghost_above_reach_mm > 0:
        drop = max(cfg.ghost_drop_mm, 10.0 * noise)
        real = np.ones(len(s), dtype=bool)
        if cfg.ghost_drop_mm > 0:
            real &= ~ghost_points(s, height, reach_mm=cfg.ghost_reach_mm, drop_mm=drop)
        if cfg.ghost_above_reach_mm > 0:
            up = max(cfg.ghost_above_drop_mm, drop)
            real &= ~ghost_points(s, height, reach_mm=cfg.ghost_above_reach_mm, drop_mm=up, above=True)
        if np.sum(real) >= cfg.min_points and not np.all(real):
            s, r, pts, height, cam = s[real], r[real], pts[real], height[real], cam[real]
            end_s = end_s[real]

    # --- apex and the bead run around it
    k_smooth = 5 if len(height) >= 15 else 1
    smooth = np.convolve(height, np.ones(k_smooth) / k_smooth, mode="same")
    i_apex = int(np.argmax(smooth))
    if len(height) >= 15:
        # A cluster of a few reflections high above the substrate (glossy glue mirrors the stripe upwards
        # too) can outweigh the crown in a short moving average and become the apex of nothing. A running
        # median over apex_zone_mm of stripe cannot be won by a cluster narrower than half of it: it finds
        # the bead, and the apex is the moving average's top within apex_zone_reach_mm of it.
        spacing = max(median_f64(np.diff(s)), 1e-6)
        k_zone = int(np.clip(round(cfg.apex_zone_mm / spacing), 5, 41))
        i_zone = int(np.argmax(_running_median(height, k_zone)))
        around = np.nonzero(np.abs(s - s[i_zone]) <= cfg.apex_zone_reach_mm)[0]
        i_apex = int(around[np.argmax(smooth[around])])
    h_max = float(smooth[i_apex])
    if h_max < max(6.0 * noise, 0.03):
        # Flat where the stripe was seen. If the seed's bead zone is mostly without stripe (black glue
        # swallows the laser), the bead was not seen rather than absent: say which.
        seen = True
        if initial_keypoints_mm is not None:
            k = (np.asarray(initial_keypoints_mm, dtype=np.float64) - origin) @ axis_s
            z_lo, z_hi = float(min(k[D], k[B])), float(max(k[E], k[C]))
            if z_hi - z_lo > 0.2:
                bins = np.arange(z_lo, z_hi + 0.1, 0.1)
                hist, _ = np.histogram(s, bins=bins)
                seen = bool(np.mean(hist > 0) >= 0.5)
        flags.append("no_bead_in_profile" if seen else "bead_zone_unseen")
        flat = _section(pts, s, r, height, origin, normal, axis_s, axis_r, None, noise, plane_rms, flags)
        flat.inlier_fraction = inlier_fraction
        return flat
    lo = max(cfg.band_low_sigmas * noise, cfg.band_low_fraction * h_max)
    hi = max(cfg.band_high_fraction * h_max, lo + 3.0 * noise)
    seed_s = None
    if initial_keypoints_mm is not None:
        seed_s = (np.asarray(initial_keypoints_mm, dtype=np.float64) - origin) @ axis_s
    toes: list[float] = []
    bead_ends: list[FloatArray | None] = []  # B (C) where the stripe breaks between bead and substrate
    gap_mm = max(cfg.gap_min_mm, cfg.gap_min_blurs * cfg.blur_mm)
    long_gap_mm = max(cfg.long_gap_mm, cfg.long_gap_blurs * cfg.blur_mm)
    for outward, side_name in ((-1, "left"), (1, "right")):
        idx = np.arange(i_apex, -1, -1) if outward < 0 else np.arange(i_apex, len(s))
        s_side, h_side = s[idx], height[idx]
        # the flank's foot, found once for the flank fit and the gap search below
        found = foot_index(
            s_side,
            h_side,
            floor=2.0 * noise,
            high=hi,
            confirm_mm=cfg.foot_confirm_mm,
            confirm_points=cfg.foot_confirm_points,
        )
        toe = _flank_toe(
            s_side,
            h_side,
            low=lo,
            high=hi,
            floor=2.0 * noise,
            blur_mm=cfg.blur_mm,
            exclusion_blurs=cfg.exclusion_blurs,
            landing=cfg.steep_landing,
            drop_fraction=cfg.steep_drop_fraction,
            curvature_sigmas=cfg.curvature_sigmas,
            confirm_mm=cfg.foot_confirm_mm,
            confirm_points=cfg.foot_confirm_points,
            foot=found,
        )
        bead_end = None
        # A stretch without stripe between the flank and the substrate (black glue's dark flank, a flank too
        # steep for the cameras, a laser shadow): the stripe resumes on the substrate at the bead's edge, so
        # that end of the gap is the toe (``substrate_end_toe``). The older rules are kept for comparison:
        # the seed (refined cascade points) clamped to the gap, or the flank's extrapolation.
        foot_i = found if found is not None else len(s_side) - 1
        # gaps up to the foot, and the one right after it (a long gap may start at the foot: see below)
        jumps = np.nonzero(np.abs(np.diff(s_side[: foot_i + 2])) > gap_mm)[0]
        # the gap nearest the substrate (the last going outward) that spans a drop from flank to substrate
        for g in jumps[::-1]:
            h_in, h_out = float(h_side[g]), float(h_side[g + 1])
            # a long hole may end a little above the substrate (blur); a short one is a gap only if it lands
            # on the substrate, else it is a sampling hole in a shallow flank
            long_gap = abs(float(s_side[g + 1] - s_side[g])) > long_gap_mm
            start_ok = h_in >= (cfg.long_gap_start_fraction * lo if long_gap else lo)
            end_max = min(3.0 * lo, max(cfg.long_gap_end_mm, lo)) if long_gap else lo
            if start_ok and h_out < end_max:
                flags.append(f"{side_name}_stripe_gap")
                s_in, s_out = float(s_side[g]), float(s_side[g + 1])
                lo_s, hi_s = min(s_in, s_out), max(s_in, s_out)
                flank_inside = toe is not None and lo_s <= toe <= hi_s
                if cfg.gap_toe == "substrate":
                    toe = substrate_end_toe(
                        s_side,
                        g,
                        steps=cfg.gap_end_steps,
                        cam=cam[idx],
                        end_s=end_s[idx],
                        camera_steps=cfg.gap_camera_steps,
                        run_end_steps=cfg.gap_run_end_steps,
                    )
                elif cfg.gap_toe == "flank" and flank_inside:
                    pass  # the flank's extrapolation to the substrate, where it lands inside the gap
                elif seed_s is not None:
                    d_i, b_i = (D, B) if outward < 0 else (E, C)
                    toe = float(np.clip(seed_s[d_i], lo_s, hi_s))
                    b_s = float(np.clip(seed_s[b_i], lo_s, hi_s))
                    if abs(b_s - toe) > 2.0 * cfg.blur_mm:
                        b_pt = np.asarray(initial_keypoints_mm, dtype=np.float64)[b_i]
                        bead_end = b_pt - float((b_pt - origin) @ normal) * normal  # into the laser plane
                else:
                    # Unseeded (one image detected, or no detector): nothing places the toe inside the gap.
                    # The flank's extrapolation or the gap's middle is reported, flagged as unreliable.
                    inside = toe is not None and lo_s <= toe <= hi_s
                    toe = toe if inside else 0.5 * (s_in + s_out)
                    flags.append(f"{side_name}_toe_in_unseeded_gap")
                break
        if toe is None:
            flags.append(f"{side_name}_toe_not_found")
            toe = float(s[idx[-1]])
        side_len = (toe - float(s[0])) if outward < 0 else (float(s[-1]) - toe)
        if side_len < cfg.min_side_mm:
            flags.append(f"{side_name}_substrate_not_visible")
        toes.append(toe)
        bead_ends.append(bead_end)
    s_toe = np.array(toes)
    if not s_toe[1] - s_toe[0] > max(2.0 * cfg.blur_mm, 0.05):
        flags.append("degenerate_section")
        bad = _section(pts, s, r, height, origin, normal, axis_s, axis_r, None, noise, plane_rms, flags)
        bad.inlier_fraction = inlier_fraction
        return bad
    r_toe = np.polyval(coef, s_toe)
    kp = np.zeros((5, 3))
    toe_3d = _to3d(origin, axis_s, axis_r, s_toe, r_toe)
    kp[D] = kp[B] = toe_3d[0]
    kp[E] = kp[C] = toe_3d[1]
    if bead_ends[0] is not None:
        kp[B] = bead_ends[0]
    if bead_ends[1] is not None:
        kp[C] = bead_ends[1]
    # --- apex: farthest from the chord D-E, to sub-sample with a local fit in chord coordinates
    top = apex_point(
        s,
        r,
        s_toe,
        r_toe,
        noise_mm=noise,
        median_points=cfg.apex_median_points,
        top_fraction=cfg.apex_top_fraction,
        reach_mm=cfg.apex_reach_mm,
        clip_sigmas=cfg.apex_clip_sigmas,
    )
    kp[A] = _to3d(origin, axis_s, axis_r, top[:1], top[1:])[0]
    if seed_s is not None:
        # No stripe where the seed puts the apex (black glue swallowing the laser on the crown): the data
        # cannot show the top, so the seed's apex (in the laser plane) stands in, and the flag says so.
        reach = max(0.5, 0.1 * float(s_toe[1] - s_toe[0]))
        if not np.any(np.abs(s - seed_s[A]) <= reach):
            flags.append("apex_unseen")
            a_pt = np.asarray(initial_keypoints_mm, dtype=np.float64)[A]
            kp[A] = a_pt - float((a_pt - origin) @ normal) * normal
    section = _section(pts, s, r, height, origin, normal, axis_s, axis_r, kp, noise, plane_rms, flags)
    section.inlier_fraction = inlier_fraction
    return section


@functools.lru_cache(maxsize=64)
def _window_index(n: int, k: int) -> NDArray[np.intp]:
    """Indices of the n - k + 1 windows of k consecutive values (one window per row)."""
    out: NDArray[np.intp] = np.arange(n - k + 1)[:, None] + np.arange(k)[None, :]
    out.setflags(write=False)
    return out


def _running_median(values: FloatArray, k: int) -> FloatArray:
    k = max(1, min(int(k), len(values)))
    k -= 1 - k % 2  # odd
    if k <= 1:
        return np.asarray(values, dtype=np.float64)
    vals = np.asarray(values, dtype=np.float64)
    n, half = len(vals), k // 2
    out: FloatArray = np.empty(n)
    windows = vals[_window_index(n, k)]  # (n - k + 1) x k, as sliding_window_view lays them out
    if np.isnan(vals).any():
        out[half : n - half] = np.median(windows, axis=1)  # NaN windows give NaN
    else:
        # the median of an odd window is its middle order statistic: one partition per row, the same value
        # as np.median (which partitions and averages that one element) at a third of the cost
        out[half : n - half] = np.partition(windows, half, axis=1)[:, half]
    # the ends take the first and last full window's median: a replicated end point would outvote its
    # neighbours there (a glint at the end of a short crown became its top)
    out[:half] = out[half]
    out[n - half :] = out[n - 1 - half]
    return out


def apex_point(
    s: FloatArray,
    r: FloatArray,
    s_toe: FloatArray,
    r_toe: FloatArray,
    *,
    noise_mm: float,
    median_points: int = 7,
    top_fraction: float = 0.15,
    reach_mm: float = 0.5,
    clip_sigmas: float = 3.0,
) -> FloatArray:
    """(s, r) of the apex: the top of the profile above the chord between the toes.

    The crown of glossy glue throws glints: single points a tenth of a millimetre or more off the surface,
    mostly above it, a different few in every frame. The highest point, or a short moving average's, follows
    them (it made the height of black glue jump by 0.2 mm between frames of the same bead). So the top is
    found on a running median of ``median_points``, and placed by a quadratic (in chord coordinates) fitted
    to the whole crown: the run of points around the top within ``top_fraction`` of its height above the
    chord, at least ``reach_mm`` either side, refitted without the points farther than ``clip_sigmas``
    robust sigmas from it. A convex fit, or one that would invent a top the data do not show, leaves the
    running median's top.
    """
    chord = np.array([s_toe[1] - s_toe[0], r_toe[1] - r_toe[0]])
    chord /= np.linalg.norm(chord)
    perp = np.array([-chord[1], chord[0]])
    t = (s - s_toe[0]) * chord[0] + (r - r_toe[0]) * chord[1]
    dist = (s - s_toe[0]) * perp[0] + (r - r_toe[0]) * perp[1]
    cand = np.nonzero((s > s_toe[0]) & (s < s_toe[1]))[0]
    if len(cand) == 0:
        cand = np.arange(len(s))
    med = _running_median(dist[cand], median_points)
    j = int(np.argmax(med))
    i_top = int(cand[j])
    t_top, d_top = float(t[i_top]), float(med[j])
    high = med >= (1.0 - top_fraction) * d_top
    j_lo, j_hi = j, j
    while j_lo > 0 and high[j_lo - 1]:
        j_lo -= 1
    while j_hi < len(cand) - 1 and high[j_hi + 1]:
        j_hi += 1
    t_lo = min(float(t[cand[j_lo]]), t_top - reach_mm)
    t_hi = max(float(t[cand[j_hi]]), t_top + reach_mm)
    win = cand[(t[cand] >= t_lo) & (t[cand] <= t_hi)]
    if len(win) >= 6:
        tw, dw = t[win], dist[win]
        keep = np.ones(len(win), dtype=bool)
        qd = _polyfit(tw, dw, 2)
        for _ in range(4):
            res = dw - np.polyval(qd, tw)
            scale = max(1.4826 * median_f64(np.abs(res[keep])), noise_mm)
            new = np.abs(res) <= clip_sigmas * scale
            if np.count_nonzero(new) < 6 or bool((new == keep).all()):  # np.sum, np.array_equal
                break
            keep = new
            qd = _polyfit(tw[keep], dw[keep], 2)
        if qd[0] < 0:
            t_q = float(np.clip(-qd[1] / (2 * qd[0]), tw[keep].min(), tw[keep].max()))
            d_q = float(np.polyval(qd, t_q))
            # the parabola may smooth the top, never invent one the data do not show: not above the
            # running median's top by more than the noise (a glint at the end of a short crown bends it up)
            if d_q <= d_top + 2.0 * noise_mm:
                t_top, d_top = t_q, d_q
    out: FloatArray = np.array([s_toe[0], r_toe[0]]) + t_top * chord + d_top * perp
    return out


def _to3d(
    origin: FloatArray, axis_s: FloatArray, axis_r: FloatArray, s: FloatArray, r: FloatArray
) -> FloatArray:
    out: FloatArray = (
        origin[None, :] + np.asarray(s)[:, None] * axis_s[None, :] + np.asarray(r)[:, None] * axis_r[None, :]
    )
    return out


def _section(
    pts: FloatArray,
    s: FloatArray,
    r: FloatArray,
    height: FloatArray,
    origin: FloatArray,
    normal: FloatArray,
    axis_s: FloatArray,
    axis_r: FloatArray,
    kp: FloatArray | None,
    noise: float,
    plane_rms: float,
    flags: list[str],
) -> Section:
    return Section(
        keypoints_mm=np.full((5, 3), np.nan) if kp is None else kp,
        plane_origin_mm=origin,
        plane_normal=normal,
        axis_s=axis_s,
        axis_r=axis_r,
        s_mm=s,
        r_mm=r,
        height_above_substrate_mm=height,
        profile_mm=pts,
        noise_mm=noise,
        plane_rms_mm=plane_rms,
        inlier_fraction=1.0,
        flags=flags,
    )


def safe_analyse_section(
    points_mm: FloatArray,
    *,
    initial_keypoints_mm: FloatArray | None = None,
    settings: ToeSettings | None = None,
    from_left: NDArray[np.bool_] | None = None,
    run_end_mm: FloatArray | None = None,
) -> Section | None:
    """:func:`analyse_section` that turns numerical failures on degenerate point sets into "no section".

    A frame of noise or a handful of collinear points can make a fit singular; the pipeline must answer
    with a result, never a traceback.
    """
    with np.errstate(all="ignore"):
        try:
            return analyse_section(
                points_mm,
                initial_keypoints_mm=initial_keypoints_mm,
                settings=settings,
                from_left=from_left,
                run_end_mm=run_end_mm,
            )
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            return None
