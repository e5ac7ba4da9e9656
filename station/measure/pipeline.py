"""Stereo pair + stereo calibration -> one bead cross-section, with confidence, flags and stage timings.

Stages (each timed): the detector on the left and on the right image (the MTCNN cascade, or anything with
its ``detect`` interface); the paper's refinement of the 5 key-point pairs (refine.py); sub-pixel stripe
centres inside the detected regions (stripe.py); epipolar matching and triangulation of the stripe
(stripe.py); the section geometry: laser plane, substrate, toes, apex (toes.py); the metrics (bead.py).

``method`` picks how far the chain goes, so the bench can compare like with like:

- ``cascade``: triangulate the cascade's key points as they come (the ablation);
- ``refined``: the paper: cascade + section 3.3 refinement + triangulation;
- ``ours``: the paper's chain, then key points, width, height and area from the stripe's own geometry
  inside the detected region (falls back to ``refined`` where the stripe cannot carry it, with a flag).

"No bead" is a result (``detected`` False with a reason in ``flags``). An image that is not 8-bit, is empty,
or whose size differs from the calibration's is an ``InputError`` that says what was expected.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from station.errors import InputError
from station.geometry import FloatArray, PinholeCamera, StereoRig
from station.measure.bead import D, E, bead_centre_mm, bead_height_mm, bead_width_mm, cross_section_area_mm2
from station.measure.refine import RefineResult, RefineSettings, refine_keypoints
from station.measure.stereo_match import StripeCloud, ideal_rig, project_px, triangulate_stripes, undistort_px
from station.measure.stripe import StripeCurve, extract_centres, median_f64, stripe_axis, stripe_roi
from station.measure.toes import Section, ToeSettings, safe_analyse_section

METHODS = ("ours", "refined", "cascade")

# The right camera sees the bead at nearly the left camera's scale (same lens, similar depth): its stereo
# search scans only the pyramid levels whose P-Net window is within this factor of the left box's side.
STEREO_WINDOW_RATIO = 2.0

# The axes' closest-approach depth per rig pose (R, T bytes): a function of R and T alone.
_CONVERGENCE_MM: dict[tuple[bytes, bytes], float] = {}

# One rig object per distinct rig value: the stages key their per-rig work on the object (the distortion-free
# twin, stereo_match.ideal_rig, ~0.1 ms to build), and a bench brings a new, equal calibration every pair.
_RIGS: dict[tuple[Any, ...], StereoRig] = {}


class StereoCalibration(Protocol):
    """What the pipeline reads of a stereo calibration (station.calibration.files.StereoCalibration).

    A Protocol, because station.measure sits beside station.calibration in the layers and imports it not.
    """

    @property
    def rig(self) -> StereoRig: ...

    @property
    def rms_px(self) -> float: ...

    @property
    def image_size_px(self) -> tuple[int, int]: ...


class DetectionLike(Protocol):
    """What the pipeline reads from a detection (station.measure.mtcnn.Detection has exactly this)."""

    @property
    def box_px(self) -> tuple[float, float, float, float]: ...

    @property
    def score(self) -> float: ...

    @property
    def keypoints_px(self) -> NDArray[Any] | None: ...


class Detector(Protocol):
    """The coarse stage: ``Cascade.detect(image) -> list[Detection]``.

    A detector may also offer ``detect_in(image, region_px)`` (the cascade does): the same detection with
    the search restricted to a region. The pipeline then searches the right image only where the left box
    can appear (``PipelineSettings.stereo_search``). With ``detect_near(image, region_px, side_px)`` (the
    cascade has it) and ``PipelineSettings.stereo_near``, R-Net / O-Net alone are tried there first, on
    squares of the left box's size.
    """

    def detect(self, image_u8: NDArray[np.uint8]) -> Sequence[DetectionLike]: ...


@dataclass(frozen=True)
class PipelineSettings:
    method: str = "ours"
    refine: RefineSettings = field(default_factory=RefineSettings)
    toes: ToeSettings = field(default_factory=ToeSettings)
    roi_margin_along: float = 0.3  # the stripe ROI: the detected box widened along the stripe by this ...
    roi_margin_across: float = 0.15  # ... and across it by this fraction of its size, each side
    roi_min_along_px: float = 40.0  # at least this much substrate beside the box, each side
    # a side without substrate beside its toe: measured once more with the ROI this much wider each side
    roi_retry_along: float = 0.3
    # ... and across it by this slope times the along widening: the flank of a bead the box cut short may
    # rise on beyond the box's side (a 14.3 mm bead's stripe left a 186 x 32 px box's ROI 1 mm before its toe)
    roi_retry_drift: float = 0.5
    # a section reported as not measured for low confidence, whose ROI was not widened, is measured once
    # more with the wider ROI and reported if that one is confident enough (3 of the 10 such sections in
    # 2,100 bench and tuning sections, then 0.02-0.06 mm off; no other section changed)
    roi_low_confidence_retry: bool = True
    # a detection scoring less is not used; at the measurement cascade's O-Net threshold (0.4) or under it,
    # since the cascade has decided. At 0.5 a 2.8 mm blue bead found at 0.44 in the left image was measured
    # one-sided and rejected; 0 of 200 bead-free pairs were measured at 0.4 (two images had a detection)
    min_score: float = 0.4
    low_contrast_grey: float = 30.0  # median stripe contrast below this: "low_contrast"
    saturated_fraction: float = 0.25  # more stripe points than this saturated: "saturation"
    disagreement_px: float = 4.0  # median epipolar distance of the raw cascade pairs above this
    min_stripe_points: int = 15
    mono_agree_px: float = 0.7  # a single-camera (ray x laser plane) point must land this near a centre
    one_sided: bool = True  # "ours": a bead found in one image only is searched for in the other's band
    # below this a section is reported as not measured ("low_confidence"). Over 1,788 bench sections (6 seeds,
    # 13 December) the 7 under 0.05 included 4 read 2.5-9.7 mm off; the 8 at 0.05-0.1 were within 0.27 mm
    min_confidence: float = 0.05
    # a profile lower than this fraction of the detected bead's height (the refined cascade points') is not
    # that bead: the stripe in the boxes missed it (one trial in 560 on the bench read 0.6 mm for a 5.2 mm
    # bead; the next-lowest ratio was 0.93). Reported as not measured ("profile_below_detection").
    min_height_ratio: float = 0.5
    stereo_search: bool = True  # right image: search only the left box's epipolar band (whole image if none)
    # ... and first with R-Net / O-Net alone on squares of the left box's size at the stripe there (the
    # detector's ``detect_near``; the band search on a miss). With the 13 December models: MT 22.7 ->
    # 21.3 ms, misses 9 -> 8, every per-glue MAE within 2 % either way (300 sections, seed 20261213)
    stereo_near: bool = True

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")


@dataclass
class SectionResult:
    """One measured section. Key points A..E; pixels are distorted image pixels, mm the left camera frame."""

    detected: bool
    method: str
    width_mm: float | None = None
    height_mm: float | None = None
    area_mm2: float | None = None
    centre_mm: FloatArray | None = None
    keypoints_left_px: FloatArray | None = None
    keypoints_right_px: FloatArray | None = None
    keypoints_cam_mm: FloatArray | None = None
    confidence: float = 0.0
    flags: list[str] = field(default_factory=list)
    timing_ms: dict[str, float] = field(default_factory=dict)
    refine_iterations: int = 0
    refine_converged: bool = False
    profile_mm: FloatArray | None = None
    detections: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The ``station measure --json`` document."""

        def lst(a: FloatArray | None) -> Any:
            return None if a is None else np.asarray(a, dtype=float).tolist()

        return {
            "detected": self.detected,
            "method": self.method,
            "width_mm": self.width_mm,
            "height_mm": self.height_mm,
            "area_mm2": self.area_mm2,
            "centre_mm": lst(self.centre_mm),
            "keypoints_left_px": lst(self.keypoints_left_px),
            "keypoints_right_px": lst(self.keypoints_right_px),
            "keypoints_cam_mm": lst(self.keypoints_cam_mm),
            "confidence": self.confidence,
            "flags": list(self.flags),
            "timing_ms": dict(self.timing_ms),
            "refine": {"iterations": self.refine_iterations, "converged": self.refine_converged},
        }


