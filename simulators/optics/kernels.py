"""Compiled (numba) height field of a part: seam closest point, bead profile, cross-section, blobs, substrate.

The ray marches, shadow tests, key-point refinement and glue layer evaluate the height field many times on
small arrays, where numpy's per-call overhead costs more than the arithmetic. This kernel does one point at a
time with the same formulas, in the same order, as the numpy code in ``simulators.world`` (which stays the
reference: ``tests/unit/test_optics_kernels.py`` compares the two). No fastmath, so results agree to float
rounding (~1e-14 mm); ``error_model="numpy"``: a division by zero gives inf/nan as in numpy instead of
raising. No random numbers are drawn here.

The part is packed once into float64 tables (``simulators.world.packed_height_field``); every entry point
takes 1-D contiguous float64 coordinates, so each function compiles for exactly one signature.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, cast

import numpy as np
from numba import njit, types
from numba.extending import intrinsic
from numpy.typing import NDArray

from station.geometry import FloatArray

TWO_PI = 2.0 * math.pi

# Layout of the packed tables (kept in one place; ``simulators.world`` fills them).
# seg rows: kind (0 line, 1 arc), arclength at start, then
#   line: ax, ay, tx, ty, length (max(L, 1e-12)), 0
#   arc:  cx, cy, r, start angle, sign (+-1), |sweep|
# then the segment's midpoint (x, y) and half its length (a bounding circle, for pruning)
SEG_COLS = 11
# Pruning slack (mm): far above the rounding of the midpoint and the distances, far below any real gap.
PRUNE_SLACK_MM = 1e-9
# bead vector: present (0/1), family code, family param, width, height, lateral offset, start taper,
#   seam length, max reach, asymmetric peak, asymmetric x_star (unused), substrate kind (0 plane, 1 cylinder),
#   cylinder radius, cos(axis), sin(axis), convex (0/1)
BEAD_LEN = 16
FAMILY_CODES = {"parabolic": 0, "elliptic": 1, "contact_angle": 2, "slumped": 3, "asymmetric": 4}
# variation rows: rate (rad/mm), phase, amp width, amp height
# defect rows: kind (0 gap, 1 neck, 2 blob, 3 offset), s, length, magnitude
DEFECT_CODES = {"gap": 0, "neck": 1, "blob": 2, "offset": 3}
# blob rows: cx, cy, radius, height

MODE_SURFACE = 0  # out[0] = surface z (substrate + glue), out[1] = glue thickness (bead near the seam only)
MODE_GLUE = 1  # out[0] = glue thickness, out[1] = signed distance to the glue edge (exact profile)
MODE_GLUE_INTERP = 2  # as MODE_GLUE with the profile interpolated every ``step`` mm (see Bead)
MODE_MARGIN = 3  # out[0] = lower bound of the distance to any glue
MODE_CLOSEST = 4  # out[0] = arclength s, out[1] = signed lateral distance d


@njit(cache=True, nogil=True, error_model="numpy")
def _closest(seg: FloatArray, x: float, y: float) -> tuple[float, float]:
    """Arclength and signed lateral distance of the closest seam point (ties: the earlier segment).

    A segment lies within half its length of its midpoint, a point on it: a segment whose midpoint is
    farther, less that half length, than the nearest midpoint (or the best distance found) cannot be the
    closest and is skipped (as ``Seam.closest`` prunes)."""
    best = np.inf
    best_s = 0.0
    best_d = 0.0
    nseg = seg.shape[0]
    upper = np.inf
    if nseg > 1:
        for k in range(nseg):
            ex = x - seg[k, 8]
            ey = y - seg[k, 9]
            upper = min(upper, math.sqrt(ex * ex + ey * ey))
    for k in range(nseg):
        if nseg > 1:
            ex = x - seg[k, 8]
            ey = y - seg[k, 9]
            lower = math.sqrt(ex * ex + ey * ey) - seg[k, 10] - PRUNE_SLACK_MM
            if lower > upper or lower > best:
                continue
        start = seg[k, 1]
        if seg[k, 0] == 0.0:
            ax, ay, tx, ty, length = seg[k, 2], seg[k, 3], seg[k, 4], seg[k, 5], seg[k, 6]
            px = x - ax
            py = y - ay
            along = px * tx + py * ty
            proj = min(max(along, 0.0), length)
            cross = tx * py - ty * px
            beyond = along - proj
            dist = math.sqrt(cross * cross + beyond * beyond)
            lateral = math.copysign(dist, cross + 0.0)
            s = start + proj
        else:
            cx, cy, r, a0, sign, sweep = seg[k, 2], seg[k, 3], seg[k, 4], seg[k, 5], seg[k, 6], seg[k, 7]
            px = x - cx
            py = y - cy
            rho = math.sqrt(px * px + py * py)
            rel = math.atan2(py, px) - a0
            if sign < 0:
                rel = -rel
            rel -= TWO_PI * math.floor(rel * (1.0 / TWO_PI))
            lateral = r - rho
            if sign < 0:
                lateral = -lateral
            dist = abs(lateral)
            if rel > sweep:
                rel = sweep if rel - sweep < TWO_PI - rel else 0.0
                phi = a0 + sign * rel
                ex = px - r * math.cos(phi)
                ey = py - r * math.sin(phi)
                dist = math.sqrt(ex * ex + ey * ey)
                lateral = dist if (rho < r) == (sign > 0) else -dist
            s = start + r * rel
        if dist < best:
            best = dist
            best_s = s
            best_d = lateral
    return best_s, best_d


@njit(cache=True, nogil=True, error_model="numpy")
def _window(s: float, lo: float, hi: float, taper: float) -> float:
    a = min(max((s - lo) / taper, 0.0), 1.0)
    b = min(max((hi - s) / taper, 0.0), 1.0)
    return 0.5 * (1.0 - math.cos(math.pi * a)) * 0.5 * (1.0 - math.cos(math.pi * b))


@njit(cache=True, nogil=True, error_model="numpy")
def _bump(s: float, centre: float, length: float) -> float:
    u = (s - centre) / max(length / 2.0, 1e-9)
    if abs(u) < 1.0:
        return 0.5 * (1.0 + math.cos(math.pi * u))
    return 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def _profile(bead: FloatArray, var: FloatArray, defects: FloatArray, s: float) -> tuple[float, float, float]:
    """Width, height and lateral offset of the bead at arclength s (``Bead.profile_at``)."""
    vw = 0.0
    vh = 0.0
    for i in range(var.shape[0]):
        sn = math.sin(var[i, 0] * s + var[i, 1])
        vw += var[i, 2] * sn
        vh += var[i, 3] * sn
    w = bead[3] * (1.0 + vw)
    h = bead[4] * (1.0 + vh)
    off = bead[5]
    taper = bead[6]
    length = bead[7]
    if s < taper or s > length - taper:
        ends = _window(s, 0.0, length, taper)
        h = h * ends
        w = w * math.sqrt(ends)
    for i in range(defects.shape[0]):
        kind, ds, dl, mag = defects[i, 0], defects[i, 1], defects[i, 2], defects[i, 3]
        reach = dl / 2 + 1.5
        if s < ds - reach or s > ds + reach:
            continue
        if kind == 0.0:
            keep = 1.0 - _window(s, ds - dl / 2, ds + dl / 2, 1.5)
            h = h * keep
            w = w * math.sqrt(keep)
        elif kind == 1.0:
            bump = _bump(s, ds, dl)
            h = h * (1.0 - mag * bump)
            w = w * (1.0 - mag * bump)
        elif kind == 2.0:
            bump = _bump(s, ds, dl)
            h = h * (1.0 + mag * bump)
            w = w * (1.0 + mag * bump)
        else:
            off = off + mag * _bump(s, ds, dl)
    return w, h, off


@njit(cache=True, nogil=True, error_model="numpy")
def _shape(family: float, xi: float, param: float, aspect: float, peak: float) -> float:
    """Cross-section f(xi) (``profile_shape``)."""
    if not abs(xi) < 1.0:
        return 0.0
    x = xi
    if family == 0.0:
        f = 1.0 - x * x
    elif family == 1.0:
        f = math.sqrt(max(1.0 - x * x, 0.0))
    elif family == 2.0:
        a = min(max(aspect, 1e-6), 0.999)
        rc = (1.0 + a * a) / (2.0 * a)
        f = (math.sqrt(max(rc * rc - x * x, 0.0)) - (rc - a)) / a
    elif family == 3.0:
        f = 1.0 - abs(x) ** param
    elif abs(param) < 1e-9:
        f = 1.0 - x * x
    else:
        f = (1.0 - x * x) * (1.0 + param * x) / peak
    return max(f, 0.0)


@njit(cache=True, nogil=True, error_model="numpy")
def _thickness_edge(bead: FloatArray, w: float, h: float, off: float, d: float) -> tuple[float, float]:
    if not (h > 0.02 and w > 0.05):  # PRESENT_HEIGHT_MM
        return 0.0, -np.inf
    half = max(w / 2.0, 1e-9)
    f = _shape(bead[1], (d - off) / half, bead[2], h / half, bead[9])
    return h * f, w / 2.0 - abs(d - off)


@njit(cache=True, nogil=True, error_model="numpy")
def _substrate_z(bead: FloatArray, x: float, y: float) -> float:
    if bead[11] == 0.0:
        return 0.0
    r = bead[12]
    q = min(abs(-bead[14] * x + bead[13] * y), 0.95 * r)
    sag = r - math.sqrt(r * r - q * q)
    return -sag if bead[15] != 0.0 else sag


@njit(cache=True, nogil=True, error_model="numpy")
def _node_below(nodes: FloatArray, lo: float, delta: float, s: float) -> int:
    """The last j with nodes[j] <= s (nodes from ``lo`` every ``delta``, nodes[0] <= s < nodes[-1]): what
    ``np.searchsorted(nodes, s, side="right") - 1`` gives, from a guess on the even spacing, then fixed."""
    last = nodes.shape[0] - 2
    j = min(max(int((s - lo) / delta), 0), last)
    while j > 0 and nodes[j] > s:
        j -= 1
    while j < last and nodes[j + 1] <= s:
        j += 1
    return j


@njit(cache=True, nogil=True, error_model="numpy")
def _height_field(
    x: FloatArray,
    y: FloatArray,
    seg: FloatArray,
    bead: FloatArray,
    var: FloatArray,
    defects: FloatArray,
    blobs: FloatArray,
    mode: int,
    step: float,
) -> FloatArray:
    """Evaluate the height field at points (x, y) (1-D, part frame); what ``out`` (2 x n) holds: MODE_*."""
    n = x.shape[0]
    out = np.empty((2, n))
    has_bead = bead[0] != 0.0
    s_all = np.empty(n)
    d_all = np.empty(n)
    if has_bead:
        for i in range(n):
            s_all[i], d_all[i] = _closest(seg, x[i], y[i])
    if mode == MODE_CLOSEST:
        for i in range(n):
            out[0, i] = s_all[i]
            out[1, i] = d_all[i]
        return out
    # interpolation nodes of the profile (``Bead.profile_interpolated``: np.linspace over the range of s)
    interp = mode == MODE_GLUE_INTERP and has_bead and n >= 64
    lo = 0.0
    delta = 1.0
    nodes = np.empty(0)
    nw = np.empty(0)
    nh = np.empty(0)
    noff = np.empty(0)
    if interp:
        lo = s_all[0]
        hi = s_all[0]
        for i in range(n):
            lo = min(lo, s_all[i])
            hi = max(hi, s_all[i])
        num = max(math.ceil((hi - lo) / step) + 1, 2)
        delta = (hi - lo) / (num - 1)
        nodes = np.empty(num)
        nw = np.empty(num)
        nh = np.empty(num)
        noff = np.empty(num)
        for j in range(num):
            nodes[j] = j * delta + lo
        nodes[num - 1] = hi
        for j in range(num):
            nw[j], nh[j], noff[j] = _profile(bead, var, defects, nodes[j])
    reach = bead[8]
    for i in range(n):
        xi = x[i]
        yi = y[i]
        s = s_all[i]
        d = d_all[i]
        if mode == MODE_MARGIN:
            m = abs(d) - reach if has_bead else np.inf
            for b in range(blobs.shape[0]):
                ex = xi - blobs[b, 0]
                ey = yi - blobs[b, 1]
                m = min(m, math.sqrt(ex * ex + ey * ey) - blobs[b, 2])
            out[0, i] = m
            out[1, i] = 0.0
            continue
        thick = 0.0
        edge = -np.inf
        if has_bead and (mode != MODE_SURFACE or abs(d) < reach):
            if interp:
                # np.interp's formula (``interp_many``)
                if s < nodes[0]:
                    w, h, off = nw[0], nh[0], noff[0]
                elif s >= nodes[-1]:
                    w, h, off = nw[-1], nh[-1], noff[-1]
                else:
                    j = _node_below(nodes, lo, delta, s)
                    dx = s - nodes[j]
                    if dx == 0.0:
                        w, h, off = nw[j], nh[j], noff[j]
                    else:
                        dxp = nodes[j + 1] - nodes[j]
                        w = (nw[j + 1] - nw[j]) / dxp * dx + nw[j]
                        h = (nh[j + 1] - nh[j]) / dxp * dx + nh[j]
                        off = (noff[j + 1] - noff[j]) / dxp * dx + noff[j]
            else:
                w, h, off = _profile(bead, var, defects, s)
            thick, edge = _thickness_edge(bead, w, h, off, d)
        for b in range(blobs.shape[0]):
            ex = xi - blobs[b, 0]
            ey = yi - blobs[b, 1]
            r2 = (ex**2 + ey**2) / blobs[b, 2] ** 2
            tb = blobs[b, 3] * (1.0 - r2) if r2 < 1.0 else 0.0
            thick = max(thick, tb)
            edge = max(edge, blobs[b, 2] - math.sqrt(ex * ex + ey * ey))
        if mode == MODE_SURFACE:
            out[0, i] = _substrate_z(bead, xi, yi) + thick
            out[1, i] = thick
        else:
            out[0, i] = thick
            out[1, i] = edge
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _surface_point(
    seg: FloatArray,
    bead: FloatArray,
    var: FloatArray,
    defects: FloatArray,
    blobs: FloatArray,
    x: float,
    y: float,
) -> float:
    """Surface z at one point (``Part.surface_z``: substrate plus glue), as MODE_SURFACE."""
    s, d = _closest(seg, x, y) if bead[0] != 0.0 else (0.0, math.inf)  # no bead: no glue at any d
    return _surface_at(bead, var, defects, blobs, x, y, s, d)


@njit(cache=True, nogil=True, error_model="numpy")
def _gap(
    seg: FloatArray,
    bead: FloatArray,
    var: FloatArray,
    defects: FloatArray,
    blobs: FloatArray,
    o: FloatArray,
    d: FloatArray,
    i: int,
    t: float,
) -> float:
    """Height of ray i's point at t above the surface (< 0: inside the glue or below the substrate)."""
    px = o[i, 0] + t * d[i, 0]
    py = o[i, 1] + t * d[i, 1]
    pz = o[i, 2] + t * d[i, 2]
    return pz - _surface_point(seg, bead, var, defects, blobs, px, py)


