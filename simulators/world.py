"""The simulated cell's world: parts (substrate, seam, glue bead with defects) and calibration boards.

Everything here is geometry with exact answers, so the renderer can give ground truth. A part lives in its
own frame ``part`` (x, y span the substrate, z is up, out of the surface) and is placed in the robot base
frame by ``part2base``. The bead is a height field on the substrate: at a point of the substrate, the seam's
closest point gives the arclength ``s`` along the seam and the signed lateral distance ``d`` (positive to the
left of the seam direction); the bead's thickness is ``height(s) * f((d - offset(s)) / (width(s) / 2))``
with ``f`` the cross-section family, 1 at the crown and 0 at and beyond the toes.

Units are millimetres and radians throughout.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from simulators.backend import BackendName, BackendSwitch
from station.geometry import FloatArray

GLUE_KINDS = ("white", "blue", "black")
PROFILE_FAMILIES = ("parabolic", "elliptic", "contact_angle", "slumped", "asymmetric")
DEFECT_KINDS = ("gap", "neck", "blob", "offset")

# Below this thickness (mm) a bead is treated as absent: the stripe cannot show less than a micron.
PRESENT_HEIGHT_MM = 0.02
TWO_PI = 2.0 * math.pi


# ---------------------------------------------------------------------------------------------- substrate


@dataclass(frozen=True)
class Substrate:
    """The part's surface: a plane z = 0, or a gently curved cylindrical panel.

    For ``kind="cylinder"`` the panel is a cylinder of ``radius_mm`` whose axis runs along the in-plane
    direction at ``axis_angle_rad`` from x; ``convex`` panels bulge up (z <= 0 away from the axis line).
    """

    kind: Literal["plane", "cylinder"] = "plane"
    radius_mm: float = 600.0
    axis_angle_rad: float = 0.0
    convex: bool = True
    albedo: float = 0.45
    gloss: float = 0.05
    texture_contrast: float = 0.12
    texture_seed: int = 0
    brushed: bool = False

    def _across(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """Coordinate across the cylinder axis."""
        ca, sa = math.cos(self.axis_angle_rad), math.sin(self.axis_angle_rad)
        out: FloatArray = -sa * x + ca * y
        return out

    def height_mm(self, x: ArrayLike, y: ArrayLike) -> FloatArray:
        """Substrate z (mm) at part (x, y)."""
        xa = np.asarray(x, dtype=np.float64)
        ya = np.asarray(y, dtype=np.float64)
        if self.kind == "plane":
            return np.zeros(np.broadcast(xa, ya).shape)
        r = self.radius_mm
        q = np.minimum(np.abs(self._across(xa, ya)), 0.95 * r)
        sag: FloatArray = r - np.sqrt(r * r - q * q)
        return -sag if self.convex else sag

    def intersect(self, origins: FloatArray, dirs: FloatArray) -> FloatArray:
        """Ray parameter t of the first hit with the substrate (inf where none), rays in the part frame."""
        o, d = origins, dirs
        if self.kind == "plane":
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -o[:, 2] / d[:, 2]
            t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
            return t
        # Cylinder around the line {across = 0, z = zc}: (across)^2 + (z - zc)^2 = r^2.
        r = self.radius_mm
        zc = -r if self.convex else r
        ca, sa = math.cos(self.axis_angle_rad), math.sin(self.axis_angle_rad)
        oq = -sa * o[:, 0] + ca * o[:, 1]
        dq = -sa * d[:, 0] + ca * d[:, 1]
        oz = o[:, 2] - zc
        a = dq * dq + d[:, 2] ** 2
        b = 2.0 * (oq * dq + oz * d[:, 2])
        c = oq * oq + oz * oz - r * r
        disc = b * b - 4 * a * c
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-b - sq) / (2 * a)
            t2 = (-b + sq) / (2 * a)
        # Convex: the outer surface is hit first (smaller t) from above; concave: inside, take the far root.
        t = t1 if self.convex else t2
        t = np.where(ok & (t > 0), t, np.inf)
        return t


# --------------------------------------------------------------------------------------------------- seam


@dataclass(frozen=True)
class LineSegment:
    start_xy: tuple[float, float]
    end_xy: tuple[float, float]

    @property
    def length_mm(self) -> float:
        return math.dist(self.start_xy, self.end_xy)


@dataclass(frozen=True)
class ArcSegment:
    """Circular arc around ``center_xy``; ``sweep_rad`` > 0 runs counter-clockwise."""

    center_xy: tuple[float, float]
    radius_mm: float
    start_angle_rad: float
    sweep_rad: float

    @property
    def length_mm(self) -> float:
        return abs(self.sweep_rad) * self.radius_mm


Segment = LineSegment | ArcSegment


@dataclass(frozen=True)
class Seam:
    """A seam path on the substrate, in part (x, y): lines and arcs joined end to end."""

    segments: tuple[Segment, ...]

    @functools.cached_property
    def length_mm(self) -> float:
        """Total arclength (cached: every height-field evaluation asks for it)."""
        return float(sum(s.length_mm for s in self.segments))

    def point(self, s_mm: float) -> tuple[FloatArray, FloatArray]:
        """Point (x, y) and unit tangent at arclength ``s_mm`` (clamped to the seam)."""
        s = min(max(s_mm, 0.0), self.length_mm)
        start = 0.0
        for seg in self.segments:
            if s <= start + seg.length_mm or seg is self.segments[-1]:
                local = s - start
                if isinstance(seg, LineSegment):
                    a = np.asarray(seg.start_xy)
                    b = np.asarray(seg.end_xy)
                    t = (b - a) / max(seg.length_mm, 1e-12)
                    return a + local * t, t
                sign = 1.0 if seg.sweep_rad >= 0 else -1.0
                phi = seg.start_angle_rad + sign * local / seg.radius_mm
                c = np.asarray(seg.center_xy)
                p = c + seg.radius_mm * np.array([math.cos(phi), math.sin(phi)])
                tan = sign * np.array([-math.sin(phi), math.cos(phi)])
                return p, tan
            start += seg.length_mm
        raise AssertionError("unreachable")

    @functools.cached_property
    def _bounds(self) -> list[tuple[float, float, float, float]]:
        """Per segment: arclength at its start, bounding-circle centre (x, y) and radius (half its length)."""
        out = []
        start = 0.0
        for seg in self.segments:
            mid, _ = self.point(start + seg.length_mm / 2)
            out.append((start, float(mid[0]), float(mid[1]), seg.length_mm / 2))
            start += seg.length_mm
        return out

    def segment_plan(self, x: FloatArray, y: FloatArray, radius_mm: FloatArray) -> SegmentPlan:
        """Which segment is the closest one for every point within ``radius_mm`` of each (x, y) (1-D).

        A ray march evaluates the height field many times inside a short bracket per ray; where one segment
        is provably the strict closest over the whole bracket (its distance plus the radius stays below every
        other segment's distance minus the radius, distances being 1-Lipschitz), ``closest(..., plan=)``
        evaluates only that segment: the same numbers as the full search, without its per-segment overhead.
        """
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        y = np.asarray(y, dtype=np.float64).reshape(-1)
        if len(self.segments) == 1:
            return SegmentPlan.from_index(np.zeros(len(x), dtype=np.int64))
        # Distances to every segment, except where its bound (midpoint distance - L/2) already puts it out
        # of reach of the best; those keep the bound (a lower bound is safe for the runner-up test).
        slack = 2.0 * np.asarray(radius_mm, dtype=np.float64).reshape(-1) + PLAN_MARGIN_MM
        centre = [_hypot(x - cx, y - cy) for _, cx, cy, _ in self._bounds]
        upper = np.minimum.reduce(centre)
        best = np.full(len(x), np.inf)
        second = np.full(len(x), np.inf)
        k = np.full(len(x), -1, dtype=np.int64)
        for j, (seg, (start, _, _, half)) in enumerate(zip(self.segments, self._bounds, strict=True)):
            dist = centre[j] - half
            need = np.flatnonzero(dist <= upper + slack)
            if len(need) == len(x):
                dist = _segment_closest(seg, start, x, y)[0]
            elif len(need):
                dist[need] = _segment_closest(seg, start, x[need], y[need])[0]
            closer = dist < best
            second = np.where(closer, best, np.minimum(second, dist))
            best = np.where(closer, dist, best)
            k = np.where(closer, j, k)
        # margin far above the rounding of the distances (~1e-13 mm) and of the bracket's points
        sure = best + slack < second
        return SegmentPlan.from_index(np.where(sure, k, -1))

    def closest(
        self, x: FloatArray, y: FloatArray, plan: SegmentPlan | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Arclength s (mm) of the closest seam point and signed lateral distance d (mm, + to the left).

        ``plan`` (``segment_plan``, one entry per row of x and y) names, per row, the segment known to be the
        closest; rows without one (-1) take the full search. Results are the same with or without it.
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if plan is not None and len(self.segments) > 1:
            return self._closest_planned(x, y, plan)
        if len(self.segments) == 1:
            _, s, d = _segment_closest(self.segments[0], 0.0, x, y)
            return s, d
        # Skip, per point, the segments that cannot be the closest. Each segment lies within L/2 of its
        # midpoint (a point ON the segment), so cd - L/2 bounds its distance from below and cd from above.
        # Segments are visited nearest first, so the exact distances found prune the later ones; exact ties
        # go to the earlier segment, as a plain loop over all segments would decide.
        bounds = self._bounds
        centre_dist = [_hypot(x - cx, y - cy) for _, cx, cy, _ in bounds]
        best_upper = np.minimum.reduce(centre_dist)
        mid = x.size // 2
        order = np.argsort([float(cd.flat[mid]) if cd.size else 0.0 for cd in centre_dist])
        best_dist = np.full(x.shape, np.inf)
        best_s = np.zeros(x.shape)
        best_d = np.zeros(x.shape)
        best_k = np.full(x.shape, len(bounds), dtype=np.int64)
        flat_dist, flat_s, flat_d, flat_k = (a.reshape(-1) for a in (best_dist, best_s, best_d, best_k))
        xf, yf = x.reshape(-1), y.reshape(-1)
        for k in order:
            seg = self.segments[k]
            start, _, _, r = bounds[k]
            need = (centre_dist[k] - r).reshape(-1) <= np.minimum(best_upper.reshape(-1), flat_dist)
            idx = np.flatnonzero(need)
            if len(idx) == 0:
                continue
            dist, s_k, lateral = _segment_closest(seg, start, xf[idx], yf[idx])
            cur = flat_dist[idx]
            better = (dist < cur) | ((dist == cur) & (k < flat_k[idx]))
            sel = idx[better]
            flat_dist[sel] = dist[better]
            flat_s[sel] = s_k[better]
            flat_d[sel] = lateral[better]
            flat_k[sel] = k
        return best_s, best_d

    def _closest_planned(
        self, x: FloatArray, y: FloatArray, plan: SegmentPlan
    ) -> tuple[FloatArray, FloatArray]:
        if len(plan.groups) == 1 and plan.groups[0][1] is None:
            k = plan.groups[0][0]
            if k >= 0:
                _, s, d = _segment_closest(self.segments[k], self._bounds[k][0], x, y)
                return s, d
            return self.closest(x, y)
        s_out = np.empty(x.shape)
        d_out = np.empty(x.shape)
        for k, rows in plan.groups:
            xr, yr = x[rows], y[rows]
            if k >= 0:
                _, s_k, d_k = _segment_closest(self.segments[k], self._bounds[k][0], xr, yr)
            else:
                s_k, d_k = self.closest(xr, yr)
            s_out[rows] = s_k
            d_out[rows] = d_k
        return s_out, d_out


PLAN_MARGIN_MM = 1e-6


@dataclass(frozen=True)
class SegmentPlan:
    """Per row of a batch of points: the seam segment known to be the closest (-1: unknown), grouped."""

    index: NDArray[np.int64]
    groups: tuple[tuple[int, NDArray[np.intp] | None], ...]  # (segment, rows); rows None = every row

    @staticmethod
    def from_index(index: NDArray[np.int64]) -> SegmentPlan:
        if len(index) == 0:
            return SegmentPlan(index, ((-1, None),))
        lo, hi = int(index.min()), int(index.max())
        if lo == hi:  # the usual case: one segment for every row
            return SegmentPlan(index, ((lo, None),))
        groups = ((k, np.flatnonzero(index == k)) for k in range(lo, hi + 1))
        return SegmentPlan(index, tuple((k, rows) for k, rows in groups if len(rows)))

    def take(self, rows: NDArray[np.intp]) -> SegmentPlan:
        """The plan of a subset (or a repetition) of the rows."""
        if len(self.groups) == 1:  # one group covers every row
            return SegmentPlan(self.index[rows], self.groups)
        return SegmentPlan.from_index(self.index[rows])


def _hypot(a: FloatArray, b: FloatArray) -> FloatArray:
    """sqrt(a^2 + b^2): about 3x faster than np.hypot, which guards against overflow mm never reach."""
    out: FloatArray = np.sqrt(a * a + b * b)
    return out


def _segment_closest(
    seg: Segment, start: float, x: FloatArray, y: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Distance, arclength and signed lateral distance of points to one seam segment."""
    if isinstance(seg, LineSegment):
        ax, ay = seg.start_xy
        length = max(seg.length_mm, 1e-12)
        tx = (seg.end_xy[0] - ax) / length
        ty = (seg.end_xy[1] - ay) / length
        px, py = x - ax, y - ay
        along = px * tx + py * ty
        proj = np.minimum(np.maximum(along, 0.0), length)  # np.clip, without its Python-level dispatch
        cross = tx * py - ty * px
        # Pythagoras: |cross| inside the segment (along == proj), the distance to the nearer end beyond it
        beyond = along - proj
        dist = np.sqrt(cross * cross + beyond * beyond)
        lateral = np.copysign(dist, cross + 0.0)  # + 0.0 makes -0.0 positive: cross >= 0 counts as left
        return dist, start + proj, lateral
    shape = np.shape(x)
    cxy = seg.center_xy
    r = seg.radius_mm
    # Flat arrays: the beyond-the-end fix-up below indexes by flat position.
    px, py = np.ravel(x) - cxy[0], np.ravel(y) - cxy[1]
    rho = _hypot(px, py)
    sign = 1.0 if seg.sweep_rad >= 0 else -1.0
    sweep = abs(seg.sweep_rad)
    # angle from the arc's start in its running direction, in [0, 2 pi) (floor-mod: cheaper than np.mod)
    rel = np.arctan2(py, px)
    rel -= seg.start_angle_rad
    if sign < 0:
        np.negative(rel, out=rel)
    rel -= TWO_PI * np.floor(rel * (1.0 / TWO_PI))
    # On the arc's span: distance |rho - r|, + to the left of the running direction: sign * (r - rho).
    lateral = r - rho
    if sign < 0:
        np.negative(lateral, out=lateral)
    dist = np.abs(lateral)
    over = np.flatnonzero(rel > sweep)
    if len(over):
        # Beyond the end: clamp to whichever end is angularly closer (only these points need it).
        ro = rel[over]
        rel_c = np.where(ro - sweep < TWO_PI - ro, sweep, 0.0)
        phi_c = seg.start_angle_rad + sign * rel_c
        d_end = _hypot(px[over] - r * np.cos(phi_c), py[over] - r * np.sin(phi_c))
        dist[over] = d_end
        lateral[over] = np.where((rho[over] < r) == (sign > 0), d_end, -d_end)
        rel[over] = rel_c
    return dist.reshape(shape), (start + r * rel).reshape(shape), lateral.reshape(shape)


# --------------------------------------------------------------------------------------------------- bead


def profile_shape(family: str, xi: FloatArray, param: float, aspect: FloatArray | float) -> FloatArray:
    """Cross-section shape f(xi) in [0, 1] for |xi| < 1 (0 outside); xi = lateral / half-width.

    ``param``: slumped exponent n (3..6) or asymmetric skew k (-0.7..0.7); ``aspect`` = height / half-width
    (only the contact-angle cap, a circular segment, depends on it).
    """
    inside = np.abs(xi) < 1.0
    x = np.where(inside, xi, 0.0)
    if family == "parabolic":
        f = 1.0 - x * x
    elif family == "elliptic":
        f = np.sqrt(np.maximum(1.0 - x * x, 0.0))
    elif family == "contact_angle":
        # Circular segment through the toes (+-1, 0) and the crown (0, aspect), in half-width units.
        a = np.clip(np.asarray(aspect, dtype=np.float64), 1e-6, 0.999)
        rc = (1.0 + a * a) / (2.0 * a)
        f = (np.sqrt(np.maximum(rc * rc - x * x, 0.0)) - (rc - a)) / a
    elif family == "slumped":
        f = 1.0 - np.abs(x) ** param
    elif family == "asymmetric":
        k = param
        if abs(k) < 1e-9:
            f = 1.0 - x * x
        else:
            x_star = (-2.0 + math.sqrt(4.0 + 12.0 * k * k)) / (6.0 * k)
            peak = (1.0 - x_star**2) * (1.0 + k * x_star)
            f = (1.0 - x * x) * (1.0 + k * x) / peak
    else:
        raise ValueError(f"unknown profile family {family!r}; expected one of {PROFILE_FAMILIES}")
    out: FloatArray = np.where(inside, np.maximum(f, 0.0), 0.0)
    return out


@dataclass(frozen=True)
class Defect:
    """A local change of the bead around arclength ``s_mm`` over ``length_mm``.

    gap: no bead (height and width go to zero); neck: width and height reduced by ``magnitude`` (0..1);
    blob: width and height increased by ``magnitude``; offset: the bead shifts sideways by ``magnitude`` mm.
    """

    kind: Literal["gap", "neck", "blob", "offset"]
    s_mm: float
    length_mm: float
    magnitude: float = 0.5


def _bump(s: FloatArray, centre: float, length: float) -> FloatArray:
    """Smooth bump: 1 at the centre, raised-cosine to 0 at +-length/2... with Gaussian-like shoulders."""
    u = (s - centre) / max(length / 2.0, 1e-9)
    out: FloatArray = np.where(np.abs(u) < 1.0, 0.5 * (1.0 + np.cos(np.pi * u)), 0.0)
    return out


def _window(s: FloatArray, lo: float, hi: float, taper: float) -> FloatArray:
    """1 inside [lo, hi], 0 outside, raised-cosine tapers of ``taper`` mm inside the interval ends."""
    a = np.clip((s - lo) / taper, 0.0, 1.0)
    b = np.clip((hi - s) / taper, 0.0, 1.0)
    out: FloatArray = 0.5 * (1.0 - np.cos(np.pi * a)) * 0.5 * (1.0 - np.cos(np.pi * b))
    return out


@functools.lru_cache(maxsize=256)
def _variation_arrays(
    width_terms: tuple[tuple[float, float, float], ...], height_terms: tuple[tuple[float, float, float], ...]
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The sine terms of a bead as arrays (cached per bead outside the instance, so ``Bead.__dict__`` holds
    only its fields)."""
    terms = [(a, wl, ph, 0) for a, wl, ph in width_terms] + [(a, wl, ph, 1) for a, wl, ph in height_terms]
    rate = np.array([2 * np.pi / wl for _, wl, _, _ in terms])
    phase = np.array([ph for _, _, ph, _ in terms])
    amps = np.zeros((len(terms), 2))
    for i, (a, _, _, which) in enumerate(terms):
        amps[i, which] = a
    return rate, phase, amps


def interp_many(x: FloatArray, xp: FloatArray, fps: tuple[FloatArray, ...]) -> tuple[FloatArray, ...]:
    """``np.interp(x, xp, fp)`` for several ``fp`` on the same increasing ``xp`` (at least two nodes, no nan),
    with one search instead of one per ``fp``.

    Bit for bit numpy's formula: ``fp[j]`` where x equals node j (and left of / right of the nodes the end
    values), else ``slope[j] * (x - xp[j]) + fp[j]`` with ``slope[j] = (fp[j+1] - fp[j]) / (xp[j+1] - xp[j])``
    and ``xp[j] <= x < xp[j+1]``.
    """
    n = len(xp)
    j = np.searchsorted(xp, x, side="right") - 1
    left = j < 0
    right = x >= xp[-1]
    np.clip(j, 0, n - 2, out=j)
    x0 = xp[j]
    dx = x - x0
    at_node = dx == 0.0
    dxp = xp[1:] - xp[:-1]
    out = []
    for fp in fps:
        fp = np.asarray(fp, dtype=np.float64)
        y0 = fp[j]
        r = ((fp[1:] - fp[:-1]) / dxp)[j] * dx + y0
        r = np.where(at_node | left, y0, r)
        r = np.where(right, fp[-1], r)
        out.append(r)
    return tuple(out)


@functools.lru_cache(maxsize=256)
def _max_reach_mm(
    width_mm: float,
    width_variation: tuple[tuple[float, float, float], ...],
    lateral_offset_mm: float,
    defects: tuple[Defect, ...],
) -> float:
    """``Bead.max_reach_mm``, cached outside the instance (asked on every height-field evaluation)."""
    amp = 1.0 + sum(abs(a) for a, _, _ in width_variation)
    blob = math.prod(1.0 + abs(d.magnitude) for d in defects if d.kind == "blob")
    shift = abs(lateral_offset_mm) + sum(abs(d.magnitude) for d in defects if d.kind == "offset")
    return width_mm / 2.0 * amp * blob + shift


@dataclass(frozen=True)
class Bead:
    """A glue bead along the seam: family, nominal width/height, smooth variation, defects, optics kind."""

    glue: str = "white"
    family: str = "parabolic"
    width_mm: float = 6.0
    height_mm: float = 2.0
    family_param: float = 4.0
    # Smooth variation: relative amplitudes, wavelengths (mm) and phases of a sum of sines.
    width_variation: tuple[tuple[float, float, float], ...] = ()
    height_variation: tuple[tuple[float, float, float], ...] = ()
    lateral_offset_mm: float = 0.0
    defects: tuple[Defect, ...] = ()
    start_taper_mm: float = 2.0
    translucent: bool = False

    def __post_init__(self) -> None:
        if self.glue not in GLUE_KINDS:
            raise ValueError(f"glue must be one of {GLUE_KINDS}, got {self.glue!r}")
        if self.family not in PROFILE_FAMILIES:
            raise ValueError(f"family must be one of {PROFILE_FAMILIES}, got {self.family!r}")

    @property
    def _variation_terms(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Wavenumbers (rad/mm), phases and amplitudes (T x 2: width, height) of all variation terms."""
        return _variation_arrays(self.width_variation, self.height_variation)

    def profile_at(self, s: ArrayLike, seam_length_mm: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Width (mm), height (mm) and lateral offset (mm) of the bead at arclength ``s``."""
        sa = np.asarray(s, dtype=np.float64)
        rate, phase, amps = self._variation_terms
        if len(rate):
            # all sine terms of width and height at once: [amp_w, amp_h]^T . sin(k s + phase), terms first
            # (rows of s contiguous, which keeps np.sin on its fast path)
            arg = np.multiply.outer(rate, sa)
            arg += phase.reshape((-1,) + (1,) * sa.ndim)
            np.sin(arg, out=arg)
            var = (amps.T @ arg.reshape(len(rate), -1)).reshape((2, *sa.shape))
            w = self.width_mm * (1.0 + var[0])
            h = self.height_mm * (1.0 + var[1])
        else:
            w = np.full(sa.shape, self.width_mm)
            h = np.full(sa.shape, self.height_mm)
        off = np.full(sa.shape, self.lateral_offset_mm)
        if sa.size == 0:
            return w, h, off
        s_lo, s_hi = float(sa.min()), float(sa.max())
        if s_lo < self.start_taper_mm or s_hi > seam_length_mm - self.start_taper_mm:
            ends = _window(sa, 0.0, seam_length_mm, self.start_taper_mm)
            h = h * ends
            w = w * np.sqrt(ends)
        for defect in self.defects:
            reach = defect.length_mm / 2 + 1.5
            if s_hi < defect.s_mm - reach or s_lo > defect.s_mm + reach:
                continue  # this defect does not touch these points
            bump = _bump(sa, defect.s_mm, defect.length_mm)
            if defect.kind == "gap":
                keep = 1.0 - _window(
                    sa, defect.s_mm - defect.length_mm / 2, defect.s_mm + defect.length_mm / 2, 1.5
                )
                h = h * keep
                w = w * np.sqrt(keep)
            elif defect.kind == "neck":
                h = h * (1.0 - defect.magnitude * bump)
                w = w * (1.0 - defect.magnitude * bump)
            elif defect.kind == "blob":
                h = h * (1.0 + defect.magnitude * bump)
                w = w * (1.0 + defect.magnitude * bump)
            elif defect.kind == "offset":
                off = off + defect.magnitude * bump
        return w, h, off

    def max_height_mm(self) -> float:
        amp = 1.0 + sum(abs(a) for a, _, _ in self.height_variation)
        return self.height_mm * amp * self._blob_factor()

    def _blob_factor(self) -> float:
        """Upper bound of the blob defects' growth factor (overlapping blobs multiply)."""
        return math.prod(1.0 + abs(d.magnitude) for d in self.defects if d.kind == "blob")

    def max_reach_mm(self) -> float:
        """Upper bound of the lateral distance from the seam at which the bead can have material."""
        return _max_reach_mm(self.width_mm, self.width_variation, self.lateral_offset_mm, self.defects)

    def edge_distance_mm(self, s: FloatArray, d: FloatArray, seam_length_mm: float) -> FloatArray:
        """Signed in-plane distance to the nearer toe (mm, > 0 on the bead); -inf where there is no bead."""
        w, h, off = self.profile_at(s, seam_length_mm)
        out: FloatArray = np.where((h > PRESENT_HEIGHT_MM) & (w > 0.05), w / 2.0 - np.abs(d - off), -np.inf)
        return out

    def profile_interpolated(
        self, s: FloatArray, seam_length_mm: float, step_mm: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``profile_at`` sampled every ``step_mm`` over the range of ``s`` and interpolated linearly.

        For images where 1e-4 mm does not show (the scene under ambient light); the ground truth and the
        laser stripe always use the exact ``profile_at``.
        """
        sa = np.asarray(s, dtype=np.float64)
        if sa.size < 64:
            return self.profile_at(sa, seam_length_mm)
        lo, hi = float(sa.min()), float(sa.max())
        nodes = np.linspace(lo, hi, max(math.ceil((hi - lo) / step_mm) + 1, 2))
        w, h, off = self.profile_at(nodes, seam_length_mm)
        iw, ih, ioff = interp_many(sa, nodes, (w, h, off))
        return iw, ih, ioff

    def thickness_and_edge(
        self, s: FloatArray, d: FloatArray, seam_length_mm: float, profile_step_mm: float | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """``thickness`` and ``edge_distance_mm`` together, from one evaluation of the profile (interpolated
        every ``profile_step_mm`` when given: see ``profile_interpolated``)."""
        if profile_step_mm is None:
            w, h, off = self.profile_at(s, seam_length_mm)
        else:
            w, h, off = self.profile_interpolated(s, seam_length_mm, profile_step_mm)
        present = (h > PRESENT_HEIGHT_MM) & (w > 0.05)
        half = np.maximum(w / 2.0, 1e-9)
        f = profile_shape(self.family, (d - off) / half, self.family_param, h / half)
        thick: FloatArray = np.where(present, h * f, 0.0)
        edge: FloatArray = np.where(present, w / 2.0 - np.abs(d - off), -np.inf)
        return thick, edge

    def thickness(self, s: FloatArray, d: FloatArray, seam_length_mm: float) -> FloatArray:
        """Bead thickness (mm, along part z) at arclength s and lateral distance d."""
        w, h, off = self.profile_at(s, seam_length_mm)
        half = np.maximum(w / 2.0, 1e-9)
        xi = (d - off) / half
        aspect = h / half
        f = profile_shape(self.family, xi, self.family_param, aspect)
        out: FloatArray = np.where((h > PRESENT_HEIGHT_MM) & (w > 0.05), h * f, 0.0)
        return out


@dataclass(frozen=True)
class Blob:
    """A stray drop of glue on the substrate (spatter, drip): a paraboloid cap at ``centre_xy``."""

    centre_xy: tuple[float, float]
    radius_mm: float
    height_mm: float

    def thickness(self, x: FloatArray, y: FloatArray) -> FloatArray:
        r2 = ((x - self.centre_xy[0]) ** 2 + (y - self.centre_xy[1]) ** 2) / self.radius_mm**2
        out: FloatArray = np.where(r2 < 1.0, self.height_mm * (1.0 - r2), 0.0)
        return out


# --------------------------------------------------------------------------------------------------- part


@dataclass(frozen=True)
class Part:
    """A substrate with a seam and (optionally) a bead, placed in the base frame by ``part2base``."""

    substrate: Substrate
    seam: Seam
    bead: Bead | None
    part2base: FloatArray = field(default_factory=lambda: np.eye(4))
    name: str = "part"
    blobs: tuple[Blob, ...] = ()  # stray glue drops (same glue as the bead)

    def __post_init__(self) -> None:
        object.__setattr__(self, "part2base", np.asarray(self.part2base, dtype=np.float64).reshape(4, 4))

    def bead_thickness(self, x: FloatArray, y: FloatArray, plan: SegmentPlan | None = None) -> FloatArray:
        """Glue thickness (mm, along part z): the bead and any stray blobs (``plan``: ``Seam.closest``)."""
        if _use_kernel():
            return _kernel_eval(self, x, y, _MODE_SURFACE)[1]
        out = np.zeros(np.shape(x))
        if self.bead is not None:
            s, d = self.seam.closest(x, y, plan)
            near = np.abs(d) < self.bead.max_reach_mm()
            if near.all():
                out = self.bead.thickness(s, d, self.seam.length_mm)
            elif near.any():
                out[near] = self.bead.thickness(s[near], d[near], self.seam.length_mm)
        for blob in self.blobs:
            out = np.maximum(out, blob.thickness(x, y))
        return out

    def glue_thickness_and_edge(
        self,
        x: FloatArray,
        y: FloatArray,
        profile_step_mm: float | None = None,
        plan: SegmentPlan | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """``bead_thickness`` and ``glue_edge_mm`` at the same points, sharing one closest-point search
        (``profile_step_mm``: see ``Bead.profile_interpolated``; ``plan``: see ``Seam.closest``)."""
        if _use_kernel():
            if profile_step_mm is None:
                return _kernel_eval(self, x, y, _MODE_GLUE)
            return _kernel_eval(self, x, y, _MODE_GLUE_INTERP, profile_step_mm)
        thick = np.zeros(np.shape(x))
        edge = np.full(np.shape(x), -np.inf)
        if self.bead is not None:
            s, d = self.seam.closest(x, y, plan)
            thick, edge = self.bead.thickness_and_edge(s, d, self.seam.length_mm, profile_step_mm)
        for blob in self.blobs:
            thick = np.maximum(thick, blob.thickness(x, y))
            edge = np.maximum(edge, blob.radius_mm - _hypot(x - blob.centre_xy[0], y - blob.centre_xy[1]))
        return thick, edge

    def glue_edge_mm(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """Signed in-plane distance (mm) to the edge of the glue: > 0 inside the bead or a blob."""
        if _use_kernel():
            return _kernel_eval(self, x, y, _MODE_GLUE)[1]
        out = np.full(np.shape(x), -np.inf)
        if self.bead is not None:
            s, d = self.seam.closest(x, y)
            out = self.bead.edge_distance_mm(s, d, self.seam.length_mm)
        for blob in self.blobs:
            out = np.maximum(out, blob.radius_mm - _hypot(x - blob.centre_xy[0], y - blob.centre_xy[1]))
        return out

    def material_margin_mm(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """Lower bound of the in-plane distance (mm) from (x, y) to any glue (<= 0 where glue may be)."""
        if _use_kernel():
            return _kernel_eval(self, x, y, _MODE_MARGIN)[0]
        out = np.full(np.shape(x), np.inf)
        if self.bead is not None:
            _, d = self.seam.closest(x, y)
            out = np.abs(d) - self.bead.max_reach_mm()
        for blob in self.blobs:
            dist = _hypot(x - blob.centre_xy[0], y - blob.centre_xy[1]) - blob.radius_mm
            out = np.minimum(out, dist)
        return out

    def surface_z(
        self, x: FloatArray, y: FloatArray, plan: SegmentPlan | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """(surface z, bead thickness) at part (x, y): substrate plus bead (``plan``: ``Seam.closest``)."""
        if _use_kernel():
            return _kernel_eval(self, x, y, _MODE_SURFACE)
        b = self.bead_thickness(x, y, plan)
        return self.substrate.height_mm(x, y) + b, b

    def max_bead_height_mm(self) -> float:
        """Upper bound of the glue thickness anywhere on the part (bead and blobs)."""
        bead = 0.0 if self.bead is None else self.bead.max_height_mm()
        return max([bead, *(b.height_mm for b in self.blobs)])

    def normals(self, x: FloatArray, y: FloatArray, step_mm: float = 1e-3) -> FloatArray:
        """Unit surface normals (part frame) by central differences of the height field.

        Away from any glue only the (cheap) substrate is differentiated.
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        h = self.substrate.height_mm
        gx = (h(x + step_mm, y) - h(x - step_mm, y)) / (2 * step_mm)
        gy = (h(x, y + step_mm) - h(x, y - step_mm)) / (2 * step_mm)
        near = self.material_margin_mm(x, y) < 2 * step_mm
        if np.any(near):
            xn, yn = x[near], y[near]
            plan = None
            if self.bead is not None and len(self.seam.segments) > 1 and not _use_kernel():
                plan = self.seam.segment_plan(xn, yn, np.full(xn.size, 1.5 * step_mm))
            zx1, _ = self.surface_z(xn + step_mm, yn, plan)
            zx0, _ = self.surface_z(xn - step_mm, yn, plan)
            zy1, _ = self.surface_z(xn, yn + step_mm, plan)
            zy0, _ = self.surface_z(xn, yn - step_mm, plan)
            gx[near] = (zx1 - zx0) / (2 * step_mm)
            gy[near] = (zy1 - zy0) / (2 * step_mm)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        out: FloatArray = n / np.linalg.norm(n, axis=-1, keepdims=True)
        return out

    def seam_frame(self, s_mm: float) -> FloatArray:
        """4 x 4 ``section2part`` at arclength s: origin on the substrate at the seam, x across (to the right
        of the seam direction), y along the seam, z = surface normal."""
        p, t = self.seam.point(s_mm)
        z0 = float(self.substrate.height_mm(p[0], p[1]))
        origin = np.array([p[0], p[1], z0])
        n = self.substrate_normal(p[0], p[1])
        tan = np.array([t[0], t[1], 0.0])
        tan = tan - np.dot(tan, n) * n
        tan /= np.linalg.norm(tan)
        xs = np.cross(tan, n)
        out = np.eye(4)
        out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = xs, tan, n, origin
        return out

    def substrate_normal(self, x: float, y: float, step_mm: float = 1e-3) -> FloatArray:
        h = self.substrate.height_mm
        gx = (float(h(x + step_mm, y)) - float(h(x - step_mm, y))) / (2 * step_mm)
        gy = (float(h(x, y + step_mm)) - float(h(x, y - step_mm))) / (2 * step_mm)
        n = np.array([-gx, -gy, 1.0])
        out: FloatArray = n / np.linalg.norm(n)
        return out


# ------------------------------------------------------------------------------ compiled height field

# The height field of a part is evaluated by a compiled kernel (``simulators.optics.kernels``, numba) when
# numba is installed: the same formulas point by point, without numpy's per-call overhead on the small
# arrays of the ray marches. The numpy code above stays the reference (and the fallback without numba);
# ``SIM_HEIGHT_FIELD=numpy`` in the environment, or ``set_height_field_backend("numpy")``, selects it.
_MODE_SURFACE, _MODE_GLUE, _MODE_GLUE_INTERP, _MODE_MARGIN = 0, 1, 2, 3
_HEIGHT_FIELD_BACKEND = BackendSwitch("SIM_HEIGHT_FIELD", "height-field")
_PACKED: dict[int, tuple[Part, tuple[FloatArray, ...]]] = {}
_PACKED_MAX = 64
_KERNEL: list[Callable[..., FloatArray]] = []  # the compiled entry point, imported on first use


def set_height_field_backend(name: BackendName) -> str:
    """Select how parts evaluate their height field; returns the previous backend. ``numba`` needs numba."""
    return _HEIGHT_FIELD_BACKEND.set(name)


def height_field_backend() -> str:
    """The backend in use: ``numba`` when installed (and SIM_HEIGHT_FIELD is not ``numpy``), else numpy."""
    return _HEIGHT_FIELD_BACKEND.get()


def _use_kernel() -> bool:
    return _HEIGHT_FIELD_BACKEND.get() == "numba"


def packed_height_field(part: Part) -> tuple[FloatArray, ...]:
    """The part as the kernel's float64 tables (layout: ``simulators.optics.kernels``), cached per part."""
    hit = _PACKED.get(id(part))
    if hit is not None and hit[0] is part:
        return hit[1]
    from simulators.optics import kernels as kn

    seam, bead, sub = part.seam, part.bead, part.substrate
    seg = np.zeros((len(seam.segments), kn.SEG_COLS))
    start = 0.0
    for k, sg in enumerate(seam.segments):
        if isinstance(sg, LineSegment):
            ax, ay = sg.start_xy
            length = max(sg.length_mm, 1e-12)
            tx = (sg.end_xy[0] - ax) / length
            ty = (sg.end_xy[1] - ay) / length
            seg[k, :8] = (0.0, start, ax, ay, tx, ty, length, 0.0)
        else:
            sign = 1.0 if sg.sweep_rad >= 0 else -1.0
            cx, cy = sg.center_xy
            seg[k, :8] = (1.0, start, cx, cy, sg.radius_mm, sg.start_angle_rad, sign, abs(sg.sweep_rad))
        seg[k, 8:] = seam._bounds[k][1:]
        start += sg.length_mm
    vec = np.zeros(kn.BEAD_LEN)
    var = np.zeros((0, 4))
    defects = np.zeros((0, 4))
    if bead is not None:
        peak = 1.0
        k_skew = bead.family_param
        if bead.family == "asymmetric" and abs(k_skew) >= 1e-9:
            x_star = (-2.0 + math.sqrt(4.0 + 12.0 * k_skew * k_skew)) / (6.0 * k_skew)
            peak = (1.0 - x_star**2) * (1.0 + k_skew * x_star)
        vec[:11] = (
            1.0,
            kn.FAMILY_CODES[bead.family],
            bead.family_param,
            bead.width_mm,
            bead.height_mm,
            bead.lateral_offset_mm,
            bead.start_taper_mm,
            seam.length_mm,
            bead.max_reach_mm(),
            peak,
            0.0,
        )
        rate, phase, amps = bead._variation_terms
        var = np.ascontiguousarray(np.column_stack([rate, phase, amps]).reshape(-1, 4), dtype=np.float64)
        defects = np.array(
            [(kn.DEFECT_CODES[d.kind], d.s_mm, d.length_mm, d.magnitude) for d in bead.defects],
            dtype=np.float64,
        ).reshape(-1, 4)
    if sub.kind == "cylinder":
        ca, sa = math.cos(sub.axis_angle_rad), math.sin(sub.axis_angle_rad)
        vec[11:] = (1.0, sub.radius_mm, ca, sa, 1.0 if sub.convex else 0.0)
    blobs = np.array(
        [(b.centre_xy[0], b.centre_xy[1], b.radius_mm, b.height_mm) for b in part.blobs], dtype=np.float64
    ).reshape(-1, 4)
    tables = (seg, vec, var, defects, blobs)
    if len(_PACKED) >= _PACKED_MAX:
        _PACKED.clear()
    _PACKED[id(part)] = (part, tables)
    return tables


def _kernel_eval(
    part: Part, x: ArrayLike, y: ArrayLike, mode: int, step_mm: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """Two outputs of the compiled height field at (x, y) (any shape, broadcast), as ``mode`` defines."""
    if not _KERNEL:
        from simulators.optics.kernels import height_field

        _KERNEL.append(height_field)
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    shape = xa.shape
    if ya.shape != shape:
        shape = np.broadcast_shapes(xa.shape, ya.shape)
        xa, ya = np.broadcast_to(xa, shape), np.broadcast_to(ya, shape)
    xf = np.ascontiguousarray(xa).reshape(-1)
    yf = np.ascontiguousarray(ya).reshape(-1)
    out = _KERNEL[0](xf, yf, packed_height_field(part), mode, float(step_mm))
    return out[0].reshape(shape), out[1].reshape(shape)


# ---------------------------------------------------------------------------------------------- boards


@dataclass(frozen=True)
class CalibrationBoard:
    """A flat printed calibration target placed in the base frame by ``board2base``.

    Board frame: origin at the outer corner of the top-left square, x along the rows (``squares_x``), y along
    the columns, z into the board (OpenCV's object-point convention, z = 0 on the surface). Chessboard inner
    corners are ``(squares_x - 1) x (squares_y - 1)``; ChArUco uses ``cv2.aruco`` with ``dictionary``.
    """

    kind: Literal["chessboard", "charuco"] = "charuco"
    squares_x: int = 10
    squares_y: int = 8
    square_mm: float = 5.0
    marker_mm: float = 3.75
    dictionary: str = "DICT_5X5_100"
    board2base: FloatArray = field(default_factory=lambda: np.eye(4))
    margin_mm: float = 6.0
    albedo_white: float = 0.85
    albedo_black: float = 0.04

    def __post_init__(self) -> None:
        object.__setattr__(self, "board2base", np.asarray(self.board2base, dtype=np.float64).reshape(4, 4))

    @property
    def size_mm(self) -> tuple[float, float]:
        return self.squares_x * self.square_mm, self.squares_y * self.square_mm

    def inner_corners_mm(self) -> FloatArray:
        """Inner corners (N x 3, board frame, z = 0), row-major: x fastest, as OpenCV numbers them."""
        nx, ny = self.squares_x - 1, self.squares_y - 1
        gx, gy = np.meshgrid(np.arange(1, nx + 1), np.arange(1, ny + 1))
        pts = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(nx * ny)]) * [
            self.square_mm,
            self.square_mm,
            1,
        ]
        out: FloatArray = pts.astype(np.float64)
        return out

    def pattern_size(self) -> tuple[int, int]:
        """Inner-corner pattern size (columns, rows) as ``cv2.findChessboardCorners`` wants it."""
        return self.squares_x - 1, self.squares_y - 1


@functools.lru_cache(maxsize=8)
def board_texture(
    kind: str,
    squares_x: int,
    squares_y: int,
    square_mm: float,
    marker_mm: float,
    dictionary: str,
    margin_mm: float,
    mm_per_texel: float,
) -> tuple[NDArray[np.float32], float]:
    """Board reflectance image (0 black .. 1 white) and the board-mm position of texel (0, 0) centre.

    The texture includes a white margin around the squares; texel (i, j) centre sits at board
    ((j + 0.5) * mm_per_texel - margin_mm, (i + 0.5) * mm_per_texel - margin_mm).
    """
    import cv2

    w_mm = squares_x * square_mm
    h_mm = squares_y * square_mm
    px_per_square = max(round(square_mm / mm_per_texel), 4)
    real_mm_per_texel = square_mm / px_per_square
    margin_px = round(margin_mm / real_mm_per_texel)
    inner_w, inner_h = squares_x * px_per_square, squares_y * px_per_square
    if kind == "chessboard":
        iy, ix = np.mgrid[0:inner_h, 0:inner_w]
        img = (((ix // px_per_square) + (iy // px_per_square)) % 2 == 1).astype(np.uint8) * 255
        # OpenCV chessboards start with a black square at the top-left.
        img = 255 - img
    elif kind == "charuco":
        dic = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        board = cv2.aruco.CharucoBoard((squares_x, squares_y), square_mm, marker_mm, dic)
        img = board.generateImage((inner_w, inner_h), marginSize=0, borderBits=1)
    else:
        raise ValueError(f"unknown board kind {kind!r}")
    canvas = np.full((inner_h + 2 * margin_px, inner_w + 2 * margin_px), 255, np.uint8)
    canvas[margin_px : margin_px + inner_h, margin_px : margin_px + inner_w] = img
    del w_mm, h_mm
    return canvas.astype(np.float32) / 255.0, margin_px * real_mm_per_texel


def board_facing(
    cam2base: ArrayLike,
    board: CalibrationBoard,
    distance_mm: float = 200.0,
    tilt_rad: ArrayLike = (0.0, 0.0, 0.0),
) -> CalibrationBoard:
    """A copy of ``board`` centred on the left camera's axis at ``distance_mm``, facing it, then tilted by the
    rotation vector ``tilt_rad`` (board frame) about its centre. Handy for calibration scenes."""
    from station.geometry import compose, make_transform

    w, h = board.size_mm
    centre2cam = make_transform(np.asarray(tilt_rad, dtype=np.float64), [0.0, 0.0, distance_mm])
    board2centre = make_transform(np.zeros(3), [-w / 2.0, -h / 2.0, 0.0])
    board2base = compose(np.asarray(cam2base, dtype=np.float64), centre2cam, board2centre)
    return CalibrationBoard(**{**board.__dict__, "board2base": board2base})


def charuco_board(board: CalibrationBoard) -> object:
    """The matching ``cv2.aruco.CharucoBoard`` (for detection in tests and by the calibration routine)."""
    import cv2

    dic = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    return cv2.aruco.CharucoBoard((board.squares_x, board.squares_y), board.square_mm, board.marker_mm, dic)


# -------------------------------------------------------------------------------------------------- world


@dataclass(frozen=True)
class World:
    """Everything in the cell the cameras can see, in the robot base frame."""

    parts: tuple[Part, ...] = ()
    boards: tuple[CalibrationBoard, ...] = ()


# ----------------------------------------------------------------------------------------- random parts


def _smooth_terms(rng: np.random.Generator, max_amp: float) -> tuple[tuple[float, float, float], ...]:
    n = int(rng.integers(1, 4))
    return tuple(
        (
            float(rng.uniform(0, max_amp / n)),
            float(rng.uniform(20.0, 200.0)),
            float(rng.uniform(0, 2 * np.pi)),
        )
        for _ in range(n)
    )


def random_bead(rng: np.random.Generator, glue: str | None = None) -> Bead:
    """A bead with a random family, size (width 2-15 mm, height 0.5-6 mm) and smooth variation."""
    kind = glue if glue is not None else str(rng.choice(GLUE_KINDS))
    family = str(rng.choice(PROFILE_FAMILIES))
    width = float(np.exp(rng.uniform(np.log(2.0), np.log(15.0))))
    height = float(np.clip(width * rng.uniform(0.15, 0.6), 0.5, 6.0))
    if family == "contact_angle":
        height = min(height, 0.8 * width / 2)
        height = max(height, 0.5)
    param = float(rng.uniform(3.0, 6.0)) if family == "slumped" else float(rng.uniform(0.25, 0.7))
    if family == "asymmetric" and rng.random() < 0.5:
        param = -param
    return Bead(
        glue=kind,
        family=family,
        width_mm=width,
        height_mm=height,
        family_param=param,
        width_variation=_smooth_terms(rng, 0.12),
        height_variation=_smooth_terms(rng, 0.12),
        lateral_offset_mm=float(rng.normal(0.0, 0.3)),
        translucent=bool(kind != "black" and rng.random() < 0.4),
    )


def random_substrate(rng: np.random.Generator) -> Substrate:
    if rng.random() < 0.7:
        return Substrate(
            kind="plane",
            albedo=float(rng.uniform(0.2, 0.6)),
            gloss=float(rng.uniform(0.0, 0.06)),
            texture_contrast=float(rng.uniform(0.03, 0.2)),
            texture_seed=int(rng.integers(0, 2**31)),
            brushed=bool(rng.random() < 0.3),
        )
    return Substrate(
        kind="cylinder",
        radius_mm=float(rng.uniform(250.0, 1500.0)),
        axis_angle_rad=float(rng.uniform(0, np.pi)),
        convex=bool(rng.random() < 0.6),
        albedo=float(rng.uniform(0.2, 0.6)),
        gloss=float(rng.uniform(0.0, 0.06)),
        texture_contrast=float(rng.uniform(0.03, 0.2)),
        texture_seed=int(rng.integers(0, 2**31)),
        brushed=bool(rng.random() < 0.3),
    )


def random_seam(rng: np.random.Generator) -> Seam:
    """A seam of one to three segments (lines and arcs) starting at the part origin along +x."""
    segs: list[Segment] = []
    pos = np.zeros(2)
    heading = 0.0
    for _ in range(int(rng.integers(1, 4))):
        if rng.random() < 0.55:
            length = float(rng.uniform(60.0, 200.0))
            end = pos + length * np.array([math.cos(heading), math.sin(heading)])
            segs.append(LineSegment((float(pos[0]), float(pos[1])), (float(end[0]), float(end[1]))))
            pos = end
        else:
            radius = float(rng.uniform(40.0, 400.0))
            sweep = float(rng.uniform(0.3, 1.5)) * (1 if rng.random() < 0.5 else -1)
            sign = 1.0 if sweep > 0 else -1.0
            centre = pos + sign * radius * np.array([-math.sin(heading), math.cos(heading)])
            start_angle = math.atan2(pos[1] - centre[1], pos[0] - centre[0])
            segs.append(ArcSegment((float(centre[0]), float(centre[1])), radius, start_angle, sweep))
            heading += sweep
            phi = start_angle + sweep
            pos = centre + radius * np.array([math.cos(phi), math.sin(phi)])
    return Seam(tuple(segs))


def random_part(
    rng: np.random.Generator,
    *,
    glue: str | None = None,
    defect_rate_per_m: float = 8.0,
    part2base: ArrayLike | None = None,
) -> Part:
    """A random part: substrate, seam, bead with smooth variation and random defects."""
    substrate = random_substrate(rng)
    seam = random_seam(rng)
    bead = random_bead(rng, glue)
    length = seam.length_mm
    n_defects = int(rng.poisson(defect_rate_per_m * length / 1000.0))
    defects = []
    for _ in range(n_defects):
        kind = str(rng.choice(DEFECT_KINDS))
        s = float(rng.uniform(10.0, max(length - 10.0, 11.0)))
        if kind == "gap":
            defects.append(Defect("gap", s, float(rng.uniform(4.0, 20.0))))
        elif kind == "neck":
            defects.append(Defect("neck", s, float(rng.uniform(5.0, 25.0)), float(rng.uniform(0.3, 0.7))))
        elif kind == "blob":
            defects.append(Defect("blob", s, float(rng.uniform(4.0, 15.0)), float(rng.uniform(0.2, 0.6))))
        else:
            defects.append(Defect("offset", s, float(rng.uniform(10.0, 40.0)), float(rng.normal(0.0, 2.0))))
    bead = dataclasses.replace(bead, defects=tuple(defects))
    return Part(substrate, seam, bead, np.eye(4) if part2base is None else np.asarray(part2base))


def demo_cell_world() -> World:
    """The simulated cell's fixed scene: a flat panel with an L-shaped seam (line, arc, line) carrying a
    white bead with one of each defect, and a ChArUco board beside it. Deterministic (no randomness).

    Part frame: the seam starts at the part origin along +x; the panel lies 500 mm in front of the robot
    base at z = 20 mm. Defects (arclength along the seam): neck at 60 mm, gap at 120 mm (10 mm long), blob at
    180 mm, lateral offset of 2 mm around 240 mm.
    """
    from station.geometry import make_transform

    seam = Seam(
        (
            LineSegment((0.0, 0.0), (150.0, 0.0)),
            ArcSegment((150.0, 60.0), 60.0, -math.pi / 2, math.pi / 2),
            LineSegment((210.0, 60.0), (210.0, 200.0)),
        )
    )
    bead = Bead(
        glue="white",
        family="parabolic",
        width_mm=6.0,
        height_mm=2.0,
        width_variation=((0.05, 90.0, 0.4),),
        height_variation=((0.05, 70.0, 1.3),),
        defects=(
            Defect("neck", 60.0, 16.0, 0.5),
            Defect("gap", 120.0, 10.0),
            Defect("blob", 180.0, 10.0, 0.5),
            Defect("offset", 240.0, 30.0, 2.0),
        ),
    )
    part = Part(
        Substrate(albedo=0.4, gloss=0.03, texture_contrast=0.1, texture_seed=7),
        seam,
        bead,
        make_transform(np.zeros(3), [400.0, -150.0, 20.0]),
        name="demo-panel",
    )
    board = CalibrationBoard(
        kind="charuco", board2base=make_transform(np.array([math.pi, 0.0, 0.0]), [400.0, 150.0, 20.0])
    )
    return World(parts=(part,), boards=(board,))
