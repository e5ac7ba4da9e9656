"""An estimated stereo calibration for the bench: ChArUco board views rendered with the simulator's rig,
calibrated by the station's own Zhang routine, as a real cell would calibrate before it measures.

``--calibration estimated`` measures the rendered sections with this estimate instead of the true rig, so
the table shows what calibration error adds to the measurement error.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from station.calibration.files import StereoCalibration


def estimate_stereo(seed: int, views: int = 16) -> tuple[StereoCalibration, dict[str, Any]]:
    """Render ``views`` board pairs in front of the default rig, calibrate, and compare with the truth."""
    import cv2

    from simulators.optics import default_rig, render_pair_at
    from simulators.world import CalibrationBoard, World, board_facing
    from station.calibration.boards import parse_board
    from station.calibration.stereo import calibrate_stereo_dir, error_vs_truth

    rig = default_rig()
    rng = np.random.default_rng([seed, 7])
    cam2base = np.eye(4)
    board = CalibrationBoard(kind="charuco")
    spec = parse_board(
        f"charuco:{board.squares_x}x{board.squares_y}:{board.square_mm}:{board.marker_mm}:{board.dictionary}"
    )
    truth: StereoCalibration | None = None
    with tempfile.TemporaryDirectory(prefix="bench-calib-") as tmp:
        folder = Path(tmp)
        for i in range(views):
            tilt = rng.uniform(-0.45, 0.45, 3) * np.array([1.0, 1.0, 0.6])
            placed = board_facing(cam2base, board, float(rng.uniform(185.0, 225.0)), tilt)
            pair = render_pair_at(
                World(boards=(placed,)), cam2base, rig, rng, laser_on=False, ambient_fullwell=0.6
            )
            truth = pair.stereo
            cv2.imwrite(str(folder / f"left{i:02d}.png"), pair.left)
            cv2.imwrite(str(folder / f"right{i:02d}.png"), pair.right)
        result = calibrate_stereo_dir(folder, spec)
    assert truth is not None
    calib = result.calibration(source=f"bench: {views} rendered ChArUco views, seed {seed}")
    info = {
        "views": views,
        "views_used": len(result.views_used),
        "rms_px": result.rms_px,
        "status": result.status,
        "error_vs_truth": error_vs_truth(result.rig, truth.rig),
    }
    return calib, info
