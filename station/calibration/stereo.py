"""Stereo calibration by Zhang's method, the recipe of docs/calibration.md 3.3.

Mono ``calibrateCamera`` per camera (5-coefficient model), then ``stereoCalibrate`` with the intrinsics
fixed, optionally a joint refinement from there, then a rectification check (vertical disparity of the
corners after ``stereoRectify``). The result carries per-view and per-corner residuals, views flagged by
name, and the acceptance verdict of docs 3.2.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from station.calibration.boards import BoardSpec, BoardView, detect_board, view_residuals
from station.calibration.files import StereoCalibration
from station.errors import CalibrationError, InputError
from station.geometry import FloatArray, PinholeCamera, StereoRig, make_transform

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
MIN_VIEWS = 3  # Zhang needs at least 3 views of a plane; use many more
RECOMMENDED_VIEWS = 10

# docs/calibration.md 3.2: (pass, warn-at) limits
MONO_RMS_PX = (0.25, 0.4)
STEREO_RMS_PX = (0.3, 0.5)
RECTIFIED_DY_RMS_PX = 0.2
RECTIFIED_DY_MAX_PX = 1.0
VIEW_FLAG_FACTOR = 2.0  # per-view RMS above 2x the median flags the view


@dataclass(frozen=True)
class ImagePair:
    name: str
    left: Path
    right: Path


def find_pairs(images_dir: str | Path) -> tuple[list[ImagePair], list[str]]:
    """Pair images by name: ``left01.jpg``/``right01.jpg``, ``000001_left.png``/``000001_right.png``,
    ``left/07.png``/``right/07.png`` and the like. Returns the pairs and the unpaired file names."""
    root = Path(images_dir)
    if not root.is_dir():
        raise InputError(f"{root}: expected a folder of stereo images", detail={"images": str(root)})
    sides: dict[str, dict[str, Path]] = {"left": {}, "right": {}}
    names = []
    for p in sorted(root.rglob("*")):
        if not p.is_file() or p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        rel = p.relative_to(root).as_posix()
        names.append(rel)
        for side in ("left", "right"):
            if re.search(side, rel, re.IGNORECASE):
                key = re.sub(side, "{}", rel, count=1, flags=re.IGNORECASE)
                sides[side][key.lower()] = p
    pairs = []
    for key in sorted(set(sides["left"]) & set(sides["right"])):
        stem = Path(key.replace("{}", "")).stem.strip("_-. ") or key
        pairs.append(ImagePair(stem, sides["left"][key], sides["right"][key]))
    used = {str(p.left) for p in pairs} | {str(p.right) for p in pairs}
    unpaired = [n for n in names if str(root / n) not in used]
    return pairs, unpaired


def read_gray(path: Path) -> np.ndarray[Any, np.dtype[np.uint8]]:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(f"{path}: not a readable image", detail={"image": str(path)})
    return np.asarray(img, dtype=np.uint8)


@dataclass(frozen=True)
class PairViews:
    name: str
    left: BoardView | None
    right: BoardView | None


def detect_pairs(pairs: Sequence[ImagePair], board: BoardSpec) -> tuple[list[PairViews], tuple[int, int]]:
    """Detect the board in every image; all images must share one size."""
    out = []
    size: tuple[int, int] | None = None
    for pair in pairs:
        views = []
        for path in (pair.left, pair.right):
            img = read_gray(path)
            s = (img.shape[1], img.shape[0])
            if size is None:
                size = s
            elif s != size:
                raise InputError(
                    f"{path}: image size {s[0]}x{s[1]} differs from the first image's {size[0]}x{size[1]}",
                    detail={"image": str(path)},
                )
            views.append(detect_board(img, board, pair.name))
        out.append(PairViews(pair.name, views[0], views[1]))
    if size is None:
        raise InputError("no stereo image pairs found (expected names like left01.png / right01.png)")
    return out, size


# ----------------------------------------------------------------------------------------------- results


@dataclass
class Check:
    value: float
    pass_limit: float
    warn_limit: float | None = None

    @property
    def status(self) -> str:
        if self.value <= self.pass_limit:
            return "pass"
        if self.warn_limit is not None and self.value <= self.warn_limit:
            return "warn"
        return "fail"

    def to_dict(self) -> dict[str, Any]:
        return {"value": self.value, "pass": self.pass_limit, "warn": self.warn_limit, "status": self.status}


def overall_status(checks: dict[str, Check]) -> str:
    states = {c.status for c in checks.values()}
    return "fail" if "fail" in states else "warn" if "warn" in states else "pass"


@dataclass
class StereoResult:
    rig: StereoRig
    rms_px: float
    mono_rms_px: tuple[float, float]
    per_view_rms_px: dict[str, tuple[float, float]]
    rectified_dy_rms_px: float
    rectified_dy_max_px: float
    views_used: list[str]
    views_rejected: dict[str, str]
    flagged_views: list[str]
    worst_corners: list[dict[str, Any]]
    board: BoardSpec
    checks: dict[str, Check] = field(default_factory=dict)
    refined: bool = False

    @property
    def status(self) -> str:
        return overall_status(self.checks)

    def calibration(self, source: str = "") -> StereoCalibration:
        prov = {
            "method": "zhang: calibrateCamera x2, stereoCalibrate(FIX_INTRINSIC)"
            + (", joint refinement" if self.refined else ""),
            "board": self.board.describe(),
            "views": self.views_used,
            "source": source,
            "opencv": cv2.__version__,
            "rectified_dy_rms_px": self.rectified_dy_rms_px,
            "status": self.status,
        }
        return StereoCalibration(self.rig, self.rms_px, prov)

    def to_dict(self) -> dict[str, Any]:
        rig = self.rig
        return {
            "rms_px": self.rms_px,
            "left": {"K": rig.left.K, "dist": rig.left.dist, "rms_px": self.mono_rms_px[0]},
            "right": {"K": rig.right.K, "dist": rig.right.dist, "rms_px": self.mono_rms_px[1]},
            "R": rig.R,
            "T": rig.T,
            "baseline_mm": rig.baseline_mm,
            "image_size": list(rig.left.image_size_px),
            "per_view_rms_px": {k: list(v) for k, v in self.per_view_rms_px.items()},
            "rectified_dy_rms_px": self.rectified_dy_rms_px,
            "rectified_dy_max_px": self.rectified_dy_max_px,
            "views_used": self.views_used,
            "views_rejected": self.views_rejected,
            "flagged_views": self.flagged_views,
            "worst_corners": self.worst_corners,
            "board": self.board.describe(),
            "joint_refinement": self.refined,
            "checks": {k: c.to_dict() for k, c in self.checks.items()},
            "status": self.status,
        }


# ---------------------------------------------------------------------------------------------- solving


def _mono(
    views: list[BoardView], board: BoardSpec, size: tuple[int, int]
) -> tuple[float, FloatArray, FloatArray]:
    obj = [v.object_points(board).astype(np.float32) for v in views]
    img = [v.corners_px.astype(np.float32).reshape(-1, 1, 2) for v in views]
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, size, None, None)
    return float(rms), np.asarray(K, dtype=np.float64), np.asarray(dist, dtype=np.float64).ravel()[:5]


def _common(left: BoardView, right: BoardView) -> tuple[BoardView, BoardView]:
    """Restrict both views to the corner ids seen in both (ChArUco views may be partial)."""
    common = np.intersect1d(left.ids, right.ids)
    if len(common) == len(left.ids) == len(right.ids):
        return left, right

    def keep(v: BoardView) -> BoardView:
        mask = np.isin(v.ids, common)
        return BoardView(
            v.name,
            v.image_size_px,
            v.corners_px[mask],
            v.ids[mask],
            v.subpix_half_window_px,
            v.min_square_px,
            v.meta,
        )

    return keep(left), keep(right)


def _rectified_dy(rig: StereoRig, pairs: list[tuple[BoardView, BoardView]]) -> FloatArray:
    """Disparity across the rectified epipolar lines for every corner seen in both images (px).

    For a side-by-side rig that is y_left - y_right; a rig with its baseline along the image y axis (the
    simulated head) is rectified vertically, and then it is x_left - x_right.
    """
    cl, cr = rig.left, rig.right
    size = cl.image_size_px
    r1, r2, p1, p2, *_ = cv2.stereoRectify(
        cl.K, cl.dist, cr.K, cr.dist, size, rig.R, rig.T.reshape(3, 1), alpha=0
    )
    across = 0 if abs(float(p2[1, 3])) > abs(float(p2[0, 3])) else 1  # the axis without disparity
    dys = []
    for lv, rv in pairs:
        ul = cv2.undistortPoints(lv.corners_px.reshape(-1, 1, 2), cl.K, cl.dist, R=r1, P=p1).reshape(-1, 2)
        ur = cv2.undistortPoints(rv.corners_px.reshape(-1, 1, 2), cr.K, cr.dist, R=r2, P=p2).reshape(-1, 2)
        dys.append(ul[:, across] - ur[:, across])
    return np.concatenate(dys)


def calibrate_stereo(
    detections: Sequence[PairViews],
    board: BoardSpec,
    image_size_px: tuple[int, int],
    *,
    joint_refinement: bool = False,
    min_views: int = MIN_VIEWS,
) -> StereoResult:
    """Calibrate the rig from per-pair board detections (see ``detect_pairs``)."""
    rejected: dict[str, str] = {}
    pairs: list[tuple[BoardView, BoardView]] = []
    for d in detections:
        if d.left is None or d.right is None:
            missing = [s for s, v in (("left", d.left), ("right", d.right)) if v is None]
            rejected[d.name] = f"board not found in the {' and '.join(missing)} image"
            continue
        lv, rv = _common(d.left, d.right)
        if len(lv.ids) < 6:
            rejected[d.name] = f"only {len(lv.ids)} corners seen in both images (need 6)"
            continue
        pairs.append((lv, rv))
    if len(pairs) < min_views:
        raise CalibrationError(
            f"too few usable stereo views: {len(pairs)} of {len(detections)} (need at least {min_views}, "
            f"{RECOMMENDED_VIEWS}+ recommended); capture more pairs with the whole board in both images"
            + (f"; rejected: {rejected}" if rejected else ""),
            detail={"usable": len(pairs), "rejected": rejected},
        )
    left_views = [d.left for d in detections if d.left is not None]
    right_views = [d.right for d in detections if d.right is not None]
    rms_l, K_l, d_l = _mono(left_views, board, image_size_px)
    rms_r, K_r, d_r = _mono(right_views, board, image_size_px)

    obj = [lv.object_points(board).astype(np.float32) for lv, _ in pairs]
    img_l = [lv.corners_px.astype(np.float32).reshape(-1, 1, 2) for lv, _ in pairs]
    img_r = [rv.corners_px.astype(np.float32).reshape(-1, 1, 2) for _, rv in pairs]
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-9)

    def stereo(flags: int, K1: FloatArray, D1: FloatArray, K2: FloatArray, D2: FloatArray) -> tuple[Any, ...]:
        out = cv2.stereoCalibrateExtended(
            obj,
            img_l,
            img_r,
            K1.copy(),
            D1.copy(),
            K2.copy(),
            D2.copy(),
            image_size_px,
            np.eye(3),
            np.zeros((3, 1)),
            flags=flags,
            criteria=criteria,
        )
        return tuple(out)

    rms, K_l2, d_l2, K_r2, d_r2, R, T, _, _, rvecs, tvecs, per_view = stereo(
        cv2.CALIB_FIX_INTRINSIC, K_l, d_l, K_r, d_r
    )
    if joint_refinement:
        rms, K_l2, d_l2, K_r2, d_r2, R, T, _, _, rvecs, tvecs, per_view = stereo(
            cv2.CALIB_USE_INTRINSIC_GUESS, K_l2, d_l2, K_r2, d_r2
        )
    left = PinholeCamera(np.asarray(K_l2), np.asarray(d_l2).ravel()[:5], image_size_px)
    right = PinholeCamera(np.asarray(K_r2), np.asarray(d_r2).ravel()[:5], image_size_px)
    rig = StereoRig(left, right, np.asarray(R, dtype=np.float64), np.asarray(T, dtype=np.float64).ravel())

    names = [lv.name for lv, _ in pairs]
    pv = np.asarray(per_view, dtype=np.float64).reshape(-1, 2)
    per_view_rms = {n: (float(a), float(b)) for n, (a, b) in zip(names, pv, strict=True)}
    combined = np.sqrt(0.5 * (pv[:, 0] ** 2 + pv[:, 1] ** 2))
    median = float(np.median(combined))
    flagged = [n for n, c in zip(names, combined, strict=True) if c > VIEW_FLAG_FACTOR * median]

    worst: list[dict[str, Any]] = []
    cam2cam_r = rig.cam2cam_r
    for (lv, rv), rvec, tvec in zip(pairs, rvecs, tvecs, strict=True):
        b2c = make_transform(np.asarray(rvec).ravel(), np.asarray(tvec).ravel())
        for side, view, cam, pose in (("left", lv, left, b2c), ("right", rv, right, cam2cam_r @ b2c)):
            for w in view_residuals(view, board, cam.K, cam.dist, pose).worst(2):
                worst.append({**w, "side": side})
    worst = sorted(worst, key=lambda w: -float(w["error_px"]))[:8]

    dy = _rectified_dy(rig, pairs)
    dy_rms = float(np.sqrt(np.mean(dy**2)))
    dy_max = float(np.max(np.abs(dy)))
    checks = {
        "mono_rms_left_px": Check(rms_l, *MONO_RMS_PX),
        "mono_rms_right_px": Check(rms_r, *MONO_RMS_PX),
        "stereo_rms_px": Check(float(rms), *STEREO_RMS_PX),
        "rectified_dy_rms_px": Check(dy_rms, RECTIFIED_DY_RMS_PX),
        "rectified_dy_max_px": Check(dy_max, RECTIFIED_DY_MAX_PX),
    }
    return StereoResult(
        rig=rig,
        rms_px=float(rms),
        mono_rms_px=(rms_l, rms_r),
        per_view_rms_px=per_view_rms,
        rectified_dy_rms_px=dy_rms,
        rectified_dy_max_px=dy_max,
        views_used=names,
        views_rejected=rejected,
        flagged_views=flagged,
        worst_corners=worst,
        board=board,
        checks=checks,
        refined=joint_refinement,
    )


def error_vs_truth(estimate: StereoRig, truth: StereoRig) -> dict[str, Any]:
    """How far a calibrated rig is from the true one (simulation): focal lengths in %, principal points
    in px, baseline in mm, left-to-right rotation in deg."""
    out: dict[str, Any] = {}
    for side in ("left", "right"):
        e, t = estimate.camera(side), truth.camera(side)
        out[side] = {
            "fx_pct": 100.0 * (e.K[0, 0] / t.K[0, 0] - 1.0),
            "fy_pct": 100.0 * (e.K[1, 1] / t.K[1, 1] - 1.0),
            "principal_point_px": float(np.hypot(e.K[0, 2] - t.K[0, 2], e.K[1, 2] - t.K[1, 2])),
        }
    out["baseline_mm"] = estimate.baseline_mm - truth.baseline_mm
    out["T_mm"] = float(np.linalg.norm(estimate.T - truth.T))
    rel = estimate.R @ truth.R.T
    out["R_deg"] = float(np.degrees(np.arccos(np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0))))
    return out


def calibrate_stereo_dir(
    images_dir: str | Path, board: BoardSpec, *, joint_refinement: bool = False
) -> StereoResult:
    """Find the pairs in a folder, detect the board and calibrate."""
    pairs, _ = find_pairs(images_dir)
    if not pairs:
        raise InputError(
            f"{images_dir}: no stereo pairs found; expected names like left01.png / right01.png",
            detail={"images": str(images_dir)},
        )
    detections, size = detect_pairs(pairs, board)
    return calibrate_stereo(detections, board, size, joint_refinement=joint_refinement)
