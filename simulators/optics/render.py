"""Render what the rig sees: ``render_pair_at(world, cam2base, rig, rng)`` -> RenderedPair with exact truth.

The laser stripe is rendered analytically: the laser fan is ray-cast into the world, the hit curve is
sampled densely, every sample's light is computed from its surface (albedo, glints, subsurface scattering,
secondary reflections), tested for visibility in each camera, projected with the true distorted camera
model and splatted as a Gaussian spot whose width follows the sheet thickness, lens PSF and defocus at that
depth. The scene under ambient light is ray-cast on a coarse pixel grid (boards per pixel, since their
edges must be sharp) and interpolated. A sensor model turns electrons into 8-bit DN.
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from simulators.optics.effects import GLUE_OPTICS, Effects
from simulators.optics.imaging import (
    F32,
    TEXTURE_MM_PER_TEXEL,
    as_f32,
    full_rays,
    grid_rays,
    pixel_gain,
    ray_bounds,
    roi_in_box,
    row_dot,
    row_norm,
    sample_texture,
    sensor_to_dn,
    speckle,
    splat_box,
    substrate_texture,
)
from simulators.optics.rig import Rig, default_rig
from simulators.optics.scene import cast, occluded
from simulators.optics.stripe import SectionTruth, Stripe, sample_stripe, section_truth
from simulators.world import (
    CalibrationBoard,
    Part,
    SegmentPlan,
    World,
    board_texture,
    height_field_backend,
    packed_height_field,
)
from station.calibration.files import StereoCalibration
from station.geometry import FloatArray, PinholeCamera, compose, invert, transform_points
from station.measure.bead import bead_height_mm, bead_width_mm, cross_section_area_mm2

AMBIENT_GRID_PX = 12
# The ambient glue layer interpolates the bead's width/height/offset along the seam every 0.05 mm (errors
# ~1e-4 mm at the sharpest defect, invisible at 0.24 mm per pixel; the laser stripe and truth are exact).
AMBIENT_PROFILE_STEP_MM = 0.05
NORMAL_STEP_MM = 1e-3  # forward-difference step of the glue layer's normals
# With the numba height field, the glue layer runs as two compiled passes (the same numbers as its numpy
# steps around the compiled height field, which False selects: the tests compare the two).
FUSED_GLUE_LAYER = True
BOARD_MM_PER_TEXEL = 0.03
BACKGROUND_ALBEDO = 0.03
CEILING_LIGHT_BASE = np.array([0.25, 0.35, 1.0]) / np.linalg.norm([0.25, 0.35, 1.0])
TRUTH_KEYS = (
    "glue",
    "image_size",
    "bead_present",
    "bbox_left_px",
    "bbox_right_px",
    "keypoints_left_px",
    "keypoints_right_px",
    "keypoints_cam_mm",
    "width_mm",
    "height_mm",
    "area_mm2",
)


@dataclass(frozen=True)
class BoardView:
    """Exact truth of a calibration board in one rendered pair."""

    board_index: int
    board2cam: FloatArray  # board frame -> left camera frame
    corners_board_mm: FloatArray  # N x 3 (chessboard inner corners == ChArUco corner ids 0..N-1)
    corners_left_px: FloatArray
    corners_right_px: FloatArray
    visible_left: NDArray[np.bool_]
    visible_right: NDArray[np.bool_]


@dataclass(frozen=True)
class RenderedPair:
    """One rendered stereo pair and everything true about it."""

    left: NDArray[np.uint8]
    right: NDArray[np.uint8]
    truth: dict[str, Any]
    stereo: StereoCalibration
    cam2base: FloatArray = field(default_factory=lambda: np.eye(4))
    visible_left: NDArray[np.bool_] | None = None  # per key point A..E: on the image and not occluded
    visible_right: NDArray[np.bool_] | None = None
    profile_cam_mm: FloatArray | None = None  # true stripe polyline D..E (left camera frame)
    boards: tuple[BoardView, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------- surface info


@dataclass(frozen=True)
class _Surface:
    normals: FloatArray  # in the frame the points were given in
    albedo: FloatArray
    ks: FloatArray
    shininess: FloatArray
    fresnel: FloatArray
    translucency: FloatArray
    mfp_mm: FloatArray
    thickness_mm: FloatArray


def _surface_info(
    world: World, frame2base: FloatArray, pts: FloatArray, obj: NDArray[np.int64], effects: Effects
) -> _Surface:
    n = len(pts)
    normals = np.zeros((n, 3))
    normals[:, 2] = -1.0
    albedo = np.full(n, BACKGROUND_ALBEDO)
    ks = np.zeros(n)
    shin = np.full(n, 10.0)
    fres = np.zeros(n)
    transl = np.zeros(n)
    mfp = np.full(n, 0.5)
    thick = np.zeros(n)
    for i, part in enumerate(world.parts):
        sel = np.flatnonzero(obj == i)
        if len(sel) == 0:
            continue
        f2p = compose(invert(part.part2base), frame2base)
        q = transform_points(f2p, pts[sel])
        nrm = part.normals(q[:, 0], q[:, 1])
        normals[sel] = nrm @ invert(f2p)[:3, :3].T
        b = part.bead_thickness(q[:, 0], q[:, 1])
        thick[sel] = b
        sub = part.substrate
        tex = (
            sample_texture(
                substrate_texture(sub.texture_seed, sub.texture_contrast, sub.brushed), q[:, 0], q[:, 1]
            )
            if effects.texture
            else np.ones(len(sel))
        )
        on = b > 0
        albedo[sel] = np.where(on, 0.0, sub.albedo * tex)
        ks[sel] = np.where(on, 0.0, sub.gloss)
        shin[sel] = np.where(on, 1.0, 40.0)
        if part.bead is not None:
            g = GLUE_OPTICS[part.bead.glue]
            albedo[sel] = np.where(on, g.albedo, albedo[sel])
            ks[sel] = np.where(on, g.specular, ks[sel])
            shin[sel] = np.where(on, g.shininess, shin[sel])
            fres[sel] = np.where(on, g.fresnel, 0.0)
            if part.bead.translucent:
                transl[sel] = np.where(on, g.translucency, 0.0)
                mfp[sel] = g.mean_free_path_mm
    for j, board in enumerate(world.boards):
        sel = np.flatnonzero(obj == len(world.parts) + j)
        if len(sel) == 0:
            continue
        f2b = compose(invert(board.board2base), frame2base)
        q = transform_points(f2b, pts[sel])
        normals[sel] = -invert(f2b)[:3, 2]
        albedo[sel] = _board_albedo(board, q[:, 0], q[:, 1])
        ks[sel] = 0.02
    return _Surface(normals, albedo, ks, shin, fres, transl, mfp, thick)


def _board_tex(board: CalibrationBoard) -> tuple[F32, float]:
    return board_texture(
        board.kind,
        board.squares_x,
        board.squares_y,
        board.square_mm,
        board.marker_mm,
        board.dictionary,
        board.margin_mm,
        BOARD_MM_PER_TEXEL,
    )


def _board_albedo(board: CalibrationBoard, x_mm: FloatArray, y_mm: FloatArray) -> FloatArray:
    tex, margin = _board_tex(board)
    mm_per_texel = board.square_mm / max(round(board.square_mm / BOARD_MM_PER_TEXEL), 4)
    j = np.clip(np.rint((x_mm + margin) / mm_per_texel - 0.5).astype(np.int64), 0, tex.shape[1] - 1)
    i = np.clip(np.rint((y_mm + margin) / mm_per_texel - 0.5).astype(np.int64), 0, tex.shape[0] - 1)
    refl = tex[i, j].astype(np.float64)
    out: FloatArray = board.albedo_black + (board.albedo_white - board.albedo_black) * refl
    return out


# ------------------------------------------------------------------------------------------ stripe light


@dataclass(frozen=True)
class _LightSamples:
    """Light leaving stripe points, camera-independent parts (left camera frame)."""

    pts: FloatArray
    obj: NDArray[np.int64]
    surf: _Surface
    flux: FloatArray  # laser flux per sample (arbitrary units; G scales it to electrons)
    laser_dirs: FloatArray
    dist_laser_mm: FloatArray
    # secondary reflections: where mirrored light lands and its flux
    sec_pts: FloatArray
    sec_obj: NDArray[np.int64]
    sec_surf: _Surface | None
    sec_flux: FloatArray
    sec_spread_mm: FloatArray


def _light_samples(
    world: World, cam2base: FloatArray, rig: Rig, stripe: Stripe, effects: Effects
) -> _LightSamples:
    ok = np.isfinite(stripe.points_cam[:, 0]) & (stripe.obj >= 0)
    th = stripe.theta_rad
    dth = np.gradient(th) if len(th) > 1 else np.ones_like(th)
    # dtheta of a sample: half the gaps to its neighbours
    if len(th) > 1:
        gaps = np.diff(th)
        dth = 0.5 * (np.concatenate([[gaps[0]], gaps]) + np.concatenate([gaps, [gaps[-1]]]))
    half = math.radians(rig.spec.laser.fan_angle_deg) / 2.0
    power = 1.0 - rig.spec.laser.line_falloff * (th / half) ** 2
    pts = stripe.points_cam[ok]
    obj = stripe.obj[ok]
    surf = _surface_info(world, cam2base, pts, obj, effects)
    flux = (dth * power)[ok]
    ldirs = stripe.laser_dirs_cam[ok]
    dist_l = row_norm(pts - stripe.laser_origin_cam[None, :])
    sec_pts = np.zeros((0, 3))
    sec_obj = np.zeros(0, np.int64)
    sec_surf = None
    sec_flux = np.zeros(0)
    sec_spread = np.zeros(0)
    if effects.secondary_reflections:
        src = np.flatnonzero(surf.fresnel > 0)
        if len(src):
            nrm = surf.normals[src]
            ldir = ldirs[src]
            mirror = ldir - 2.0 * row_dot(ldir, nrm)[:, None] * nrm
            origin = pts[src] + 1e-3 * nrm
            hits = cast(world, cam2base, origin, mirror)
            good = np.isfinite(hits.t) & (hits.t > 0.05) & (hits.t < 80.0)
            if np.any(good):
                sec_pts = origin[good] + hits.t[good, None] * mirror[good]
                sec_obj = hits.obj[good]
                sec_surf = _surface_info(world, cam2base, sec_pts, sec_obj, effects)
                sec_flux = flux[src][good] * surf.fresnel[src][good]
                sec_spread = 0.12 + 0.03 * hits.t[good]
    return _LightSamples(
        pts, obj, surf, flux, ldirs, dist_l, sec_pts, sec_obj, sec_surf, sec_flux, sec_spread
    )


def _gain_e(rig: Rig, effects: Effects, side: str) -> float:
    """Electrons per unit flux x BRDF such that a white Lambertian plane at stand-off peaks at the target."""
    spec = rig.camera_spec(side)
    f_px = spec.focal_px
    r0 = rig.spec.geometry.camera_distance_mm
    sheet_px = rig.spec.laser.sheet_waist_mm / 2.0 * f_px / r0
    sigma_nom = math.hypot(sheet_px, spec.psf_sigma_px)
    cos_v = math.cos(math.radians(rig.spec.geometry.camera_tilt_deg))
    peak_e = effects.laser_peak_fullwell * spec.full_well_e
    return peak_e * math.pi * f_px * math.sqrt(2 * math.pi) * sigma_nom / cos_v


def _defocus_sigma_px(rig: Rig, side: str, depth_mm: FloatArray) -> FloatArray:
    spec = rig.camera_spec(side)
    f = spec.focal_mm
    aperture = f / spec.f_number
    df = spec.focus_distance_mm
    d = np.maximum(depth_mm, f * 1.5)
    blur_mm = aperture * f * np.abs(d - df) / (d * (df - f))
    out: FloatArray = blur_mm / (spec.pixel_pitch_um * 1e-3) / 4.0
    return out


def _stripe_electrons(
    world: World,
    cam2base: FloatArray,
    rig: Rig,
    side: str,
    light: _LightSamples,
    effects: Effects,
    exposure: float,
    rng: np.random.Generator,
) -> tuple[F32, tuple[slice, slice] | None, tuple[slice, slice] | None]:
    """The stripe's light in one camera (electrons) as a box image, where the box sits in the image (the
    rest is 0; None: no light), and the ROI of its bright part (None: none)."""
    cam = rig.left if side == "left" else rig.right
    spec = rig.camera_spec(side)
    w, h = cam.image_size_px
    cam2this = np.eye(4) if side == "left" else rig.cam2cam_r
    eye = invert(cam2this)[:3, 3]
    rot = cam2this[:3, :3]
    g = _gain_e(rig, effects, side) * exposure
    r0 = rig.spec.geometry.camera_distance_mm
    spots_px: list[FloatArray] = []
    spots_e: list[FloatArray] = []
    spots_sigma: list[FloatArray] = []

    def visible(
        pts_cam: FloatArray, p_this: FloatArray, px: FloatArray, normals: FloatArray
    ) -> tuple[NDArray[np.bool_], FloatArray, FloatArray, FloatArray, FloatArray]:
        """Visibility, cos of the view angle, distance, normals and unit view vectors in this camera
        (``p_this``: the points in this camera's frame; the caller reuses the last two)."""
        n_this = normals @ rot.T
        r = row_norm(p_this)
        v = -p_this / r[:, None]
        cos_v = row_dot(n_this, v)
        vis = (p_this[:, 2] > 1.0) & (cos_v > 0) & cam.contains(np.nan_to_num(px, nan=-1e9), -8.0)
        if effects.occlusion and np.any(vis):
            idx = np.flatnonzero(vis)
            vis[idx] = ~occluded(world, cam2base, pts_cam[idx], eye)
        return vis, cos_v, r, n_this, v

    pts = light.pts
    if len(pts):
        p_this = transform_points(cam2this, pts)
        px = cam.project(p_this)
        vis, cos_v, r, n_this, v = visible(pts, p_this, px, light.surf.normals)
        s = light.surf
        l_this = light.laser_dirs @ rot.T
        hvec = v - l_this
        hvec /= row_norm(hvec)[:, None]
        ndoth = np.clip(row_dot(n_this, hvec), 0.0, 1.0)
        spec_term = (
            s.ks * (s.shininess + 2) / (2 * np.pi) * ndoth**s.shininess if effects.specular_glints else 0.0
        )
        transl = s.translucency if effects.subsurface else np.zeros(len(pts))
        diffuse = s.albedo / np.pi
        base = g * light.flux * cos_v * (r0 / r) ** 2
        e_surface = base * (diffuse * (1 - transl) + spec_term)
        # Gaussian width: sheet thickness projected onto the image, lens PSF, defocus.
        las = rig.spec.laser
        waist = las.sheet_waist_mm * np.sqrt(
            1 + ((light.dist_laser_mm - las.sheet_focus_mm) / las.rayleigh_mm) ** 2
        )
        plane_n = rig.laser2cam[:3, 1]
        tau = np.cross(s.normals, plane_n[None, :])
        tau /= np.maximum(row_norm(tau), 1e-12)[:, None]
        cross_dir = np.cross(s.normals, tau)
        denom = cross_dir @ plane_n
        cross_dir = cross_dir / np.where(np.abs(denom) < 0.05, np.sign(denom + 1e-12) * 0.05, denom)[:, None]
        eps = 0.01
        px2 = cam.project(transform_points(cam2this, pts + eps * cross_dir))
        sheet_px = row_norm(px2 - px) / eps * waist / 2.0
        sig2: FloatArray = spec.psf_sigma_px**2 + (sheet_px**2 if effects.gaussian_stripe else 0.0 * sheet_px)
        if effects.defocus:
            sig2 = sig2 + _defocus_sigma_px(rig, side, p_this[:, 2]) ** 2
        sigma = np.sqrt(sig2) if effects.gaussian_stripe else np.full(len(pts), 0.45)
        spots_px.append(px[vis])
        spots_e.append(e_surface[vis])
        spots_sigma.append(sigma[vis])
        # Subsurface scattering: light re-emerges from below the surface along the laser's path.
        ss = np.flatnonzero(vis & (transl > 0))
        if len(ss):
            quant = -np.log(1.0 - (np.arange(4) + 0.5) / 4.0)
            for qd in quant:
                depth = np.minimum(qd * s.mfp_mm[ss], s.thickness_mm[ss])
                inner = pts[ss] + (depth / 1.5)[:, None] * light.laser_dirs[ss]
                ipx = cam.project(transform_points(cam2this, inner))
                mm_to_px = rig.camera_spec(side).focal_px / np.maximum(p_this[ss, 2], 1.0)
                isig = np.sqrt(sigma[ss] ** 2 + (0.5 * qd * s.mfp_mm[ss] * mm_to_px) ** 2)
                spots_px.append(ipx)
                spots_e.append(base[ss] * diffuse[ss] * transl[ss] / 4.0)
                spots_sigma.append(isig)
    if light.sec_surf is not None and len(light.sec_pts):
        sp = light.sec_pts
        sp_this = transform_points(cam2this, sp)
        spx = cam.project(sp_this)
        svis, scos, sr, _, _ = visible(sp, sp_this, spx, light.sec_surf.normals)
        e_sec = g * light.sec_flux * light.sec_surf.albedo / np.pi * scos * (r0 / sr) ** 2
        mm_to_px = spec.focal_px / np.maximum(sp_this[:, 2], 1.0)
        ssig = np.sqrt(spec.psf_sigma_px**2 + (light.sec_spread_mm * mm_to_px) ** 2)
        spots_px.append(spx[svis])
        spots_e.append(e_sec[svis])
        spots_sigma.append(ssig[svis])
    if not spots_px:
        return np.zeros((0, 0), np.float32), None, None
    # Only the box the spots touch (plus the ROI's 6 px padding) is built: the image is 0 elsewhere.
    pad = 6
    img, where = splat_box(
        (h, w), np.vstack(spots_px), np.concatenate(spots_e), np.concatenate(spots_sigma), margin_px=pad
    )
    if where is None:
        return img, None, None
    roi = roi_in_box(img, where, 1e-3 * spec.full_well_e, pad, (h, w))
    if roi is not None and effects.speckle and effects.speckle_contrast > 0:
        shape = (roi[0].stop - roi[0].start, roi[1].stop - roi[1].start)
        r0, c0 = where[0].start, where[1].start
        local = (slice(roi[0].start - r0, roi[0].stop - r0), slice(roi[1].start - c0, roi[1].stop - c0))
        img[local] *= speckle(rng, shape, effects.speckle_grain_px, effects.speckle_contrast)
    return img, where, roi


# ---------------------------------------------------------------------------------------------- ambient


@functools.lru_cache(maxsize=8)
def _grid_maps(w: int, h: int, step: float) -> tuple[F32, F32]:
    """remap() maps sampling a grid with nodes every ``step`` pixels at every pixel centre of a w x h image.

    Pixel centre i of an image at 1/scale resolution sits at full-resolution position (i + 0.5) * scale - 0.5.
    """
    scale = AMBIENT_GRID_PX / step
    gu, gv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    fu = ((gu + 0.5) * scale - 0.5) / AMBIENT_GRID_PX
    fv = ((gv + 0.5) * scale - 0.5) / AMBIENT_GRID_PX
    return fu.astype(np.float32), fv.astype(np.float32)


def _uneven(rng: np.random.Generator, shape: tuple[int, int], strength: float) -> FloatArray:
    gh, gw = shape
    y, x = np.mgrid[0:gh, 0:gw]
    xn, yn = x / max(gw - 1, 1) - 0.5, y / max(gh - 1, 1) - 0.5
    ang = rng.uniform(0, 2 * np.pi)
    field = 1.0 + strength * rng.uniform(0.2, 1.0) * (np.cos(ang) * xn + np.sin(ang) * yn) * 1.6
    for _ in range(int(rng.integers(0, 3))):
        cx, cy = rng.uniform(-0.6, 0.6, size=2)
        s = rng.uniform(0.1, 0.35)
        field = field + strength * rng.uniform(0.3, 1.5) * np.exp(
            -((xn - cx) ** 2 + (yn - cy) ** 2) / (2 * s * s)
        )
    out: FloatArray = np.maximum(field, 0.05)
    return out


def _substrate_grid(
    world: World, this2base: FloatArray, rays: FloatArray
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Ray parameter and part index of each grid ray's hit with the bare substrates (analytic, no glue)."""
    best_t = np.full(len(rays), np.inf)
    best_obj = np.full(len(rays), -1, dtype=np.int64)
    for i, part in enumerate(world.parts):
        this2part = compose(invert(part.part2base), this2base)
        o = np.broadcast_to(this2part[:3, 3], rays.shape)
        t = part.substrate.intersect(np.ascontiguousarray(o), rays @ this2part[:3, :3].T)
        better = t < best_t
        best_t = np.where(better, t, best_t)
        best_obj = np.where(better, i, best_obj)
    return best_t, best_obj


def _forward_normals(
    part: Part, x: FloatArray, y: FloatArray, thickness: FloatArray, plan: SegmentPlan | None = None
) -> FloatArray:
    """Unit surface normals (part frame) by forward differences where the glue thickness is already known
    (two surface evaluations instead of four; the 1 um step makes the difference to central ones negligible
    for shading)."""
    step = NORMAL_STEP_MM
    sub = part.substrate.height_mm
    z0 = sub(x, y) + thickness
    zx = sub(x + step, y) + part.glue_thickness_and_edge(x + step, y, AMBIENT_PROFILE_STEP_MM, plan)[0]
    zy = sub(x, y + step) + part.glue_thickness_and_edge(x, y + step, AMBIENT_PROFILE_STEP_MM, plan)[0]
    n = np.stack([-(zx - z0) / step, -(zy - z0) / step, np.ones_like(z0)], axis=-1)
    out: FloatArray = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return out


def _glue_layer(
    part: Part,
    qx: F32,
    qy: F32,
    ray_part: tuple[F32, F32, F32],
    light_dir_part: FloatArray,
    glue_albedo: float,
    candidates: NDArray[np.bool_],
    pixel_mm: float,
) -> tuple[F32, F32]:
    """Glue coverage (0..1, anti-aliased) and shaded glue albedo per pixel of a low-resolution image.

    Per pixel: the bare-substrate hit (qx, qy) is moved back along the viewing ray to the glue's height
    (two fixed-point steps: parallax of the bead), the coverage comes from the exact signed distance to the
    glue's edge over the pixel footprint ``pixel_mm``, and the normal from forward differences. Only the
    ``candidates`` are evaluated.
    """
    shape = qx.shape
    # inputs may be channel views of one multi-channel image: gather the candidates, never copy it all
    near = np.flatnonzero(candidates.reshape(-1))
    cover = np.zeros(qx.size, np.float32)
    value = np.zeros(qx.size, np.float32)
    if len(near) == 0:
        return cover.reshape(shape), value.reshape(shape)
    rx, ry, rz = (r.reshape(-1)[near].astype(np.float64) for r in ray_part)
    back = 1.0 / np.maximum(np.abs(rz), 0.05)
    x0 = qx.reshape(-1)[near].astype(np.float64)
    y0 = qy.reshape(-1)[near].astype(np.float64)
    # Every later evaluation lies within the parallax shift (at most the glue's height along the ray) plus
    # the normals' 1 um step of (x0, y0): one segment plan serves them all (same numbers, fewer calls).
    if height_field_backend() == "numba" and FUSED_GLUE_LAYER:
        # the same batches and formulas in two compiled calls (``kernels.glue_parallax``/``glue_slopes``)
        from simulators.optics.kernels import glue_parallax, glue_slopes

        tables = packed_height_field(part)
        b, edge, xs, ys = glue_parallax(x0, y0, (rx, ry, rz), tables, AMBIENT_PROFILE_STEP_MM)
        c = np.clip(0.5 + edge / pixel_mm, 0.0, 1.0)
        on = c > 0.0
        idx = near[on]
        if len(idx):
            gx, gy = glue_slopes(
                np.ascontiguousarray(xs[on]),
                np.ascontiguousarray(ys[on]),
                np.ascontiguousarray(b[on]),
                tables,
                AMBIENT_PROFILE_STEP_MM,
                NORMAL_STEP_MM,
            )
            n = np.stack([gx, gy, np.ones_like(gx)], axis=-1)
            n = n / row_norm(n)[:, None]
            shade = 0.45 + 0.55 * np.clip(n @ light_dir_part, 0.0, 1.0)
            cover[idx] = c[on]
            value[idx] = glue_albedo * shade
        return cover.reshape(shape), value.reshape(shape)
    plan = None
    if part.bead is not None and len(part.seam.segments) > 1 and height_field_backend() != "numba":
        reach_mm = part.max_bead_height_mm() * back * np.sqrt(rx * rx + ry * ry) + 2e-3
        plan = part.seam.segment_plan(x0, y0, reach_mm)
    b, edge = part.glue_thickness_and_edge(x0, y0, AMBIENT_PROFILE_STEP_MM, plan)
    xs, ys = x0.copy(), y0.copy()
    # Where the bare-substrate hit carries no glue the parallax shift is zero and the fixed point is reached
    # at once; only glue pixels iterate.
    act = np.flatnonzero(b > 0.0)
    if len(act):
        xa, ya, ba = x0[act], y0[act], b[act]
        plan_act = None if plan is None else plan.take(act)
        for i in range(2):
            xa = x0[act] - ba * back[act] * rx[act]
            ya = y0[act] - ba * back[act] * ry[act]
            tb, te = part.glue_thickness_and_edge(xa, ya, AMBIENT_PROFILE_STEP_MM, plan_act)
            ba = tb
            if i == 1:
                edge[act] = te
        xs[act], ys[act], b[act] = xa, ya, ba
    c = np.clip(0.5 + edge / pixel_mm, 0.0, 1.0)
    on = c > 0.0
    idx = near[on]
    if len(idx):
        n = _forward_normals(
            part, xs[on], ys[on], b[on], None if plan is None else plan.take(np.flatnonzero(on))
        )
        shade = 0.45 + 0.55 * np.clip(n @ light_dir_part, 0.0, 1.0)
        cover[idx] = c[on]
        value[idx] = glue_albedo * shade
    return cover.reshape(shape), value.reshape(shape)


_KEEPS_ONES: dict[int, tuple[F32, bool]] = {}
_CACHE_LOCK = threading.Lock()  # guards the eviction of the two small caches below


def _remap_keeps_ones(mx: F32, my: F32, shape: tuple[int, int]) -> bool:
    """Whether remapping a grid of ones with these (cached) maps gives exactly 1 everywhere (bilinear
    weights summing to 1 exactly, no sample outside the grid). Remembered per map."""
    hit = _KEEPS_ONES.get(id(mx))
    if hit is not None and hit[0] is mx:
        return hit[1]
    ones = np.ones(shape, np.float32)
    keeps = bool(np.all(cv2.remap(ones, mx, my, cv2.INTER_LINEAR) == 1.0))
    with _CACHE_LOCK:  # the two cameras may render on two threads
        if len(_KEEPS_ONES) >= 8:
            _KEEPS_ONES.pop(next(iter(_KEEPS_ONES), 0), None)
        _KEEPS_ONES[id(mx)] = (mx, keeps)
    return keeps


_PADDED: dict[int, tuple[F32, F32]] = {}


def _wrap_padded(tex: F32) -> F32:
    """``tex`` with two wrapped rows and columns appended (kept for the last few textures seen)."""
    hit = _PADDED.get(id(tex))
    if hit is not None and hit[0] is tex:
        return hit[1]
    padded = as_f32(np.pad(tex, ((0, 2), (0, 2)), mode="wrap"))
    with _CACHE_LOCK:
        if len(_PADDED) >= 4:
            _PADDED.pop(next(iter(_PADDED), 0), None)
        _PADDED[id(tex)] = (tex, padded)
    return padded


def wrap_padded_texture(tex: F32) -> F32:
    """A substrate texture with its wrapped border for the ambient remap (cached for recent textures)."""
    return _wrap_padded(tex)


def _remap_wrapped(tex: F32, mu: F32, mv: F32) -> F32:
    """``cv2.remap(tex, mu, mv, INTER_LINEAR, BORDER_WRAP)`` for maps already wrapped into [0, n].

    remap takes its slow border path for every pixel whose 2 x 2 neighbourhood leaves the image; with two
    wrapped texels appended, the neighbourhoods of maps in [0, n] stay inside and read the same texels, so
    the result is identical at about 2/3 of the cost. Maps outside that range (rounding) take BORDER_WRAP.
    """
    n_v, n_u = tex.shape
    lo_u, hi_u, _, _ = cv2.minMaxLoc(mu)
    lo_v, hi_v, _, _ = cv2.minMaxLoc(mv)
    if lo_u >= 0.0 and lo_v >= 0.0 and hi_u <= n_u and hi_v <= n_v:
        padded = _wrap_padded(tex)
        return as_f32(cv2.remap(padded, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
    return as_f32(cv2.remap(tex, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP))


def _remap_grids(grids: tuple[FloatArray, ...], shape: tuple[int, int], mx: F32, my: F32) -> list[F32]:
    """Bilinear interpolation of several flat grids (``shape``) at the maps, four channels per remap.

    Returns channel views of the remapped images (strided; numpy and remap read them as they are).
    """
    out: list[F32] = []
    for k in range(0, len(grids), 4):
        chunk = grids[k : k + 4]
        if len(chunk) == 1:
            out.append(
                as_f32(cv2.remap(chunk[0].reshape(shape).astype(np.float32), mx, my, cv2.INTER_LINEAR))
            )
            continue
        stack = np.zeros((*shape, 4), np.float32)  # 4 channels remap faster than 2 or 3
        for c, g in enumerate(chunk):
            stack[..., c] = g.reshape(shape)
        res = as_f32(cv2.remap(stack, mx, my, cv2.INTER_LINEAR))
        out.extend(res[..., c] for c in range(len(chunk)))
    return out


TEXTURE_BAND_ROWS = 64


def _textured_in_bands(
    grids: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    shape: tuple[int, int],
    mx: F32,
    my: F32,
    tex: F32,
) -> tuple[F32, F32]:
    """Half-resolution shading x texture and the light field from the grids (value, u, v, field).

    The same remaps and element-wise steps as the general path of ``_ambient_electrons`` (with the part's
    coverage exactly 1), pixel for pixel, but over bands of ``TEXTURE_BAND_ROWS`` rows: a band's remap
    result, wrapped texel maps and texture stay in the cache instead of crossing memory several times.
    """
    stack = np.zeros((*shape, 4), np.float32)
    for c, g in enumerate(grids):
        stack[..., c] = g.reshape(shape)
    n_tex = tex.shape[0]
    hh, hw = mx.shape
    amb = np.empty((hh, hw), np.float32)
    field_half = np.empty((hh, hw), np.float32)
    compiled = height_field_backend() == "numba"
    if compiled:
        from simulators.optics.kernels import shade_band, texel_band
    for r0 in range(0, hh, TEXTURE_BAND_ROWS):
        rows = slice(r0, min(r0 + TEXTURE_BAND_ROWS, hh))
        res = as_f32(cv2.remap(stack, mx[rows], my[rows], cv2.INTER_LINEAR))
        if compiled:
            # the steps below in two compiled passes over the band (``kernels.texel_band``/``shade_band``)
            mu, mv = texel_band(res, n_tex, field_half[rows])
            shade_band(res, _remap_wrapped(tex, mu, mv), amb[rows])
            continue
        band = amb[rows]
        band[...] = res[..., 0]
        maps = _wrapped_texel_maps(res, n_tex)
        tex_band = _remap_wrapped(tex, maps[0], maps[1])
        tex_band -= np.float32(1.0)
        tex_band += np.float32(1.0)
        band *= tex_band
        field_half[rows] = res[..., 3]
    return amb, field_half


def _wrapped_texel_maps(res: F32, n_tex: int) -> tuple[F32, F32]:
    """Channels 1 and 2 (texel u, v) of a remapped band wrapped into one tile: ``f - floor(f / n) * n``
    in float32 (the numpy steps; ``kernels.texel_band`` does the same in one compiled pass)."""
    maps = []
    for f in (res[..., 1], res[..., 2]):
        tiles = f * np.float32(1.0 / n_tex)
        np.floor(tiles, out=tiles)
        tiles *= np.float32(n_tex)
        maps.append(as_f32(f - tiles))
    return maps[0], maps[1]


def _blend_glue(amb: F32, cover_q: F32, glue_val: F32) -> None:
    """Blend the quarter-resolution glue layer into the half-resolution image, in place, only within the
    glue's bounding box (with a zero margin, so the result equals resizing the whole layer)."""
    rows = np.flatnonzero(cover_q.max(axis=1) > 0)
    if len(rows) == 0:
        return
    cols = np.flatnonzero(cover_q[rows[0] : rows[-1] + 1].max(axis=0) > 0)
    qh, qw = cover_q.shape
    r0, r1 = max(int(rows[0]) - 2, 0), min(int(rows[-1]) + 3, qh)
    c0, c1 = max(int(cols[0]) - 2, 0), min(int(cols[-1]) + 3, qw)
    hh, hw = amb.shape
    # half-res pixels [2 r0, 2 r1) sit over quarter-res pixels [r0, r1); clip to the half-res image
    y0, y1, x0, x1 = 2 * r0, min(2 * r1, hh), 2 * c0, min(2 * c1, hw)
    cq = np.ascontiguousarray(cover_q[r0:r1, c0:c1])
    vq = np.ascontiguousarray(glue_val[r0:r1, c0:c1])
    size = (2 * (c1 - c0), 2 * (r1 - r0))
    cover = as_f32(cv2.resize(cq, size, interpolation=cv2.INTER_LINEAR))[: y1 - y0, : x1 - x0]
    val = as_f32(cv2.resize(vq, size, interpolation=cv2.INTER_LINEAR))[: y1 - y0, : x1 - x0]
    weight = as_f32(cv2.resize((cq > 0).astype(np.float32), size, interpolation=cv2.INTER_LINEAR))
    weight = weight[: y1 - y0, : x1 - x0]
    # the resized value is diluted by the zeros outside the glue: undo it
    val = np.where(weight > 1e-3, val / np.maximum(weight, 1e-3), 0.0).astype(np.float32)
    box = amb[y0:y1, x0:x1]
    box[...] = cover * val + (1.0 - cover) * box


def _ambient_electrons(
    world: World,
    cam2base: FloatArray,
    rig: Rig,
    side: str,
    effects: Effects,
    level_e: float,
    rng: np.random.Generator,
) -> F32:
    """The scene under ambient light (electrons): substrates with texture, glue, boards, uneven light.

    Substrates are intersected analytically on a coarse pixel grid and interpolated to half resolution; the
    glue is evaluated exactly per half-resolution pixel (so thin beads keep clean edges); boards per pixel.
    """
    cam = rig.left if side == "left" else rig.right
    spec = rig.camera_spec(side)
    w, h = cam.image_size_px
    cam2this = np.eye(4) if side == "left" else rig.cam2cam_r
    this2base = compose(cam2base, invert(cam2this))
    step = AMBIENT_GRID_PX
    _, rays = grid_rays(cam, step)
    gw = len(np.arange(0, w + step, step))
    gh = len(np.arange(0, h + step, step))
    t_hit, part_obj = _substrate_grid(world, this2base, rays)
    t = np.where(np.isfinite(t_hit), t_hit, 5000.0)
    pts = rays * t[:, None]
    light_base = CEILING_LIGHT_BASE
    value = np.full(len(rays), BACKGROUND_ALBEDO)
    for i, part in enumerate(world.parts):
        sel = np.flatnonzero(part_obj == i)
        if len(sel) == 0:
            continue
        this2part = compose(invert(part.part2base), this2base)
        q = transform_points(this2part, pts[sel])
        sub = part.substrate
        hgt = sub.height_mm
        eps = 1e-3
        gx = (hgt(q[:, 0] + eps, q[:, 1]) - hgt(q[:, 0] - eps, q[:, 1])) / (2 * eps)
        gy = (hgt(q[:, 0], q[:, 1] + eps) - hgt(q[:, 0], q[:, 1] - eps)) / (2 * eps)
        nn = np.column_stack([-gx, -gy, np.ones_like(gx)])
        nn /= row_norm(nn)[:, None]
        light_part = part.part2base[:3, :3].T @ light_base
        view_part = -(rays[sel] @ this2part[:3, :3].T)
        shade = 0.45 + 0.55 * np.clip(nn @ light_part, 0.0, 1.0)
        glossy = sub.gloss * np.clip(row_dot(nn, view_part), 0.0, 1.0) ** 8
        value[sel] = sub.albedo * shade + glossy
    field = _uneven(rng, (gh, gw), effects.ambient_unevenness)
    # Ambient light is smooth and the substrate texture has 0.12 mm texels (about 2 px): build it at half
    # resolution and enlarge once at the end. Grid quantities are interpolated four at a time (one remap of
    # a 4-channel grid costs little more than one of a single channel).
    hw, hh = (w + 1) // 2, (h + 1) // 2
    mx, my = _grid_maps(hw, hh, step / 2)

    def up_many(*grids: FloatArray) -> list[F32]:
        return _remap_grids(grids, (gh, gw), mx, my)

    main: Part | None = None
    pi = -1
    q = pts
    if world.parts and np.any(part_obj >= 0):
        counts = np.bincount(part_obj[part_obj >= 0], minlength=len(world.parts))
        pi = int(np.argmax(counts))
        main = world.parts[pi]
        this2part = compose(invert(main.part2base), this2base)
        q = transform_points(this2part, pts)
    if main is not None and effects.texture:
        tex = substrate_texture(
            main.substrate.texture_seed, main.substrate.texture_contrast, main.substrate.brushed
        )
        n_tex = tex.shape[0]
        # texel coordinates (linear in the pixel, so interpolated from the grid), wrapped into [0, n) per
        # pixel: remap's BORDER_WRAP is slow when many pixels fall outside the texture
        u = q[:, 0] / TEXTURE_MM_PER_TEXEL
        v = q[:, 1] / TEXTURE_MM_PER_TEXEL
        if bool(np.all(part_obj == pi)) and _remap_keeps_ones(mx, my, (gh, gw)):
            # The part fills the view: its coverage map would be exactly 1 everywhere (checked for these
            # maps), so the field takes its channel instead of a remap of its own, and the whole textured
            # layer is built in bands of rows that stay in the cache. The same numbers as below.
            amb, field_half = _textured_in_bands((value, u, v, field), (gh, gw), mx, my, tex)
        else:
            amb, on_part, fu, fv = up_many(value, (part_obj == pi).astype(np.float64), u, v)
            amb = amb.copy()  # the image being built: contiguous
            maps = []
            for f in (fu, fv):
                tiles = f * np.float32(1.0 / n_tex)
                np.floor(tiles, out=tiles)
                tiles *= np.float32(n_tex)
                maps.append(as_f32(f - tiles))
            tex_half = _remap_wrapped(tex, maps[0], maps[1])
            tex_half -= np.float32(1.0)
            tex_half *= on_part
            tex_half += np.float32(1.0)
            amb *= tex_half
            (field_half,) = up_many(field)
    else:
        amb, field_half = (a.copy() for a in up_many(value, field))
    if main is not None and (main.bead is not None or main.blobs):
        # Glue at quarter resolution (0.24 mm per pixel), blended in as a coverage map.
        qw, qh = (w + 3) // 4, (h + 3) // 4
        mqx, mqy = _grid_maps(qw, qh, step / 4)
        r_part = rays @ this2part[:3, :3].T
        glue = GLUE_OPTICS[main.bead.glue].albedo if main.bead is not None else 0.3
        light_part = main.part2base[:3, :3].T @ light_base
        # only pixels whose grid cell is within reach of glue (bead reach + parallax + a cell)
        t_median = float(np.median(t))
        reach = 0.8 * main.max_bead_height_mm() + 2.0 * step * t_median / spec.focal_px
        grid_near = (main.material_margin_mm(q[:, 0], q[:, 1]) < reach) & (part_obj == pi)
        rx4, ry4, rz4, near4, qx4, qy4 = _remap_grids(
            (r_part[:, 0], r_part[:, 1], r_part[:, 2], grid_near.astype(np.float64), q[:, 0], q[:, 1]),
            (gh, gw),
            mqx,
            mqy,
        )
        pixel_mm = 4.0 * t_median / spec.focal_px
        cover_q, glue_val = _glue_layer(
            main, qx4, qy4, (rx4, ry4, rz4), light_part, glue, near4 > 0.0, pixel_mm
        )
        _blend_glue(amb, cover_q, glue_val)
    amb *= field_half
    depth = float(np.median(pts[part_obj >= 0, 2])) if np.any(part_obj >= 0) else spec.focus_distance_mm
    sig2 = spec.psf_sigma_px**2
    if effects.defocus:
        sig2 += float(_defocus_sigma_px(rig, side, np.array([depth]))[0]) ** 2
    if math.sqrt(sig2) / 2 > 0.3:
        amb = as_f32(cv2.GaussianBlur(amb, (0, 0), math.sqrt(sig2) / 2))
    amb *= np.float32(level_e)  # the image being built (owned here): in place
    full = as_f32(cv2.resize(amb, (w, h), interpolation=cv2.INTER_LINEAR))
    if world.boards:
        full = _draw_boards(
            world, cam2base, rig, side, full, t.reshape(gh, gw), CEILING_LIGHT_BASE, rng, effects, level_e
        )
    out: F32 = full.astype(np.float32, copy=False)
    return out


def _draw_boards(
    world: World,
    cam2base: FloatArray,
    rig: Rig,
    side: str,
    amb: F32,
    grid_t: FloatArray,
    light_dir: FloatArray,  # base frame
    rng: np.random.Generator,
    effects: Effects,
    level_e: float,
) -> F32:
    """Boards per pixel (sharp edges): exact ray-plane hits, depth-tested against the ambient grid."""
    cam = rig.left if side == "left" else rig.right
    w, h = cam.image_size_px
    cam2this = np.eye(4) if side == "left" else rig.cam2cam_r
    this2base = compose(cam2base, invert(cam2this))
    rays: F32 | None = None
    t_parts = None
    out = amb.copy()
    for board in world.boards:
        this2board = compose(invert(board.board2base), this2base)
        tex, margin = _board_tex(board)
        mm_per_texel = board.square_mm / max(round(board.square_mm / BOARD_MM_PER_TEXEL), 4)
        # Prefilter to the pixel footprint (about 2 texels) so the sampled edges do not alias.
        tex_f = _prefiltered(board)
        normal_base = -board.board2base[:3, 2]  # the printed face looks along -z of the board frame
        shade = 0.45 + 0.55 * max(float(normal_base @ light_dir), 0.0)
        spec = rig.camera_spec(side)
        if _board_out_of_view(cam, this2board, margin, mm_per_texel, tex_f.shape):
            # No pixel's ray meets the texture: every sample is the border value (albedo_black), nothing
            # is covered, and the board adds its (blurred) uniform light. The same numbers as the general
            # path below, without its per-pixel ray casting and texture lookup.
            field = cv2.resize(
                _uneven(rng, (8, 10), 0.3 * effects.ambient_unevenness).astype(np.float32),
                (w, h),
                interpolation=cv2.INTER_LINEAR,
            )
            albedo_shade = np.float32(np.float32(board.albedo_black) * np.float32(shade))
            lit = field * albedo_shade
            lit *= np.float32(level_e)
            sigma = spec.psf_sigma_px
            if effects.defocus:
                depth = spec.focus_distance_mm
                sigma = math.hypot(sigma, float(_defocus_sigma_px(rig, side, np.array([depth]))[0]))
            lit = as_f32(cv2.GaussianBlur(lit, (0, 0), sigma))
            out = as_f32(lit + out)  # (1 - cover) == 1 exactly
            continue
        if rays is None or t_parts is None:
            rays = full_rays(cam)
            mx, my = _grid_maps(w, h, AMBIENT_GRID_PX)
            t_parts = cv2.remap(grid_t.astype(np.float32), mx, my, cv2.INTER_LINEAR)
        r = this2board[:3, :3].astype(np.float32)
        o = this2board[:3, 3].astype(np.float32)
        dz = rays @ r[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / dz
        bx = o[0] + t * (rays @ r[0])
        by = o[1] + t * (rays @ r[1])
        mu = ((bx + margin) / mm_per_texel - 0.5).astype(np.float32)
        mv = ((by + margin) / mm_per_texel - 0.5).astype(np.float32)
        refl = cv2.remap(tex_f, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        on = (t > 0) & (refl >= 0) & (t < t_parts)
        albedo = board.albedo_black + (board.albedo_white - board.albedo_black) * np.clip(refl, 0, 1)
        field = cv2.resize(
            _uneven(rng, (8, 10), 0.3 * effects.ambient_unevenness).astype(np.float32),
            (w, h),
            interpolation=cv2.INTER_LINEAR,
        )
        lit = albedo * shade * field * np.float32(level_e)
        sigma = spec.psf_sigma_px
        if effects.defocus:
            depth = float(np.median(t[on] * rays[..., 2][on])) if np.any(on) else spec.focus_distance_mm
            sigma = math.hypot(sigma, float(_defocus_sigma_px(rig, side, np.array([depth]))[0]))
        lit = as_f32(cv2.GaussianBlur(lit.astype(np.float32), (0, 0), sigma))
        cover = as_f32(cv2.GaussianBlur(on.astype(np.float32), (0, 0), sigma))
        out = as_f32(lit + (1.0 - cover) * out)
        del tex
    return out


def _board_out_of_view(
    cam: PinholeCamera,
    this2board: FloatArray,
    margin_mm: float,
    mm_per_texel: float,
    tex_shape: tuple[int, ...],
) -> bool:
    """True when provably no pixel's viewing line meets the board's texture (grown by two texels, so every
    bilinear lookup reads only the border): the texture rectangle lies wholly in front of the camera and
    its projection (a convex quadrilateral) misses the box of every pixel's normalised coordinates."""
    nv, nu = tex_shape[:2]
    lo_x, hi_x = -margin_mm - 2.0 * mm_per_texel, -margin_mm + (nu + 2.0) * mm_per_texel
    lo_y, hi_y = -margin_mm - 2.0 * mm_per_texel, -margin_mm + (nv + 2.0) * mm_per_texel
    corners = np.array([[lo_x, lo_y, 0.0], [hi_x, lo_y, 0.0], [hi_x, hi_y, 0.0], [lo_x, hi_y, 0.0]])
    c = transform_points(invert(this2board), corners)
    if np.any(c[:, 2] <= 1.0):
        return False
    a, b = c[:, 0] / c[:, 2], c[:, 1] / c[:, 2]
    a_min, a_max, b_min, b_max = ray_bounds(cam)
    tol = 1e-3  # normalised units (about 3 px): far above the float32 rounding of the rays
    return bool(
        a.max() < a_min - tol or a.min() > a_max + tol or b.max() < b_min - tol or b.min() > b_max + tol
    )


@functools.lru_cache(maxsize=8)
def _prefiltered_cached(key: tuple[str, int, int, float, float, str, float]) -> F32:
    kind, sx, sy, sq, mk, dic, margin = key
    tex, _ = board_texture(kind, sx, sy, sq, mk, dic, margin, BOARD_MM_PER_TEXEL)
    return as_f32(cv2.GaussianBlur(tex, (0, 0), 1.0))


def prefiltered_board_texture(board: CalibrationBoard) -> F32:
    """The board's texture prefiltered to the pixel footprint (cached per board design)."""
    _board_tex(board)
    return _prefiltered(board)


def _prefiltered(board: CalibrationBoard) -> F32:
    return _prefiltered_cached(
        (
            board.kind,
            board.squares_x,
            board.squares_y,
            board.square_mm,
            board.marker_mm,
            board.dictionary,
            board.margin_mm,
        )
    )


# ----------------------------------------------------------------------------------------------- truth


def _bbox(px: FloatArray, pad: float, size: tuple[int, int]) -> list[float]:
    w, h = size
    x1 = float(np.clip(np.min(px[:, 0]) - pad, 0, w - 1))
    y1 = float(np.clip(np.min(px[:, 1]) - pad, 0, h - 1))
    x2 = float(np.clip(np.max(px[:, 0]) + pad, 0, w - 1))
    y2 = float(np.clip(np.max(px[:, 1]) + pad, 0, h - 1))
    return [x1, y1, x2, y2]


def truth_dict(rig: Rig, world: World, section: SectionTruth | None) -> dict[str, Any]:
    """Ground truth in the DESIGN.md 6 format (exactly its keys)."""
    size = list(rig.left.image_size_px)
    glue = next((p.bead.glue for p in world.parts if p.bead is not None), None)
    if section is None:
        return {
            "glue": glue,
            "image_size": size,
            "bead_present": False,
            "bbox_left_px": None,
            "bbox_right_px": None,
            "keypoints_left_px": None,
            "keypoints_right_px": None,
            "keypoints_cam_mm": None,
            "width_mm": 0.0,
            "height_mm": 0.0,
            "area_mm2": 0.0,
        }
    part = world.parts[section.part_index]
    glue = part.bead.glue if part.bead is not None else glue
    kp = section.keypoints_cam_mm
    st = rig.stereo_rig
    kl, kr = st.project(kp)
    pl, pr = st.project(section.profile_cam_mm)
    # the bead region: the stripe from D to E, padded by the stripe's half-width (about 3 sigma)
    pad = 4.0
    return {
        "glue": glue,
        "image_size": size,
        "bead_present": True,
        "bbox_left_px": _bbox(pl, pad, rig.left.image_size_px),
        "bbox_right_px": _bbox(pr, pad, rig.right.image_size_px),
        "keypoints_left_px": kl.tolist(),
        "keypoints_right_px": kr.tolist(),
        "keypoints_cam_mm": kp.tolist(),
        "width_mm": bead_width_mm(kp),
        "height_mm": bead_height_mm(kp),
        "area_mm2": cross_section_area_mm2(kp, section.profile_cam_mm),
    }


def _keypoint_visibility(
    world: World, cam2base: FloatArray, rig: Rig, kp: FloatArray
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    out = []
    for side in ("left", "right"):
        cam = rig.left if side == "left" else rig.right
        cam2this = np.eye(4) if side == "left" else rig.cam2cam_r
        p = transform_points(cam2this, kp)
        px = cam.project(p)
        eye = invert(cam2this)[:3, 3]
        # lift slightly off the surface towards the camera so the point does not occlude itself
        towards = eye[None, :] - kp
        towards /= np.linalg.norm(towards, axis=1, keepdims=True)
        vis = cam.contains(px) & (p[:, 2] > 0) & ~occluded(world, cam2base, kp + 1e-4 * towards, eye)
        out.append(vis)
    return out[0], out[1]


def _board_views(world: World, cam2base: FloatArray, rig: Rig) -> tuple[BoardView, ...]:
    views = []
    st = rig.stereo_rig
    for j, board in enumerate(world.boards):
        board2cam = compose(invert(cam2base), board.board2base)
        corners = board.inner_corners_mm()
        pc = transform_points(board2cam, corners)
        pl, pr = st.project(pc)
        normal_cam = board2cam[:3, 2]
        facing_l = float(normal_cam @ board2cam[:3, 3]) > 0
        pr_cam = transform_points(rig.cam2cam_r, pc)
        facing_r = float((rig.cam2cam_r[:3, :3] @ normal_cam) @ pr_cam.mean(axis=0)) > 0
        views.append(
            BoardView(
                j,
                board2cam,
                corners,
                pl,
                pr,
                rig.left.contains(pl) & (pc[:, 2] > 0) & facing_l,
                rig.right.contains(pr) & (pr_cam[:, 2] > 0) & facing_r,
            )
        )
    return tuple(views)


# ------------------------------------------------------------------------------------------------ entry


def render_pair_at(
    world: World,
    cam2base: FloatArray,
    rig: Rig | None = None,
    rng: np.random.Generator | int | None = None,
    *,
    effects: Effects | None = None,
    laser_on: bool = True,
    ambient_fullwell: float | None = None,
    laser_power: float = 1.0,
    exposure_scale: float = 1.0,
    parallel: bool = False,
) -> RenderedPair:
    """Render the pair the rig sees with its left camera at ``cam2base`` (laser fixed to the rig).

    ``ambient_fullwell`` fixes the mean scene illumination (fraction of full well; calibration images want
    about 0.6 with the laser off); None draws it from ``effects.ambient_fullwell``. ``laser_power`` scales
    the laser (1 = nominal, e.g. a trigger's laser_power_pct / 100); ``exposure_scale`` scales all light
    (exposure time relative to nominal).

    ``parallel=True`` renders the two cameras concurrently (``simulators.optics.concurrent``: one worker
    thread plus the calling one, each stage with its own random stream drawn from ``rng``): deterministic
    for a seed, the same scene, truth, exposure and light level, but other noise than the sequential
    render (which datasets use, bit-identical to earlier versions).
    """
    if parallel:
        from simulators.optics.concurrent import render_pair_concurrent

        return render_pair_concurrent(
            world,
            cam2base,
            rig,
            rng,
            effects=effects,
            laser_on=laser_on,
            ambient_fullwell=ambient_fullwell,
            laser_power=laser_power,
            exposure_scale=exposure_scale,
        )
    rig, eff, gen, cam2base = setup_render(rig, effects, rng, cam2base)
    exposure = draw_exposure(gen, eff, laser_power, exposure_scale)
    section = None
    light = None
    if laser_on and (world.parts or world.boards):
        stripe = sample_stripe(world, cam2base, rig)
        section = section_truth(world, cam2base, rig, stripe)
        light = _light_samples(world, cam2base, rig, stripe, eff)
    level = draw_level(gen, eff, ambient_fullwell)
    images = []
    for side in ("left", "right"):
        e, bright = ambient_image(world, cam2base, rig, side, eff, level, exposure_scale, gen)
        if light is not None:
            stripe_e = stripe_image(world, cam2base, rig, side, light, eff, exposure, gen)
            bright = add_stripe(e, bright, stripe_e)
        images.append(sensor_image(e, rig, side, eff, bright, gen))
    vis = section_visibility(world, cam2base, rig, section)
    return assemble_pair(world, cam2base, rig, section, vis, images[0], images[1], exposure, level)


# Stages of one pair, shared by the sequential render above and the concurrent one
# (``simulators.optics.concurrent``): each takes its random generator explicitly.

Bright = tuple[slice, slice] | None
StripeImage = tuple[F32, tuple[slice, slice] | None, tuple[slice, slice] | None]


def setup_render(
    rig: Rig | None,
    effects: Effects | None,
    rng: np.random.Generator | int | None,
    cam2base: FloatArray,
) -> tuple[Rig, Effects, np.random.Generator, FloatArray]:
    """Defaults: the default rig, all effects, a generator from a seed, cam2base as a 4 x 4 float array."""
    rig = rig or default_rig()
    eff = effects if effects is not None else Effects()
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    return rig, eff, gen, np.asarray(cam2base, dtype=np.float64).reshape(4, 4)


def draw_exposure(gen: np.random.Generator, eff: Effects, laser_power: float, exposure_scale: float) -> float:
    """The pair's laser exposure factor (jitter x laser power x exposure scale); draws from ``gen``."""
    exposure = float(np.exp(gen.normal(0.0, eff.exposure_jitter))) if eff.exposure_jitter > 0 else 1.0
    return exposure * (laser_power * exposure_scale)  # as ``exposure *= laser_power * exposure_scale``


def draw_level(gen: np.random.Generator, eff: Effects, ambient_fullwell: float | None) -> float:
    """The pair's ambient light level (fraction of full well): fixed, or drawn from ``gen``."""
    if ambient_fullwell is not None:
        return ambient_fullwell
    lo, hi = eff.ambient_fullwell
    if not eff.ambient:
        return 0.0
    return float(np.exp(gen.uniform(math.log(max(lo, 1e-6)), math.log(max(hi, 1e-6)))))


def ambient_image(
    world: World,
    cam2base: FloatArray,
    rig: Rig,
    side: str,
    eff: Effects,
    level: float,
    exposure_scale: float,
    rng: np.random.Generator,
) -> tuple[F32, Bright]:
    """One camera's scene under ambient light (electrons, a fresh image) and where it may saturate
    (None: anywhere; an empty box: nowhere yet)."""
    spec = rig.camera_spec(side)
    cam = rig.left if side == "left" else rig.right
    w, h = cam.image_size_px
    bright: Bright = (slice(0, 0), slice(0, 0))
    if level > 0:
        level_e = level * exposure_scale * spec.full_well_e
        e = _ambient_electrons(world, cam2base, rig, side, eff, level_e, rng)
        e = np.ascontiguousarray(e, dtype=np.float32)
        if level > 0.3 or world.boards:
            bright = None  # bright scenes may saturate anywhere
    else:
        e = np.zeros((h, w), np.float32)
    return e, bright


def light_samples(
    world: World, cam2base: FloatArray, rig: Rig, stripe: Stripe, eff: Effects
) -> _LightSamples:
    """The light leaving the stripe's samples (camera-independent; no random numbers)."""
    return _light_samples(world, cam2base, rig, stripe, eff)


def stripe_image(
    world: World,
    cam2base: FloatArray,
    rig: Rig,
    side: str,
    light: _LightSamples,
    eff: Effects,
    exposure: float,
    rng: np.random.Generator,
) -> StripeImage:
    """One camera's laser stripe (electrons) as a box image, where it sits and its bright ROI."""
    return _stripe_electrons(world, cam2base, rig, side, light, eff, exposure, rng)


def add_stripe(e: F32, bright: Bright, stripe: StripeImage) -> Bright:
    """Add the stripe into the ambient image ``e`` (in place); returns where the sum may saturate."""
    stripe_box, where, stripe_roi = stripe
    if where is not None:
        e[where] += stripe_box  # the stripe image is exactly 0 outside its box
    if bright is not None:
        bright = stripe_roi if stripe_roi is not None else bright
    return bright


def sensor_image(
    e: F32,
    rig: Rig,
    side: str,
    eff: Effects,
    bright: Bright,
    rng: np.random.Generator,
    noise_u16: NDArray[np.uint16] | None = None,
) -> NDArray[np.uint8]:
    """Electrons -> 8-bit DN for one camera (works in place on ``e``; ``noise_u16``: see sensor_to_dn)."""
    spec = rig.camera_spec(side)
    cam = rig.left if side == "left" else rig.right
    # vignetting x PRNU in one cached map
    gain = pixel_gain(cam, spec, eff)
    return sensor_to_dn(e, spec, eff, rng, bright, gain_map=gain, noise_u16=noise_u16)


def section_visibility(
    world: World, cam2base: FloatArray, rig: Rig, section: SectionTruth | None
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]] | None:
    """Per key point, whether each camera sees it (None without a section)."""
    if section is None:
        return None
    return _keypoint_visibility(world, cam2base, rig, section.keypoints_cam_mm)


def assemble_pair(
    world: World,
    cam2base: FloatArray,
    rig: Rig,
    section: SectionTruth | None,
    visibility: tuple[NDArray[np.bool_], NDArray[np.bool_]] | None,
    left: NDArray[np.uint8],
    right: NDArray[np.uint8],
    exposure: float,
    level: float,
) -> RenderedPair:
    """The RenderedPair of two rendered images with its truth."""
    truth = truth_dict(rig, world, section)
    vis_l, vis_r = visibility if visibility is not None else (None, None)
    meta: dict[str, Any] = {
        "exposure": exposure,
        "ambient_fullwell": level,
        "continuous_left": None if section is None else section.continuous_left,
        "continuous_right": None if section is None else section.continuous_right,
    }
    return RenderedPair(
        left=left,
        right=right,
        truth=truth,
        stereo=rig.stereo,
        cam2base=cam2base,
        visible_left=vis_l,
        visible_right=vis_r,
        profile_cam_mm=None if section is None else section.profile_cam_mm,
        boards=_board_views(world, cam2base, rig),
        meta=meta,
    )


def renderer_for(
    world: World,
    rig: Rig | None = None,
    *,
    effects: Effects | None = None,
    seed: int = 0,
) -> Callable[..., RenderedPair]:
    """A render callable for the virtual camera: ``render(cam2base, trigger_id, laser_on=True,
    laser_power=1.0, exposure_scale=1.0)``; the noise of each trigger is fixed by (seed, trigger_id)."""
    r = rig or default_rig()

    def render(
        cam2base: FloatArray,
        trigger_id: int = 0,
        *,
        laser_on: bool = True,
        laser_power: float = 1.0,
        exposure_scale: float = 1.0,
    ) -> RenderedPair:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(trigger_id), 0xCA11]))
        return render_pair_at(
            world,
            cam2base,
            r,
            rng,
            effects=effects,
            laser_on=laser_on,
            laser_power=laser_power,
            exposure_scale=exposure_scale,
        )

    return render
