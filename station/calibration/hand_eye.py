"""The automated eye-in-hand routine: the robot moves itself around the board, captures, solves, reports.

Written against the station's Protocols (``Robot``, ``IOBoard``, ``StereoCamera``), so the same code runs on
the real cell and on the simulated one. Per planned pose: move, settle, read the pose, trigger both
cameras with the laser off, read the pose again (both readings must agree, else settle again), save the
raw images and poses. Every raw sample goes to a samples folder (``samples.yaml`` + PNGs) before the next
move, so ``solve_samples_dir`` reruns the whole solve offline, and the same images can feed the stereo
calibration (they are named ``pose_000_left.png`` / ``pose_000_right.png``).

Calibrate against the flange (a zero TCP): the result is ``cam2tcp`` for the TCP the robot reports.
"""

from __future__ import annotations

import datetime as _dt
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from station.calibration.boards import BoardSpec, detect_board, parse_board
from station.calibration.files import (
    HandEyeCalibration,
    StereoCalibration,
    load_stereo,
    read_yaml_mapping,
    save_stereo,
)
from station.calibration.hand_eye_solve import (
    HandEyeResult,
    HandEyeSample,
    board_pose_stereo,
    solve_hand_eye,
)
from station.calibration.pose_plan import IKSolver, PlannedPose, PlanSettings, PosePlan, plan_poses
from station.errors import CalibrationError, DeviceError, ErrorCode, FileFieldError, InputError, SafetyStop
from station.geometry import FloatArray, StereoRig, invert, rotation_angle_rad
from station.interfaces import FramePair, IOBoard, Robot, StereoCamera, TimedPose

MANIFEST = "samples.yaml"
STEREO_FILE = "stereo.yaml"
SAMPLES_KIND = "hand-eye-samples"
SAMPLES_VERSION = 1


@dataclass(frozen=True)
class CaptureSettings:
    settle_s: float = 1.0
    speed_rad_s: float = 0.6
    accel_rad_s2: float = 1.0
    speed_mm_s: float = 150.0
    accel_mm_s2: float = 500.0
    motion: str = "joint"  # "joint" (move_joint to the planned q) or "linear"
    pulse_width_us: int = 3000
    strobe_us: int = 3000
    frame_timeout_s: float = 5.0
    still_mm: float = 0.05  # the two pose readings around the exposure must agree this well
    still_deg: float = 0.02
    max_attempts: int = 3
    return_to_start: bool = True


# -------------------------------------------------------------------------------------------- samples


@dataclass
class SampleRecord:
    """One saved raw sample: image files and the poses read around the exposure."""

    name: str
    left: str
    right: str
    tcp2base: FloatArray
    tcp2base_before: FloatArray
    q_rad: FloatArray | None
    t_s: float
    trigger_id: int
    t_exposure_s: float
    planned: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "left": self.left,
            "right": self.right,
            "tcp2base": self.tcp2base.tolist(),
            "tcp2base_before": self.tcp2base_before.tolist(),
            "q_rad": None if self.q_rad is None else np.asarray(self.q_rad).tolist(),
            "t_s": float(self.t_s),
            "trigger_id": int(self.trigger_id),
            "t_exposure_s": float(self.t_exposure_s),
            "planned": _plain(self.planned),
        }


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


class SampleWriter:
    """Writes the samples folder incrementally: the manifest is rewritten (atomically) after every sample."""

    def __init__(
        self, out_dir: str | Path, board: BoardSpec, stereo: StereoCalibration, meta: dict[str, Any]
    ):
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.board = board
        self.meta = meta
        self.records: list[SampleRecord] = []
        save_stereo(self.dir / STEREO_FILE, stereo)
        self._write()

    def add(
        self, index: int, pair: FramePair, before: TimedPose, after: TimedPose, planned: PlannedPose
    ) -> SampleRecord:
        name = f"pose_{index:03d}"
        files = []
        for side, img in (("left", pair.left), ("right", pair.right)):
            fname = f"{name}_{side}.png"
            if not cv2.imwrite(str(self.dir / fname), np.asarray(img)):
                raise InputError(f"{self.dir / fname}: could not write the image", detail={"file": fname})
            files.append(fname)
        rec = SampleRecord(
            name,
            files[0],
            files[1],
            np.asarray(after.tcp2base),
            np.asarray(before.tcp2base),
            None if after.q_rad is None else np.asarray(after.q_rad),
            after.t_s,
            pair.trigger_id,
            pair.t_exposure_s,
            {k: v for k, v in planned.to_dict().items() if k not in ("tcp2base",)},
        )
        self.records.append(rec)
        self._write()
        return rec

    def _write(self) -> None:
        doc = {
            "kind": SAMPLES_KIND,
            "version": SAMPLES_VERSION,
            "board": self.board.describe(),
            "stereo": STEREO_FILE,
            **_plain(self.meta),
            "samples": [r.to_dict() for r in self.records],
        }
        tmp = self.dir / (MANIFEST + ".tmp")
        tmp.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None), encoding="utf-8")
        tmp.replace(self.dir / MANIFEST)


