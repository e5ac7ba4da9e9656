"""Image-formation building blocks: splatting light, speckle, textures, ambient light and the sensor model.

Everything works in electrons per pixel (float32) until the sensor model turns them into 8-bit DN. Costly
per-camera constants (pixel rays, vignetting, fixed-pattern noise) are cached.
"""

from __future__ import annotations

import functools
import math
import sys

import cv2
import numpy as np
from numpy.typing import NDArray

from simulators.backend import BackendName, BackendSwitch
from simulators.optics.effects import Effects
from simulators.optics.rig import CameraSpec
from station.geometry import FloatArray, PinholeCamera

F32 = NDArray[np.float32]


def as_f32(a: object) -> F32:
    """View (or convert) an array as float32; also gives OpenCV's loosely typed results a type."""
    out: F32 = np.asarray(a, dtype=np.float32)
    return out


def row_norm(a: FloatArray) -> FloatArray:
    """``np.linalg.norm(a, axis=1)`` of an N x 2 or N x 3 float64 array, column by column.

    numpy squares the entries and sums each row left to right, ``(x*x + y*y) + z*z`` (the tests check it
    on every layout), so these are the same numbers at about a fifth of the cost: its reduction over a
    short row axis is slow. Other shapes and dtypes go to numpy.
    """
    if a.ndim != 2 or a.dtype != np.float64 or a.shape[1] not in (2, 3):
        out: FloatArray = np.linalg.norm(a, axis=1)
        return out
    acc = a[:, 0] * a[:, 0]
    acc += a[:, 1] * a[:, 1]
    if a.shape[1] == 3:
        acc += a[:, 2] * a[:, 2]
    return np.sqrt(acc, out=acc)


def row_dot(a: FloatArray, b: FloatArray) -> FloatArray:
    """``np.sum(a * b, axis=1)`` of two N x 3 float64 arrays, summed left to right as numpy sums them."""
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or a.dtype != np.float64 or b.dtype != np.float64:
        out: FloatArray = np.sum(a * b, axis=1)
        return out
    acc = a[:, 0] * b[:, 0]
    acc += a[:, 1] * b[:, 1]
    acc += a[:, 2] * b[:, 2]
    return acc


SIGMA_LEVELS_PX = np.array([0.6, 0.85, 1.2, 1.7, 2.4, 3.4, 4.8, 6.8, 9.6, 13.6])
TEXTURE_TEXELS = 512
TEXTURE_MM_PER_TEXEL = 0.12


@functools.lru_cache(maxsize=1)
def _normal_lut() -> F32:
    from scipy.special import ndtri

    return as_f32(ndtri((np.arange(65536) + 0.5) / 65536.0))


