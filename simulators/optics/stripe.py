"""Where the laser sheet lands: the stripe as a dense, adaptively sampled curve, and the exact key points.

The laser fans in its x-z plane; each fan angle theta is a ray cast into the world. The stripe is sampled
densely enough that neighbouring samples are at most ~0.35 px apart in either image. Key points come from
the same geometry, refined to ~1e-12 rad in theta: the toes B/D and C/E are where the stripe enters and
leaves the bead (B = D where the stripe runs on continuously, B != D where the bead shadows the laser), and
the apex A is the stripe point farthest from the base line D-E.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from simulators.optics.imaging import row_norm
from simulators.optics.rig import Rig
from simulators.optics.scene import Hits, cast
from simulators.world import World
from station.geometry import FloatArray, compose, invert, transform_points

COARSE_SAMPLES = 600
MAX_GAP_PX = 0.35
MAX_SUBDIVISION = 48
REFINE_POINTS = 65
REFINE_ITERS = 6
APEX_ITERS = 2
APEX_POINTS = 129
CONTINUITY_MM = 1e-5


@dataclass(frozen=True)
class Stripe:
    """Samples of the stripe, all in the left camera frame."""

    theta_rad: FloatArray
    points_cam: FloatArray  # N x 3 (inf where the ray hit nothing)
    obj: NDArray[np.int64]  # hit object per sample (-1 none)
    laser_origin_cam: FloatArray
    laser_dirs_cam: FloatArray  # N x 3 propagation directions


@dataclass(frozen=True)
class SectionTruth:
    """The five key points (left camera frame, mm) of the bead section the stripe crosses, and its profile."""

    part_index: int
    keypoints_cam_mm: FloatArray  # 5 x 3, A..E
    theta_keypoints_rad: FloatArray  # 5
    profile_cam_mm: FloatArray  # dense stripe polyline from D to E (with the key points in it)
    continuous_left: bool
    continuous_right: bool


def laser_rays(rig: Rig, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Origin and unit directions (left camera frame) of the fan rays at angles theta."""
    l2c = rig.laser2cam
    d_laser = np.column_stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)])
    return l2c[:3, 3].copy(), d_laser @ l2c[:3, :3].T


def cast_fan(
    world: World, cam2base: FloatArray, rig: Rig, theta: FloatArray
) -> tuple[Hits, FloatArray, FloatArray]:
    o, d = laser_rays(rig, theta)
    origins = np.broadcast_to(o, d.shape)
    hits = cast(world, cam2base, np.ascontiguousarray(origins), d)
    pts = o[None, :] + np.where(np.isfinite(hits.t), hits.t, np.nan)[:, None] * d
    return hits, pts, d


def _pixels_both(rig: Rig, pts_cam: FloatArray) -> tuple[FloatArray, FloatArray]:
    left = rig.left.project(pts_cam)
    right = rig.right.project(transform_points(rig.cam2cam_r, pts_cam))
    z_l = pts_cam[:, 2]
    z_r = transform_points(rig.cam2cam_r, pts_cam)[:, 2]
    left[~(z_l > 1.0)] = np.nan
    right[~(z_r > 1.0)] = np.nan
    return left, right


