"""The whole automated hand-eye routine against the simulated cell (issue 9, Show).

``station calibrate hand-eye --config configs/sim-cell/cell-calibration.yaml --board charuco:8x6:5:3.75
--sim --poses 8 --json`` starts ``simulators.cell`` with ``world-calibration.yaml`` (a ChArUco board in view
at the start pose, a steady lamp, the arm's smooth accuracy error of 0.1 mm / 0.01 deg RMS), moves the UR
simulator around the board, triggers the IO board emulator, captures rendered pairs from the virtual camera,
saves the samples and solves. It must recover the rig's true ``cam2tcp`` (``hand_eye.yaml``, method
``truth``) within 0.5 mm / 0.1 deg, with every capture taken with the laser off and the laser off at the
end. The issue's 15-pose figure is reduced to 8 poses to keep the suite fast.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

import station.config
from simulators.cell import PoseError, load_world
from simulators.optics import build_rig, load_rig_spec
from station.calibration.files import load_hand_eye
from station.calibration.hand_eye_solve import transform_error
from station.cli import main
from station.geometry import compose, invert, make_transform, transform_points
from station.interfaces import TriggerEvent
from station.kinematics import forward, get_model

ROOT = Path(__file__).resolve().parents[2]
CELL = ROOT / "configs" / "sim-cell" / "cell-calibration.yaml"
WORLD = ROOT / "configs" / "sim-cell" / "world-calibration.yaml"
TRUTH = ROOT / "configs" / "sim-cell" / "hand_eye.yaml"
POSES = 8


class RecordingIOBoard:
    """Passes every call to the real IO board driver and records the laser commands and the triggers."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.laser_commands: list[bool] = []
        self.triggers: list[TriggerEvent] = []
        self.laser_on_at_close: bool | None = None

    def set_laser(self, on: bool, power_pct: float = 100.0) -> None:
        self.laser_commands.append(bool(on))
        self.inner.set_laser(on, power_pct)

    def trigger(self, pulse_width_us: int, strobe_us: int) -> TriggerEvent:
        event: TriggerEvent = self.inner.trigger(pulse_width_us, strobe_us)
        self.triggers.append(event)
        return event

    def close(self) -> None:
        self.laser_on_at_close = bool(self.inner.status().laser_on)
        self.inner.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def test_calibration_world_shows_the_whole_board_at_the_start_pose() -> None:
    world, doc = load_world(WORLD)
    assert len(world.boards) == 1
    board = world.boards[0]
    assert (board.kind, board.squares_x, board.squares_y, board.square_mm, board.marker_mm) == (
        "charuco",
        8,
        6,
        5.0,
        3.75,
    )
    rig = build_rig(load_rig_spec(WORLD.parent / doc["rig"]))
    cam0 = forward(get_model("ur5e"), np.asarray(doc["cell"]["q0_rad"])) @ rig.cam2tcp
    w_mm, h_mm = board.size_mm
    outline = np.array([[0, 0, 0], [w_mm, 0, 0], [w_mm, h_mm, 0], [0, h_mm, 0]], dtype=float)
    in_cam = transform_points(compose(invert(cam0), board.board2base), outline)
    assert np.all((in_cam[:, 2] > 170.0) & (in_cam[:, 2] < 230.0)), in_cam
    left_px, right_px = rig.stereo_rig.project(in_cam)
    for cam, px in ((rig.stereo_rig.left, left_px), (rig.stereo_rig.right, right_px)):
        w_px, h_px = cam.image_size_px
        assert np.all((px > 50) & (px < [w_px - 50, h_px - 50])), px


def test_arm_error_is_steady_at_rest_and_of_the_set_size() -> None:
    err = PoseError(translation_mm=0.1, rotation_deg=0.01, wavelength_mm=150.0, seed=3)
    rng = np.random.default_rng(0)
    poses = [make_transform(rng.normal(0, 0.5, 3), rng.uniform(-300, 300, 3)) for _ in range(400)]
    np.testing.assert_array_equal(err.true_tcp2base(poses[0]), err.true_tcp2base(poses[0]))
    offsets = np.array([transform_error(p, err.true_tcp2base(p)) for p in poses])
    assert 0.1 < np.sqrt(np.mean(offsets[:, 0] ** 2)) < 0.25  # 3 axes of 0.1 mm RMS: about 0.17 mm
    assert 0.01 < np.sqrt(np.mean(offsets[:, 1] ** 2)) < 0.025


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_hand_eye_routine_in_the_simulated_cell_recovers_the_true_cam2tcp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    boards: list[RecordingIOBoard] = []
    real_build = station.config.build_device

    def build_device(role: Any, spec: Any) -> Any:
        device = real_build(role, spec)
        if role == "io_board":
            boards.append(RecordingIOBoard(device))
            return boards[-1]
        return device

    monkeypatch.setattr(station.config, "build_device", build_device)
    samples = tmp_path / "samples"
    code = main(
        [
            "calibrate",
            "hand-eye",
            "--config",
            str(CELL),
            "--board",
            "charuco:8x6:5:3.75",
            "--sim",
            "--poses",
            str(POSES),
            "--settle-s",
            "0.2",
            "--samples",
            str(samples),
            "--json",
        ]
    )
    out = capsys.readouterr()
    assert code == 0, out.err
    doc = json.loads(out.out)

    # the truth: the JSON's own figures, and the same figures computed here from the solved cam2tcp
    truth = load_hand_eye(TRUTH)
    assert truth.method == "truth"
    mm, deg = transform_error(truth.cam2tcp, np.asarray(doc["cam2tcp"], dtype=float))
    assert mm < 0.5 and deg < 0.1, (mm, deg, doc["methods_vs_truth"])
    assert doc["error_vs_truth_mm"] == pytest.approx(mm, abs=1e-6)
    assert doc["error_vs_truth_deg"] == pytest.approx(deg, abs=1e-6)
    assert set(doc["methods_vs_truth"]) == {"tsai", "park", "horaud", "daniilidis"}
    assert doc["status"] != "fail", doc["checks"]

    # every raw sample saved (images and poses), enough of them used
    assert Path(doc["samples_dir"]) == samples
    saved = yaml.safe_load((samples / "samples.yaml").read_text(encoding="utf-8"))
    assert len(saved["samples"]) == doc["plan"]["poses"] == POSES
    for sample in saved["samples"]:
        assert (samples / sample["left"]).stat().st_size > 0
        assert (samples / sample["right"]).stat().st_size > 0
        assert np.asarray(sample["tcp2base"]).shape == (4, 4)
    assert len(doc["poses_used"]) >= POSES - 2

    # the laser stayed off: commanded off, every capture without it, off when the board was closed
    (io,) = boards
    assert io.laser_commands and not any(io.laser_commands)
    assert len(io.triggers) >= POSES and all(t.laser_power_pct == 0.0 for t in io.triggers)
    assert io.laser_on_at_close is False
