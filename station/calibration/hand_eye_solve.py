"""Offline eye-in-hand solve: ``cam2tcp`` from robot poses and board poses, checked and reported.

Four OpenCV solvers (Tsai, Park, Horaud, Daniilidis) run on the same data; the result is the one whose
board-in-base picture is most consistent, among the methods that agree with the consensus (Daniilidis
occasionally fails badly, docs/calibration.md 2.2). Reported: per-pose board-in-base residuals (mm,
deg), AX = XB residuals, the chain reprojection error (px), a leave-one-out spread; poses above 3x the
median residual are dropped and the solve runs once more; an optional joint refinement minimises the
corner reprojection error over all views. Acceptance values are those of docs/calibration.md 5.

Conventions: ``tcp2base`` (the UR pose), ``board2cam`` (PnP), result ``cam2tcp`` (OpenCV's
``cam2gripper``); ``tcp2base @ cam2tcp @ board2cam == board2base`` for every pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from station.calibration.boards import BoardSpec, BoardView, solve_board_pose
from station.calibration.stereo import Check, overall_status
from station.errors import CalibrationError
from station.geometry import (
    FloatArray,
    StereoRig,
    invert,
    make_transform,
    rotation_angle_rad,
    transform_points,
)

METHODS: dict[str, int] = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
AGREEMENT_METHODS = ("park", "horaud", "tsai")  # the gate of docs 5 (Shah is not in calibrateHandEye)
MIN_POSES = 4
MIN_POSES_AFTER_DROP = 5
OUTLIER_FACTOR = 3.0
OUTLIER_FLOOR_MM = 0.3  # residuals below these never count as outliers, whatever the median
OUTLIER_FLOOR_DEG = 0.03
CONSENSUS_GATE_MM = 5.0  # a method further than this from the consensus is not a candidate
CONSENSUS_GATE_DEG = 0.5
DEG_TO_MM_WEIGHT = 10.0  # 0.1 deg of board-in-base rotation scores like 1 mm (consistency score)

# docs/calibration.md 5: pass / warn limits
METHOD_SPREAD_MM = 0.5
METHOD_SPREAD_DEG = 0.05
BOARD_IN_BASE_RMS_MM = (1.0, 2.0)
BOARD_IN_BASE_MAX_DEG = (0.2, 0.5)
CHAIN_REPROJECTION_RMS_PX = (1.0, 3.0)
MIN_RELATIVE_ROTATION_DEG = 10.0
MIN_AXIS_SCATTER = 0.05
DEGENERATE_ROTATION_DEG = 2.0  # a motion set whose largest rotation is below this is pure translation


@dataclass(frozen=True)
class HandEyeSample:
    """One pose: the robot's ``tcp2base`` and the board seen by the left (and right) camera."""

    name: str
    tcp2base: FloatArray
    board2cam: FloatArray
    left: BoardView
    right: BoardView | None = None


def _r_deg(m: FloatArray) -> float:
    return float(np.degrees(rotation_angle_rad(m[:3, :3])))


def transform_error(a: FloatArray, b: FloatArray) -> tuple[float, float]:
    """(translation mm, rotation deg) between two transforms."""
    d = invert(a) @ b
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), _r_deg(d)


# ---------------------------------------------------------------------------------------- board poses


def board_pose_stereo(
    left: BoardView, right: BoardView | None, rig: StereoRig, board: BoardSpec
) -> FloatArray:
    """``board2cam`` (left camera) from PnP on the left view, refined on both views with the rig fixed."""
    b2c = solve_board_pose(left, board, rig.left.K, rig.left.dist)
    if right is None:
        return b2c
    obj_l, obj_r = left.object_points(board), right.object_points(board)
    c2r = rig.cam2cam_r

    def residuals(x: FloatArray) -> FloatArray:
        m = make_transform(x[:3], x[3:])
        el = rig.left.project(transform_points(m, obj_l)) - left.corners_px
        er = rig.right.project(transform_points(c2r @ m, obj_r)) - right.corners_px
        return np.concatenate([el.ravel(), er.ravel()])

    x0 = np.concatenate([Rotation.from_matrix(b2c[:3, :3]).as_rotvec(), b2c[:3, 3]])
    sol = least_squares(residuals, x0, method="lm", x_scale="jac")
    return make_transform(sol.x[:3], sol.x[3:])


