"""The automated hand-eye routine against small in-process fakes of Robot, IOBoard and StereoCamera.

The fake camera renders the board seen from the arm's *true* pose (``true tcp2base @ true cam2tcp``),
while the fake robot reports its pose with a per-pose error (0.1 mm / 0.01 deg, docs/calibration.md 2.2):
the routine must recover the true ``cam2tcp`` within the docs' acceptance values.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from station.calibration.boards import BoardSpec, parse_board
from station.calibration.files import StereoCalibration, load_hand_eye
from station.calibration.hand_eye import CaptureSettings, run_hand_eye, solve_samples_dir
from station.calibration.hand_eye_solve import transform_error
from station.calibration.pose_plan import KinematicIK, PlanSettings, rig_aim_cam
from station.calibration.stereo import find_pairs
from station.cli import main
from station.errors import CommError, DeviceError, SafetyStop
from station.geometry import FloatArray, StereoRig, invert, make_transform, transform_points
from station.interfaces import (
    BoardStatus,
    FramePair,
    Image,
    IOBoard,
    Robot,
    SafetyState,
    StereoCamera,
    TimedPose,
    TriggerEvent,
)
from tests.unit.test_calib_synth import render_pair, small_rig

Q_START = np.radians([0.0, -100.0, -110.0, -60.0, 90.0, 0.0])
TRUE_CAM2TCP = make_transform(np.radians([1.5, -2.0, 91.0]), [42.0, -31.0, 88.0])
NOMINAL_CAM2TCP = make_transform(np.radians([0.0, 0.0, 90.0]), [40.0, -30.0, 90.0])  # the CAD value


class FakeRobot:
    """Moves instantly; reports ``true @ error`` with an error drawn per move (a UR's pose error is stable
    while the arm stands still)."""

    def __init__(self, ik: KinematicIK, q: FloatArray, rng: np.random.Generator, noise: tuple[float, float]):
        self.ik = ik
        self.q = np.asarray(q, dtype=np.float64)
        self.true_tcp2base = ik.forward(self.q)
        self.rng = rng
        self.noise_mm, self.noise_deg = noise
        self.error = np.eye(4)
        self.state = SafetyState.NORMAL
        self.moves = 0
        self.drift_per_read_mm = 0.0

    def _moved(self) -> None:
        self.moves += 1
        self.error = make_transform(
            self.rng.normal(0.0, np.radians(self.noise_deg), 3), self.rng.normal(0.0, self.noise_mm, 3)
        )

    def pose(self) -> TimedPose:
        if self.drift_per_read_mm:
            self.true_tcp2base = self.true_tcp2base @ make_transform(
                np.zeros(3), [self.drift_per_read_mm, 0, 0]
            )
        return TimedPose(0.0, self.true_tcp2base @ self.error, self.q.copy())

    def pose_at(self, t_s: float) -> FloatArray:
        return self.pose().tcp2base

    def move_linear(self, tcp2base: FloatArray, speed_mm_s: float, accel_mm_s2: float) -> None:
        q = self.ik(tcp2base, self.q)
        assert q is not None
        self.q, self.true_tcp2base = q, np.asarray(tcp2base, dtype=np.float64)
        self._moved()

    def move_joint(self, q_rad: FloatArray, speed_rad_s: float, accel_rad_s2: float) -> None:
        self.q = np.asarray(q_rad, dtype=np.float64)
        self.true_tcp2base = self.ik.forward(self.q)
        self._moved()

    def stop(self) -> None:
        pass

    def safety_state(self) -> SafetyState:
        return self.state

    def acknowledge_stop(self) -> None:
        self.state = SafetyState.NORMAL

    def set_tcp(self, tcp2flange: FloatArray) -> None:
        pass

    def close(self) -> None:
        pass


class FakeCell:
    """IO board + camera: a trigger renders the pair the rig sees from the robot's true pose."""

    def __init__(
        self,
        robot: FakeRobot,
        board: BoardSpec,
        board2base: FloatArray,
        rig: StereoRig,
        rng: np.random.Generator,
    ):
        self.robot, self.board, self.board2base, self.rig, self.rng = robot, board, board2base, rig, rng
        self.next_id = 1
        self.frames: dict[int, FramePair] = {}
        self.laser_on = False
        self.laser_was_on_at_trigger = False
        self.drop_frames = False
        self.cam2tcp = TRUE_CAM2TCP

    def render(self, cam2base: FloatArray) -> tuple[Image, Image]:
        """What the rig sees with its left camera at ``cam2base`` (override for another renderer)."""
        return render_pair(self.board, self.rig, invert(cam2base) @ self.board2base, rng=self.rng)

    # IOBoard
    def set_laser(self, on: bool, power_pct: float = 100.0) -> None:
        self.laser_on = on

    def trigger(self, pulse_width_us: int, strobe_us: int) -> TriggerEvent:
        tid = self.next_id
        self.next_id += 1
        self.laser_was_on_at_trigger |= self.laser_on
        left, right = self.render(self.robot.true_tcp2base @ self.cam2tcp)
        if not self.drop_frames:
            self.frames[tid] = FramePair(tid, left, right, float(tid))
        return TriggerEvent(tid, tid * 1000, float(tid))

    def status(self) -> BoardStatus:
        return BoardStatus(True, self.laser_on, 0.0, 25.0)

    def set_outputs(self, outputs: dict[str, bool]) -> None:
        pass

    def clear_faults(self, names: set[str] | frozenset[str] | None = None) -> frozenset[str]:
        return frozenset()

    def close(self) -> None:
        self.laser_on = False

    # StereoCamera
    def wait_pair(self, trigger_id: int, timeout_s: float) -> FramePair:
        if trigger_id not in self.frames:
            raise CommError(f"no frame pair for trigger {trigger_id} within {timeout_s} s", device="camera")
        return self.frames.pop(trigger_id)