@dataclass
class LoadedSamples:
    dir: Path
    board: BoardSpec
    stereo: StereoCalibration
    records: list[dict[str, Any]]
    meta: dict[str, Any]


def _matrix(value: Any, path: Path, field_name: str) -> FloatArray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FileFieldError(
            str(path), field_name, "a 4 x 4 matrix of numbers", code=ErrorCode.CALIB
        ) from exc
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise FileFieldError(str(path), field_name, "a 4 x 4 matrix of finite numbers", code=ErrorCode.CALIB)
    return m


def load_samples(samples_dir: str | Path, board: BoardSpec | None = None) -> LoadedSamples:
    d = Path(samples_dir)
    path = d / MANIFEST
    doc = read_yaml_mapping(path)
    if doc.get("kind") != SAMPLES_KIND:
        raise FileFieldError(str(path), "kind", f"'{SAMPLES_KIND}'", code=ErrorCode.CALIB)
    if board is None:
        spec = doc.get("board")
        if not isinstance(spec, str):
            raise FileFieldError(str(path), "board", "a board spec string", code=ErrorCode.CALIB)
        board = parse_board(spec)
    stereo = load_stereo(d / str(doc.get("stereo", STEREO_FILE)))
    records = doc.get("samples")
    if not isinstance(records, list):
        raise FileFieldError(str(path), "samples", "a list of samples", code=ErrorCode.CALIB)
    for i, r in enumerate(records):
        if not isinstance(r, dict) or not all(k in r for k in ("name", "left", "right", "tcp2base")):
            raise FileFieldError(
                str(path), f"samples[{i}]", "name, left, right and tcp2base", code=ErrorCode.CALIB
            )
        r["tcp2base"] = _matrix(r["tcp2base"], path, f"samples[{i}].tcp2base")
    meta = {k: v for k, v in doc.items() if k not in ("samples", "kind", "version", "board", "stereo")}
    return LoadedSamples(d, board, stereo, records, meta)