def sample_stripe(world: World, cam2base: FloatArray, rig: Rig) -> Stripe:
    """Dense stripe samples over the part of the fan that either camera can see."""
    half = np.radians(rig.spec.laser.fan_angle_deg) / 2.0
    theta0 = np.linspace(-half, half, COARSE_SAMPLES)
    hits0, pts0, d0 = cast_fan(world, cam2base, rig, theta0)
    pl, pr = _pixels_both(rig, pts0)
    in_l = rig.left.contains(np.nan_to_num(pl, nan=-1e9), -30.0)
    in_r = rig.right.contains(np.nan_to_num(pr, nan=-1e9), -30.0)
    seen = np.flatnonzero(in_l | in_r)
    if len(seen) == 0:
        o, d = laser_rays(rig, theta0[:0])
        return Stripe(theta0[:0], np.zeros((0, 3)), np.zeros(0, np.int64), o, d)
    i0, i1 = max(int(seen[0]) - 1, 0), min(int(seen[-1]) + 1, COARSE_SAMPLES - 1)
    th = theta0[i0 : i1 + 1]
    gl = row_norm(np.diff(pl[i0 : i1 + 1], axis=0))
    gr = row_norm(np.diff(pr[i0 : i1 + 1], axis=0))
    gap = np.fmax(np.nan_to_num(gl, nan=0.0), np.nan_to_num(gr, nan=0.0))
    n_sub = np.clip(np.ceil(gap / MAX_GAP_PX), 1, MAX_SUBDIVISION).astype(np.int64)
    # Piecewise-uniform refinement: interval k gets n_sub[k] samples starting at its left end.
    starts = np.repeat(th[:-1], n_sub)
    widths = np.repeat(np.diff(th) / n_sub, n_sub)
    offsets = np.arange(int(n_sub.sum())) - np.repeat(np.cumsum(n_sub) - n_sub, n_sub)
    theta = np.concatenate([starts + offsets * widths, th[-1:]])
    # The coarse nodes are samples too (offset 0 of each interval, and the last node): reuse their hits
    # and cast only the new rays (a ray's hit does not depend on the other rays of the batch).
    node = np.concatenate([offsets == 0, [True]])
    pts = np.empty((len(theta), 3))
    d = np.empty((len(theta), 3))
    obj = np.empty(len(theta), np.int64)
    node_src = np.arange(i0, i1 + 1)
    pts[node], d[node], obj[node] = pts0[node_src], d0[node_src], hits0.obj[node_src]
    if np.any(~node):
        hits_new, pts_new, d_new = cast_fan(world, cam2base, rig, theta[~node])
        pts[~node], d[~node], obj[~node] = pts_new, d_new, hits_new.obj
    o, _ = laser_rays(rig, theta[:1])
    return Stripe(theta, pts, obj, o, d)


# ------------------------------------------------------------------------------------------- key points


def _bead_thickness_at(
    world: World, cam2base: FloatArray, part_index: int, pts_cam: FloatArray
) -> FloatArray:
    part = world.parts[part_index]
    cam2part = compose(invert(part.part2base), cam2base)
    q = transform_points(cam2part, np.nan_to_num(pts_cam, nan=0.0))
    b = part.bead_thickness(q[:, 0], q[:, 1])
    out: FloatArray = np.where(np.isfinite(pts_cam[:, 0]), b, 0.0)
    return out


def _on_bead(
    world: World, cam2base: FloatArray, rig: Rig, part_index: int, theta: FloatArray
) -> tuple[NDArray[np.bool_], FloatArray]:
    hits, pts, _ = cast_fan(world, cam2base, rig, theta)
    b = _bead_thickness_at(world, cam2base, part_index, pts)
    return (hits.obj == part_index) & (b > 0.0), pts


def _substrate_hits(
    world: World, cam2base: FloatArray, rig: Rig, part_index: int, theta: FloatArray
) -> FloatArray:
    """Where the fan rays would meet the bare substrate (left camera frame), ignoring the bead."""
    part = world.parts[part_index]
    o, d = laser_rays(rig, theta)
    cam2part = compose(invert(part.part2base), cam2base)
    oo = np.broadcast_to(cam2part[:3, :3] @ o + cam2part[:3, 3], d.shape)
    t = part.substrate.intersect(np.ascontiguousarray(oo), d @ cam2part[:3, :3].T)
    out: FloatArray = o[None, :] + np.where(np.isfinite(t), t, np.nan)[:, None] * d
    return out