class CameraView:
    """The cell seen through the StereoCamera Protocol only."""

    def __init__(self, cell: FakeCell) -> None:
        self.cell = cell

    def wait_pair(self, trigger_id: int, timeout_s: float) -> FramePair:
        return self.cell.wait_pair(trigger_id, timeout_s)

    def close(self) -> None:
        pass


BOARD = "chessboard:9x6:15"


def _cell(
    seed: int, noise: tuple[float, float] = (0.1, 0.01)
) -> tuple[FakeRobot, FakeCell, StereoRig, BoardSpec]:
    board = parse_board(BOARD)
    rig = small_rig()
    rng = np.random.default_rng(seed)
    robot = FakeRobot(KinematicIK("ur5e"), Q_START, rng, noise)
    # the board lies where the rig at the start pose looks, 350 mm away, a little off and rotated
    cam0 = robot.true_tcp2base @ TRUE_CAM2TCP
    aim_base = transform_points(cam0, rig_aim_cam(rig, 350.0)[None])[0]
    board2base = cam0 @ make_transform(np.radians([4.0, -3.0, 10.0]), [0.0, 0.0, 0.0])
    board2base[:3, 3] = aim_base - board2base[:3, :3] @ board.centre_mm() + [8.0, -5.0, 0.0]
    return robot, FakeCell(robot, board, board2base, rig, rng), rig, board


def _run(tmp_path: Path, seed: int, count: int, **kw: Any) -> tuple[Any, FakeRobot, FakeCell]:
    robot, cell, rig, board = _cell(seed, kw.pop("noise", (0.1, 0.01)))
    assert (
        isinstance(robot, Robot) and isinstance(cell, IOBoard) and isinstance(CameraView(cell), StereoCamera)
    )
    out = run_hand_eye(
        robot,
        cell,
        CameraView(cell),
        stereo=StereoCalibration(rig, 0.1),
        board=board,
        cam2tcp_nominal=NOMINAL_CAM2TCP,
        samples_dir=tmp_path / "samples",
        plan_settings=PlanSettings(count=count, distance_mm=350.0, seed=seed),
        capture=CaptureSettings(settle_s=0.0),
        ik=KinematicIK("ur5e"),
        truth_cam2tcp=TRUE_CAM2TCP,
        sleep=lambda _s: None,
        **kw,
    )
    return out, robot, cell


def test_routine_recovers_the_true_cam2tcp_from_15_poses(tmp_path: Path) -> None:
    out, robot, cell = _run(tmp_path, seed=5, count=15)
    res = out.result
    mm, deg = transform_error(TRUE_CAM2TCP, res.cam2tcp)
    assert mm < 0.5 and deg < 0.1, (mm, deg)
    assert res.status == "pass", {k: c.to_dict() for k, c in res.checks.items()}
    assert set(res.methods) == {"tsai", "park", "horaud", "daniilidis"}
    assert len(res.residuals.names) + len(res.dropped) == 15 and not out.rejected
    assert res.residuals.rms_mm < 1.0 and res.residuals.chain_px_rms < 1.0
    assert not cell.laser_on and not cell.laser_was_on_at_trigger
    assert np.allclose(robot.q, Q_START)  # back at the start
    assert robot.moves == 16
    doc = res.to_dict()
    assert doc["error_vs_truth_mm"] == pytest.approx(mm)
    json.dumps(doc, default=lambda v: v.tolist())  # the report is JSON-able