@njit(cache=True, nogil=True, error_model="numpy")
def _surface_at(
    bead: FloatArray,
    var: FloatArray,
    defects: FloatArray,
    blobs: FloatArray,
    x: float,
    y: float,
    s: float,
    d: float,
) -> float:
    """``_surface_point`` at (x, y) whose closest seam point (s, d) is already known: the same steps."""
    thick = 0.0
    if abs(d) < bead[8]:
        w, h, off = _profile(bead, var, defects, s)
        thick = _thickness_edge(bead, w, h, off, d)[0]
    for b in range(blobs.shape[0]):
        ex = x - blobs[b, 0]
        ey = y - blobs[b, 1]
        r2 = (ex**2 + ey**2) / blobs[b, 2] ** 2
        tb = blobs[b, 3] * (1.0 - r2) if r2 < 1.0 else 0.0
        thick = max(thick, tb)
    return _substrate_z(bead, x, y) + thick


@njit(cache=True, nogil=True, error_model="numpy")
def _thick_bound(bound: FloatArray, s: float) -> float:
    """Upper bound of the glue thickness anywhere at seam arclength ``s`` (``glue_height_bound``)."""
    k = math.floor((s - bound[0]) * bound[1])
    if not 0 <= k < bound[2]:
        return bound[3]
    return bound[4 + int(k)]