# -------------------------------------------------------------------------------------- motion checks


@dataclass(frozen=True)
class MotionDiversity:
    """How well a pose set excites the hand-eye problem (docs 1.6 step 3)."""

    max_relative_rotation_deg: float
    min_consecutive_rotation_deg: float  # between poses taken one after the other
    min_pair_rotation_deg: float  # the closest two poses (near-duplicates add nothing)
    axis_scatter_eigenvalues: tuple[float, float, float]  # of the unit relative-rotation axes, ascending

    @property
    def axis_scatter_min(self) -> float:
        return self.axis_scatter_eigenvalues[0]

    def to_dict(self) -> dict[str, Any]:
        return {
            "max_relative_rotation_deg": self.max_relative_rotation_deg,
            "min_consecutive_rotation_deg": self.min_consecutive_rotation_deg,
            "min_pair_rotation_deg": self.min_pair_rotation_deg,
            "axis_scatter_eigenvalues": list(self.axis_scatter_eigenvalues),
        }


def motion_diversity(rotations: Sequence[FloatArray]) -> MotionDiversity:
    """Pairwise relative rotations of the poses (in the given order): their size and the spread of their
    axes (the eigenvalues of the scatter matrix of the unit axes, kinhec's ``axis_scatter``)."""
    rots = Rotation.from_matrix(np.stack([np.asarray(r)[:3, :3] for r in rotations]))
    n = len(rots)
    angles = np.zeros((n, n))
    axes = []
    for i in range(n):
        rv = (rots[i].inv() * rots).as_rotvec()
        a = np.linalg.norm(rv, axis=1)
        angles[i] = np.degrees(a)
        for j in range(i + 1, n):
            if angles[i, j] >= 1.0:
                axes.append(rv[j] / a[j])
    if axes:
        ax = np.asarray(axes)
        eig = np.sort(np.linalg.eigvalsh(ax.T @ ax / len(ax)))
    else:
        eig = np.zeros(3)
    consecutive = [angles[i, i + 1] for i in range(n - 1)]
    off = angles + np.diag(np.full(n, np.inf))
    return MotionDiversity(
        float(angles.max()),
        float(min(consecutive)) if consecutive else 0.0,
        float(off.min()) if n > 1 else 0.0,
        (float(eig[0]), float(eig[1]), float(eig[2])),
    )


def check_motion(diversity: MotionDiversity, count: int) -> None:
    """Refuse a pose set that cannot determine ``cam2tcp``, saying what to change."""
    if count < MIN_POSES:
        raise CalibrationError(
            f"too few usable poses: {count} (need at least {MIN_POSES}, 15-20 recommended)",
            detail={"poses": count},
        )
    if diversity.max_relative_rotation_deg < DEGENERATE_ROTATION_DEG:
        raise CalibrationError(
            "degenerate pose set: the poses differ by translations only (largest relative rotation "
            f"{diversity.max_relative_rotation_deg:.2f} deg); tilt the camera 10-35 deg around the board",
            detail=diversity.to_dict(),
        )
    if diversity.max_relative_rotation_deg < MIN_RELATIVE_ROTATION_DEG:
        raise CalibrationError(
            "degenerate pose set: the rotations are too small (largest relative rotation "
            f"{diversity.max_relative_rotation_deg:.1f} deg, need >= {MIN_RELATIVE_ROTATION_DEG:g}); "
            "tilt the camera 10-35 deg around the board in several directions",
            detail=diversity.to_dict(),
        )
    if diversity.axis_scatter_eigenvalues[1] < 1e-3:
        raise CalibrationError(
            "degenerate pose set: every relative rotation is about one axis; rotate about at least two "
            "non-parallel axes (tilt in several directions and roll about the optical axis)",
            detail=diversity.to_dict(),
        )


# ------------------------------------------------------------------------------------------ residuals


