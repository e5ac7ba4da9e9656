"""Vectorised ray casting against the world: parts (height fields) and calibration boards (planes).

Rays are given in one common frame (usually a camera frame) together with ``frame2base``; each object is
intersected in its own frame. Hits are found by marching a bracket between the top of the bead layer and the
substrate, then bisecting it, so the hit is exact to ~1e-12 mm, which the ground truth relies on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from simulators.optics.imaging import row_norm
from simulators.world import (
    CalibrationBoard,
    Part,
    SegmentPlan,
    World,
    height_field_backend,
    packed_height_field,
)
from station.geometry import FloatArray, compose, invert

MARCH_STEPS = 28
BISECT_ITERS = 14
FALSI_ITERS = 5
SMALL_BATCH_RAYS = 600
SMALL_BATCH_SECTIONS = 3


@dataclass(frozen=True)
class Hits:
    """First hits of N rays: parameter t (inf = none), object index (-1 none; parts first, then boards)."""

    t: FloatArray
    obj: NDArray[np.int64]


def _to_frame(a2b: FloatArray, o: FloatArray, d: FloatArray) -> tuple[FloatArray, FloatArray]:
    r = a2b[:3, :3]
    return o @ r.T + a2b[:3, 3], d @ r.T


def _surface_gap(part: Part, pts: FloatArray, plan: SegmentPlan | None = None) -> FloatArray:
    z, _ = part.surface_z(pts[..., 0], pts[..., 1], plan)
    out: FloatArray = pts[..., 2] - z
    return out


def _plan(
    part: Part, o: FloatArray, d: FloatArray, t_lo: FloatArray, t_hi: FloatArray, speed_xy: FloatArray
) -> SegmentPlan | None:
    """The seam segment closest to every point of each ray's bracket [t_lo, t_hi], where provable (exact
    results, fewer numpy calls per height-field evaluation); None for beadless or one-segment seams."""
    if part.bead is None or len(part.seam.segments) < 2 or height_field_backend() == "numba":
        return None  # (the compiled height field searches all segments at no extra numpy calls)
    mid = o + (0.5 * (t_lo + t_hi))[:, None] * d
    return part.seam.segment_plan(mid[:, 0], mid[:, 1], 0.5 * (t_hi - t_lo) * speed_xy)


def _take(plan: SegmentPlan | None, rows: NDArray[np.intp]) -> SegmentPlan | None:
    return None if plan is None else plan.take(rows)


def hit_part(
    part: Part,
    o: FloatArray,
    d: FloatArray,
    *,
    steps: int = MARCH_STEPS,
    iters: int = BISECT_ITERS,
    precise: bool = True,
) -> FloatArray:
    """First-hit t of rays (part frame) with the part's surface (substrate + bead); inf where none.

    Rays whose whole bracket stays farther from the seam than the bead can reach hit the bare substrate
    and skip the march.
    """
    t_sub = part.substrate.intersect(o, d)
    hmax = part.max_bead_height_mm()
    finite = np.isfinite(t_sub)
    out = np.full(len(o), np.inf)
    if not np.any(finite):
        return out
    out[finite] = t_sub[finite]
    if hmax <= 0.0:
        return out
    idx = np.flatnonzero(finite)
    oo, dd, ts = o[idx], d[idx], t_sub[idx]
    rate = np.maximum(-dd[:, 2], 0.08)
    t_top = np.maximum(ts - 1.25 * (hmax + 0.1) / rate - 0.2, 0.0)
    p_sub = oo + ts[:, None] * dd
    speed_xy = row_norm(dd[:, :2])
    travel = (ts - t_top) * speed_xy
    margin = part.material_margin_mm(p_sub[:, 0], p_sub[:, 1])
    near = margin - travel < 0.05
    if not np.any(near):
        return out
    idx, oo, dd, ts, t_top = idx[near], oo[near], dd[near], ts[near], t_top[near]
    margin, speed_xy = margin[near], speed_xy[near]
    frac = np.linspace(0.0, 1.0, steps)
    if height_field_backend() == "numba":
        # the same march, bisection and regula falsi, compiled (simulators.optics.kernels)
        from simulators.optics.kernels import march_hits

        out[idx] = march_hits(
            np.ascontiguousarray(oo),
            np.ascontiguousarray(dd),
            np.ascontiguousarray(t_top),
            np.ascontiguousarray(ts),
            np.ascontiguousarray(margin),
            np.ascontiguousarray(speed_xy),
            frac,
            iters,
            precise,
            SMALL_BATCH_RAYS,
            packed_height_field(part),
            float(hmax),
        )
        return out
    plan = _plan(part, oo, dd, t_top, ts, speed_xy)
    tt = t_top[:, None] + (ts - t_top)[:, None] * frac[None, :]
    pts = oo[:, None, :] + tt[..., None] * dd[:, None, :]
    # Points higher above the substrate than any glue can reach, or provably away from the glue (the margin
    # to glue at the substrate hit shrinks at most by the in-plane distance from it), lie above the surface
    # (the ray is above the substrate before its first substrate hit): only the others need the glue.
    z_rel = pts[..., 2] - part.substrate.height_mm(pts[..., 0], pts[..., 1])
    low = (z_rel <= hmax) & (margin[:, None] - (ts[:, None] - tt) * speed_xy[:, None] < 0.05)
    below = np.zeros(z_rel.shape, dtype=bool)
    g_march = np.full(z_rel.shape, np.nan)  # the gaps evaluated (the regula falsi may reuse them)
    if np.any(low):
        g_march[low] = _surface_gap(part, pts[low], _take(plan, np.nonzero(low)[0]))
        below[low] = g_march[low] <= 0.0
    below[:, -1] = True  # the substrate hit bounds the search
    k = np.argmax(below, axis=1)
    rows = np.arange(len(idx))
    hi = tt[rows, k]
    lo = np.where(k > 0, tt[rows, np.maximum(k - 1, 0)], hi)
    active = k > 0
    if np.any(active):
        lo_a, hi_a = lo[active], hi[active]
        oa, da = oo[active], dd[active]
        # the brackets are now one march step long: most rays have one provably closest seam segment
        plan_a = _plan(part, oa, da, lo_a, hi_a, speed_xy[active])
        # Shrink the brackets by (m + 1) per pass, keeping the first crossing: bisection (m = 1) for many
        # rays; few rays are dominated by per-call overhead, so they take m = 3 (two bisections per pass).
        m = SMALL_BATCH_SECTIONS if len(lo_a) < SMALL_BATCH_RAYS else 1
        frac_m = np.arange(1, m + 1) / (m + 1)
        rows_a = np.arange(len(lo_a))
        passes = math.ceil(iters / math.log2(m + 1))
        # The gap at each bracket end, as evaluated when the end was set (nan: not evaluated yet): the
        # regula falsi below starts from them instead of evaluating both ends again (same points, same
        # numbers).
        g_lo = g_march[rows, np.maximum(k - 1, 0)][active]
        g_hi = g_march[rows, k][active]
        if m == 1:
            # plain bisection, written without the (length-1) grid axis: the same numbers, fewer calls
            half = frac_m[0]
            for _ in range(passes):
                mid = lo_a + (hi_a - lo_a) * half
                g_mid = _surface_gap(part, oa + mid[:, None] * da, plan_a)
                inside = g_mid <= 0.0
                hi_a = np.where(inside, mid, hi_a)
                g_hi = np.where(inside, g_mid, g_hi)
                lo_a = np.where(inside, lo_a, mid)
                g_lo = np.where(inside, g_lo, g_mid)
            passes = 0
        for _ in range(passes):
            grid = lo_a[:, None] + (hi_a - lo_a)[:, None] * frac_m[None, :]
            g = _surface_gap(part, oa[:, None, :] + grid[..., None] * da[:, None, :], plan_a)
            inside = g <= 0.0
            hit = inside.any(axis=1)
            first = np.argmax(inside, axis=1)
            before = np.maximum(first - 1, 0)
            new_lo = np.where(first > 0, grid[rows_a, before], lo_a)
            new_g_lo = np.where(first > 0, g[rows_a, before], g_lo)
            hi_a = np.where(hit, grid[rows_a, first], hi_a)
            g_hi = np.where(hit, g[rows_a, first], g_hi)
            lo_a = np.where(hit, new_lo, grid[:, -1])
            g_lo = np.where(hit, new_g_lo, g[:, -1])
        if precise:
            # Illinois regula falsi on the (now tiny, nearly linear) bracket: ~1e-12 mm in a few steps.
            for g_end, t_end in ((g_lo, lo_a), (g_hi, hi_a)):
                todo = np.flatnonzero(np.isnan(g_end))
                if len(todo):
                    g_end[todo] = _surface_gap(
                        part, oa[todo] + t_end[todo, None] * da[todo], _take(plan_a, todo)
                    )
            side = np.zeros(len(lo_a), dtype=np.int8)
            for _ in range(FALSI_ITERS):
                denom = g_lo - g_hi
                x = np.where(
                    denom > 0,
                    lo_a + (hi_a - lo_a) * g_lo / np.where(denom > 0, denom, 1.0),
                    0.5 * (lo_a + hi_a),
                )
                x = np.clip(x, lo_a, hi_a)
                g = _surface_gap(part, oa + x[:, None] * da, plan_a)
                inside = g <= 0.0
                hi_a = np.where(inside, x, hi_a)
                g_hi = np.where(inside, g, np.where(side == 1, 0.5 * g_hi, g_hi))
                lo_a = np.where(inside, lo_a, x)
                g_lo = np.where(inside, np.where(side == -1, 0.5 * g_lo, g_lo), g)
                side = np.where(inside, 1, -1).astype(np.int8)
        hi[active] = hi_a
    out[idx] = hi
    return out


def hit_board(board: CalibrationBoard, o: FloatArray, d: FloatArray) -> tuple[FloatArray, FloatArray]:
    """t of rays (board frame) with the board rectangle (incl. margin), and the hit's board (x, y)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[:, 2] / d[:, 2]
    xy = o[:, :2] + t[:, None] * d[:, :2]
    w, h = board.size_mm
    m = board.margin_mm
    inside = (xy[:, 0] >= -m) & (xy[:, 0] <= w + m) & (xy[:, 1] >= -m) & (xy[:, 1] <= h + m)
    ok = np.isfinite(t) & (t > 0) & inside
    return np.where(ok, t, np.inf), xy


