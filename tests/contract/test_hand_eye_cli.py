"""``station calibrate hand-eye --config CELL``: devices built by the config registry, routine, file.

The cell config names the fake devices as explicit ``module:Class`` backends; the classes hand back the
shared objects of one fake cell, so the CLI path (config -> registry -> routine -> hand-eye file) runs
exactly as on a real cell.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from station.calibration.files import (
    HandEyeCalibration,
    StereoCalibration,
    load_hand_eye,
    save_hand_eye,
    save_stereo,
)
from station.calibration.hand_eye_solve import transform_error
from station.cli import main
from tests.contract.test_hand_eye_routine import (
    BOARD,
    NOMINAL_CAM2TCP,
    Q_START,
    TRUE_CAM2TCP,
    CameraView,
    _cell,
)

CELLS: dict[str, dict[str, Any]] = {}


class CellRobot:
    def __new__(cls, cell: str) -> Any:  # the registry builds Class(**params): hand back the shared fake
        return CELLS[cell]["robot"]


class CellIOBoard:
    def __new__(cls, cell: str) -> Any:
        return CELLS[cell]["io"]


class CellCamera:
    def __new__(cls, cell: str) -> Any:
        return CELLS[cell]["camera"]


def _config(tmp_path: Path, cell: str) -> Path:
    robot, fake, rig, _ = _cell(21)
    CELLS[cell] = {"robot": robot, "io": fake, "camera": CameraView(fake), "fake": fake}
    save_stereo(tmp_path / "stereo.yaml", StereoCalibration(rig, 0.1))
    save_hand_eye(tmp_path / "hand_eye.yaml", HandEyeCalibration(NOMINAL_CAM2TCP, "cad"))
    save_hand_eye(tmp_path / "truth.yaml", HandEyeCalibration(TRUE_CAM2TCP, "truth"))
    mod = __name__
    doc = {
        "schema_version": 1,
        "name": "fake-cell",
        "devices": {
            "robot": {"backend": f"{mod}:CellRobot", "params": {"cell": cell}},
            "io_board": {"backend": f"{mod}:CellIOBoard", "params": {"cell": cell}},
            "camera": {"backend": f"{mod}:CellCamera", "params": {"cell": cell}},
        },
        "robot": {"model": "ur5e", "tcp2flange": [0, 0, 0, 0, 0, 0]},
        "calibration": {"stereo": "stereo.yaml", "hand_eye": "hand_eye.yaml"},
        "limits": {
            "workspace_min_mm": [-900, -900, -100],
            "workspace_max_mm": [900, 900, 900],
            "max_speed_mm_s": 250,
            "max_accel_mm_s2": 1500,
        },
        "view": {"point_cam_mm": [0.0, 0.0, 200.0]},
    }
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_config_run_plans_captures_solves_and_writes_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _config(tmp_path, "a")
    out = tmp_path / "new_hand_eye.yaml"
    code = main(
        [
            "calibrate",
            "hand-eye",
            "--config",
            str(cfg),
            "--board",
            BOARD,
            "--poses",
            "8",
            "--samples",
            str(tmp_path / "samples"),
            "--settle-s",
            "0",
            "--truth",
            str(tmp_path / "truth.yaml"),
            "--out",
            str(out),
            "--json",
        ]
    )
    doc = json.loads(capsys.readouterr().out)
    assert code == 0
    assert doc["plan"]["poses"] == 8 and doc["samples_dir"] == str(tmp_path / "samples")
    assert doc["error_vs_truth_mm"] < 0.5 and doc["error_vs_truth_deg"] < 0.1
    saved = load_hand_eye(out)
    mm, deg = transform_error(TRUE_CAM2TCP, saved.cam2tcp)
    assert mm < 0.5 and deg < 0.1
    assert saved.residuals["poses_used"] + saved.residuals["poses_dropped"] == 8
    assert not CELLS["a"]["fake"].laser_on
    assert np.allclose(CELLS["a"]["robot"].q, Q_START)  # back at the start pose


def test_config_run_needs_a_board(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = _config(tmp_path, "b")
    assert main(["calibrate", "hand-eye", "--config", str(cfg)]) == 2
    assert "--board" in capsys.readouterr().err