@dataclass
class Residuals:
    """Everything that says how well one ``cam2tcp`` explains the samples."""

    names: list[str]
    board2base: FloatArray
    per_pose_mm: FloatArray
    per_pose_deg: FloatArray
    axxb_mm_rms: float
    axxb_deg_rms: float
    chain_px_per_pose: FloatArray
    chain_px_rms: float

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.per_pose_mm**2)))

    @property
    def max_deg(self) -> float:
        return float(np.max(self.per_pose_deg))

    @property
    def score(self) -> float:
        return self.rms_mm + DEG_TO_MM_WEIGHT * float(np.sqrt(np.mean(self.per_pose_deg**2)))

    def to_dict(self) -> dict[str, Any]:
        return {
            "board_in_base_rms_mm": self.rms_mm,
            "board_in_base_max_mm": float(np.max(self.per_pose_mm)),
            "board_in_base_max_deg": self.max_deg,
            "per_pose": [
                {"pose": n, "mm": float(a), "deg": float(b), "chain_px": float(c)}
                for n, a, b, c in zip(
                    self.names, self.per_pose_mm, self.per_pose_deg, self.chain_px_per_pose, strict=True
                )
            ],
            "axxb_rms_mm": self.axxb_mm_rms,
            "axxb_rms_deg": self.axxb_deg_rms,
            "chain_reprojection_rms_px": self.chain_px_rms,
        }


def mean_transform(ms: Sequence[FloatArray]) -> FloatArray:
    stack = np.stack(ms)
    return make_transform(
        Rotation.from_matrix(stack[:, :3, :3]).mean().as_matrix(), stack[:, :3, 3].mean(axis=0)
    )


def residuals(
    cam2tcp: FloatArray, samples: Sequence[HandEyeSample], board: BoardSpec, rig: StereoRig
) -> Residuals:
    b2b = [s.tcp2base @ cam2tcp @ s.board2cam for s in samples]
    mean = mean_transform(b2b)
    corners = board.object_points()
    ref = transform_points(mean, corners)
    mm = np.array([np.sqrt(np.mean(np.sum((transform_points(m, corners) - ref) ** 2, axis=1))) for m in b2b])
    deg = np.array([_r_deg(invert(mean) @ m) for m in b2b])
    t_err, r_err = [], []
    for i in range(len(samples)):
        for j in range(i + 1, len(samples)):
            a = invert(samples[j].tcp2base) @ samples[i].tcp2base
            b = samples[j].board2cam @ invert(samples[i].board2cam)
            e = invert(a @ cam2tcp) @ (cam2tcp @ b)
            t_err.append(float(np.linalg.norm(e[:3, 3])))
            r_err.append(_r_deg(e))
    chain = []
    sq_sum, count = 0.0, 0
    for s in samples:
        b2c = invert(s.tcp2base @ cam2tcp) @ mean
        sq = 0.0
        n = 0
        for view, cam, pose in ((s.left, rig.left, b2c), (s.right, rig.right, rig.cam2cam_r @ b2c)):
            if view is None:
                continue
            e = cam.project(transform_points(pose, view.object_points(board))) - view.corners_px
            sq += float(np.sum(e**2))
            n += len(e)
        chain.append(np.sqrt(sq / n))
        sq_sum += sq
        count += n
    return Residuals(
        names=[s.name for s in samples],
        board2base=mean,
        per_pose_mm=mm,
        per_pose_deg=deg,
        axxb_mm_rms=float(np.sqrt(np.mean(np.square(t_err)))) if t_err else 0.0,
        axxb_deg_rms=float(np.sqrt(np.mean(np.square(r_err)))) if r_err else 0.0,
        chain_px_per_pose=np.asarray(chain),
        chain_px_rms=float(np.sqrt(sq_sum / count)),
    )


# -------------------------------------------------------------------------------------------- solving


def solve_method(samples: Sequence[HandEyeSample], method: str) -> FloatArray:
    """One OpenCV solver on the samples; its failure becomes a ``CalibrationError``."""
    r_g = [s.tcp2base[:3, :3] for s in samples]
    t_g = [s.tcp2base[:3, 3].reshape(3, 1) for s in samples]
    r_t = [s.board2cam[:3, :3] for s in samples]
    t_t = [s.board2cam[:3, 3].reshape(3, 1) for s in samples]
    try:
        r, t = cv2.calibrateHandEye(r_g, t_g, r_t, t_t, method=METHODS[method])
    except cv2.error as exc:
        raise CalibrationError(
            f"hand-eye solver {method} failed: {exc.err}", detail={"method": method}
        ) from exc
    out = make_transform(np.asarray(r, dtype=np.float64), np.asarray(t, dtype=np.float64).ravel())
    if not np.all(np.isfinite(out)):
        raise CalibrationError(
            f"hand-eye solver {method} returned a non-finite result", detail={"method": method}
        )
    return out


