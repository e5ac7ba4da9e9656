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

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from station.geometry import FloatArray, PinholeCamera, StereoRig
from station.measure.stripe import block_centroids_px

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


def _weighted_batch(
    k0: FloatArray,
    lines: FloatArray,
    cents: FloatArray,
    has: NDArray[np.bool_],
    across: FloatArray,
    cfg: RefineSettings,
    sigma_epipolar_px: float,
) -> FloatArray:
    """The ``weighted`` solution of every point at once, ignoring the box (checked by the caller)."""
    w1 = 1.0 / cfg.sigma_cnn_px**2
    w2 = 1.0 / sigma_epipolar_px**2
    w3 = np.where(has, 1.0 / cfg.sigma_centroid_px**2, 0.0)
    n, c = lines[:, :2], lines[:, 2]
    q = (
        w1 * np.eye(2)[None]
        + w2 * n[:, :, None] * n[:, None, :]
        + w3[:, None, None] * np.outer(across, across)
    )
    kc = np.where(has[:, None], cents, k0)
    b = w1 * k0 - w2 * c[:, None] * n + (w3 * (kc @ across))[:, None] * across[None, :]
    out: FloatArray = np.asarray(np.linalg.solve(q, b[:, :, None])[:, :, 0], dtype=np.float64)
    return out


# ----------------------------------------------------------------------------------- pixel conversions


class LocalUndistortion:
    """Distorted <-> undistorted pixels near a fixed set of points, as one affine map per point.

    The refinement moves each point by at most H_l pixels from its cascade position, where the lens
    distortion is affine to far better than 0.001 px; linearising once (one batched Newton solve) instead of
    undistorting at every step keeps the whole left/right loop well under a millisecond.
    """

    def __init__(self, cam: PinholeCamera, base_px: FloatArray, step_px: float = 1.0) -> None:
        base = np.asarray(base_px, dtype=np.float64).reshape(-1, 2)
        n = len(base)
        probe = np.vstack([base, base + np.array([step_px, 0.0]), base + np.array([0.0, step_px])])
        und = cam.undistort_points(probe)
        self.base_px = base
        self.base_und = und[:n]
        jac = np.empty((n, 2, 2))
        jac[:, :, 0] = (und[n : 2 * n] - und[:n]) / step_px
        jac[:, :, 1] = (und[2 * n :] - und[:n]) / step_px
        self.jac = jac
        self.jac_inv = np.linalg.inv(jac)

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
    """
    cfg = settings or RefineSettings()
    sigma_epi = max(cfg.sigma_epipolar_px if cfg.sigma_epipolar_px is not None else rms_px, 0.1)
    stop_px = max(rms_px, cfg.stop_floor_px)
    sides = ("left", "right")
    images = {"left": left_image, "right": right_image}
    axes = {"left": axis_left, "right": axis_right}
    cnn = {
        "left": np.asarray(cnn_left_px, dtype=np.float64).reshape(-1, 2),
        "right": np.asarray(cnn_right_px, dtype=np.float64).reshape(-1, 2),
    }
    n_points = len(cnn["left"])
    local = {side: LocalUndistortion(rig.camera(side), cnn[side]) for side in sides}
    k0 = {side: local[side].base_und for side in sides}
    und = {side: k0[side].copy() for side in sides}
    px = {side: cnn[side].copy() for side in sides}
    f_lr = rig.fundamental  # x_r^T F x_l = 0: lines in the right image are F x_l, in the left F^T x_r
    fund = {"right": f_lr, "left": f_lr.T}  # keyed by the image the lines live in
    h_l = cfg.half_height_px
    bounds = {}
    for side in sides:
        w, h = rig.camera(side).image_size_px
        lo = np.maximum(k0[side] - h_l, [-0.5, -0.5])
        hi = np.maximum(np.minimum(k0[side] + h_l, [w - 0.5, h - 0.5]), lo)
        bounds[side] = (lo, hi)
    centroid_cache: dict[str, FloatArray] = {}
    across = {
        side: np.array([0.0, 1.0]) if axes[side] == "columns" else np.array([1.0, 0.0]) for side in sides
    }

    def centroids_und(side: str) -> FloatArray:
        if side not in centroid_cache:
            c = block_centroids_px(images[side], px[side], h_l, axis=axes[side])
            good = np.all(np.isfinite(c), axis=1)
            c_und = np.full_like(c, np.nan)
            if np.any(good):
                c_und[good] = local[side].to_undistorted(np.where(good[:, None], c, px[side]))[good]
            centroid_cache[side] = c_und
        return centroid_cache[side]

    on_stripe = np.ones(n_points, dtype=bool)

    def refine_side(side: str) -> float:
        other = "right" if side == "left" else "left"
        lines = _lines(fund[side], und[other])
        cents = centroids_und(side)
        has = np.all(np.isfinite(cents), axis=1)
        on_stripe[~has] = False
        lo, hi = bounds[side]
        if cfg.formulation == "weighted":
            new = _weighted_batch(k0[side], lines, cents, has, across[side], cfg, sigma_epi)
            todo = np.nonzero(np.any((new < lo) | (new > hi), axis=1))[0]  # the box binds: solve exactly
        else:
            new = np.empty((n_points, 2))
            todo = np.arange(n_points)
        for i in todo:
            problem = PointProblem(
                k0[side][i], lines[i], cents[i] if has[i] else None, lo[i], hi[i], across[side]
            )
            new[i] = solve_point(problem, cfg, sigma_epi)
        moved = float(np.max(np.linalg.norm(new - und[side], axis=1), initial=0.0))
        und[side] = new
        px[side] = local[side].to_distorted(new)
        centroid_cache.pop(side, None)
        return moved

    def distances() -> tuple[FloatArray, FloatArray]:
        epi = np.empty((n_points, 2))
        cen = np.full((n_points, 2), np.nan)
        for j, side in enumerate(sides):
            other = "right" if side == "left" else "left"
            lines = _lines(fund[side], und[other])
            epi[:, j] = np.abs(np.sum(lines[:, :2] * und[side], axis=1) + lines[:, 2])
            cen[:, j] = np.abs((centroids_und(side) - und[side]) @ across[side])
        return epi, cen

    iterations = 0
    converged = False
    initial_epi = np.column_stack(
        [
            np.abs(
                np.sum(_lines(fund[side], und[o])[:, :2] * und[side], axis=1)
                + _lines(fund[side], und[o])[:, 2]
            )
            for side, o in (("left", "right"), ("right", "left"))
        ]
    )
    epi, cen = initial_epi, np.full((n_points, 2), np.nan)
    for iterations in range(1, cfg.max_iterations + 1):  # noqa: B007 - the count is reported
        moved = max(refine_side("left"), refine_side("right"))
        epi, cen = distances()
        worst = max(float(np.max(epi)), float(np.nanmax(cen, initial=0.0)))
        if worst < stop_px:
            converged = True
            break
        if moved < cfg.move_tol_px:
            break
    return RefineResult(
        px["left"],
        px["right"],
        iterations,
        converged,
        epi,
        cen,
        stop_px,
        on_stripe,
        und["left"],
        und["right"],
        initial_epi,
    )