def cast(world: World, frame2base: FloatArray, o: FloatArray, d: FloatArray, *, precise: bool = True) -> Hits:
    """First hits of rays (origins o, unit directions d, in the frame given by frame2base).

    ``precise=False`` (ambient light) uses a coarser march and fewer bisections (~1e-3 mm).
    """
    n = len(o)
    best_t = np.full(n, np.inf)
    best_obj = np.full(n, -1, dtype=np.int64)
    for i, part in enumerate(world.parts):
        oo, dd = _to_frame(compose(invert(part.part2base), frame2base), o, d)
        t = hit_part(part, oo, dd) if precise else hit_part(part, oo, dd, steps=10, iters=7, precise=False)
        better = t < best_t
        best_t = np.where(better, t, best_t)
        best_obj = np.where(better, i, best_obj)
    for j, board in enumerate(world.boards):
        oo, dd = _to_frame(compose(invert(board.board2base), frame2base), o, d)
        t, _ = hit_board(board, oo, dd)
        better = t < best_t
        best_t = np.where(better, t, best_t)
        best_obj = np.where(better, len(world.parts) + j, best_obj)
    return Hits(best_t, best_obj)


def occluded(world: World, frame2base: FloatArray, pts: FloatArray, eye: FloatArray) -> NDArray[np.bool_]:
    """True where the segment from each point (on a surface) towards ``eye`` is blocked by a part or board.

    Parts are tested by marching the segment through the bead layer (the only place a height field can rise
    above the point's line of sight); boards by an exact plane test.
    """
    n = len(pts)
    blocked = np.zeros(n, dtype=bool)
    if n == 0:
        return blocked
    vec = eye[None, :] - pts
    dist = row_norm(vec)
    d = vec / dist[:, None]
    for part in world.parts:
        oo, dd = _to_frame(compose(invert(part.part2base), frame2base), pts, d)
        hmax = part.max_bead_height_mm()
        if hmax <= 0:
            continue
        rise = np.maximum(dd[:, 2], 0.03)
        sub_here = part.substrate.height_mm(oo[:, 0], oo[:, 1])
        t_exit = np.minimum((hmax + 0.1 - (oo[:, 2] - sub_here)) / rise + 0.5, dist)
        t_exit = np.maximum(t_exit, 0.02)
        travel = t_exit * row_norm(dd[:, :2])
        margin = part.material_margin_mm(oo[:, 0], oo[:, 1])
        near = margin - travel < 0.05
        if not np.any(near):
            continue
        sel = np.flatnonzero(near)
        frac = np.linspace(0.0, 1.0, 33)[1:]
        if height_field_backend() == "numba":
            from simulators.optics.kernels import shadow_blocked

            blocked[sel] |= shadow_blocked(
                np.ascontiguousarray(oo[sel]),
                np.ascontiguousarray(dd[sel]),
                np.ascontiguousarray(t_exit[sel]),
                np.ascontiguousarray(margin[sel]),
                row_norm(dd[sel, :2]),
                np.ascontiguousarray(frac),
                packed_height_field(part),
                float(hmax),
            )
            continue
        tt = 1e-3 + t_exit[sel, None] * frac[None, :]
        p = oo[sel, None, :] + tt[..., None] * dd[sel, None, :]
        # Only points within the glue layer's reach of the substrate, and not provably away from the glue
        # (the margin to glue shrinks at most by the in-plane distance travelled), can be inside glue.
        reach = margin[sel, None] - tt * row_norm(dd[sel, :2])[:, None] < 0.05
        low = (p[..., 2] - part.substrate.height_mm(p[..., 0], p[..., 1]) <= hmax) & reach
        inside = np.zeros(low.shape, dtype=bool)
        if np.any(low):
            inside[low] = _surface_gap(part, p[low]) < -1e-6
        blocked[sel] |= np.any(inside, axis=1)
    for board in world.boards:
        oo, dd = _to_frame(compose(invert(board.board2base), frame2base), pts, d)
        t, _ = hit_board(board, oo, dd)
        blocked |= (t > 1e-3) & (t < dist - 1e-3)
    return blocked


if height_field_backend() == "numba":
    # compile or load the kernels now, not in the first render (a camera trigger has a deadline)
    from simulators.optics.kernels import warm_up

    warm_up()