@dataclass
class MethodResult:
    method: str
    cam2tcp: FloatArray | None
    residuals: Residuals | None = None
    error: str | None = None
    consensus_mm: float = float("nan")
    consensus_deg: float = float("nan")


def _consensus(results: dict[str, MethodResult]) -> FloatArray:
    """The candidate with the smallest summed distance to the others (a medoid: robust to one failure)."""
    ok = [r.cam2tcp for r in results.values() if r.cam2tcp is not None]
    scores = [
        sum(transform_error(a, b)[0] + DEG_TO_MM_WEIGHT * transform_error(a, b)[1] for b in ok) for a in ok
    ]
    return ok[int(np.argmin(scores))]


def solve_all(
    samples: Sequence[HandEyeSample],
    board: BoardSpec,
    rig: StereoRig,
    methods: Sequence[str] = tuple(METHODS),
) -> tuple[str, dict[str, MethodResult]]:
    """Run every method; choose the most consistent one among those that agree with the consensus."""
    results: dict[str, MethodResult] = {}
    for m in methods:
        try:
            x = solve_method(samples, m)
            results[m] = MethodResult(m, x, residuals(x, samples, board, rig))
        except CalibrationError as exc:
            results[m] = MethodResult(m, None, error=exc.message)
    if not any(r.cam2tcp is not None for r in results.values()):
        raise CalibrationError(
            "every hand-eye solver failed: " + "; ".join(f"{k}: {r.error}" for k, r in results.items()),
            detail={"methods": {k: r.error for k, r in results.items()}},
        )
    consensus = _consensus(results)
    candidates = []
    for r in results.values():
        if r.cam2tcp is None or r.residuals is None:
            continue
        r.consensus_mm, r.consensus_deg = transform_error(consensus, r.cam2tcp)
        if r.consensus_mm <= CONSENSUS_GATE_MM and r.consensus_deg <= CONSENSUS_GATE_DEG:
            candidates.append(r)
    chosen = min(candidates, key=lambda r: r.residuals.score if r.residuals else np.inf)
    return chosen.method, results


def method_spread(results: dict[str, MethodResult]) -> tuple[float, float]:
    """Largest pairwise disagreement (mm, deg) among Park, Horaud and Tsai."""
    xs = [results[m].cam2tcp for m in AGREEMENT_METHODS if m in results and results[m].cam2tcp is not None]
    mm, deg = 0.0, 0.0
    for i, a in enumerate(xs):
        for b in xs[i + 1 :]:
            assert a is not None and b is not None
            t, r = transform_error(a, b)
            mm, deg = max(mm, t), max(deg, r)
    return mm, deg