@njit(cache=True, nogil=True, error_model="numpy")
def _glue_cap(bound: FloatArray, blobs: FloatArray, s: float, x: float, y: float) -> float:
    """Upper bound of the glue thickness at (x, y) whose closest seam point is at ``s``: the bead's
    (``glue_height_bound``) or the blobs' there (their thickness as ``_surface_at`` computes it, widened)."""
    cap = _thick_bound(bound, s)
    for b in range(blobs.shape[0]):
        ex = x - blobs[b, 0]
        ey = y - blobs[b, 1]
        r2 = (ex**2 + ey**2) / blobs[b, 2] ** 2
        if r2 < 1.0:
            cap = max(cap, blobs[b, 3] * (1.0 - r2) + 1e-9)
    return cap


@njit(cache=True, nogil=True, error_model="numpy")
def _march_hits(
    o: FloatArray,
    d: FloatArray,
    t_top: FloatArray,
    t_sub: FloatArray,
    margin: FloatArray,
    speed_xy: FloatArray,
    frac: FloatArray,
    iters: int,
    precise: bool,
    small_batch: int,
    seg: FloatArray,
    bead: FloatArray,
    var: FloatArray,
    defects: FloatArray,
    blobs: FloatArray,
    hmax: float,
    bound: FloatArray,
) -> FloatArray:
    """``scene.hit_part``'s march, bisection and regula falsi, ray by ray, with the same formulas and the
    same per-batch choice (fewer than ``small_batch`` bracketed rays: 4 sections per pass, else 2).

    March points provably above the glue (``bound``, ``_glue_cap``) are not evaluated: their gap is > 0
    either way, and a bracket end left unevaluated (nan) is evaluated at the same t before the regula
    falsi uses it, so the hits are the same."""
    n = o.shape[0]
    steps = frac.shape[0]
    lo = np.empty(n)
    hi = np.empty(n)
    g_lo = np.full(n, np.nan)
    g_hi = np.full(n, np.nan)
    active = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        prev_t = 0.0
        prev_g = np.nan
        for j in range(steps):
            t = t_top[i] + (t_sub[i] - t_top[i]) * frac[j]
            g = np.nan
            below = j == steps - 1  # the substrate hit bounds the search
            px = o[i, 0] + t * d[i, 0]
            py = o[i, 1] + t * d[i, 1]
            pz = o[i, 2] + t * d[i, 2]
            z_rel = pz - _substrate_z(bead, px, py)
            if z_rel <= hmax and margin[i] - (t_sub[i] - t) * speed_xy[i] < 0.05:
                if bead[0] != 0.0:
                    s, lateral = _closest(seg, px, py)
                    if z_rel <= _glue_cap(bound, blobs, s, px, py):  # else provably above: g > 0
                        g = pz - _surface_at(bead, var, defects, blobs, px, py, s, lateral)
                else:
                    g = pz - _surface_point(seg, bead, var, defects, blobs, px, py)
                below = below or g <= 0.0
            if below:
                hi[i] = t
                g_hi[i] = g
                if j > 0:
                    lo[i] = prev_t
                    g_lo[i] = prev_g
                    active[i] = True
                else:
                    lo[i] = t
                break
            prev_t = t
            prev_g = g
    n_active = 0
    for i in range(n):
        if active[i]:
            n_active += 1
    m = 3 if n_active < small_batch else 1
    passes = math.ceil(iters / math.log2(m + 1))
    for i in range(n):
        if not active[i]:
            continue
        a, b, ga, gb = lo[i], hi[i], g_lo[i], g_hi[i]
        for _ in range(passes):
            if m == 1:
                mid = a + (b - a) * 0.5
                g = _gap(seg, bead, var, defects, blobs, o, d, i, mid)
                if g <= 0.0:
                    b, gb = mid, g
                else:
                    a, ga = mid, g
            else:
                width = b - a
                prev_t, prev_g = a, ga
                hit = False
                for q in range(1, m + 1):
                    tq = a + width * (q / (m + 1))
                    g = _gap(seg, bead, var, defects, blobs, o, d, i, tq)
                    if g <= 0.0:
                        a, ga = prev_t, prev_g
                        b, gb = tq, g
                        hit = True
                        break
                    prev_t, prev_g = tq, g
                if not hit:
                    a, ga = prev_t, prev_g
        if precise:
            if math.isnan(ga):
                ga = _gap(seg, bead, var, defects, blobs, o, d, i, a)
            if math.isnan(gb):
                gb = _gap(seg, bead, var, defects, blobs, o, d, i, b)
            side = 0
            for _ in range(5):  # FALSI_ITERS
                denom = ga - gb
                x = a + (b - a) * ga / denom if denom > 0 else 0.5 * (a + b)
                x = min(max(x, a), b)
                g = _gap(seg, bead, var, defects, blobs, o, d, i, x)
                if g <= 0.0:
                    b = x
                    gb = g
                    if side == -1:
                        ga = 0.5 * ga
                    side = 1
                else:
                    a = x
                    if side == 1:
                        gb = 0.5 * gb
                    ga = g
                    side = -1
        hi[i] = b
    return hi


