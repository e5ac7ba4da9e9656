"""The hand-eye routine and the stereo calibration on boards rendered by the cell's optics simulator.

The camera of the fake cell renders with ``simulators.optics.render_pair_at`` (the simulated cell's own
renderer, its default rig and its true ``cam2tcp``), with a ChArUco board placed in the simulated world; the
robot reports its pose 0.1 mm / 0.01 deg off the true one. The routine must recover the rig's true
``cam2tcp`` within 0.5 mm / 0.1 deg, and the same captures must calibrate the stereo rig close to the truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from simulators.optics import Rig, default_rig, render_pair_at
from simulators.world import CalibrationBoard, World
from station.calibration.boards import parse_board
from station.calibration.hand_eye import CaptureSettings, run_hand_eye
from station.calibration.hand_eye_solve import transform_error
from station.calibration.pose_plan import KinematicIK, PlanSettings, rig_aim_cam
from station.calibration.stereo import calibrate_stereo_dir, error_vs_truth
from station.geometry import FloatArray, make_transform, transform_points
from station.interfaces import Image
from tests.contract.test_hand_eye_routine import Q_START, CameraView, FakeCell, FakeRobot

BOARD = "charuco:8x6:5:3.75:DICT_5X5_100"


class OpticsCell(FakeCell):
    world: World
    sim_rig: Rig

    def render(self, cam2base: FloatArray) -> tuple[Image, Image]:
        pair = render_pair_at(
            self.world, cam2base, self.sim_rig, self.rng, laser_on=self.laser_on, ambient_fullwell=0.5
        )
        return pair.left, pair.right


@pytest.mark.slow
def test_routine_on_optics_renders_recovers_the_true_cam2tcp(tmp_path: Path) -> None:
    sim_rig = default_rig()
    rig = sim_rig.stereo_rig
    board = parse_board(BOARD)
    ik = KinematicIK("ur5e")
    rng = np.random.default_rng(11)
    robot = FakeRobot(ik, Q_START, rng, (0.1, 0.01))
    cam0 = robot.true_tcp2base @ sim_rig.cam2tcp
    board2base = cam0 @ make_transform(np.radians([3.0, -2.0, 8.0]), [0.0, 0.0, 0.0])
    board2base[:3, 3] = (
        transform_points(cam0, rig_aim_cam(rig)[None])[0] - board2base[:3, :3] @ board.centre_mm()
    )
    cell = OpticsCell(robot, board, board2base, rig, rng)
    cell.sim_rig = sim_rig
    cell.world = World(
        boards=(
            CalibrationBoard(
                kind="charuco", squares_x=8, squares_y=6, square_mm=5.0, marker_mm=3.75, board2base=board2base
            ),
        )
    )
    cell.cam2tcp = sim_rig.cam2tcp
    nominal = sim_rig.cam2tcp @ make_transform(np.radians([0.4, -0.3, 0.5]), [1.0, -0.5, 0.8])
    out = run_hand_eye(
        robot,
        cell,
        CameraView(cell),
        stereo=sim_rig.stereo,
        board=board,
        cam2tcp_nominal=nominal,
        samples_dir=tmp_path / "samples",
        plan_settings=PlanSettings(count=10, seed=3),
        capture=CaptureSettings(settle_s=0.0),
        ik=ik,
        truth_cam2tcp=sim_rig.cam2tcp,
        sleep=lambda _s: None,
    )
    mm, deg = transform_error(sim_rig.cam2tcp, out.result.cam2tcp)
    assert mm < 0.5 and deg < 0.1, (mm, deg, out.result.method_errors_vs_truth())
    assert out.result.status != "fail"
    # the same captures calibrate the stereo rig
    stereo = calibrate_stereo_dir(tmp_path / "samples", board)
    assert stereo.status == "pass" and stereo.rectified_dy_rms_px < 0.2  # a vertical-baseline rig
    err = error_vs_truth(stereo.rig, rig)
    assert abs(err["left"]["fx_pct"]) < 0.2 and abs(err["right"]["fx_pct"]) < 0.2, err
    assert abs(err["baseline_mm"]) < 0.1, err