def _k_section(classify: object, lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Shrink brackets [lo, hi] around the first change of a boolean classification of theta."""
    fn = classify  # callable(theta) -> bool array
    state_lo = fn(lo)  # type: ignore[operator]
    frac = np.linspace(0.0, 1.0, REFINE_POINTS)
    for _ in range(REFINE_ITERS):
        grid = lo[:, None] + (hi - lo)[:, None] * frac[None, :]
        on = fn(grid.ravel()).reshape(grid.shape)  # type: ignore[operator]
        changed = on != state_lo[:, None]
        changed[:, -1] = True
        k = np.maximum(np.argmax(changed, axis=1), 1)
        rows = np.arange(len(lo))
        lo, hi = grid[rows, k - 1], grid[rows, k]
    return lo, hi


def _refine_transitions(
    world: World, cam2base: FloatArray, rig: Rig, part_index: int, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Bracket each bead/substrate transition to ~1e-12 rad; returns (theta_lo, theta_hi, pts_lo, pts_hi).

    Fast path: a toe where the stripe runs on continuously lies on the bare substrate, so it is found on the
    analytic substrate curve (no ray marching) and then checked against the true first hits. Shadowed
    transitions (the bead hides the substrate from the laser) are refined on the first hits.
    """

    def on_substrate_curve(theta: FloatArray) -> NDArray[np.bool_]:
        pts = _substrate_hits(world, cam2base, rig, part_index, theta)
        return _bead_thickness_at(world, cam2base, part_index, pts) > 0.0

    def on_first_hit(theta: FloatArray) -> NDArray[np.bool_]:
        return _on_bead(world, cam2base, rig, part_index, theta)[0]

    n = len(lo)
    s_lo, s_hi = _k_section(on_substrate_curve, lo, hi)
    # check: the true first hits at the bracket ends must be the substrate curve's points
    both = np.concatenate([s_lo, s_hi])
    on_true, p_true = _on_bead(world, cam2base, rig, part_index, both)
    p_sub = _substrate_hits(world, cam2base, rig, part_index, both)
    on_sub = on_substrate_curve(both)
    near = np.linalg.norm(p_true - p_sub, axis=1) < CONTINUITY_MM
    agree = on_true == on_sub
    # the substrate side must be a true substrate hit; the bead side a bead hit at the same place
    fast = near[:n] & near[n:] & agree[:n] & agree[n:] & (on_sub[:n] != on_sub[n:])
    # on the fast path both ends sit on the substrate curve: use its exact points
    out_lo, out_hi = s_lo.copy(), s_hi.copy()
    p_lo, p_hi = p_sub[:n].copy(), p_sub[n:].copy()
    if np.any(~fast):
        slow_lo, slow_hi = _k_section(on_first_hit, lo[~fast], hi[~fast])
        _, p_slow = _on_bead(world, cam2base, rig, part_index, np.concatenate([slow_lo, slow_hi]))
        m = len(slow_lo)
        out_lo[~fast], out_hi[~fast] = slow_lo, slow_hi
        p_lo[~fast], p_hi[~fast] = p_slow[:m], p_slow[m:]
    return out_lo, out_hi, p_lo, p_hi


def _line_distance(pts: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    u = (b - a) / np.linalg.norm(b - a)
    v = pts - a
    out: FloatArray = row_norm(v - (v @ u)[:, None] * u[None, :])
    return out


def section_truth(world: World, cam2base: FloatArray, rig: Rig, stripe: Stripe) -> SectionTruth | None:
    """Key points of the bead section the stripe crosses; None when it crosses no bead completely."""
    best: tuple[int, int, int] | None = None  # (part, run start, run end) of the longest on-bead run
    for pi, part in enumerate(world.parts):
        if part.bead is None or len(stripe.theta_rad) < 3:
            continue
        b = _bead_thickness_at(world, cam2base, pi, stripe.points_cam)
        on = (stripe.obj == pi) & (b > 0.0)
        if not np.any(on):
            continue
        edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
        k = int(np.argmax(ends - starts))
        if best is None or ends[k] - starts[k] > best[2] - best[1]:
            best = (pi, int(starts[k]), int(ends[k]))
    if best is None:
        return None
    pi, i_in, i_out = best
    th = stripe.theta_rad
    if i_in == 0 or i_out >= len(th) - 1:
        return None  # the bead runs off the visible fan: no complete section
    lo = np.array([th[i_in - 1], th[i_out]])
    hi = np.array([th[i_in], th[i_out + 1]])
    t_lo, t_hi, p_lo, p_hi = _refine_transitions(world, cam2base, rig, pi, lo, hi)
    if not (np.all(np.isfinite(p_lo)) and np.all(np.isfinite(p_hi))):
        return None  # the laser beside the bead meets no surface (the part ends there): no complete section
    # Entry: lo side is substrate. Exit: lo side is bead.
    sub_in, bead_in = p_lo[0], p_hi[0]
    bead_out, sub_out = p_lo[1], p_hi[1]
    th_sub_in, th_bead_in, th_bead_out, th_sub_out = t_lo[0], t_hi[0], t_lo[1], t_hi[1]
    cont_in = bool(np.linalg.norm(sub_in - bead_in) < CONTINUITY_MM)
    cont_out = bool(np.linalg.norm(sub_out - bead_out) < CONTINUITY_MM)
    if cont_in:
        bead_in, th_bead_in = sub_in, th_sub_in
    if cont_out:
        bead_out, th_bead_out = sub_out, th_sub_out
    # Apex: farthest from D-E over the run, refined around the best sample.
    d_pt, e_pt = sub_in, sub_out
    run_pts = stripe.points_cam[i_in : i_out + 1]
    dist = _line_distance(run_pts, d_pt, e_pt)
    j = int(np.argmax(dist)) + i_in
    a_lo, a_hi = th[max(j - 1, i_in)], th[min(j + 1, i_out)]
    a_lo, a_hi = max(a_lo, th_bead_in), min(a_hi, th_bead_out)
    apex = stripe.points_cam[j]
    th_a = float(th[j])
    best_dist = float(dist[j - i_in])
    for _ in range(APEX_ITERS):
        grid = np.linspace(a_lo, a_hi, APEX_POINTS)
        pts = cast_fan(world, cam2base, rig, grid)[1]
        dd = np.nan_to_num(_line_distance(pts, d_pt, e_pt), nan=-1.0)
        k = int(np.argmax(dd))
        if dd[k] > best_dist:
            best_dist, th_a, apex = float(dd[k]), float(grid[k]), pts[k]
        step = grid[1] - grid[0]
        a_lo, a_hi = max(grid[k] - step, th_bead_in), min(grid[k] + step, th_bead_out)
    # Order left/right as seen in the left image.
    u_in = rig.left.project(sub_in[None])[0, 0]
    u_out = rig.left.project(sub_out[None])[0, 0]
    if u_in <= u_out:
        b_pt, c_pt, d_kp, e_kp = bead_in, bead_out, sub_in, sub_out
        thetas = [th_a, th_bead_in, th_bead_out, th_sub_in, th_sub_out]
        cl, cr = cont_in, cont_out
    else:
        b_pt, c_pt, d_kp, e_kp = bead_out, bead_in, sub_out, sub_in
        thetas = [th_a, th_bead_out, th_bead_in, th_sub_out, th_sub_in]
        cl, cr = cont_out, cont_in
    kp = np.vstack([apex, b_pt, c_pt, d_kp, e_kp])
    # Profile D..E in theta order, with the exact transition and apex points spliced in.
    inner_t = th[i_in : i_out + 1]
    inner_p = stripe.points_cam[i_in : i_out + 1]
    all_t = np.concatenate([[th_sub_in, th_bead_in, th_a, th_bead_out, th_sub_out], inner_t])
    all_p = np.vstack([sub_in, bead_in, apex, bead_out, sub_out, inner_p])
    order = np.argsort(all_t, kind="stable")
    profile = all_p[order]
    if u_in > u_out:
        profile = profile[::-1]
    return SectionTruth(pi, kp, np.asarray(thetas), profile, cl, cr)
