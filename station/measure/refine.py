"""Key-point refinement, the paper's section 3.3: CNN point, epipolar line and stripe grey centroid at once.

For a key point K of one image with cascade position K0, partner K' in the other image and Kc the grey
centroid of the stripe in a 3 x H_l block around K, the paper minimises together

    D1 = |K - K0|     (stay near the cascade),
    D2 = d(K, l(K'))  (lie on the epipolar line of the partner),
    D3 = |K - Kc|     (lie at the centre of the stripe),

subject to K inside the image and |x - x0|, |y - y0| < H_l, and calls it a max-min model. Three
formulations are implemented (docs/measurement.md argues the choice):

- ``weighted`` (default): minimise sum (D_i / sigma_i)^2, each distance scaled by its expected error
  (the cascade's key-point error, the calibration's reprojection error, the centroid's noise). It is the
  maximum-likelihood point under independent Gaussian errors, has a closed form (a 2 x 2 solve, box
  constraints handled exactly), and balances the two cascade points of a pair along the stripe.
- ``minimax``: minimise max_i D_i / sigma_i (the literal reading of "max-min"), solved as a small convex
  program. It spreads the residual equally in sigma units, so the least reliable term (the cascade point,
  pixels off) drags the precise ones (epipolar, centroid) off by the same number of sigmas.
- ``lexicographic``: the epipolar line first, then the centroid (K = projection of Kc onto l); the cascade
  point only picks the start. Along the stripe its result depends on which image goes first.

The left/right iteration replaces a point, recomputes its centroid and the partner's epipolar line, refines
the partner, and stops when every epipolar and centroid distance is below the stopping threshold (the
calibration's reprojection error, with a floor) or after ``max_iterations`` rounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from station.geometry import FloatArray, PinholeCamera, StereoRig
from station.measure.stereo_match import ideal_rig, undistort_px
from station.measure.stripe import BlockCentroids

FORMULATIONS = ("weighted", "minimax", "lexicographic")


@dataclass(frozen=True)
class RefineSettings:
    """Parameters of the refinement; ``sigma_epipolar_px=None`` takes the calibration's rms."""

    formulation: str = "weighted"
    half_height_px: int = 8  # H_l: half the block height, and the search box half-size
    sigma_cnn_px: float = 2.0
    sigma_centroid_px: float = 0.2
    sigma_epipolar_px: float | None = None
    max_iterations: int = 8
    stop_floor_px: float = 0.05  # the stopping threshold never goes below this (a perfect rig has rms 0)
    move_tol_px: float = 1e-3  # also stop when no point moved more than this in a round

    def __post_init__(self) -> None:
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, got {self.formulation!r}")
        if self.max_iterations < 1:
            raise ValueError("max_iterations must be >= 1")


@dataclass(frozen=True)
class PointProblem:
    """One key point's problem in undistorted pixels of its image: K0, the line l (a, b, c; a^2 + b^2 = 1),
    the centroid Kc (None when the block holds no stripe), the unit direction across the stripe (the
    block's H_l axis) and the box |K - K0|_inf <= H_l within the image.

    D3 is measured across the stripe: the 3 x H_l block centred on K gives the stripe centre's position
    across it, while along the stripe the block's centroid is K's own column, so a point distance would only
    pull K back to where it already is.
    """

    k0: FloatArray
    line: FloatArray
    centroid: FloatArray | None
    lo: FloatArray
    hi: FloatArray
    across: FloatArray = field(default_factory=lambda: np.array([0.0, 1.0]))


@dataclass
class RefineResult:
    left_px: FloatArray
    right_px: FloatArray
    iterations: int
    converged: bool
    epipolar_px: FloatArray  # 5 x 2: distance to the partner's epipolar line, left and right image
    centroid_px: FloatArray  # 5 x 2: distance across the stripe to the block centroid (NaN: none), L and R
    stop_threshold_px: float
    on_stripe: NDArray[np.bool_] = field(default_factory=lambda: np.ones(5, dtype=bool))
    left_und_px: FloatArray | None = None  # the refined points in undistorted pixels (for ideal_rig)
    right_und_px: FloatArray | None = None
    initial_epipolar_px: FloatArray | None = None  # the cascade pairs' distance to each other's lines