# --------------------------------------------------------------------------------------------- inputs


def as_mono_u8(image: Any, name: str) -> NDArray[np.uint8]:
    """Validate one image: a non-empty 8-bit array, mono (H x W) or colour (H x W x 3, converted)."""
    arr = np.asarray(image) if image is not None else None
    if arr is None or arr.size == 0 or arr.ndim not in (2, 3):
        shape = None if arr is None else list(arr.shape)
        raise InputError(
            f"{name} image: expected a non-empty H x W 8-bit image, got shape {shape}",
            detail={"image": name, "shape": shape},
        )
    if arr.dtype != np.uint8:
        raise InputError(
            f"{name} image: expected 8-bit pixels (uint8), got {arr.dtype}",
            detail={"image": name, "dtype": str(arr.dtype)},
        )
    if arr.ndim == 3:
        if arr.shape[2] == 1:
            arr = arr[:, :, 0]
        elif arr.shape[2] in (3, 4):
            import cv2

            arr = cv2.cvtColor(arr, cv2.COLOR_BGR2GRAY if arr.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        else:
            raise InputError(
                f"{name} image: expected 1 or 3 channels, got {arr.shape[2]}",
                detail={"image": name, "shape": list(arr.shape)},
            )
    return np.ascontiguousarray(arr)


def check_size(image: NDArray[np.uint8], calibration: StereoCalibration, name: str) -> None:
    w, h = calibration.image_size_px
    if image.shape[:2] != (h, w):
        raise InputError(
            f"{name} image is {image.shape[1]} x {image.shape[0]} px but the stereo calibration is for "
            f"{w} x {h} px (wrong camera, binning or a truncated frame?)",
            detail={"image": name, "got_wh": [image.shape[1], image.shape[0]], "expected_wh": [w, h]},
        )


# ------------------------------------------------------------------------------------------- helpers


def _shared_rig(rig: StereoRig) -> StereoRig:
    """The first rig seen with exactly this rig's values (cameras' K, distortion and image size, R, T; bit
    for bit), so equal calibrations share the stages' per-rig caches; the rig itself for subclasses, whose
    fields this key would not cover."""
    cams = (rig.left, rig.right)
    if type(rig) is not StereoRig or any(type(c) is not PinholeCamera for c in cams):
        return rig
    key = (
        *((c.K.tobytes(), c.dist.tobytes(), c.image_size_px) for c in cams),
        rig.R.tobytes(),
        rig.T.tobytes(),
    )
    hit = _RIGS.get(key)
    if hit is None:
        if len(_RIGS) >= 16:
            _RIGS.clear()
        hit = _RIGS[key] = rig
    return hit


def _median_nan(values: FloatArray) -> float:
    """``float(np.median(values))`` (NaN if any value is NaN) by one partition (a few values per pair)."""
    return math.nan if bool(np.isnan(values).any()) else median_f64(values)


def _best(dets: Sequence[DetectionLike], min_score: float) -> DetectionLike | None:
    """The highest-scoring detection; framed by O-Net's regressed box where the cascade reports one.

    Why: a box drawn around the key points (the cascade's ``keypoint_box_margin_px``) is the better bead
    box, but it is only as wide as the key points are right; the regressed box is an independent estimate
    that reaches further, and the stripe ROI and the stereo search are sized from it.
    """
    good = [d for d in dets if float(d.score) >= min_score]
    if not good:
        return None
    best = max(good, key=lambda d: float(d.score))
    regressed = getattr(best, "regressed_box_px", None)
    return best if regressed is None else _Box(regressed, float(best.score), best.keypoints_px)


def _fresh(result: SectionResult) -> SectionResult:
    """A copy of a result so far (detections, refinement) to finish one way; the stage times stay shared."""
    return replace(result, flags=list(result.flags), detections=dict(result.detections))


def _roi_trouble(section: Section) -> int:
    """What a wider ROI may cure: each side without substrate beside its toe (1), no bead in the profile (3:
    a section with a bead is better whatever its sides show)."""
    unseen = sum(f.endswith("_substrate_not_visible") for f in section.flags)
    return unseen + (3 if "no_bead_in_profile" in section.flags else 0)


def _orientation(kp: FloatArray | None, box: tuple[float, float, float, float]) -> str:
    if kp is not None and np.all(np.isfinite(kp)):
        return stripe_axis(kp[E] - kp[D])
    return "columns" if (box[2] - box[0]) >= (box[3] - box[1]) else "rows"


@dataclass(frozen=True)
class _Box:
    """A stand-in detection: a search box without key points (the one-sided fallback)."""

    box_px: tuple[float, float, float, float]
    score: float
    keypoints_px: NDArray[Any] | None


class _Clock:
    def __init__(self) -> None:
        self.timing_ms: dict[str, float] = {}
        self._t0 = time.perf_counter()
        self._last = self._t0

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.timing_ms[name] = self.timing_ms.get(name, 0.0) + 1e3 * (now - self._last)
        self._last = now

    def total(self) -> None:
        self.timing_ms["total"] = 1e3 * (time.perf_counter() - self._t0)


def _metrics(
    kp_mm: FloatArray, profile_mm: FloatArray | None
) -> tuple[float, float, float | None, FloatArray]:
    width = bead_width_mm(kp_mm)
    height = bead_height_mm(kp_mm)
    area = None
    if profile_mm is not None and len(profile_mm) >= 3:
        try:
            area = cross_section_area_mm2(kp_mm, profile_mm)
        except ValueError:
            area = None
    return width, height, area, bead_centre_mm(kp_mm)


# ------------------------------------------------------------------------------------------ the pipeline


class BeadMeasurer:
    """Measures stereo pairs against one calibration with one detector; build once, call per pair."""

    def __init__(
        self,
        calibration: StereoCalibration,
        detector: Detector,
        settings: PipelineSettings | None = None,
    ) -> None:
        self.calibration = calibration
        self.rig: StereoRig = _shared_rig(calibration.rig)
        self.detector = detector
        self.settings = settings or PipelineSettings()
        self._convergence_cache_mm: float | None = None

    def measure(self, left_image: Any, right_image: Any) -> SectionResult:
        cfg = self.settings
        left = as_mono_u8(left_image, "left")
        right = as_mono_u8(right_image, "right")
        check_size(left, self.calibration, "left")
        check_size(right, self.calibration, "right")
        with np.errstate(all="ignore"):
            try:
                return self._measure(left, right)
            except (np.linalg.LinAlgError, FloatingPointError, cv2.error) as exc:
                # A numerically degenerate frame (noise, a few collinear centres), or one OpenCV refuses
                # (over a thousand run ends in one ROI once passed a size limit): a result, not a traceback.
                failed = SectionResult(detected=False, method=cfg.method, flags=["measurement_failed"])
                failed.detections = {"error": f"{type(exc).__name__}: {exc}"}
                return failed

    def _measure(self, left: NDArray[np.uint8], right: NDArray[np.uint8]) -> SectionResult:
        cfg = self.settings
        clock = _Clock()
        det_l = _best(self.detector.detect(left), cfg.min_score)
        clock.lap("detect_left")
        det_r = self._detect_right(right, det_l)
        clock.lap("detect_right")
        result = SectionResult(detected=False, method=cfg.method, timing_ms=clock.timing_ms)
        one_sided: list[str] = []
        if (det_l is None) != (det_r is None) and cfg.method == "ours" and cfg.one_sided:
            # The bead was found in one image only: look for the stripe in the other image where the found
            # box can appear there (its epipolar band over the working depth range).
            found, side_missing = (det_l, "right") if det_r is None else (det_r, "left")
            assert found is not None
            box = self.transfer_box(found.box_px, "left" if side_missing == "right" else "right")
            if box is not None:
                stand_in = _Box(box, 0.5 * float(found.score), None)
                det_l, det_r = (det_l, stand_in) if side_missing == "right" else (stand_in, det_r)
                one_sided = [f"no_detection_{side_missing}", "one_side_detected"]
        if det_l is None or det_r is None:
            result.flags += [
                f"no_detection_{side}" for side, d in (("left", det_l), ("right", det_r)) if d is None
            ]
            clock.total()
            return result
        result.detections = {
            "left": {"box_px": list(det_l.box_px), "score": float(det_l.score)},
            "right": {"box_px": list(det_r.box_px), "score": float(det_r.score)},
        }
        kp_l0 = None if det_l.keypoints_px is None else np.asarray(det_l.keypoints_px, float).reshape(5, 2)
        kp_r0 = None if det_r.keypoints_px is None else np.asarray(det_r.keypoints_px, float).reshape(5, 2)
        axis_l = _orientation(kp_l0 if kp_l0 is not None else kp_r0, det_l.box_px)
        axis_r = _orientation(kp_r0 if kp_r0 is not None else kp_l0, det_r.box_px)
        flags: list[str] = list(one_sided)
        score = min(float(det_l.score), float(det_r.score))

        # --- the paper: refine the key points, triangulate them
        kp_paper_mm: FloatArray | None = None
        ref: RefineResult | None = None
        if kp_l0 is not None and kp_r0 is not None:
            if cfg.method == "cascade":
                raw_disagreement = float(np.median(self.rig.epipolar_distance(kp_l0, kp_r0)))
                kp_paper_mm = self.rig.triangulate(kp_l0, kp_r0)
                pix_l, pix_r = kp_l0, kp_r0
            else:
                ref = refine_keypoints(
                    left,
                    right,
                    self.rig,
                    kp_l0,
                    kp_r0,
                    rms_px=self.calibration.rms_px,
                    settings=cfg.refine,
                    axis_left=axis_l,
                    axis_right=axis_r,
                )
                assert ref.left_und_px is not None and ref.right_und_px is not None
                assert ref.initial_epipolar_px is not None
                raw_disagreement = _median_nan(ref.initial_epipolar_px[:, 1])
                kp_paper_mm = ideal_rig(self.rig).triangulate(ref.left_und_px, ref.right_und_px)
                pix_l, pix_r = ref.left_px, ref.right_px
                result.refine_iterations, result.refine_converged = ref.iterations, ref.converged
                if not bool(np.all(ref.on_stripe)):
                    flags.append("keypoint_off_stripe")
            if raw_disagreement > cfg.disagreement_px:
                flags.append("lr_disagreement")
        elif not one_sided:
            flags.append("no_keypoints_from_detector")
        clock.lap("refine")

        if cfg.method in ("cascade", "refined"):
            if kp_paper_mm is None:
                result.flags = flags
                clock.total()
                return result
            return self._finish(result, kp_paper_mm, pix_l, pix_r, None, flags, score, clock, 1.0)

        # --- ours: the stripe inside the detected regions
        def profile(
            along: float, drift: float
        ) -> tuple[StripeCurve, StripeCurve, StripeCloud, Section | None]:
            boxes = (det_l.box_px, det_r.box_px)
            return self._profile(left, right, boxes, (axis_l, axis_r), kp_paper_mm, (along, drift), clock)

        first = profile(cfg.roi_margin_along, 0.0)
        wider = None
        widened = False
        if first[3] is not None and cfg.roi_retry_along > 0 and _roi_trouble(first[3]):
            # A side without substrate next to its toe: a box short of the bead (one cascade box in ~700 came
            # 57 px short and put a toe 0.9 mm inside) cuts the stripe there; or no bead in the profile,
            # where a box framing a crown only (O-Net's box 8 px too low on a 10.5 mm bead) held nothing
            # but the crown's flat stripe. Once, with a wider ROI; kept if it sees more.
            wider = profile(cfg.roi_margin_along + cfg.roi_retry_along, cfg.roi_retry_drift)
            if wider[3] is not None and _roi_trouble(wider[3]) < _roi_trouble(first[3]):
                first, widened = wider, True
        # the paper's refined points (their pixels exist where their points do), for the fallback and checks
        paper = (kp_paper_mm, *((pix_l, pix_r) if kp_paper_mm is not None else (None, None)), score)
        out = self._ours(_fresh(result), first, [*flags, *(["roi_widened"] if widened else [])], paper, clock)
        if (
            not out.detected
            and "low_confidence" in out.flags
            and not widened
            and cfg.roi_low_confidence_retry
            and cfg.roi_retry_along > 0
        ):
            # A section too little agrees on to report: once more with the wider ROI, kept only if that one
            # is reported. A box ending short of a long dim flank leaves the toe on the flank, near the ROI's
            # end, with a substrate side that is still "visible" (a black 11.0 mm bead read 9.31 mm at
            # confidence 0.03; with the wider ROI 11.03 mm at 0.15).
            if wider is None:  # (the retry above may have made it already, and not kept it)
                wider = profile(cfg.roi_margin_along + cfg.roi_retry_along, cfg.roi_retry_drift)
            if wider[3] is not None:
                alt = self._ours(_fresh(result), wider, [*flags, "roi_widened"], paper, clock)
                if alt.detected:
                    return alt
        return out

    def _ours(
        self,
        result: SectionResult,
        found: tuple[StripeCurve, StripeCurve, StripeCloud, Section | None],
        flags: list[str],
        paper: tuple[FloatArray | None, FloatArray | None, FloatArray | None, float],
        clock: _Clock,
    ) -> SectionResult:
        """``ours`` from the stripe inside the detected regions (``found``: the two curves, their cloud and
        the section); ``paper``: the paper's refined points (mm, left px, right px) and the detection score,
        for the fallback and the checks."""
        cfg = self.settings
        curve_l, curve_r, cloud, section = found
        kp_paper_mm, pix_l, pix_r, score = paper
        # each a median or mean over the centres: taken once, for the flags and the quality
        contrast = min(curve_l.median_contrast, curve_r.median_contrast)
        flags += self._stripe_flags(curve_l, curve_r, contrast)
        unreliable = section is not None and any(
            f.endswith(("_toe_not_found", "_toe_in_unseeded_gap")) for f in section.flags
        )
        if section is None or unreliable or not np.all(np.isfinite(section.keypoints_mm)):
            if section is not None:
                flags += section.flags
            if min(len(curve_l), len(curve_r)) < cfg.min_stripe_points:
                flags.append("no_stripe")
            if kp_paper_mm is None or "no_bead_in_profile" in flags or "no_stripe" in flags:
                result.flags = flags
                clock.total()
                return result
            flags.append("fallback_refined")
            # the fallback is the cascade pair's refined points; where the two images' points disagree it
            # has nothing to stand on (2 of 2 such sections in 900 + 270 on the bench were 0.4-2.5 mm off),
            # nor where a refined point found no stripe under it (an 11.7 x 5.9 mm black bead whose crown
            # the stripe did not show read 1.06 mm high): reported as not measured, its values kept under
            # detections["rejected"]
            trust = 0.0 if {"lr_disagreement", "keypoint_off_stripe"} & set(flags) else 1.0
            assert pix_l is not None and pix_r is not None
            return self._finish(result, kp_paper_mm, pix_l, pix_r, None, flags, 0.5 * score, clock, trust)
        flags += section.flags
        flags += self._coverage_flags(cloud)
        kp_mm = section.keypoints_mm
        px_l, px_r = project_px(self.rig, kp_mm)
        quality = self._quality(section, cloud, contrast)
        if kp_paper_mm is not None and self._below_detection(kp_mm, kp_paper_mm):
            flags.append("profile_below_detection")
            quality = 0.0  # reported as not measured, its values kept under detections["rejected"]
        return self._finish(result, kp_mm, px_l, px_r, section, flags, score, clock, quality)

    # ---------------------------------------------------------------------------------------- pieces

    def _detect_right(self, right: NDArray[np.uint8], det_l: DetectionLike | None) -> DetectionLike | None:
        """The right image's best detection: first where the left box can appear (its epipolar band over the
        working depths, ``transfer_box``), then, if nothing is found there, in the whole image.

        The bead seen on the left can only be imaged in that band, so the narrowed search finds it at a
        fraction of the cost; searching the rest of the image only on a miss keeps every right detection
        the whole-image search would have made for a pair whose left side was missed or wrong. With
        ``stereo_near``, R-Net / O-Net on squares of the left box's size where the stripe crosses the band
        (``detect_near``) come first, the band search only on their miss.
        """
        cfg = self.settings
        detect_in = getattr(self.detector, "detect_in", None)
        detect_near = getattr(self.detector, "detect_near", None) if cfg.stereo_near else None
        if cfg.stereo_search and det_l is not None and (detect_in is not None or detect_near is not None):
            region = self.transfer_box(det_l.box_px, "left")
            if region is not None:
                x1, y1, x2, y2 = det_l.box_px
                side_px = max(x2 - x1, y2 - y1) + 1.0  # the cascade's squared box
                if detect_near is not None:
                    found = _best(detect_near(right, region, side_px), cfg.min_score)
                    if found is not None:
                        return found
                if detect_in is not None:
                    window_px = (side_px / STEREO_WINDOW_RATIO, side_px * STEREO_WINDOW_RATIO)
                    found = _best(detect_in(right, region, window_px), cfg.min_score)
                    if found is not None:
                        return found
        return _best(self.detector.detect(right), cfg.min_score)

    def _stripe_flags(self, curve_l: StripeCurve, curve_r: StripeCurve, contrast: float) -> list[str]:
        """``contrast``: the lower of the two curves' median contrasts."""
        cfg = self.settings
        flags = []
        if 0 < contrast < cfg.low_contrast_grey:
            flags.append("low_contrast")
        if max(curve_l.saturated_fraction, curve_r.saturated_fraction) > cfg.saturated_fraction:
            flags.append("saturation")
        return flags

    def transfer_box(
        self, box_px: tuple[float, float, float, float], from_side: str
    ) -> tuple[float, float, float, float] | None:
        """Where a box of one image can appear in the other: its corners' rays over the working depths
        (0.85 to 1.2 times the depth where the optical axes pass closest), projected; clipped to the image.
        The pipeline's stereo search region; public for the cascade bench, which times that search."""
        rig = self.rig
        src, dst = rig.camera(from_side), rig.camera("right" if from_side == "left" else "left")
        x1, y1, x2, y2 = (float(v) for v in box_px)
        corners = np.array([[x1, y1], [x2, y1], [x1, y2], [x2, y2], [(x1 + x2) / 2, (y1 + y2) / 2]])
        und = undistort_px(src, corners)
        k = src.K
        yn = (und[:, 1] - k[1, 2]) / k[1, 1]
        rays = np.column_stack([(und[:, 0] - k[0, 2] - k[0, 1] * yn) / k[0, 0], yn, np.ones(len(und))])
        depth = self._convergence_mm()
        pts = np.concatenate([rays * (f * depth) for f in (0.85, 1.0, 1.2)])  # rays with z = 1
        if from_side == "right":  # source frame is the right camera: back to the left camera frame
            pts = (pts - rig.T) @ rig.R
        pl, pr = project_px(rig, pts)
        proj = pr if from_side == "left" else pl
        proj = proj[np.all(np.isfinite(proj), axis=1)]
        if len(proj) == 0:
            return None
        w, h = dst.image_size_px
        bx1, by1 = max(0.0, float(proj[:, 0].min())), max(0.0, float(proj[:, 1].min()))
        bx2, by2 = min(w - 1.0, float(proj[:, 0].max())), min(h - 1.0, float(proj[:, 1].max()))
        return (bx1, by1, bx2, by2) if bx2 > bx1 + 4 and by2 > by1 + 4 else None

    def _convergence_mm(self) -> float:
        """Depth (left camera z) where the two optical axes pass closest: the rig's working distance
        (computed once per measurer, and once per rig pose: a bench brings a new calibration object, with
        the same R and T, with every pair)."""
        cached = self._convergence_cache_mm
        if cached is None:
            rig = self.rig
            key = (rig.R.tobytes(), rig.T.tobytes())
            cached = _CONVERGENCE_MM.get(key)
            if cached is None:
                cached = self._axes_closest_mm()
                if len(_CONVERGENCE_MM) >= 16:
                    _CONVERGENCE_MM.clear()
                _CONVERGENCE_MM[key] = cached
            self._convergence_cache_mm = cached
        return cached

    def _axes_closest_mm(self) -> float:
        rig = self.rig
        c_r = -rig.R.T @ rig.T  # right camera centre in the left frame
        a, b = np.array([0.0, 0.0, 1.0]), rig.R.T @ np.array([0.0, 0.0, 1.0])
        # closest points of the lines t a and c_r + u b
        m = np.array([[a @ a, -(a @ b)], [a @ b, -(b @ b)]])
        try:
            t, _ = np.linalg.solve(m, np.array([a @ c_r, b @ c_r]))
        except np.linalg.LinAlgError:
            return 200.0
        return float(t) if 20.0 < t < 5000.0 else 200.0

    def _below_detection(self, kp_mm: FloatArray, kp_detected_mm: FloatArray) -> bool:
        """Is the profile's bead far lower than the detected one (``min_height_ratio``)?"""
        try:
            detected = bead_height_mm(kp_detected_mm)
            measured = bead_height_mm(kp_mm)
        except ValueError:
            return False
        return bool(detected > 0.0 and measured < self.settings.min_height_ratio * detected)

    def _profile(
        self,
        left: NDArray[np.uint8],
        right: NDArray[np.uint8],
        boxes: tuple[tuple[float, float, float, float], tuple[float, float, float, float]],
        axes: tuple[str, str],
        kp_paper_mm: FloatArray | None,
        widening: tuple[float, float],
        clock: _Clock,
    ) -> tuple[StripeCurve, StripeCurve, StripeCloud, Section | None]:
        """Stripe centres in both ROIs (the left and right boxes widened by ``widening`` = (along, drift), see
        :func:`_roi`), the stereo cloud and the section found in it (None: too few points)."""
        cfg = self.settings
        (box_l, box_r), (axis_l, axis_r), (along, drift) = boxes, axes, widening
        margins = (along, cfg.roi_margin_across, cfg.roi_min_along_px)
        curve_l = extract_centres(left, stripe_roi(box_l, axis_l, *margins, drift), axis=axis_l)
        curve_r = extract_centres(right, stripe_roi(box_r, axis_r, *margins, drift), axis=axis_r)
        clock.lap("stripe")
        cloud = triangulate_stripes(
            self.rig, curve_l, curve_r, plane_tol_mm=cfg.toes.plane_tol_mm, mono_agree_px=cfg.mono_agree_px
        )
        clock.lap("match")
        section = None
        if len(cloud.points_mm) >= cfg.min_stripe_points:
            toe_cfg = replace(cfg.toes, blur_mm=self._blur_mm(cloud, curve_l, curve_r))
            section = safe_analyse_section(
                cloud.points_mm,
                initial_keypoints_mm=kp_paper_mm,
                settings=toe_cfg,
                from_left=cloud.from_left,  # a gap toe from each camera's own sub-pixel stripe end
                run_end_mm=cloud.run_end_mm,
            )
        clock.lap("section")
        return curve_l, curve_r, cloud, section

    def _blur_mm(self, cloud: StripeCloud, curve_l: StripeCurve, curve_r: StripeCurve) -> float:
        """The image blur (stripe sigma and the ridge detector's smoothing) as a length in the section."""
        sigma_px = float(np.sqrt(2.0) * max(curve_l.sigma_px, curve_r.sigma_px))
        depth_mm = median_f64(cloud.points_mm[:, 2])
        focal_px = float(0.5 * (self.rig.left.K[0, 0] + self.rig.left.K[1, 1]))
        return sigma_px * depth_mm / focal_px

    @staticmethod
    def _coverage_flags(cloud: StripeCloud) -> list[str]:
        flags = []
        if cloud.coverage_left < 0.6:
            flags.append("left_stripe_unmatched")
        if cloud.coverage_right < 0.6:
            flags.append("right_stripe_unmatched")
        return flags

    @staticmethod
    def _quality(section: Section, cloud: StripeCloud, median_contrast: float) -> float:
        """In [0, 1]: how much of the stripe was matched, how well it fits one laser plane and a substrate
        (``median_contrast``: the lower of the two curves')."""
        coverage = min(1.0, 0.5 * (cloud.coverage_left + cloud.coverage_right) / 0.8)
        plane = float(np.exp(-section.plane_rms_mm / 0.03))
        noise = float(np.exp(-section.noise_mm / 0.03))
        contrast = min(1.0, median_contrast / 40.0)
        return float(coverage * plane * noise * (0.5 + 0.5 * contrast) * section.inlier_fraction)

    def _finish(
        self,
        result: SectionResult,
        kp_mm: FloatArray,
        pix_l: FloatArray,
        pix_r: FloatArray,
        section: Section | None,
        flags: list[str],
        score: float,
        clock: _Clock,
        quality: float,
    ) -> SectionResult:
        profile = None if section is None else section.profile_mm
        try:
            width, height, area, centre = _metrics(kp_mm, profile)
        except ValueError:
            result.flags = [*flags, "degenerate_keypoints"]
            clock.total()
            return result
        clock.lap("metrics")
        serious = {
            "apex_unseen",
            "one_side_detected",
            "left_stripe_unmatched",
            "right_stripe_unmatched",
            "lr_disagreement",
            "left_toe_not_found",
            "right_toe_not_found",
            "keypoint_off_stripe",
            "left_substrate_not_visible",
            "right_substrate_not_visible",
            "fallback_refined",
        }
        penalty = 0.6 ** len(serious.intersection(flags)) * (0.8 if "low_contrast" in flags else 1.0)
        result.detected = True
        result.width_mm, result.height_mm, result.area_mm2 = width, height, area
        result.centre_mm = centre
        result.keypoints_cam_mm = kp_mm
        result.keypoints_left_px, result.keypoints_right_px = pix_l, pix_r
        result.profile_mm = profile
        result.flags = sorted(set(flags))
        result.confidence = min(max(float(score * quality * penalty), 0.0), 1.0)  # NaN stays NaN, as np.clip
        if result.confidence < self.settings.min_confidence:
            # Too little agrees (one image, unmatched stripe, an unseen apex...): a section measured from
            # that is more likely wrong than right, so it is reported as not measured, with its reasons.
            result.detections["rejected"] = {
                "width_mm": width,
                "height_mm": height,
                "confidence": result.confidence,
            }
            result.detected = False
            result.width_mm = result.height_mm = result.area_mm2 = None
            result.centre_mm = result.keypoints_cam_mm = result.profile_mm = None
            result.keypoints_left_px = result.keypoints_right_px = None
            result.flags = sorted({*result.flags, "low_confidence"})
        clock.total()
        return result


def measure_pair(
    left_image: Any,
    right_image: Any,
    calibration: StereoCalibration,
    detector: Detector,
    settings: PipelineSettings | None = None,
) -> SectionResult:
    """One-shot form of :class:`BeadMeasurer`."""
    return BeadMeasurer(calibration, detector, settings).measure(left_image, right_image)