@njit(cache=True, nogil=True, error_model="numpy")
def _shadow_blocked(
    o: FloatArray,
    d: FloatArray,
    t_exit: FloatArray,
    margin: FloatArray,
    speed_xy: FloatArray,
    frac: FloatArray,
    seg: FloatArray,
    bead: FloatArray,
    var: FloatArray,
    defects: FloatArray,
    blobs: FloatArray,
    hmax: float,
    bound: FloatArray,
) -> NDArray[np.bool_]:
    """``scene.occluded``'s march through the glue layer: True where a point of a ray is inside the glue
    (points provably above the glue, ``_glue_cap``, are not evaluated: they are not inside)."""
    n = o.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        for j in range(frac.shape[0]):
            t = 1e-3 + t_exit[i] * frac[j]
            if not margin[i] - t * speed_xy[i] < 0.05:
                continue
            px = o[i, 0] + t * d[i, 0]
            py = o[i, 1] + t * d[i, 1]
            pz = o[i, 2] + t * d[i, 2]
            z_rel = pz - _substrate_z(bead, px, py)
            if z_rel <= hmax:
                if bead[0] != 0.0:
                    s, lateral = _closest(seg, px, py)
                    if z_rel > _glue_cap(bound, blobs, s, px, py):
                        continue  # provably above the glue: not inside
                    surface = _surface_at(bead, var, defects, blobs, px, py, s, lateral)
                else:
                    surface = _surface_point(seg, bead, var, defects, blobs, px, py)
                if pz - surface < -1e-6:
                    out[i] = True
                    break
    return out


# ------------------------------------------------------------------------------ glue height bound
# The marches evaluate the surface at many points well above the glue (most of a shadow ray's steps): a
# point is provably above the glue when its height over the substrate exceeds a bound of the glue
# thickness at its seam arclength, which costs a closest-point search instead of the bead profile (its sine
# terms). The bound per arclength bin: the height times the variation's largest factor over the bin (each
# sine bounded over its argument's interval), times the end tapers' largest value over the bin, times every
# neck or blob defect reaching the bin at full strength, times each gap's largest keep over the bin, times
# the cross-section's largest value, widened by far more than the rounding of the profile's arithmetic.
# Blobs: ``_glue_cap``; arclengths beyond the bins: no bound (every point is evaluated).

BOUND_STEP_MM = 0.1
_BOUNDS: dict[int, tuple[FloatArray, FloatArray]] = {}