# ----------------------------------------------------------------------------------------- one point


def _box_qp(q: FloatArray, b: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """argmin 0.5 K^T Q K - b^T K over the box lo <= K <= hi (2-D, Q positive definite), exactly.

    The optimum is either the unconstrained one or lies on an edge of the box, where the problem is 1-D.
    """
    k: FloatArray = np.asarray(np.linalg.solve(q, b), dtype=np.float64)
    if np.all(k >= lo) and np.all(k <= hi):
        return k

    def cost(p: FloatArray) -> float:
        return float(0.5 * p @ q @ p - b @ p)

    best, best_cost = np.clip(k, lo, hi), np.inf
    for fixed in (0, 1):
        free = 1 - fixed
        for value in (lo[fixed], hi[fixed]):
            p = np.empty(2)
            p[fixed] = value
            p[free] = np.clip((b[free] - q[free, fixed] * value) / q[free, free], lo[free], hi[free])
            c = cost(p)
            if c < best_cost:
                best, best_cost = p, c
    return best


def solve_point(problem: PointProblem, settings: RefineSettings, sigma_epipolar_px: float) -> FloatArray:
    """Refined position of one key point (undistorted pixels) under the chosen formulation."""
    w1 = 1.0 / settings.sigma_cnn_px**2
    w2 = 1.0 / sigma_epipolar_px**2
    w3 = 0.0 if problem.centroid is None else 1.0 / settings.sigma_centroid_px**2
    n, c = problem.line[:2], float(problem.line[2])
    m = problem.across
    kc = problem.k0 if problem.centroid is None else problem.centroid
    if settings.formulation == "weighted":
        q = w1 * np.eye(2) + w2 * np.outer(n, n) + w3 * np.outer(m, m)
        b = w1 * problem.k0 - w2 * c * n + w3 * float(m @ kc) * m
        return _box_qp(q, b, problem.lo, problem.hi)
    if settings.formulation == "lexicographic":
        # on the epipolar line first, then at the stripe centre across: the intersection of the two lines
        a = np.vstack([n, m])
        if problem.centroid is not None and abs(float(np.linalg.det(a))) > 1e-6:
            k = np.linalg.solve(a, np.array([-c, float(m @ kc)]))
        else:
            k = problem.k0 - (float(n @ problem.k0) + c) * n
        return np.clip(k, problem.lo, problem.hi)
    return _minimax(problem, settings, sigma_epipolar_px)


def _minimax(problem: PointProblem, settings: RefineSettings, sigma_epipolar_px: float) -> FloatArray:
    """min t subject to D_i / sigma_i <= t and the box: a convex problem in (x, y, t), solved by SLSQP."""
    n, c = problem.line[:2], float(problem.line[2])
    m = problem.across
    s1, s2, s3 = settings.sigma_cnn_px, sigma_epipolar_px, settings.sigma_centroid_px
    k0, kc = problem.k0, problem.centroid

    def terms(z: FloatArray) -> list[float]:
        k = z[:2]
        out = [float(np.linalg.norm(k - k0)) / s1, abs(float(n @ k) + c) / s2]
        if kc is not None:
            out.append(abs(float(m @ (k - kc))) / s3)
        return out

    start = kc if kc is not None else k0
    start = np.clip(start - (float(n @ start) + c) * n, problem.lo, problem.hi)
    z0 = np.array([start[0], start[1], max(terms(np.append(start, 0.0)))])
    count = 3 if kc is not None else 2
    cons = [{"type": "ineq", "fun": (lambda z, i=i: z[2] - terms(z)[i])} for i in range(count)]
    bounds = [(problem.lo[0], problem.hi[0]), (problem.lo[1], problem.hi[1]), (0.0, None)]
    res = minimize(lambda z: z[2], z0, method="SLSQP", bounds=bounds, constraints=cons, tol=1e-10)
    k = np.asarray(res.x[:2], dtype=np.float64)
    return np.clip(k, problem.lo, problem.hi)


# ----------------------------------------------------------------------------------- pixel conversions


class LocalUndistortion:
    """Distorted <-> undistorted pixels near a fixed set of points, as one affine map per point.

    The refinement moves each point by at most H_l pixels from its cascade position, where the lens
    distortion is affine to far better than 0.001 px; linearising once (one undistortion of the points and
    two probes each, :func:`~station.measure.stereo_match.undistort_px`) instead of undistorting at every step
    keeps the loop's arithmetic to a few flops per point.
    """

    def __init__(self, cam: PinholeCamera, base_px: FloatArray, step_px: float = 1.0) -> None:
        base = np.asarray(base_px, dtype=np.float64).reshape(-1, 2)
        n = len(base)
        probe = np.concatenate([base, base + np.array([step_px, 0.0]), base + np.array([0.0, step_px])])
        und = undistort_px(cam, probe).tolist()
        # The 2 x 2 Jacobians and their inverses per point as plain floats (the same IEEE operations as
        # the array form; a few points cost less this way), kept as lists for the loop and as arrays.
        jac: list[list[list[float]]] = []
        for (ux, uy), (ax, ay), (bx, by) in zip(und[:n], und[n : 2 * n], und[2 * n :], strict=True):
            jac.append(
                [[(ax - ux) / step_px, (bx - ux) / step_px], [(ay - uy) / step_px, (by - uy) / step_px]]
            )
        dets = [j[0][0] * j[1][1] - j[0][1] * j[1][0] for j in jac]
        self.base_px = base
        self.base_und: FloatArray = np.array(und[:n], dtype=np.float64).reshape(n, 2)
        self.base_und_list: list[list[float]] = und[:n]
        self.jac_list = jac
        self.jac: FloatArray = np.array(jac, dtype=np.float64).reshape(n, 2, 2)
        self.jac_inv: FloatArray
        if all(math.isfinite(d) and d != 0.0 for d in dets):  # the 2 x 2 inverses in closed form
            self.jac_inv_list = [
                [[j[1][1] / d, -j[0][1] / d], [-j[1][0] / d, j[0][0] / d]]
                for j, d in zip(jac, dets, strict=True)
            ]
            self.jac_inv = np.array(self.jac_inv_list, dtype=np.float64).reshape(n, 2, 2)
        else:
            self.jac_inv = np.asarray(np.linalg.inv(self.jac), dtype=np.float64)
            self.jac_inv_list = self.jac_inv.tolist()

    def to_undistorted(self, px: FloatArray) -> FloatArray:
        out: FloatArray = self.base_und + np.einsum("nij,nj->ni", self.jac, px - self.base_px)
        return out

    def to_distorted(self, und: FloatArray) -> FloatArray:
        out: FloatArray = self.base_px + np.einsum("nij,nj->ni", self.jac_inv, und - self.base_und)
        return out


def _lines(f: FloatArray, und_src: FloatArray) -> FloatArray:
    """Epipolar lines ``f @ x`` of undistorted points, scaled so that (a, b) is a unit normal."""
    h = np.column_stack([und_src, np.ones(len(und_src))])
    lines = h @ f.T
    out: FloatArray = lines / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    return out


# ------------------------------------------------------------------------------------ left/right loop


Point = tuple[float, float]
Line = tuple[float, float, float]


def _line_of(f: list[list[float]], point: Point) -> Line:
    """The epipolar line ``f @ (u, v, 1)`` with a unit normal (NaN when it has none)."""
    u, v = point
    a = f[0][0] * u + f[0][1] * v + f[0][2]
    b = f[1][0] * u + f[1][1] * v + f[1][2]
    c = f[2][0] * u + f[2][1] * v + f[2][2]
    norm = math.sqrt(a * a + b * b)
    if not norm > 0.0:
        return (math.nan, math.nan, math.nan)
    return (a / norm, b / norm, c / norm)


def _box_qp_point(q: tuple[float, float, float, float], b: Point, lo: Point, hi: Point, k: Point) -> Point:
    """:func:`_box_qp` for one point in plain floats, ``k`` its unconstrained optimum (outside the box)."""
    q2 = ((q[0], q[1]), (q[2], q[3]))
    best, best_cost = (min(max(k[0], lo[0]), hi[0]), min(max(k[1], lo[1]), hi[1])), math.inf
    for fixed in (0, 1):
        free = 1 - fixed
        for value in (lo[fixed], hi[fixed]):
            other = min(max((b[free] - q2[free][fixed] * value) / q2[free][free], lo[free]), hi[free])
            p = (value, other) if fixed == 0 else (other, value)
            qp0 = q2[0][0] * p[0] + q2[0][1] * p[1]
            qp1 = q2[1][0] * p[0] + q2[1][1] * p[1]
            cost = 0.5 * (p[0] * qp0 + p[1] * qp1) - (b[0] * p[0] + b[1] * p[1])
            if cost < best_cost:
                best, best_cost = p, cost
    return best


class _Side:
    """One image's key points in the loop, as plain floats: five points cost less as Python numbers than as
    arrays (each array operation has a fixed cost of a few microseconds, the arithmetic is a few flops)."""

    def __init__(
        self,
        local: LocalUndistortion,
        fund: FloatArray,
        bounds: tuple[list[Point], list[Point]],
        centroider: BlockCentroids,
        across: Point,
    ) -> None:
        self.local = local
        self.fund = fund.tolist()
        self.k0: list[Point] = [(x, y) for x, y in local.base_und_list]
        self.und = list(self.k0)
        self.px: list[Point] = [(x, y) for x, y in local.base_px.tolist()]
        self.lo, self.hi = bounds
        self.base_px, self.base_und = list(self.px), list(self.k0)
        self.jac = local.jac_list
        self.jac_inv = local.jac_inv_list
        self.centroider = centroider
        self.across = across
        self.lines: list[Line] | None = None  # from the other side's current points
        self.cents: list[Point | None] | None = None  # at this side's current points (undistorted)

    def lines_from(self, other: _Side) -> list[Line]:
        if self.lines is None:
            self.lines = [_line_of(self.fund, p) for p in other.und]
        return self.lines

    def centroids(self) -> list[Point | None]:
        if self.cents is None:
            cents: list[Point | None] = []
            for i, found in enumerate(self.centroider.centres(self.px)):
                if found is not None:
                    cx, cy = found
                    (bx, by), (ux, uy), jac = self.base_px[i], self.base_und[i], self.jac[i]
                    dx, dy = cx - bx, cy - by
                    cents.append(
                        (ux + (jac[0][0] * dx + jac[0][1] * dy), uy + (jac[1][0] * dx + jac[1][1] * dy))
                    )
                else:
                    cents.append(None)
            self.cents = cents
        return self.cents

    def set_points(self, new: list[Point]) -> float:
        moved = 0.0
        px: list[Point] = []
        for i, ((x, y), (ox, oy)) in enumerate(zip(new, self.und, strict=True)):
            moved = max(moved, math.sqrt((x - ox) ** 2 + (y - oy) ** 2))
            (bx, by), (ux, uy), inv = self.base_px[i], self.base_und[i], self.jac_inv[i]
            dx, dy = x - ux, y - uy
            px.append((bx + (inv[0][0] * dx + inv[0][1] * dy), by + (inv[1][0] * dx + inv[1][1] * dy)))
        self.und, self.px = new, px
        self.cents = None
        return moved

    def epipolar(self, other: _Side) -> list[float]:
        return [
            abs(a * x + b * y + c) for (a, b, c), (x, y) in zip(self.lines_from(other), self.und, strict=True)
        ]

    def centroid_offsets(self) -> list[float]:
        m0, m1 = self.across
        return [
            math.nan if c is None else abs((c[0] - x) * m0 + (c[1] - y) * m1)
            for c, (x, y) in zip(self.centroids(), self.und, strict=True)
        ]


def _weighted_points(side: _Side, other: _Side, cfg: RefineSettings, sigma_epipolar_px: float) -> list[Point]:
    """The ``weighted`` solution of every point of ``side`` (the closed form of :func:`solve_point`)."""
    w1 = 1.0 / cfg.sigma_cnn_px**2
    w2 = 1.0 / sigma_epipolar_px**2
    w3_on = 1.0 / cfg.sigma_centroid_px**2
    m0, m1 = side.across
    out: list[Point] = []
    for k0, (a, b, c), cent, lo, hi in zip(
        side.k0, side.lines_from(other), side.centroids(), side.lo, side.hi, strict=True
    ):
        w3 = 0.0 if cent is None else w3_on
        kc = k0 if cent is None else cent
        q00 = (w1 + w2 * (a * a)) + w3 * (m0 * m0)
        q01 = (0.0 + w2 * (a * b)) + w3 * (m0 * m1)
        q11 = (w1 + w2 * (b * b)) + w3 * (m1 * m1)
        proj = w3 * (kc[0] * m0 + kc[1] * m1)
        b0 = (w1 * k0[0] - w2 * c * a) + proj * m0
        b1 = (w1 * k0[1] - w2 * c * b) + proj * m1
        det = q00 * q11 - q01 * q01
        x = (b0 * q11 - q01 * b1) / det
        y = (q00 * b1 - q01 * b0) / det
        if x < lo[0] or x > hi[0] or y < lo[1] or y > hi[1]:  # the box binds: solve exactly
            x, y = _box_qp_point((q00, q01, q01, q11), (b0, b1), lo, hi, (x, y))
        out.append((x, y))
    return out


def _general_points(side: _Side, other: _Side, cfg: RefineSettings, sigma_epipolar_px: float) -> list[Point]:
    """Any formulation, one :class:`PointProblem` per point (the ``minimax`` and ``lexicographic`` ones)."""
    out: list[Point] = []
    across = np.array(side.across)
    for k0, line, cent, lo, hi in zip(
        side.k0, side.lines_from(other), side.centroids(), side.lo, side.hi, strict=True
    ):
        problem = PointProblem(
            np.array(k0),
            np.array(line),
            None if cent is None else np.array(cent),
            np.array(lo),
            np.array(hi),
            across,
        )
        x, y = solve_point(problem, cfg, sigma_epipolar_px).tolist()
        out.append((x, y))
    return out


def _search_box(local: LocalUndistortion, cam: PinholeCamera, h_l: float) -> tuple[list[Point], list[Point]]:
    """Per point the box |K - K0|_inf <= H_l within the image (undistorted pixels), as plain floats: the
    array form ``lo = max(K0 - H_l, -0.5)``, ``hi = max(min(K0 + H_l, size - 0.5), lo)`` with NaN kept."""
    w, h = cam.image_size_px
    x_max, y_max = w - 0.5, h - 0.5
    lo: list[Point] = []
    hi: list[Point] = []
    for x, y in local.base_und_list:
        lx, ly = _nan_max(x - h_l, -0.5), _nan_max(y - h_l, -0.5)
        lo.append((lx, ly))
        hi.append((_nan_max(_nan_min(x + h_l, x_max), lx), _nan_max(_nan_min(y + h_l, y_max), ly)))
    return lo, hi


def _nan_max(a: float, b: float) -> float:
    """``np.maximum`` of two floats: NaN if either is."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


def _nan_min(a: float, b: float) -> float:
    """``np.minimum`` of two floats: NaN if either is."""
    if a != a or b != b:
        return math.nan
    return a if a <= b else b


def across_of(axis: str) -> Point:
    """The unit direction across the stripe (the block's H_l axis) for a stripe along ``axis``."""
    return (0.0, 1.0) if axis == "columns" else (1.0, 0.0)


def _max_or_nan(values: list[float]) -> float:
    """``float(np.max(values))`` of a non-empty list: NaN if any value is NaN (as NumPy propagates it)."""
    top = max(values)
    return math.nan if any(v != v for v in values) else top


def _max_finite(values: list[float]) -> float:
    """``float(np.nanmax(values, initial=0.0))``: the largest value that is not NaN, at least 0."""
    return max([0.0, *(v for v in values if v == v)])


def _pairs_array(left: list[float], right: list[float]) -> FloatArray:
    """n x 2 array of a left and a right per-point list (the result's layout)."""
    return np.array(list(zip(left, right, strict=True)), dtype=np.float64).reshape(-1, 2)


def refine_keypoints(
    left_image: NDArray[np.uint8],
    right_image: NDArray[np.uint8],
    rig: StereoRig,
    cnn_left_px: FloatArray,
    cnn_right_px: FloatArray,
    *,
    rms_px: float,
    settings: RefineSettings | None = None,
    axis_left: str = "columns",
    axis_right: str = "columns",
) -> RefineResult:
    """Refine the key-point pairs of a stereo pair by the paper's alternating left/right scheme.

    Inputs and outputs are distorted pixel coordinates (as the images are); the optimisation runs in
    undistorted pixels, where epipolar lines are straight. One round refines every left point against the
    epipolar lines of the current right points, then every right point against the new left points.

    Each set of epipolar lines and of centroids is computed once per change of the points it depends on,
    each centroid block once per image (:class:`BlockCentroids`), and the few points are plain floats.
    """
    cfg = settings or RefineSettings()
    sigma_epi = max(cfg.sigma_epipolar_px if cfg.sigma_epipolar_px is not None else rms_px, 0.1)
    stop_px = max(rms_px, cfg.stop_floor_px)
    cams = (rig.left, rig.right)
    cnn = (
        np.asarray(cnn_left_px, dtype=np.float64).reshape(-1, 2),
        np.asarray(cnn_right_px, dtype=np.float64).reshape(-1, 2),
    )
    n_points = len(cnn[0])
    # x_r^T F x_l = 0: lines in the right image are F x_l, in the left F^T x_r (the ideal twin keeps F)
    f_lr = ideal_rig(rig).fundamental
    h_l = cfg.half_height_px
    sides = []
    for cam, base, fund, image, axis in zip(
        cams, cnn, (f_lr.T, f_lr), (left_image, right_image), (axis_left, axis_right), strict=True
    ):
        local = LocalUndistortion(cam, base)
        box = _search_box(local, cam, h_l)
        sides.append(_Side(local, fund, box, BlockCentroids(image, h_l, axis=axis), across_of(axis)))
    left, right = sides
    solve = _weighted_points if cfg.formulation == "weighted" else _general_points
    on_stripe = np.ones(n_points, dtype=bool)

    def refine_side(side: _Side, other: _Side) -> float:
        for i, c in enumerate(side.centroids()):
            if c is None:
                on_stripe[i] = False
        moved = side.set_points(solve(side, other, cfg, sigma_epi))
        other.lines = None
        return moved

    # The loop's distances stay plain floats (five points a side); arrays are made once, for the result.
    iterations = 0
    converged = False
    epi_l, epi_r = left.epipolar(right), right.epipolar(left)
    initial_epi = _pairs_array(epi_l, epi_r)
    cen_l: list[float] = [math.nan] * n_points
    cen_r: list[float] = list(cen_l)
    for iterations in range(1, cfg.max_iterations + 1):  # noqa: B007 - the count is reported
        moved = max(refine_side(left, right), refine_side(right, left))
        epi_l, epi_r = left.epipolar(right), right.epipolar(left)
        cen_l, cen_r = left.centroid_offsets(), right.centroid_offsets()
        worst = max(_max_or_nan(epi_l + epi_r), _max_finite(cen_l + cen_r))
        if worst < stop_px:
            converged = True
            break
        if moved < cfg.move_tol_px:
            break
    epi = _pairs_array(epi_l, epi_r)  # max_iterations >= 1: the loop ran
    cen = _pairs_array(cen_l, cen_r)
    und_l, und_r = np.array(left.und).reshape(-1, 2), np.array(right.und).reshape(-1, 2)
    return RefineResult(
        np.array(left.px).reshape(-1, 2),
        np.array(right.px).reshape(-1, 2),
        iterations,
        converged,
        epi,
        cen,
        stop_px,
        on_stripe,
        und_l,
        und_r,
        initial_epi,
    )