def refine_reprojection(
    cam2tcp: FloatArray,
    board2base: FloatArray,
    samples: Sequence[HandEyeSample],
    board: BoardSpec,
    rig: StereoRig,
) -> tuple[FloatArray, FloatArray]:
    """Joint refinement of ``cam2tcp`` and ``board2base`` on the corner reprojection error of every view
    (left and right, rig fixed), with the robot poses taken as measured (docs 1.6 step 7)."""
    views = []
    for s in samples:
        views.append((s.tcp2base, s.left, rig.left, np.eye(4)))
        if s.right is not None:
            views.append((s.tcp2base, s.right, rig.right, rig.cam2cam_r))
    objs = [v.object_points(board) for _, v, _, _ in views]

    def unpack(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        return make_transform(x[:3], x[3:6]), make_transform(x[6:9], x[9:12])

    def res(x: FloatArray) -> FloatArray:
        x_c2t, b2base = unpack(x)
        out = []
        for (t2b, view, cam, c2side), obj in zip(views, objs, strict=True):
            b2side = c2side @ invert(t2b @ x_c2t) @ b2base
            out.append((cam.project(transform_points(b2side, obj)) - view.corners_px).ravel())
        return np.concatenate(out)

    def pack(a: FloatArray) -> FloatArray:
        return np.concatenate([Rotation.from_matrix(a[:3, :3]).as_rotvec(), a[:3, 3]])

    x0 = np.concatenate([pack(cam2tcp), pack(board2base)])
    sol = least_squares(res, x0, method="trf", x_scale="jac", loss="soft_l1", f_scale=1.0, max_nfev=200)
    return unpack(sol.x)


# --------------------------------------------------------------------------------------------- report


@dataclass
class HandEyeResult:
    cam2tcp: FloatArray
    method: str
    residuals: Residuals
    methods: dict[str, MethodResult]
    diversity: MotionDiversity
    dropped: dict[str, str]
    loo_mm: FloatArray
    loo_deg: FloatArray
    spread_mm: float
    spread_deg: float
    refined: bool
    checks: dict[str, Check] = field(default_factory=dict)
    truth_cam2tcp: FloatArray | None = None

    @property
    def status(self) -> str:
        return overall_status(self.checks)

    def error_vs_truth(self) -> tuple[float, float] | None:
        return None if self.truth_cam2tcp is None else transform_error(self.truth_cam2tcp, self.cam2tcp)

    def method_errors_vs_truth(self) -> dict[str, dict[str, float]]:
        if self.truth_cam2tcp is None:
            return {}
        out = {}
        for k, r in self.methods.items():
            if r.cam2tcp is not None:
                mm, deg = transform_error(self.truth_cam2tcp, r.cam2tcp)
                out[k] = {"mm": mm, "deg": deg}
        return out

    def residual_summary(self) -> dict[str, Any]:
        """The numbers the hand-eye file keeps (flat, mm and deg)."""
        r = self.residuals
        return {
            "board_in_base_rms_mm": r.rms_mm,
            "board_in_base_max_deg": r.max_deg,
            "axxb_rms_mm": r.axxb_mm_rms,
            "axxb_rms_deg": r.axxb_deg_rms,
            "chain_reprojection_rms_px": r.chain_px_rms,
            "leave_one_out_max_mm": float(np.max(self.loo_mm)) if len(self.loo_mm) else 0.0,
            "leave_one_out_max_deg": float(np.max(self.loo_deg)) if len(self.loo_deg) else 0.0,
            "method_spread_mm": self.spread_mm,
            "method_spread_deg": self.spread_deg,
            "poses_used": len(r.names),
            "poses_dropped": len(self.dropped),
        }

    def to_dict(self) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "cam2tcp": self.cam2tcp,
            "method": self.method,
            "refined": self.refined,
            "status": self.status,
            "checks": {k: c.to_dict() for k, c in self.checks.items()},
            "residuals": self.residuals.to_dict(),
            "methods": {
                k: {
                    "cam2tcp": r.cam2tcp,
                    "error": r.error,
                    "board_in_base_rms_mm": None if r.residuals is None else r.residuals.rms_mm,
                    "board_in_base_max_deg": None if r.residuals is None else r.residuals.max_deg,
                    "from_consensus_mm": None if r.cam2tcp is None else r.consensus_mm,
                    "from_consensus_deg": None if r.cam2tcp is None else r.consensus_deg,
                }
                for k, r in self.methods.items()
            },
            "method_spread_mm": self.spread_mm,
            "method_spread_deg": self.spread_deg,
            "leave_one_out": {
                "max_mm": float(np.max(self.loo_mm)) if len(self.loo_mm) else 0.0,
                "max_deg": float(np.max(self.loo_deg)) if len(self.loo_deg) else 0.0,
                "per_pose_mm": self.loo_mm,
                "per_pose_deg": self.loo_deg,
            },
            "motion": self.diversity.to_dict(),
            "dropped_poses": self.dropped,
            "poses_used": self.residuals.names,
        }
        err = self.error_vs_truth()
        if err is not None:
            doc["error_vs_truth_mm"], doc["error_vs_truth_deg"] = err
            doc["methods_vs_truth"] = self.method_errors_vs_truth()
        for k, v in list(doc["methods"].items()):
            if v["cam2tcp"] is None:
                doc["methods"][k] = {kk: vv for kk, vv in v.items() if vv is not None}
        return doc