def _sine_range(lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Lower and upper bounds of sin over each interval [lo, hi] (widened for rounding)."""
    widen = 1e-9 + 1e-12 * np.maximum(np.abs(lo), np.abs(hi))
    lo, hi = lo - widen, hi + widen

    def reaches(phase: float) -> NDArray[np.bool_]:  # some phase + 2 pi k in [lo, hi]
        k = np.ceil((lo - phase) / TWO_PI)
        out: NDArray[np.bool_] = phase + TWO_PI * k <= hi
        return out

    s_lo, s_hi = np.sin(lo), np.sin(hi)
    top = np.where(reaches(0.5 * math.pi), 1.0, np.minimum(np.maximum(s_lo, s_hi) + 1e-12, 1.0))
    bottom = np.where(reaches(-0.5 * math.pi), -1.0, np.maximum(np.minimum(s_lo, s_hi) - 1e-12, -1.0))
    return bottom, top


def glue_height_bound(tables: Tables, step_mm: float = BOUND_STEP_MM) -> FloatArray:
    """[s0, 1 / step, bins, bound off the bins, bound per bin...]: an upper bound of the bead's thickness
    at every point whose closest seam point lies in the bin (cached per packed part)."""
    _, bead, var, defects, _ = tables
    hit = _BOUNDS.get(id(bead))
    if hit is not None and hit[0] is bead:
        return hit[1]
    if bead[0] == 0.0:
        out = np.array([0.0, 1.0, 0.0, np.inf])  # no bead (the marches then evaluate every point)
    else:
        n = math.ceil((bead[7] + 2.0 * step_mm) / step_mm) + 1
        a = -step_mm + step_mm * np.arange(n)
        b = a + step_mm
        v_lo, v_hi = np.zeros(n), np.zeros(n)
        for rate, phase, _, amp_h in var:
            u1, u2 = rate * a + phase, rate * b + phase
            sin_lo, sin_hi = _sine_range(np.minimum(u1, u2), np.maximum(u1, u2))
            v_lo += np.minimum(amp_h * sin_lo, amp_h * sin_hi)
            v_hi += np.maximum(amp_h * sin_lo, amp_h * sin_hi)
        height = np.abs(bead[4]) * np.maximum(np.abs(1.0 + v_lo), np.abs(1.0 + v_hi))
        # the tapered ends: (1 - cos) windows rising over the first and falling over the last ``taper`` mm
        # of the seam; each is monotonic, so its bin maximum is at the bin's inner edge
        taper, length = bead[6], bead[7]
        if taper > 0.0:
            rise = np.clip((b + 1e-6) / taper, 0.0, 1.0)
            fall = np.clip((length - a + 1e-6) / taper, 0.0, 1.0)
            ends = 0.5 * (1.0 - np.cos(np.pi * rise)) * 0.5 * (1.0 - np.cos(np.pi * fall))
            height *= np.minimum(ends * (1.0 + 1e-9) + 1e-12, 1.0)
        for kind, ds, dl, mag in defects:
            if kind in (1.0, 2.0):  # a neck or a blob scales the height by (1 -+ mag x bump)
                reach = dl / 2 + 1.5
                height *= np.where((b >= ds - reach - 1e-6) & (a <= ds + reach + 1e-6), 1.0 + abs(mag), 1.0)
            elif kind == 0.0:  # a gap: by 1 - its window, whose least value over the bin is at its edges
                rise = np.clip((a - 1e-6 - (ds - dl / 2)) / 1.5, 0.0, 1.0)
                fall = np.clip((ds + dl / 2 - (b + 1e-6)) / 1.5, 0.0, 1.0)
                window = 0.5 * (1.0 - np.cos(np.pi * rise)) * 0.5 * (1.0 - np.cos(np.pi * fall))
                height *= np.minimum((1.0 - window) * (1.0 + 1e-9) + 1e-12, 1.0)
        family, param, peak = bead[1], bead[2], bead[9]
        shape_max = 1.0 + 1e-3  # profile_shape <= 1 (the contact-angle arc up to its rounding)
        if family == 4.0 and abs(param) >= 1e-9:
            # (1 - x^2)(1 + k x) / peak on a grid of step dx, plus its slope bound (2 + 3 |k|) x dx / 2
            xs = np.linspace(-1.0, 1.0, 20001)
            top = float(np.max((1.0 - xs * xs) * (1.0 + param * xs))) + (2.0 + 3.0 * abs(param)) * 0.5e-4
            shape_max = top / peak * (1.0 + 1e-9) if peak > 0.0 else np.inf
        per_bin = height * shape_max * (1.0 + 1e-6) + 1e-9
        # a point's bin from its arclength may be one off at a bin edge (rounding): take the neighbours too
        padded = np.concatenate([per_bin[:1], per_bin, per_bin[-1:]])
        per_bin = np.maximum(np.maximum(padded[:-2], padded[1:-1]), padded[2:])
        out = np.concatenate([[-step_mm, 1.0 / step_mm, float(n), np.inf], per_bin])
    if len(_BOUNDS) >= 64:
        _BOUNDS.clear()
    _BOUNDS[id(bead)] = (bead, out)
    return out


# ------------------------------------------------------------------------------------- typed entry points
# (numba's dispatchers carry no usable signature for mypy; these say what goes in and out)

_HEIGHT_FIELD = cast(Callable[..., FloatArray], _height_field)
_MARCH_HITS = cast(Callable[..., FloatArray], _march_hits)
_SHADOW_BLOCKED = cast(Callable[..., NDArray[np.bool_]], _shadow_blocked)
Tables = tuple[FloatArray, ...]  # (seg, bead, var, defects, blobs) from simulators.world.packed_height_field


def height_field(x: FloatArray, y: FloatArray, tables: Tables, mode: int, step_mm: float) -> FloatArray:
    """The height field at (x, y) (1-D contiguous float64); ``out`` (2 x n) holds what MODE_* says."""
    return _HEIGHT_FIELD(x, y, *tables, mode, step_mm)


def march_hits(
    o: FloatArray,
    d: FloatArray,
    t_top: FloatArray,
    t_sub: FloatArray,
    margin: FloatArray,
    speed_xy: FloatArray,
    frac: FloatArray,
    iters: int,
    precise: bool,
    small_batch: int,
    tables: Tables,
    hmax: float,
) -> FloatArray:
    """First-hit t per ray of ``scene.hit_part``'s bracket [t_top, t_sub] (see ``_march_hits``)."""
    bound = glue_height_bound(tables)
    return _MARCH_HITS(
        o, d, t_top, t_sub, margin, speed_xy, frac, iters, precise, small_batch, *tables, hmax, bound
    )


def shadow_blocked(
    o: FloatArray,
    d: FloatArray,
    t_exit: FloatArray,
    margin: FloatArray,
    speed_xy: FloatArray,
    frac: FloatArray,
    tables: Tables,
    hmax: float,
) -> NDArray[np.bool_]:
    """Per shadow ray: whether it passes through glue before ``t_exit`` (see ``_shadow_blocked``)."""
    return _SHADOW_BLOCKED(o, d, t_exit, margin, speed_xy, frac, *tables, hmax, glue_height_bound(tables))


# --------------------------------------------------------------------------------- sensor noise and DN
# ``imaging._noise_and_dn_in_bands`` (the numpy/OpenCV reference) makes ~10 passes over each band; this
# does the same float32 operations per pixel, in the same order, in one pass. OpenCV's float32
# ``addWeighted(e, alpha, off, 1, 0)`` computes ``fma(e, float32(alpha), fma(off, 1, 0))`` = one fused
# multiply-add (its SIMD loop and its scalar tail alike), then ``saturate_cast<uchar>``: cvRound (round
# half to even) and clamp to [0, 255]; so does this (the tests compare the two bit for bit).


@intrinsic
def _fma_f32_intrinsic(typingctx: object, a: types.Type, b: types.Type, c: types.Type) -> object:
    """``a * b + c`` rounded once (LLVM's ``llvm.fma.f32``): numba has no fused multiply-add otherwise."""
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context: object, builder: Any, signature: object, args: list[Any]) -> Any:  # llvmlite IR
        return builder.fma(args[0], args[1], args[2])

    return sig, codegen