def uniform_u16(rng: np.random.Generator, shape: tuple[int, ...]) -> NDArray[np.uint16]:
    """``rng.integers(0, 65536, size=shape, dtype=np.uint16)``: the same numbers and the same generator
    state afterwards, about 4x faster for PCG64 (numpy's default generator).

    For the full 16-bit range numpy splits each 32-bit draw into two 16-bit values (low half first), and
    PCG64 splits each 64-bit output into two 32-bit draws (low half first, the high half kept for the next
    draw): the stream is the raw 64-bit outputs read as little-endian uint16, which ``random_raw`` gives
    in bulk. A 32-bit half kept from an earlier draw comes first, and a half left over is kept again.
    """
    bg = rng.bit_generator
    n = math.prod(shape)
    if type(bg) is not np.random.PCG64 or sys.byteorder != "little" or n < 64:
        out: NDArray[np.uint16] = rng.integers(0, 65536, size=shape, dtype=np.uint16)
        return out
    state = bg.state
    n32 = (n + 1) // 2  # 32-bit draws numpy takes (the odd last value's spare half is dropped)
    head = [np.uint32(state["uinteger"])] if state["has_uint32"] else []
    n_raw32 = n32 - len(head)
    raw = bg.random_raw((n_raw32 + 1) // 2).view(np.uint32)
    draws = np.concatenate([np.asarray(head, np.uint32), raw[:n_raw32]]) if head else raw
    after = bg.state
    after["has_uint32"] = int(len(raw) > n_raw32)  # odd count: the last output's high half is kept
    # numpy leaves the last high half in the buffer field even once it is used: so do we
    after["uinteger"] = int(raw[-1]) if len(raw) else state["uinteger"]
    bg.state = after
    out = draws.view(np.uint16)[:n].reshape(shape)
    return out


def fast_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> F32:
    """Standard normal noise from 16-bit uniforms through the inverse CDF (about 2x faster than
    ``standard_normal``; quantised to 65536 levels, tails cut at 4.3 sigma: plenty for sensor noise)."""
    idx = uniform_u16(rng, shape)
    out: F32 = np.take(_normal_lut(), idx)  # take() gathers about 1.5x faster than fancy indexing
    return out


# ------------------------------------------------------------------------------------------ camera caches


def _cam_key(cam: PinholeCamera) -> tuple[bytes, bytes, tuple[int, int]]:
    return cam.K.tobytes(), cam.dist.tobytes(), cam.image_size_px


@functools.lru_cache(maxsize=16)
def _grid_rays_cached(
    key: tuple[bytes, bytes, tuple[int, int]], step_px: int
) -> tuple[FloatArray, FloatArray]:
    k = np.frombuffer(key[0]).reshape(3, 3)
    cam = PinholeCamera(k, np.frombuffer(key[1]), key[2])
    w, h = cam.image_size_px
    us = np.arange(0, w + step_px, step_px, dtype=np.float64)
    vs = np.arange(0, h + step_px, step_px, dtype=np.float64)
    gu, gv = np.meshgrid(us, vs)
    px = np.column_stack([gu.ravel(), gv.ravel()])
    return px, cam.rays(px)


def grid_rays(cam: PinholeCamera, step_px: int) -> tuple[FloatArray, FloatArray]:
    """Pixel grid (every step_px, covering the image) and its unit viewing rays (camera frame)."""
    return _grid_rays_cached(_cam_key(cam), step_px)


@functools.lru_cache(maxsize=4)
def _full_rays_cached(key: tuple[bytes, bytes, tuple[int, int]]) -> F32:
    k = np.frombuffer(key[0]).reshape(3, 3)
    dist = np.frombuffer(key[1])
    w, h = key[2]
    gu, gv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([gu, gv], axis=-1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    norm = np.asarray(cv2.undistortPoints(pts, k, dist, None, None, None, crit)).reshape(h, w, 2)
    rays = np.concatenate([norm, np.ones((h, w, 1))], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return rays.astype(np.float32)


def full_rays(cam: PinholeCamera) -> F32:
    """H x W x 3 unit viewing rays of every pixel centre (camera frame), cached per camera."""
    return _full_rays_cached(_cam_key(cam))


@functools.lru_cache(maxsize=4)
def _ray_bounds_cached(key: tuple[bytes, bytes, tuple[int, int]]) -> tuple[float, float, float, float]:
    rays = _full_rays_cached(key).astype(np.float64)
    a = rays[..., 0] / rays[..., 2]
    b = rays[..., 1] / rays[..., 2]
    return float(a.min()), float(a.max()), float(b.min()), float(b.max())


def ray_bounds(cam: PinholeCamera) -> tuple[float, float, float, float]:
    """Box (x/z min, max, y/z min, max) holding every pixel's viewing ray (``full_rays``), cached."""
    return _ray_bounds_cached(_cam_key(cam))


@functools.lru_cache(maxsize=4)
def _vignetting_cached(key: tuple[bytes, bytes, tuple[int, int]]) -> F32:
    k = np.frombuffer(key[0]).reshape(3, 3)
    w, h = key[2]
    gu, gv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (gu - k[0, 2]) / k[0, 0]
    y = (gv - k[1, 2]) / k[1, 1]
    cos2 = 1.0 / (1.0 + x * x + y * y)
    return (cos2 * cos2).astype(np.float32)


def vignetting(cam: PinholeCamera) -> F32:
    """cos^4 natural vignetting map (1 on the axis)."""
    return _vignetting_cached(_cam_key(cam))


@functools.lru_cache(maxsize=4)
def fixed_pattern(spec: CameraSpec) -> tuple[F32, F32]:
    """PRNU gain map and offset map (DN: black level + DSNU) of one sensor, fixed by its noise_seed."""
    w, h = spec.image_size
    rng = np.random.default_rng(spec.noise_seed)
    gain = 1.0 + spec.prnu * rng.standard_normal((h, w), dtype=np.float32)
    col = spec.dsnu_dn * 0.5 * rng.standard_normal((1, w), dtype=np.float32)  # column FPN
    offset = (
        spec.dsnu_dn * rng.standard_normal((h, w), dtype=np.float32) + col + np.float32(spec.black_level_dn)
    )
    return gain.astype(np.float32), offset.astype(np.float32)


@functools.lru_cache(maxsize=8)
def _pixel_gain_cached(
    key: tuple[bytes, bytes, tuple[int, int]], spec: CameraSpec, vignette: bool, prnu: bool
) -> F32 | None:
    if not vignette and not prnu:
        return None
    k = np.frombuffer(key[0]).reshape(3, 3)
    gain = np.ones(key[2][::-1], np.float32)
    if vignette:
        gain *= _vignetting_cached(key)
    if prnu:
        gain *= fixed_pattern(spec)[0]
    del k
    return gain


def pixel_gain(cam: PinholeCamera, spec: CameraSpec, effects: Effects) -> F32 | None:
    """Every per-pixel gain of one camera in one cached map: cos^4 vignetting x PRNU (None if both off).

    Multiplying once by the product saves a full-image pass per image over applying them one by one.
    """
    return _pixel_gain_cached(_cam_key(cam), spec, effects.vignetting, effects.fixed_pattern)


# --------------------------------------------------------------------------------------------- textures


@functools.lru_cache(maxsize=64)
def substrate_texture(seed: int, contrast: float, brushed: bool) -> F32:
    """Tileable reflectance modulation (mean 1) of a substrate, TEXTURE_MM_PER_TEXEL per texel."""
    rng = np.random.default_rng(seed)
    n = TEXTURE_TEXELS
    fine = fast_normal(rng, (n, n))
    pad = 48
    wrapped = as_f32(np.pad(fine, pad, mode="wrap"))
    if brushed:
        # Streaks along x: three box filters of 29 texels make a Gaussian of sigma 14.5 (a direct
        # 85-tap Gaussian costs 6x more), then a light blur across them.
        for _ in range(3):
            wrapped = as_f32(cv2.blur(wrapped, (29, 1), borderType=cv2.BORDER_REFLECT))
        wrapped = as_f32(cv2.GaussianBlur(wrapped, (1, 5), sigmaX=0.01, sigmaY=0.7))
    else:
        wrapped = as_f32(cv2.GaussianBlur(wrapped, (0, 0), 1.2))
    fine = np.ascontiguousarray(wrapped[pad:-pad, pad:-pad])
    # Large-scale blotches: a 16 x 16 periodic grid of normals, cubic-interpolated (32 texels per cell).
    coarse = np.pad(rng.standard_normal((16, 16), dtype=np.float32), 2, mode="wrap")
    coarse = as_f32(cv2.resize(coarse, (20 * 32, 20 * 32), interpolation=cv2.INTER_CUBIC))[
        64 : 64 + n, 64 : 64 + n
    ]
    tex = fine / max(float(fine.std()), 1e-6) * 0.7 + coarse / max(float(coarse.std()), 1e-6) * 0.5
    out = 1.0 + contrast * tex
    return np.clip(out, 0.2, 2.0).astype(np.float32)


def sample_texture(tex: F32, x_mm: FloatArray, y_mm: FloatArray) -> FloatArray:
    """Bilinear, wrapping lookup of a substrate texture at part (x, y) mm."""
    n = tex.shape[0]
    u = np.nan_to_num(x_mm, nan=0.0) / TEXTURE_MM_PER_TEXEL
    v = np.nan_to_num(y_mm, nan=0.0) / TEXTURE_MM_PER_TEXEL
    u0 = np.floor(u)
    v0 = np.floor(v)
    fu, fv = u - u0, v - v0
    i0 = np.mod(v0.astype(np.int64), n)
    j0 = np.mod(u0.astype(np.int64), n)
    i1, j1 = (i0 + 1) % n, (j0 + 1) % n
    out: FloatArray = (
        tex[i0, j0] * (1 - fu) * (1 - fv)
        + tex[i0, j1] * fu * (1 - fv)
        + tex[i1, j0] * (1 - fu) * fv
        + tex[i1, j1] * fu * fv
    )
    return out


# ------------------------------------------------------------------------------------------- splatting


def splat(shape: tuple[int, int], px: FloatArray, energy: FloatArray, sigma_px: FloatArray) -> F32:
    """Sum of Gaussian spots (unit integral times energy) centred at px, sigma per spot.

    Spots are grouped into a few sigma levels; each group is splatted bilinearly (which keeps every spot's
    centroid exact) into its bounding box and blurred once with its level's Gaussian.
    """
    out = np.zeros(shape, np.float32)
    box, where = splat_box(shape, px, energy, sigma_px)
    if where is not None:
        out[where] = box
    return out


def splat_box(
    shape: tuple[int, int], px: FloatArray, energy: FloatArray, sigma_px: FloatArray, margin_px: int = 0
) -> tuple[F32, tuple[slice, slice] | None]:
    """``splat`` restricted to the box its spots touch, grown by ``margin_px`` (clipped to the image): the
    box image and where it sits (None: nothing lit). The image is exactly 0 outside the box, so callers can
    skip full-frame passes over it."""
    h, w = shape
    # per column: the same flags as ``np.isfinite(px).all(axis=1)``, without its slow row reduction
    ok = np.isfinite(px[:, 0]) & np.isfinite(px[:, 1]) & (energy > 0) & np.isfinite(sigma_px)
    if not np.any(ok):
        return np.zeros((0, 0), np.float32), None
    px, energy, sigma_px = px[ok], energy[ok], sigma_px[ok]
    # bilinear splat adds about 1/6 px^2 of variance; take it out of the blur
    target = np.sqrt(np.maximum(sigma_px**2 - 1.0 / 6.0, SIGMA_LEVELS_PX[0] ** 2))
    level = _nearest_level(np.log(target))
    # the spots of each level in their original order (a stable sort), and the level's box
    order = np.argsort(level, kind="stable")
    counts = np.bincount(level, minlength=len(SIGMA_LEVELS_PX))
    ends = np.cumsum(counts)
    groups = []
    for li in np.flatnonzero(counts):
        s = float(SIGMA_LEVELS_PX[li])
        pad = int(np.ceil(4 * s)) + 2
        idx = order[ends[li] - counts[li] : ends[li]]
        p = px[idx]
        # column by column: the values of ``p.min(axis=0)`` / ``p.max(axis=0)`` (about 10x faster)
        x0 = max(int(np.floor(p[:, 0].min())) - pad, 0)
        y0 = max(int(np.floor(p[:, 1].min())) - pad, 0)
        x1 = min(int(np.ceil(p[:, 0].max())) + pad, w - 1)
        y1 = min(int(np.ceil(p[:, 1].max())) + pad, h - 1)
        if x1 >= x0 and y1 >= y0:
            groups.append((s, p, energy[idx], (x0, y0, x1, y1)))
    if not groups:
        return np.zeros((0, 0), np.float32), None
    bx0 = max(min(g[3][0] for g in groups) - margin_px, 0)
    by0 = max(min(g[3][1] for g in groups) - margin_px, 0)
    bx1 = min(max(g[3][2] for g in groups) + margin_px, w - 1)
    by1 = min(max(g[3][3] for g in groups) + margin_px, h - 1)
    out = np.zeros((by1 - by0 + 1, bx1 - bx0 + 1), np.float32)
    for s, p, e, (x0, y0, x1, y1) in groups:
        bw, bh = x1 - x0 + 1, y1 - y0 + 1
        # Wide spots (defocus, subsurface, ghosts) are splatted and blurred on a grid k times coarser and
        # enlarged bilinearly: same centroid, energy and variance (the two bilinear steps add about
        # k^2 / 4 px^2, taken out of the blur), at a fraction of the cost of a wide blur over a wide box.
        k = 1 if s < 4.0 else (2 if s < 8.0 else 4)
        bwl, bhl = (bw, bh) if k == 1 else ((bw + k - 1) // k + 1, (bh + k - 1) // k + 1)
        layer = _bilinear_layer(p, e, x0, y0, k, bwl, bhl)
        if k == 1:
            layer = as_f32(cv2.GaussianBlur(layer, (0, 0), s, borderType=cv2.BORDER_CONSTANT))
        else:
            s_low = math.sqrt(s * s + 1.0 / 6.0 - k * k / 4.0) / k
            layer = as_f32(cv2.GaussianBlur(layer, (0, 0), s_low, borderType=cv2.BORDER_CONSTANT))
            layer = as_f32(cv2.resize(layer, (bwl * k, bhl * k), interpolation=cv2.INTER_LINEAR))
            layer = layer[:bh, :bw] * np.float32(1.0 / (k * k))
        out[y0 - by0 : y1 + 1 - by0, x0 - bx0 : x1 + 1 - bx0] += layer
    return out, (slice(by0, by1 + 1), slice(bx0, bx1 + 1))


_LOG_LEVELS = np.log(SIGMA_LEVELS_PX)


def _nearest_level(log_sigma: FloatArray) -> NDArray[np.int64]:
    """The sigma level nearest in log space per spot: ``np.abs(log_sigma[:, None] - log(levels)).argmin(1)``
    (the compiled loop when numba is installed: the same differences and the first minimum)."""
    if _SENSOR_BACKEND.get() != "numpy":
        from simulators.optics.kernels import nearest_level

        return nearest_level(np.ascontiguousarray(log_sigma, np.float64), _LOG_LEVELS)
    out: NDArray[np.int64] = np.abs(log_sigma[:, None] - _LOG_LEVELS[None, :]).argmin(axis=1)
    return out


def _bilinear_layer(p: FloatArray, e: FloatArray, x0: int, y0: int, k: int, bwl: int, bhl: int) -> F32:
    """Spots at pixels ``p`` (relative to (x0, y0), on a grid k times coarser) splatted bilinearly with
    energies ``e`` into a ``bhl`` x ``bwl`` float32 layer (spots near the border may fall partly outside).

    The compiled kernel (``kernels.bilinear_splat``) when numba is installed, else the numpy reference: the
    same weights, summed in float64 in the same order as one bincount over the four corners."""
    if _SENSOR_BACKEND.get() != "numpy":
        from simulators.optics.kernels import bilinear_splat

        return bilinear_splat(np.ascontiguousarray(p), np.ascontiguousarray(e), x0, y0, k, bwl, bhl)
    lx = (p[:, 0] - x0 + 0.5) / k - 0.5
    ly = (p[:, 1] - y0 + 0.5) / k - 0.5
    ix, iy = np.floor(lx).astype(np.int64), np.floor(ly).astype(np.int64)
    fx, fy = lx - ix, ly - iy
    # the four bilinear corners in one bincount
    cx = np.concatenate([ix, ix + 1, ix, ix + 1])
    cy = np.concatenate([iy, iy, iy + 1, iy + 1])
    wgt = np.concatenate([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]) * np.tile(e, 4)
    inside = (cx >= 0) & (cx < bwl) & (cy >= 0) & (cy < bhl)
    acc = np.bincount(cy[inside] * bwl + cx[inside], weights=wgt[inside], minlength=bwl * bhl)
    return acc.reshape(bhl, bwl).astype(np.float32)


def roi_of(img: F32, threshold: float, pad: int) -> tuple[slice, slice] | None:
    """Bounding box (with padding) of the pixels above threshold, or None."""
    rows = np.flatnonzero(img.max(axis=1) > threshold)
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(img[rows[0] : rows[-1] + 1].max(axis=0) > threshold)
    h, w = img.shape
    return (
        slice(max(int(rows[0]) - pad, 0), min(int(rows[-1]) + pad + 1, h)),
        slice(max(int(cols[0]) - pad, 0), min(int(cols[-1]) + pad + 1, w)),
    )


def roi_in_box(
    box: F32, where: tuple[slice, slice], threshold: float, pad: int, shape: tuple[int, int]
) -> tuple[slice, slice] | None:
    """``roi_of`` of the full image that is ``box`` at ``where`` and 0 elsewhere (full-image coordinates)."""
    sub = roi_of(box, threshold, 0)
    if sub is None:
        return None
    r0, c0 = where[0].start, where[1].start
    h, w = shape
    return (
        slice(max(sub[0].start + r0 - pad, 0), min(sub[0].stop + r0 + pad, h)),
        slice(max(sub[1].start + c0 - pad, 0), min(sub[1].stop + c0 + pad, w)),
    )


def speckle(rng: np.random.Generator, shape: tuple[int, int], grain_px: float, contrast: float) -> F32:
    """Multiplicative laser speckle, mean 1: |low-pass complex Gaussian field|^2, partially averaged."""
    re = fast_normal(rng, shape)
    im = fast_normal(rng, shape)
    s = grain_px / 2.0
    re = as_f32(cv2.GaussianBlur(re, (0, 0), s))
    im = as_f32(cv2.GaussianBlur(im, (0, 0), s))
    inten = re * re + im * im
    inten /= np.float32(max(float(inten.mean()), 1e-12))
    out = as_f32((1.0 - contrast) + contrast * inten)
    return out


# ----------------------------------------------------------------------------------------------- sensor


def dn_with_offset(e: F32, scale: float, offset_map: F32) -> NDArray[np.uint8]:
    """8-bit DN of ``e * scale + offset_map``, clipped at 0, rounded half to even, saturated at 255.

    One ``addWeighted`` pass with an 8-bit result: the same numbers as ``scaleAdd``, ``max(., 0)`` and
    ``convertScaleAbs`` (three full-frame passes), which the tests keep as the reference.
    """
    return np.asarray(cv2.addWeighted(e, scale, offset_map, 1.0, 0.0, dtype=cv2.CV_8U), dtype=np.uint8)


BAND_ROWS = 64

# The default sensor's per-pixel chain (gain, blooming spill, clip, shot + read noise, DN) runs as one
# compiled pass (``simulators.optics.kernels.noise_dn``, numba) when numba is installed: the same float32
# operations in the same order and OpenCV's rounding, so the same bytes (the stage ~16 -> ~10 ms CPU per
# pair, 3 ms of it the uniform draw, which is unchanged). The numpy/OpenCV band code below stays the
# reference; ``SIM_SENSOR=numpy`` in the environment, or
# ``set_sensor_backend("numpy")``, selects it.
_SENSOR_BACKEND = BackendSwitch("SIM_SENSOR", "sensor")


def set_sensor_backend(name: BackendName) -> str:
    """Select how the default sensor turns electrons into DN; returns the previous backend."""
    return _SENSOR_BACKEND.set(name)


def sensor_backend() -> str:
    """The backend in use: ``numba`` when installed (and SIM_SENSOR is not ``numpy``), else numpy."""
    return _SENSOR_BACKEND.get()


def _noise_and_dn_in_bands(
    e: F32,
    full_well_e: float,
    read_var_e2: np.float32,
    rng: np.random.Generator,
    scale: float,
    offset_map: F32,
    gain: F32 | None = None,
    bloom_add: tuple[tuple[slice, slice], F32] | None = None,
    noise_u16: NDArray[np.uint16] | None = None,
) -> NDArray[np.uint8]:
    """(Gain, blooming spill,) clip, shot + read noise and DN: the compiled kernel or the numpy reference.

    The noise is drawn for the whole frame first either way (the same generator state afterwards), or
    given (``noise_u16``: ``uniform_u16(rng, e.shape)`` drawn earlier, the same numbers). The kernel
    leaves ``e`` as it was; the reference works in place on it.
    """
    if _SENSOR_BACKEND.get() == "numpy":
        return _noise_and_dn_in_bands_numpy(
            e, full_well_e, read_var_e2, rng, scale, offset_map, gain, bloom_add, noise_u16
        )
    from simulators.optics.kernels import noise_dn

    idx = uniform_u16(rng, e.shape) if noise_u16 is None else noise_u16
    spill_at = None
    if bloom_add is not None:
        (b_rows, b_cols), spill = bloom_add
        spill_at = (int(b_rows.start), int(b_cols.start), np.ascontiguousarray(spill, np.float32))
    return noise_dn(
        np.ascontiguousarray(e, np.float32),
        None if gain is None else np.ascontiguousarray(gain, np.float32),
        spill_at,
        1.6 * full_well_e,
        float(read_var_e2),
        idx,
        _normal_lut(),
        scale,
        np.ascontiguousarray(offset_map, np.float32),
    )


def _noise_and_dn_in_bands_numpy(
    e: F32,
    full_well_e: float,
    read_var_e2: np.float32,
    rng: np.random.Generator,
    scale: float,
    offset_map: F32,
    gain: F32 | None = None,
    bloom_add: tuple[tuple[slice, slice], F32] | None = None,
    noise_u16: NDArray[np.uint16] | None = None,
) -> NDArray[np.uint8]:
    """(Gain, blooming spill,) clip, shot + read noise and DN conversion over bands of ``BAND_ROWS`` rows.

    The same element-wise operations in the same order as the whole-frame steps in ``sensor_to_dn`` (and
    the noise drawn for the whole frame first, as there), so the same numbers; a band's six passes run on
    data in the cache instead of six trips through memory for the frame (about 1.6x faster).
    """
    idx = uniform_u16(rng, e.shape) if noise_u16 is None else noise_u16
    lut = _normal_lut()
    h, w = e.shape
    out = np.empty((h, w), np.uint8)
    sd_buf = np.empty((min(BAND_ROWS, h), w), np.float32)
    noise_buf = np.empty_like(sd_buf)
    for r0 in range(0, h, BAND_ROWS):
        rows = slice(r0, min(r0 + BAND_ROWS, h))
        band = e[rows]
        n = band.shape[0]
        if gain is not None:
            band *= gain[rows]
        if bloom_add is not None:
            (b_rows, b_cols), spill = bloom_add
            lo, hi = max(rows.start, b_rows.start), min(rows.stop, b_rows.stop)
            if lo < hi:
                band[lo - rows.start : hi - rows.start, b_cols] += spill[
                    lo - b_rows.start : hi - b_rows.start
                ]
        cv2.min(band, 1.6 * full_well_e, dst=band)
        sd = sd_buf[:n]
        cv2.max(band, 0.0, dst=sd)
        sd += read_var_e2
        np.sqrt(sd, out=sd)
        noise = noise_buf[:n]
        np.take(lut, idx[rows], out=noise)
        sd *= noise
        band += sd
        out[rows] = dn_with_offset(band, scale, offset_map[rows])
    return out


def draws_noise_first(effects: Effects) -> bool:
    """Whether ``sensor_to_dn`` draws nothing but ``uniform_u16(rng, shape)`` (the default sensor: PRNU
    and DSNU, shot and read noise, 8-bit output), so that draw may be made ahead (``noise_u16``)."""
    return bool(effects.fixed_pattern and effects.shot_noise and effects.read_noise and effects.quantise)


def sensor_to_dn(
    electrons: F32,
    spec: CameraSpec,
    effects: Effects,
    rng: np.random.Generator,
    bright_roi: tuple[slice, slice] | None = None,
    gain_map: F32 | None = None,
    noise_u16: NDArray[np.uint16] | None = None,
) -> NDArray[np.uint8]:
    """Electrons -> 8-bit DN: PRNU, blooming, shot and read noise, DSNU, black level, quantisation.

    Works in place on ``electrons`` (the caller's scratch image). ``bright_roi`` bounds where pixels can
    saturate (the stripe); None searches the whole image. ``gain_map`` (``pixel_gain``: vignetting x PRNU)
    replaces the PRNU map when given. ``noise_u16``: the frame's noise draw made earlier (only where
    ``draws_noise_first(effects)``: then ``uniform_u16(rng, shape)`` is all this draws, so drawing it
    beforehand gives the same image).
    """
    if noise_u16 is not None and not draws_noise_first(effects):
        raise ValueError("noise_u16 is only for the default sensor (see draws_noise_first)")
    e = electrons if electrons.flags.c_contiguous else np.ascontiguousarray(electrons)
    fw = np.float32(spec.full_well_e)
    scale = (255.0 - spec.black_level_dn) / spec.full_well_e
    if (
        effects.fixed_pattern
        and effects.shot_noise
        and effects.read_noise
        and effects.quantise
        and bright_roi is not None
    ):
        # The default sensor, with the saturation bounded by bright_roi: everything in bands of rows that
        # stay in the cache (the same numbers as the whole-frame steps below).
        prnu, offset = fixed_pattern(spec)
        gain = gain_map if gain_map is not None else prnu
        bloom_add = None
        if effects.blooming and bright_roi[0].stop - bright_roi[0].start > 0:
            gained = e[bright_roi] * gain[bright_roi]
            hot = roi_of(gained, float(fw), 24)
            if hot is not None:
                r0, c0 = bright_roi[0].start, bright_roi[1].start
                where = (
                    slice(hot[0].start + r0, hot[0].stop + r0),
                    slice(hot[1].start + c0, hot[1].stop + c0),
                )
                excess = np.maximum(gained[hot] - fw, 0.0)
                spill = cv2.GaussianBlur(np.ascontiguousarray(excess), (0, 0), sigmaX=1.2, sigmaY=4.0)
                bloom_add = (where, as_f32(np.float32(effects.bloom_fraction) * spill))
        return _noise_and_dn_in_bands(
            e, float(fw), np.float32(spec.read_noise_e**2), rng, scale, offset, gain, bloom_add, noise_u16
        )
    offset_map = None
    if effects.fixed_pattern:
        prnu_map, offset_map = fixed_pattern(spec)
        if gain_map is None:
            e *= prnu_map
    if gain_map is not None:
        e *= gain_map
    if effects.blooming:
        roi = None
        if bright_roi is None:
            roi = roi_of(e, float(fw), 24)
        elif bright_roi[0].stop - bright_roi[0].start > 0:
            sub = roi_of(e[bright_roi], float(fw), 24)
            if sub is not None:
                r0, c0 = bright_roi[0].start, bright_roi[1].start
                roi = (slice(sub[0].start + r0, sub[0].stop + r0), slice(sub[1].start + c0, sub[1].stop + c0))
        if roi is not None:
            excess = np.maximum(e[roi] - fw, 0.0)
            spill = cv2.GaussianBlur(np.ascontiguousarray(excess), (0, 0), sigmaX=1.2, sigmaY=4.0)
            e[roi] += np.float32(effects.bloom_fraction) * spill
    if effects.shot_noise and effects.read_noise and offset_map is not None and effects.quantise:
        # the default sensor: the rest in bands of rows that stay in the cache
        read_var = np.float32(spec.read_noise_e**2)
        return _noise_and_dn_in_bands(e, float(fw), read_var, rng, scale, offset_map, noise_u16=noise_u16)
    # cv2.min / cv2.max with a scalar are several times faster than np.minimum / np.maximum here
    cv2.min(e, 1.6 * float(fw), dst=e)
    if effects.shot_noise or effects.read_noise:
        sd = as_f32(cv2.max(e, 0.0)) if effects.shot_noise else np.zeros_like(e)
        if effects.read_noise:
            sd += np.float32(spec.read_noise_e**2)
        np.sqrt(sd, out=sd)
        sd *= fast_normal(rng, e.shape)
        e += sd
    if offset_map is not None and effects.quantise:
        return dn_with_offset(e, scale, offset_map)
    if offset_map is not None:
        cv2.scaleAdd(e, scale, offset_map, dst=e)  # e * scale + offset (includes the black level)
    else:
        e *= np.float32(scale)
        e += np.float32(spec.black_level_dn)
    cv2.max(e, 0.0, dst=e)
    if effects.quantise:
        # rounds half to even like np.rint and saturates at 255, in one pass
        return np.asarray(cv2.convertScaleAbs(e), dtype=np.uint8)
    cv2.min(e, 255.0, dst=e)
    return e.astype(np.uint8)