def test_saved_samples_resolve_offline_from_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _, _ = _run(tmp_path, seed=7, count=8)
    samples = tmp_path / "samples"
    assert len(list(samples.glob("pose_*_left.png"))) == 8 and (samples / "stereo.yaml").exists()
    again, _, _ = solve_samples_dir(samples)
    assert np.allclose(again.cam2tcp, out.result.cam2tcp)
    he_file = tmp_path / "hand_eye.yaml"
    code = main(["calibrate", "hand-eye", "--from-samples", str(samples), "--out", str(he_file), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 0
    assert doc["error_vs_truth_mm"] < 1.0 and doc["error_vs_truth_deg"] < 0.2
    assert {"tsai", "park", "horaud", "daniilidis"} <= set(doc["methods"])
    pairs, _ = find_pairs(samples)  # the same captures feed the stereo calibration
    assert sorted(p.name for p in pairs) == [f"pose_{i:03d}" for i in range(8)]
    saved = load_hand_eye(he_file)
    assert np.allclose(saved.cam2tcp, np.asarray(doc["cam2tcp"]))
    assert saved.residuals["board_in_base_rms_mm"] == pytest.approx(doc["residuals"]["board_in_base_rms_mm"])


def test_a_frame_that_never_arrives_stops_the_routine_with_the_laser_off(tmp_path: Path) -> None:
    robot, cell, rig, board = _cell(3)
    cell.drop_frames = True
    cell.laser_on = True
    with pytest.raises(CommError):
        run_hand_eye(
            robot,
            cell,
            CameraView(cell),
            stereo=StereoCalibration(rig, 0.1),
            board=board,
            cam2tcp_nominal=NOMINAL_CAM2TCP,
            samples_dir=tmp_path / "s",
            capture=CaptureSettings(settle_s=0.0),
            sleep=lambda _s: None,
        )
    assert not cell.laser_on


def test_a_robot_that_never_settles_is_reported(tmp_path: Path) -> None:
    robot, cell, rig, board = _cell(4)
    robot.drift_per_read_mm = 0.2
    with pytest.raises(DeviceError, match="still changing"):
        run_hand_eye(
            robot,
            cell,
            CameraView(cell),
            stereo=StereoCalibration(rig, 0.1),
            board=board,
            cam2tcp_nominal=NOMINAL_CAM2TCP,
            samples_dir=tmp_path / "s",
            capture=CaptureSettings(settle_s=0.0),
            sleep=lambda _s: None,
        )


def test_a_protective_stop_ends_the_routine(tmp_path: Path) -> None:
    robot, cell, rig, board = _cell(4)
    robot.state = SafetyState.PROTECTIVE_STOP
    with pytest.raises(SafetyStop):
        run_hand_eye(
            robot,
            cell,
            CameraView(cell),
            stereo=StereoCalibration(rig, 0.1),
            board=board,
            cam2tcp_nominal=NOMINAL_CAM2TCP,
            samples_dir=tmp_path / "s",
            capture=CaptureSettings(settle_s=0.0),
            sleep=lambda _s: None,
        )
    assert robot.moves == 0


def test_cli_names_a_samples_folder_without_a_manifest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["calibrate", "hand-eye", "--from-samples", str(tmp_path), "--json"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "samples.yaml" in err[0] and "an existing file" in err[0]


def test_cli_refuses_a_degenerate_sample_set(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _run(tmp_path, seed=9, count=6)
    manifest = tmp_path / "samples" / "samples.yaml"
    doc = yaml.safe_load(manifest.read_text())
    # keep only the first image but pretend the robot stood still in orientation: pure translations
    first = doc["samples"][0]
    for i, rec in enumerate(doc["samples"]):
        rec["left"], rec["right"] = first["left"], first["right"]
        t = np.asarray(first["tcp2base"])
        t[:3, 3] += [10.0 * i, 0.0, 0.0]
        rec["tcp2base"] = t.tolist()
    manifest.write_text(yaml.safe_dump(doc))
    code = main(["calibrate", "hand-eye", "--from-samples", str(tmp_path / "samples")])
    assert code == 2
    assert "translations only" in capsys.readouterr().err