_fma_f32 = cast(Callable[[np.float32, np.float32, np.float32], np.float32], _fma_f32_intrinsic)


@njit(cache=True, nogil=True, error_model="numpy")
def _noise_dn(
    e: NDArray[np.float32],
    gain: NDArray[np.float32],
    has_gain: bool,
    spill: NDArray[np.float32],
    bloom_r0: int,
    bloom_c0: int,
    cap_e: np.float32,
    read_var_e2: np.float32,
    idx: NDArray[np.uint16],
    lut: NDArray[np.float32],
    scale: np.float32,
    offset: NDArray[np.float32],
) -> NDArray[np.uint8]:
    """Per pixel: (x gain, + spill,) min(cap), + sqrt(max(x, 0) + read var) * lut[idx], DN = x * scale +
    offset rounded half to even and saturated; ``e`` is not modified. ``spill`` (0 x 0 for none) is added
    at (bloom_r0, bloom_c0)."""
    h, w = e.shape
    out = np.empty((h, w), np.uint8)
    sh, sw = spill.shape
    c_lo, c_hi = max(bloom_c0, 0), min(bloom_c0 + sw, w)
    row = np.empty(w, np.float32)  # one row after gain and spill, in L1
    noise = np.empty(w, np.float32)  # the row's normal deviates
    zero = np.float32(0.0)
    top = np.float32(255.0)
    for r in range(h):
        if has_gain:
            for c in range(w):
                row[c] = e[r, c] * gain[r, c]
        else:
            for c in range(w):
                row[c] = e[r, c]
        sr = r - bloom_r0
        if 0 <= sr < sh:
            for c in range(c_lo, c_hi):
                row[c] = row[c] + spill[sr, c - bloom_c0]
        for c in range(w):
            noise[c] = lut[idx[r, c]]  # a gather: kept apart so the loops around it vectorise
        for c in range(w):
            x = row[c]
            x = cap_e if x > cap_e else x
            m = x if x > zero else zero
            sd = np.float32(math.sqrt(m + read_var_e2))
            x = x + sd * noise[c]
            v = np.float32(np.rint(_fma_f32(x, scale, offset[r, c])))
            v = v if v > zero else zero
            v = top if v > top else v
            out[r, c] = np.uint8(v)
    return out


_NOISE_DN = cast(Callable[..., NDArray[np.uint8]], _noise_dn)


def noise_dn(
    e: NDArray[np.float32],
    gain: NDArray[np.float32] | None,
    bloom_add: tuple[int, int, NDArray[np.float32]] | None,
    cap_e: float,
    read_var_e2: float,
    idx: NDArray[np.uint16],
    lut: NDArray[np.float32],
    scale: float,
    offset: NDArray[np.float32],
) -> NDArray[np.uint8]:
    """The sensor's gain, blooming spill, clip, shot + read noise and 8-bit DN in one pass (``_noise_dn``).

    All arrays C-contiguous float32 (``idx`` uint16) of ``e``'s shape; ``bloom_add`` is (row, column,
    spill) of the spill's top-left corner. Scalars are rounded to float32 here, as OpenCV does.
    """
    g = gain if gain is not None else np.empty((1, 1), np.float32)
    r0, c0, spill = bloom_add if bloom_add is not None else (0, 0, np.empty((0, 0), np.float32))
    return _NOISE_DN(
        e,
        g,
        gain is not None,
        spill,
        r0,
        c0,
        np.float32(cap_e),
        np.float32(read_var_e2),
        idx,
        lut,
        np.float32(scale),
        offset,
    )


# --------------------------------------------------------------------------------------- glue layer
# ``render._glue_layer`` evaluates the height field in five batches (the candidates; twice the glue pixels
# moved back along their rays: the bead's parallax; the normals' two forward steps), with numpy gathers in
# between. These do the same: the same batches through ``_height_field`` (so the same interpolation nodes
# per batch) and the same element-wise formulas, without leaving compiled code (and the GIL) in between.