def _outliers(res: Residuals) -> dict[str, str]:
    mm_lim = max(OUTLIER_FACTOR * float(np.median(res.per_pose_mm)), OUTLIER_FLOOR_MM)
    deg_lim = max(OUTLIER_FACTOR * float(np.median(res.per_pose_deg)), OUTLIER_FLOOR_DEG)
    out = {}
    for n, mm, deg in zip(res.names, res.per_pose_mm, res.per_pose_deg, strict=True):
        if mm > mm_lim or deg > deg_lim:
            out[n] = f"board-in-base residual {mm:.3f} mm / {deg:.4f} deg over 3x the median"
    return out


def solve_hand_eye(
    samples: Sequence[HandEyeSample],
    board: BoardSpec,
    rig: StereoRig,
    *,
    refine: bool = False,
    drop_outliers: bool = True,
    truth_cam2tcp: FloatArray | None = None,
) -> HandEyeResult:
    """The whole offline solve: motion check, four solvers, outlier drop and one re-solve, optional joint
    refinement, leave-one-out, acceptance."""
    samples = list(samples)
    diversity = motion_diversity([s.tcp2base for s in samples])
    check_motion(diversity, len(samples))
    method, results = solve_all(samples, board, rig)
    chosen = results[method]
    assert chosen.residuals is not None
    dropped: dict[str, str] = {}
    if drop_outliers:
        dropped = _outliers(chosen.residuals)
        if dropped and len(samples) - len(dropped) >= MIN_POSES_AFTER_DROP:
            samples = [s for s in samples if s.name not in dropped]
            diversity = motion_diversity([s.tcp2base for s in samples])
            check_motion(diversity, len(samples))
            method, results = solve_all(samples, board, rig)
        else:
            dropped = {}
    x_linear = results[method].cam2tcp
    assert x_linear is not None
    x = x_linear
    res = residuals(x, samples, board, rig)
    if refine:
        x, _ = refine_reprojection(x, res.board2base, samples, board, rig)
        res = residuals(x, samples, board, rig)
    # leave-one-out on the chosen linear method: how much one pose moves X
    loo_mm, loo_deg = [], []
    if len(samples) > MIN_POSES:
        for i in range(len(samples)):
            try:
                xi = solve_method(samples[:i] + samples[i + 1 :], method)
            except CalibrationError:
                continue
            t, r = transform_error(x_linear, xi)
            loo_mm.append(t)
            loo_deg.append(r)
    spread_mm, spread_deg = method_spread(results)
    checks = {
        "method_spread_mm": AtMost(spread_mm, METHOD_SPREAD_MM),
        "method_spread_deg": AtMost(spread_deg, METHOD_SPREAD_DEG),
        "board_in_base_rms_mm": Check(res.rms_mm, *BOARD_IN_BASE_RMS_MM),
        "board_in_base_max_deg": Check(res.max_deg, *BOARD_IN_BASE_MAX_DEG),
        "chain_reprojection_rms_px": Check(res.chain_px_rms, *CHAIN_REPROJECTION_RMS_PX),
        # "at least" gates, checked as negated values against negated limits
        "min_consecutive_rotation_deg": _at_least(
            diversity.min_consecutive_rotation_deg, MIN_RELATIVE_ROTATION_DEG
        ),
        "axis_scatter_min": _at_least(diversity.axis_scatter_min, MIN_AXIS_SCATTER),
    }
    return HandEyeResult(
        cam2tcp=x,
        method=method + ("+reprojection" if refine else ""),
        residuals=res,
        methods=results,
        diversity=diversity,
        dropped=dropped,
        loo_mm=np.asarray(loo_mm),
        loo_deg=np.asarray(loo_deg),
        spread_mm=spread_mm,
        spread_deg=spread_deg,
        refined=refine,
        checks=checks,
        truth_cam2tcp=truth_cam2tcp,
    )


@dataclass
class AtMost(Check):
    """A check that passes at or below the limit; above it is a warning (no fail level in the docs)."""

    @property
    def status(self) -> str:
        return "pass" if self.value <= self.pass_limit else "warn"


@dataclass
class AtLeast(Check):
    """A check that passes when the value is at least the limit; a miss is a warning."""

    @property
    def status(self) -> str:
        return "pass" if self.value >= self.pass_limit else "warn"

    def to_dict(self) -> dict[str, Any]:
        return {"value": self.value, "at_least": self.pass_limit, "status": self.status}


def _at_least(value: float, limit: float) -> Check:
    return AtLeast(value, limit)
