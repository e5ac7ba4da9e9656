"""Full-stripe reconstruction in the manner of Mao et al.: the baseline the paper's cascade is meant to beat.

No detector: the sub-pixel stripe centre is taken on every column of both whole images (grey centroid of
the thresholded profile, the classic line-laser method), every left centre is matched to the right stripe
along its epipolar line (and the other way round), the matched pairs are triangulated into a 3D profile of
the whole stripe, and the bead and its key points are found in that profile by the same section analysis
as ``ours`` (toes.py), seeded by nothing. The comparison with ``ours`` therefore isolates what the cascade
buys: a small region to process (time) and a bead location that clutter cannot mislead.
"""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from station.measure.bead import bead_centre_mm, bead_height_mm, bead_width_mm, cross_section_area_mm2
from station.measure.pipeline import SectionResult, StereoCalibration, as_mono_u8, check_size
from station.measure.stereo_match import triangulate_stripes
from station.measure.stripe import SATURATION_LEVEL, StripeCurve, empty_curve
from station.measure.toes import ToeSettings, safe_analyse_section


def column_centroids(
    image: NDArray[np.uint8],
    *,
    min_contrast_grey: float = 8.0,
    threshold_fraction: float = 0.3,
    half_window_px: int = 6,
) -> StripeCurve:
    """Grey-centroid stripe centre in every column of the whole image (one centre per column at most).

    Each column is averaged with its neighbours (3 columns), its brightest pixel found, and the centroid of
    the pixels above ``threshold_fraction`` of the peak over the column median taken within
    ``half_window_px`` of it.
    """
    if image.ndim != 2 or image.size == 0:
        return empty_curve("columns")
    raw = image.astype(np.float32)
    along = cv2.blur(raw, (3, 1), borderType=cv2.BORDER_REPLICATE)
    n_rows, n_cols = along.shape
    cols = np.arange(n_cols)
    peak_row = np.argmax(along, axis=0)
    background = np.median(along[::4], axis=0)  # every 4th row: the stripe is a few rows of a thousand
    peak = along[peak_row, cols]
    contrast = peak - background
    offsets = np.arange(-half_window_px, half_window_px + 1)
    rows = np.clip(peak_row[None, :] + offsets[:, None], 0, n_rows - 1)
    window = along[rows, cols[None, :]]
    weights = np.clip(window - (background + threshold_fraction * contrast)[None, :], 0.0, None)
    total = weights.sum(axis=0)
    valid = (contrast >= min_contrast_grey) & (total > 0)
    valid &= (peak_row >= half_window_px) & (peak_row < n_rows - half_window_px)
    centre = (weights * rows).sum(axis=0) / np.where(total > 0, total, 1.0)
    idx = np.nonzero(valid)[0]
    pts = np.column_stack([idx, centre[idx]]).astype(np.float64)
    sat = raw[peak_row[idx], idx] >= SATURATION_LEVEL
    normals = np.tile([0.0, 1.0], (len(idx), 1))
    low, mid = np.percentile(raw[::8, ::8], [15.87, 50.0])
    noise = float(mid - low) + 0.5
    return StripeCurve(pts, contrast[idx].astype(np.float64), sat, normals, "columns", noise, 1.5)


def measure_full_stripe(
    left_image: Any, right_image: Any, calibration: StereoCalibration, settings: ToeSettings | None = None
) -> SectionResult:
    """The Mao et al. style baseline for one stereo pair."""
    left = as_mono_u8(left_image, "left")
    right = as_mono_u8(right_image, "right")
    check_size(left, calibration, "left")
    check_size(right, calibration, "right")
    t0 = time.perf_counter()
    timing: dict[str, float] = {}
    curve_l = column_centroids(left)
    curve_r = column_centroids(right)
    t1 = time.perf_counter()
    timing["stripe"] = 1e3 * (t1 - t0)
    result = SectionResult(detected=False, method="full-stripe", timing_ms=timing)
    cloud = triangulate_stripes(calibration.rig, curve_l, curve_r)
    t2 = time.perf_counter()
    timing["match"] = 1e3 * (t2 - t1)
    section = safe_analyse_section(cloud.points_mm, settings=settings) if len(cloud.points_mm) >= 12 else None
    timing["section"] = 1e3 * (time.perf_counter() - t2)
    if section is None or not np.all(np.isfinite(section.keypoints_mm)):
        result.flags = (section.flags or ["no_bead_in_profile"]) if section is not None else ["no_stripe"]
        timing["total"] = 1e3 * (time.perf_counter() - t0)
        return result
    kp = section.keypoints_mm
    result.detected = True
    result.keypoints_cam_mm = kp
    result.keypoints_left_px, result.keypoints_right_px = calibration.rig.project(kp)
    result.width_mm = bead_width_mm(kp)
    result.height_mm = bead_height_mm(kp)
    try:
        result.area_mm2 = cross_section_area_mm2(kp, section.profile_mm)
    except ValueError:
        result.area_mm2 = None
    result.centre_mm = bead_centre_mm(kp)
    result.profile_mm = section.profile_mm
    result.flags = sorted(set(section.flags))
    result.confidence = float(section.inlier_fraction)
    timing["total"] = 1e3 * (time.perf_counter() - t0)
    return result