@njit(cache=True, nogil=True, error_model="numpy")
def _glue_parallax(
    x0: FloatArray,
    y0: FloatArray,
    rx: FloatArray,
    ry: FloatArray,
    rz: FloatArray,
    seg: FloatArray,
    bead: FloatArray,
    var: FloatArray,
    defects: FloatArray,
    blobs: FloatArray,
    step: float,
) -> FloatArray:
    """Rows: thickness, edge distance, x, y of the glue surface seen along each ray (see above)."""
    n = x0.shape[0]
    first = _height_field(x0, y0, seg, bead, var, defects, blobs, MODE_GLUE_INTERP, step)
    out = np.empty((4, n))
    m = 0
    for i in range(n):
        out[0, i] = first[0, i]
        out[1, i] = first[1, i]
        out[2, i] = x0[i]
        out[3, i] = y0[i]
        if first[0, i] > 0.0:
            m += 1
    if m == 0:
        return out
    act = np.empty(m, np.int64)
    j = 0
    for i in range(n):
        if first[0, i] > 0.0:
            act[j] = i
            j += 1
    xa = np.empty(m)
    ya = np.empty(m)
    ba = np.empty(m)
    for j in range(m):
        ba[j] = first[0, act[j]]
    for it in range(2):
        for j in range(m):
            k = act[j]
            back = 1.0 / max(abs(rz[k]), 0.05)
            xa[j] = x0[k] - ba[j] * back * rx[k]
            ya[j] = y0[k] - ba[j] * back * ry[k]
        res = _height_field(xa, ya, seg, bead, var, defects, blobs, MODE_GLUE_INTERP, step)
        for j in range(m):
            ba[j] = res[0, j]
            if it == 1:
                out[1, act[j]] = res[1, j]
    for j in range(m):
        k = act[j]
        out[0, k] = ba[j]
        out[2, k] = xa[j]
        out[3, k] = ya[j]
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _glue_slopes(
    x: FloatArray,
    y: FloatArray,
    thickness: FloatArray,
    seg: FloatArray,
    bead: FloatArray,
    var: FloatArray,
    defects: FloatArray,
    blobs: FloatArray,
    step: float,
    h: float,
) -> FloatArray:
    """Rows: -dz/dx, -dz/dy of the surface (substrate + glue) by forward differences of step ``h``."""
    n = x.shape[0]
    xs = np.empty(n)
    ys = np.empty(n)
    for i in range(n):
        xs[i] = x[i] + h
        ys[i] = y[i] + h
    zx = _height_field(xs, y, seg, bead, var, defects, blobs, MODE_GLUE_INTERP, step)
    zy = _height_field(x, ys, seg, bead, var, defects, blobs, MODE_GLUE_INTERP, step)
    out = np.empty((2, n))
    for i in range(n):
        z0 = _substrate_z(bead, x[i], y[i]) + thickness[i]
        out[0, i] = -((_substrate_z(bead, xs[i], y[i]) + zx[0, i]) - z0) / h
        out[1, i] = -((_substrate_z(bead, x[i], ys[i]) + zy[0, i]) - z0) / h
    return out


_GLUE_PARALLAX = cast(Callable[..., FloatArray], _glue_parallax)
_GLUE_SLOPES = cast(Callable[..., FloatArray], _glue_slopes)


def glue_parallax(
    x0: FloatArray,
    y0: FloatArray,
    ray: tuple[FloatArray, FloatArray, FloatArray],
    tables: Tables,
    step: float,
) -> FloatArray:
    """(4 x n) thickness, edge distance, x, y of the glue surface along the rays from substrate hits
    (x0, y0) (1-D contiguous float64, part frame; ``ray``: the rays' part-frame components)."""
    return _GLUE_PARALLAX(x0, y0, *ray, *tables, float(step))


def glue_slopes(
    x: FloatArray, y: FloatArray, thickness: FloatArray, tables: Tables, step: float, h_mm: float
) -> FloatArray:
    """(2 x n) -dz/dx and -dz/dy of substrate + glue at (x, y) (forward differences of ``h_mm``)."""
    return _GLUE_SLOPES(x, y, thickness, *tables, float(step), float(h_mm))


# ------------------------------------------------------------------------------------ bilinear splat
# ``imaging._bilinear_layer``'s numpy reference computes the four corner weights of every spot and sums them
# with one ``bincount`` over the corners concatenated (corner 0 of every spot, then corner 1, ...), in
# float64; this does the same products and the same additions in the same order, without the temporaries.


@njit(cache=True, nogil=True, error_model="numpy")
def _bilinear_splat(
    p: FloatArray, e: FloatArray, x0: int, y0: int, k: int, bwl: int, bhl: int
) -> NDArray[np.float32]:
    n = p.shape[0]
    ix = np.empty(n, np.int64)
    iy = np.empty(n, np.int64)
    w = np.empty((4, n))
    for i in range(n):
        lx = (p[i, 0] - x0 + 0.5) / k - 0.5
        ly = (p[i, 1] - y0 + 0.5) / k - 0.5
        fix = math.floor(lx)
        fiy = math.floor(ly)
        ix[i] = np.int64(fix)
        iy[i] = np.int64(fiy)
        fx = lx - np.float64(ix[i])
        fy = ly - np.float64(iy[i])
        w[0, i] = (1 - fx) * (1 - fy) * e[i]
        w[1, i] = fx * (1 - fy) * e[i]
        w[2, i] = (1 - fx) * fy * e[i]
        w[3, i] = fx * fy * e[i]
    acc = np.zeros(bwl * bhl)
    for c in range(4):
        dx = c % 2
        dy = c // 2
        for i in range(n):
            cx = ix[i] + dx
            cy = iy[i] + dy
            if cx >= 0 and cx < bwl and cy >= 0 and cy < bhl:
                acc[cy * bwl + cx] += w[c, i]
    out = np.empty((bhl, bwl), np.float32)
    for r in range(bhl):
        for q in range(bwl):
            out[r, q] = np.float32(acc[r * bwl + q])
    return out


_BILINEAR_SPLAT = cast(Callable[..., NDArray[np.float32]], _bilinear_splat)


def bilinear_splat(
    p: FloatArray, e: FloatArray, x0: int, y0: int, k: int, bwl: int, bhl: int
) -> NDArray[np.float32]:
    """Spots ``p`` (N x 2 px, C-contiguous float64) with energies ``e`` splatted bilinearly into a
    ``bhl`` x ``bwl`` layer whose pixel (0, 0) sits at (x0, y0) on a grid ``k`` times coarser."""
    return _BILINEAR_SPLAT(p, e, int(x0), int(y0), int(k), int(bwl), int(bhl))