def samples_from_images(loaded: LoadedSamples) -> tuple[list[HandEyeSample], dict[str, str]]:
    """Detect the board in every saved pair and solve its pose; views not found are reported by name."""
    rig = loaded.stereo.rig
    out, rejected = [], {}
    for r in loaded.records:
        views = []
        for side in ("left", "right"):
            img = cv2.imread(str(loaded.dir / r[side]), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(
                    f"{loaded.dir / r[side]}: missing or unreadable image", detail={"sample": r["name"]}
                )
            views.append(detect_board(img, loaded.board, f"{r['name']}_{side}"))
        left, right = views
        if left is None:
            rejected[r["name"]] = "board not found in the left image"
            continue
        b2c = board_pose_stereo(left, right, rig, loaded.board)
        out.append(HandEyeSample(r["name"], r["tcp2base"], b2c, left, right))
        if right is None:
            rejected[r["name"] + "_right"] = "board not found in the right image (left view used alone)"
    return out, rejected


def solve_samples_dir(
    samples_dir: str | Path,
    *,
    board: BoardSpec | None = None,
    stereo: StereoCalibration | None = None,
    refine: bool = False,
    truth_cam2tcp: FloatArray | None = None,
) -> tuple[HandEyeResult, dict[str, str], LoadedSamples]:
    """The offline solve of a samples folder (what ``station calibrate hand-eye --from-samples`` runs)."""
    loaded = load_samples(samples_dir, board)
    if stereo is not None:
        loaded.stereo = stereo
    samples, rejected = samples_from_images(loaded)
    if truth_cam2tcp is None and "truth_cam2tcp" in loaded.meta:
        truth_cam2tcp = _matrix(loaded.meta["truth_cam2tcp"], loaded.dir / MANIFEST, "truth_cam2tcp")
    if len(samples) < 4:
        raise CalibrationError(
            f"{loaded.dir}: board found in only {len(samples)} of {len(loaded.records)} poses; check the "
            "board spec, the lighting and that the whole board is in view",
            detail={"rejected": rejected},
        )
    result = solve_hand_eye(
        samples, loaded.board, loaded.stereo.rig, refine=refine, truth_cam2tcp=truth_cam2tcp
    )
    return result, rejected, loaded


def hand_eye_file(result: HandEyeResult, source: str, board: BoardSpec) -> HandEyeCalibration:
    residuals = dict(result.residual_summary())
    err = result.error_vs_truth()
    if err is not None:
        residuals["error_vs_truth_mm"], residuals["error_vs_truth_deg"] = err
    prov = {
        "source": source,
        "board": board.describe(),
        "opencv": cv2.__version__,
        "status": result.status,
        "reference": "cam = left camera; tcp = the TCP the robot reported while calibrating (zero TCP)",
    }
    return HandEyeCalibration(result.cam2tcp, result.method, residuals, prov)


# ---------------------------------------------------------------------------------------------- routine


def _still(a: TimedPose, b: TimedPose, s: CaptureSettings) -> bool:
    d = invert(a.tcp2base) @ b.tcp2base
    return bool(
        np.linalg.norm(d[:3, 3]) <= s.still_mm and np.degrees(rotation_angle_rad(d[:3, :3])) <= s.still_deg
    )


def _check_safety(robot: Robot) -> None:
    state = robot.safety_state()
    if state.is_stopped:
        raise SafetyStop(f"robot reports {state.value}; calibration stopped", device="robot")


def capture_once(
    robot: Robot, io: IOBoard, camera: StereoCamera, s: CaptureSettings, sleep: Callable[[float], None]
) -> tuple[FramePair, TimedPose, TimedPose]:
    """Settle, read the pose, expose both cameras, read the pose again; retry while the arm still moves."""
    for _ in range(s.max_attempts):
        sleep(s.settle_s)
        _check_safety(robot)
        before = robot.pose()
        event = io.trigger(s.pulse_width_us, s.strobe_us)
        pair = camera.wait_pair(event.trigger_id, s.frame_timeout_s)
        after = robot.pose()
        if _still(before, after, s):
            return pair, before, after
    raise DeviceError(
        f"robot pose still changing after {s.max_attempts} settles of {s.settle_s} s "
        f"(tolerance {s.still_mm} mm / {s.still_deg} deg); check for vibration or a running program",
        device="robot",
    )


def move_to(robot: Robot, pose: PlannedPose, s: CaptureSettings) -> None:
    _check_safety(robot)
    if s.motion == "joint" and pose.q_rad is not None:
        robot.move_joint(pose.q_rad, s.speed_rad_s, s.accel_rad_s2)
    else:
        robot.move_linear(pose.tcp2base, s.speed_mm_s, s.accel_mm_s2)


def locate_board(
    robot: Robot,
    io: IOBoard,
    camera: StereoCamera,
    rig: StereoRig,
    board: BoardSpec,
    cam2tcp_nominal: FloatArray,
    s: CaptureSettings,
    sleep: Callable[[float], None] = time.sleep,
) -> FloatArray:
    """``board2base`` from one capture at the current pose and the nominal ``cam2tcp`` (plan centre)."""
    pair, _, after = capture_once(robot, io, camera, s, sleep)
    left = detect_board(pair.left, board, "start_left")
    right = detect_board(pair.right, board, "start_right")
    if left is None:
        raise CalibrationError(
            "board not found at the start pose; jog the robot so the whole board is in view of both cameras",
            detail={"board": board.describe()},
        )
    b2c = board_pose_stereo(left, right, rig, board)
    out: FloatArray = after.tcp2base @ cam2tcp_nominal @ b2c
    return out


@dataclass
class RoutineResult:
    result: HandEyeResult
    plan: PosePlan
    samples_dir: Path
    rejected: dict[str, str]
    board2base_nominal: FloatArray


def run_hand_eye(
    robot: Robot,
    io: IOBoard,
    camera: StereoCamera,
    *,
    stereo: StereoCalibration,
    board: BoardSpec,
    cam2tcp_nominal: FloatArray,
    samples_dir: str | Path,
    plan_settings: PlanSettings | None = None,
    capture: CaptureSettings | None = None,
    ik: IKSolver | None = None,
    board2base: FloatArray | None = None,
    refine: bool = False,
    truth_cam2tcp: FloatArray | None = None,
    sleep: Callable[[float], None] = time.sleep,
    progress: Callable[[str], None] | None = None,
) -> RoutineResult:
    """Locate the board (unless ``board2base`` is given), plan, capture every pose, save, solve."""
    s = capture or CaptureSettings()
    rig = stereo.rig
    say = progress or (lambda _msg: None)
    io.set_laser(False)
    start = robot.pose()
    try:
        if board2base is None:
            board2base = locate_board(robot, io, camera, rig, board, cam2tcp_nominal, s, sleep)
        plan = plan_poses(board, board2base, rig, cam2tcp_nominal, plan_settings, ik=ik, q_start=start.q_rad)
        meta: dict[str, Any] = {
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "cam2tcp_nominal": cam2tcp_nominal,
            "board2base_nominal": board2base,
            "start_tcp2base": start.tcp2base,
            "plan_warnings": plan.warnings,
        }
        if truth_cam2tcp is not None:
            meta["truth_cam2tcp"] = truth_cam2tcp
        writer = SampleWriter(samples_dir, board, stereo, meta)
        for pose in plan.poses:
            say(
                f"pose {pose.index + 1}/{len(plan.poses)}: "
                f"tilt {pose.tilt_deg:.0f} deg, roll {pose.roll_deg:.0f} deg"
            )
            move_to(robot, pose, s)
            pair, before, after = capture_once(robot, io, camera, s, sleep)
            writer.add(pose.index, pair, before, after, pose)
        if s.return_to_start:
            if start.q_rad is not None and s.motion == "joint":
                robot.move_joint(start.q_rad, s.speed_rad_s, s.accel_rad_s2)
            else:
                robot.move_linear(start.tcp2base, s.speed_mm_s, s.accel_mm_s2)
    finally:
        io.set_laser(False)
    result, rejected, _ = solve_samples_dir(samples_dir, refine=refine, truth_cam2tcp=truth_cam2tcp)
    return RoutineResult(result, plan, Path(samples_dir), rejected, board2base)
