"""A small analytic stripe scene with exact ground truth, independent of the optics simulator.

Unit tests of the measurement (and a smoke bench) need stereo stripe images whose truth is known to the
micrometre and that render in milliseconds: a Gaussian stripe drawn along the laser-plane section of a
flat substrate with a parabolic or elliptic bead, projected through a known StereoRig with distortion.
It has none of the optics simulator's nuisances (speckle, glints, subsurface scattering, occlusion), so
figures from it are a floor, not a claim; the bench proper renders with ``simulators.optics``.

World frame: substrate z = 0 (up is +z), laser plane y = 0, bead along y with its cross-section
z = h(x - centre). The cameras sit at (0, -/+ baseline/2, stand-off) looking at the origin, left camera x
along world x, so the stripe runs across the image and the epipolar lines run along it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from station.calibration.files import StereoCalibration
from station.geometry import FloatArray, PinholeCamera, StereoRig, invert, transform_points
from station.measure.bead import bead_metrics


@dataclass(frozen=True)
class SyntheticRigSpec:
    focal_px: float = 3300.0
    image_size_px: tuple[int, int] = (1280, 1024)
    stand_off_mm: float = 200.0
    baseline_mm: float = 120.0
    dist: tuple[float, float, float, float, float] = (-0.05, 0.08, 0.0003, -0.0002, 0.0)


def _look_at(centre_w: FloatArray, target_w: FloatArray) -> FloatArray:
    """world2cam for a camera at centre_w looking at target_w with its x axis as close to world x as can."""
    z = target_w - centre_w
    z /= np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.vstack([x, y, z])  # rows: camera axes in world
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ centre_w
    return out


def synthetic_rig(spec: SyntheticRigSpec | None = None) -> tuple[StereoRig, FloatArray]:
    """The rig and ``world2cam`` of its left camera."""
    sp = spec or SyntheticRigSpec()
    w, h = sp.image_size_px
    k = np.array([[sp.focal_px, 0.0, w / 2 - 0.5], [0.0, sp.focal_px, h / 2 - 0.5], [0.0, 0.0, 1.0]])
    half = sp.baseline_mm / 2
    w2l = _look_at(np.array([0.0, -half, sp.stand_off_mm]), np.zeros(3))
    w2r = _look_at(np.array([0.0, half, sp.stand_off_mm]), np.zeros(3))
    l2r = w2r @ invert(w2l)
    left = PinholeCamera(k, np.array(sp.dist), sp.image_size_px)
    right = PinholeCamera(
        k * [[1.002, 1, 1], [1, 0.999, 1], [1, 1, 1]], np.array(sp.dist) * 0.8, sp.image_size_px
    )
    return StereoRig(left, right, l2r[:3, :3], l2r[:3, 3]), w2l


def bead_profile_mm(u_mm: FloatArray, width_mm: float, height_mm: float, shape: str) -> FloatArray:
    """Bead height over the substrate at lateral offset u from the bead centre (0 outside the toes)."""
    x = np.clip(2.0 * np.abs(u_mm) / width_mm, 0.0, 1.0)
    if shape == "parabolic":
        prof = height_mm * (1.0 - x**2)
    elif shape == "elliptic":
        prof = height_mm * np.sqrt(1.0 - x**2)
    else:
        raise ValueError(f"shape must be 'parabolic' or 'elliptic', got {shape!r}")
    out: FloatArray = np.where(np.abs(u_mm) < width_mm / 2, prof, 0.0)
    return out


def profile_area_mm2(width_mm: float, height_mm: float, shape: str) -> float:
    return float(
        2.0 / 3.0 * width_mm * height_mm if shape == "parabolic" else np.pi / 4 * width_mm * height_mm
    )


@dataclass
class SyntheticPair:
    left: NDArray[np.uint8]
    right: NDArray[np.uint8]
    truth: dict[str, Any]
    stereo: StereoCalibration
    extra: dict[str, Any] = field(default_factory=dict)


def _splat(
    image: FloatArray, pts_px: FloatArray, weights: FloatArray, sigma_px: float, radius_px: int
) -> None:
    """Add a Gaussian blob of the given weight at every (sub-pixel) point, in place."""
    h, w = image.shape
    base = np.round(pts_px).astype(np.int64)
    offs = np.arange(-radius_px, radius_px + 1)
    dy, dx = (g.ravel() for g in np.meshgrid(offs, offs, indexing="ij"))
    xi = base[:, 0:1] + dx[None, :]
    yi = base[:, 1:2] + dy[None, :]
    d2 = (xi - pts_px[:, 0:1]) ** 2 + (yi - pts_px[:, 1:2]) ** 2
    val = weights[:, None] * np.exp(-0.5 * d2 / sigma_px**2)
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    flat = np.bincount((yi[ok] * w + xi[ok]), weights=val[ok], minlength=h * w)
    image += flat.reshape(h, w)


def render_synthetic(
    seed: int,
    *,
    width_mm: float = 6.0,
    height_mm: float = 1.5,
    shape: str = "parabolic",
    centre_mm: float = 0.0,
    bead_present: bool = True,
    stripe_sigma_px: float = 1.4,
    peak_grey: float = 170.0,
    background_grey: float = 12.0,
    noise_grey: float = 2.0,
    half_length_mm: float = 14.0,
    spec: SyntheticRigSpec | None = None,
) -> SyntheticPair:
    """Render one stereo pair of the scene; ``truth`` has the DESIGN.md 6 ground-truth keys."""
    rng = np.random.default_rng(seed)
    rig, w2l = synthetic_rig(spec)
    step = 0.004
    xw = np.arange(-half_length_mm, half_length_mm + step, step)
    zw = bead_profile_mm(xw - centre_mm, width_mm, height_mm, shape) if bead_present else np.zeros_like(xw)
    pts_w = np.column_stack([xw, np.zeros_like(xw), zw])
    pts_cam = transform_points(w2l, pts_w)
    images = []
    for px in rig.project(pts_cam):
        seg = np.linalg.norm(np.diff(px, axis=0), axis=1)
        ds = np.append(seg, seg[-1])
        acc = np.zeros((rig.left.image_size_px[1], rig.left.image_size_px[0]))
        # a line of Gaussian cross-section: weight per sample = its arc length / (sqrt(2 pi) sigma)
        _splat(acc, px, peak_grey * ds / (np.sqrt(2 * np.pi) * stripe_sigma_px), stripe_sigma_px, 4)
        img = background_grey + acc + rng.normal(0.0, noise_grey, acc.shape)
        images.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
    kp_w = np.array(
        [
            [centre_mm, 0.0, height_mm],
            [centre_mm - width_mm / 2, 0.0, 0.0],
            [centre_mm + width_mm / 2, 0.0, 0.0],
            [centre_mm - width_mm / 2, 0.0, 0.0],
            [centre_mm + width_mm / 2, 0.0, 0.0],
        ]
    )
    kp_cam = transform_points(w2l, kp_w)
    kl, kr = rig.project(kp_cam)
    metrics = bead_metrics(kp_cam)

    def bbox(k: FloatArray) -> list[float]:
        pad = 12.0
        return [
            float(k[:, 0].min() - pad),
            float(k[:, 1].min() - pad),
            float(k[:, 0].max() + pad),
            float(k[:, 1].max() + pad),
        ]

    truth: dict[str, Any] = {
        "glue": "synthetic",
        "image_size": list(rig.left.image_size_px),
        "bead_present": bool(bead_present),
        "bbox_left_px": bbox(kl) if bead_present else None,
        "bbox_right_px": bbox(kr) if bead_present else None,
        "keypoints_left_px": kl.tolist() if bead_present else None,
        "keypoints_right_px": kr.tolist() if bead_present else None,
        "keypoints_cam_mm": kp_cam.tolist() if bead_present else None,
        "width_mm": metrics.width_mm if bead_present else None,
        "height_mm": metrics.height_mm if bead_present else None,
        "area_mm2": profile_area_mm2(width_mm, height_mm, shape) if bead_present else None,
    }
    return SyntheticPair(images[0], images[1], truth, StereoCalibration(rig, 0.0))


# ------------------------------------------------------------------------------------- stand-in detector


@dataclass(frozen=True)
class TruthDetection:
    box_px: tuple[float, float, float, float]
    score: float
    keypoints_px: NDArray[np.float64] | None


class PerturbedTruthDetector:
    """Stands in for the cascade in tests and the bench: the true key points plus seeded Gaussian noise.

    ``prime(image, keypoints_px, box_px)`` registers the truth of an image before the pipeline sees it (keyed
    by a fingerprint of its content, so a converted copy still matches); an unprimed image gets no
    detection (a "no bead" image). The noise of a bead is a function of ``seed`` and the bead's true key
    points, like a trained network whose error belongs to the bead and barely moves with image noise; so
    re-renders of one bead get the same perturbation and the bench's repeatability measures the
    measurement, not the stand-in.
    """

    def __init__(self, sigma_px: float = 1.5, seed: int = 0, offset_px: Sequence[float] = (0.0, 0.0)) -> None:
        self.sigma_px = sigma_px
        self.seed = seed
        self.offset_px = np.asarray(offset_px, dtype=np.float64)
        self._truth: dict[bytes, tuple[FloatArray, tuple[float, float, float, float]]] = {}

    def prime(
        self, image: NDArray[np.uint8], keypoints_px: Any, box_px: Sequence[float] | None = None
    ) -> None:
        kp = np.asarray(keypoints_px, dtype=np.float64).reshape(5, 2)
        if box_px is None:
            pad = 12.0
            box = (kp[:, 0].min() - pad, kp[:, 1].min() - pad, kp[:, 0].max() + pad, kp[:, 1].max() + pad)
        else:
            box = (float(box_px[0]), float(box_px[1]), float(box_px[2]), float(box_px[3]))
        self._truth[self.fingerprint(image)] = (
            kp,
            (float(box[0]), float(box[1]), float(box[2]), float(box[3])),
        )

    @staticmethod
    def fingerprint(image: NDArray[np.uint8]) -> bytes:
        img = np.asarray(image)
        if img.ndim == 3:
            img = img[:, :, 0]
        return repr(img.shape).encode() + np.ascontiguousarray(img[::7, ::5]).tobytes()

    def detect(self, image: NDArray[np.uint8]) -> list[TruthDetection]:
        entry = self._truth.get(self.fingerprint(image))
        if entry is None:
            return []
        kp, box = entry
        key = [self.seed, *(int(v) for v in np.round(kp.ravel() * 10.0))]
        noise = np.random.default_rng([abs(k) for k in key]).normal(0.0, self.sigma_px, kp.shape)
        noisy = kp + self.offset_px + noise
        return [TruthDetection(box, 0.99, noisy)]