def warm_up() -> None:
    """Compile (or load from numba's cache) every entry point now, on tiny inputs of the real types.

    Called when the renderer is imported, so the first render of a process (a virtual camera's first
    trigger, which has a deadline) does not pay the compilation (~5-10 s CPU with a cold cache, ~0.2 s to
    load a warm one). The tables have the layout and dtypes ``packed_height_field`` gives: one signature.
    """
    seg = np.zeros((1, SEG_COLS))
    seg[0, 6] = 1.0  # a 1 mm line along x
    seg[0, 4] = 1.0
    seg[0, 10] = 0.5
    bead = np.zeros(BEAD_LEN)
    bead[:10] = (1.0, 0.0, 0.5, 1.0, 0.5, 0.0, 0.1, 1.0, 0.6, 1.0)
    tables = (seg, bead, np.zeros((1, 4)), np.zeros((1, 4)), np.zeros((0, 4)))
    x = np.full(1, 0.5)
    height_field(x, x, tables, MODE_GLUE_INTERP, 0.05)
    o = np.array([[0.5, 0.0, 10.0]])
    d = np.array([[0.0, 0.0, -1.0]])
    t = np.full(1, 10.0)
    march_hits(
        o, d, np.zeros(1), t, np.zeros(1), np.zeros(1), np.linspace(0.0, 1.0, 3), 2, True, 600, tables, 1.0
    )
    shadow_blocked(o, d, t, np.zeros(1), np.zeros(1), np.linspace(0.0, 1.0, 3), tables, 1.0)
    one = np.ones((1, 1), np.float32)
    noise_dn(one, one, (0, 0, one), 2.0, 1.0, np.zeros((1, 1), np.uint16), np.zeros(4, np.float32), 1.0, one)
    bilinear_splat(np.zeros((1, 2)), np.ones(1), 0, 0, 1, 2, 2)
    glue_parallax(x, x, (x, x, x), tables, 0.05)
    glue_slopes(x, x, x, tables, 0.05, 1e-3)
    warm_up_bands()


# ------------------------------------------------------------------------------ textured ambient band
# ``render._textured_in_bands`` per band of the half-resolution image: the remapped grid channels (value,
# texel u, texel v, light field) -> wrapped texel maps, the field, then value x texture. The same float32
# operations as its numpy steps (``render._wrapped_texel_maps``: ``f - floor(f * (1 / n)) * n``;
# ``(tex - 1) + 1`` and the product), in two passes that read the remapped band once each and keep the
# GIL free in between.


@njit(cache=True, nogil=True, error_model="numpy")
def _texel_band(
    res: NDArray[np.float32], inv_n: np.float32, n: np.float32, field: NDArray[np.float32]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Wrapped maps of channels 1 and 2 (``render._wrapped_texel_maps``); channel 3 is copied to ``field``."""
    rows, cols = res.shape[0], res.shape[1]
    mu = np.empty((rows, cols), np.float32)
    mv = np.empty((rows, cols), np.float32)
    for r in range(rows):
        for c in range(cols):
            fu = res[r, c, 1]
            fv = res[r, c, 2]
            mu[r, c] = fu - np.floor(fu * inv_n) * n
            mv[r, c] = fv - np.floor(fv * inv_n) * n
            field[r, c] = res[r, c, 3]
    return mu, mv


@njit(cache=True, nogil=True, error_model="numpy")
def _shade_band(res: NDArray[np.float32], tex: NDArray[np.float32], out: NDArray[np.float32]) -> None:
    """``out = res[..., 0] * ((tex - 1) + 1)`` in float32 (the value times the texture, as its numpy
    steps round it)."""
    one = np.float32(1.0)
    for r in range(res.shape[0]):
        for c in range(res.shape[1]):
            out[r, c] = res[r, c, 0] * ((tex[r, c] - one) + one)


_TEXEL_BAND = cast(Callable[..., tuple[NDArray[np.float32], NDArray[np.float32]]], _texel_band)
_SHADE_BAND = cast(Callable[..., None], _shade_band)


def texel_band(
    res: NDArray[np.float32], n_tex: int, field: NDArray[np.float32]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(mu, mv) of a remapped band (rows x cols x 4 float32, C-contiguous); its channel 3 goes
    into ``field`` (rows x cols float32, C-contiguous)."""
    return _TEXEL_BAND(res, np.float32(1.0 / n_tex), np.float32(n_tex), field)


def shade_band(res: NDArray[np.float32], tex: NDArray[np.float32], out: NDArray[np.float32]) -> None:
    """Channel 0 of ``res`` times the remapped texture ``tex`` into ``out`` (see ``_shade_band``)."""
    _SHADE_BAND(res, tex, out)


def warm_up_bands() -> None:
    """Compile (or load) the band kernels now (``warm_up`` calls this)."""
    res = np.zeros((1, 1, 4), np.float32)
    one = np.zeros((1, 1), np.float32)
    texel_band(res, 512, one)
    shade_band(res, one, one)
    nearest_level(np.zeros(1), np.zeros(2))


# ------------------------------------------------------------------------------------ splat levels
# ``imaging.splat_box`` puts each spot on the sigma level nearest in log space:
# ``np.abs(log_sigma[:, None] - log_levels[None, :]).argmin(axis=1)`` (the first of equal distances);
# this is the same subtraction, absolute value and first minimum per spot, without the N x levels array.


@njit(cache=True, nogil=True, error_model="numpy")
def _nearest_level(log_sigma: FloatArray, log_levels: FloatArray) -> NDArray[np.int64]:
    n = log_sigma.shape[0]
    out = np.empty(n, np.int64)
    for i in range(n):
        best = abs(log_sigma[i] - log_levels[0])
        k_best = 0
        for k in range(1, log_levels.shape[0]):
            dist = abs(log_sigma[i] - log_levels[k])
            if dist < best or (math.isnan(dist) and not math.isnan(best)):
                best = dist
                k_best = k
        out[i] = k_best
    return out


_NEAREST_LEVEL = cast(Callable[..., NDArray[np.int64]], _nearest_level)


def nearest_level(log_sigma: FloatArray, log_levels: FloatArray) -> NDArray[np.int64]:
    """Index of the nearest of ``log_levels`` per ``log_sigma`` (1-D contiguous float64; the first of
    ties, and the first nan, as ``argmin`` picks)."""
    return _NEAREST_LEVEL(log_sigma, log_levels)
