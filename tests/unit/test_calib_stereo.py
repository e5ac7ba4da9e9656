"""Stereo calibration: the real OpenCV pairs, rendered boards with known truth, bad inputs, the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from station.calibration.boards import parse_board, subpix_half_window
from station.calibration.files import load_stereo
from station.calibration.stereo import calibrate_stereo_dir, find_pairs
from station.cli import main
from station.errors import CalibrationError, InputError
from station.geometry import StereoRig, invert, make_transform
from tests.unit.test_calib_synth import look_at_board, render_pair, small_rig

OPENCV_PAIRS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "opencv-stereo"
if not OPENCV_PAIRS.is_dir():  # the checkout may sit elsewhere; the shared data has one home
    OPENCV_PAIRS = Path("/work/shared/data/opencv-stereo")


def test_opencv_pairs_calibrate_within_the_acceptance_values() -> None:
    result = calibrate_stereo_dir(OPENCV_PAIRS, parse_board("chessboard:9x6:1.0"))
    assert len(result.views_used) == 13 and not result.views_rejected
    assert result.rms_px <= 0.3
    assert result.rectified_dy_rms_px <= 0.25
    assert result.rectified_dy_max_px <= 1.0
    assert max(result.mono_rms_px) <= 0.25
    assert result.status == "pass"
    # right camera on the left camera's +x side: T_x negative, about 3.3 squares of baseline
    assert result.rig.T[0] < 0 and 3.0 < result.rig.baseline_mm < 3.7
    assert set(result.per_view_rms_px) == {f"{i:02d}" for i in (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14)}


def test_the_subpixel_window_scales_with_the_imaged_square() -> None:
    assert subpix_half_window(20.0) < subpix_half_window(30.0)
    assert subpix_half_window(8.0) >= 2 and subpix_half_window(500.0) <= 11
    charuco = parse_board("charuco:8x6:10:7")
    assert subpix_half_window(30.0, charuco) < subpix_half_window(30.0)  # stays clear of the markers


def _rendered_dir(tmp_path: Path, rig: StereoRig, board_text: str, count: int) -> Path:
    board = parse_board(board_text)
    rng = np.random.default_rng(2)
    out = tmp_path / "boards"
    out.mkdir()
    # the rig looks at the board from the midpoint of its two cameras
    mid = make_transform(np.zeros(3), -0.5 * (-rig.R.T @ rig.T))
    for i in range(count):
        b2mid = look_at_board(
            board, rng.uniform(230, 320), rng.uniform(10, 40), rng.uniform(0, 360), rng.uniform(-30, 30)
        )
        b2c = invert(mid) @ b2mid
        left, right = render_pair(board, rig, b2c, rng=rng)
        cv2.imwrite(str(out / f"{i:06d}_left.png"), left)
        cv2.imwrite(str(out / f"{i:06d}_right.png"), right)
    return out


@pytest.mark.parametrize("board_text", ["chessboard:9x6:12", "charuco:9x7:10:7"])
def test_rendered_boards_recover_the_true_rig(tmp_path: Path, board_text: str) -> None:
    rig = small_rig()
    images = _rendered_dir(tmp_path, rig, board_text, 12)
    result = calibrate_stereo_dir(images, parse_board(board_text))
    assert len(result.views_used) == 12
    for est, true in ((result.rig.left, rig.left), (result.rig.right, rig.right)):
        assert est.K[0, 0] == pytest.approx(true.K[0, 0], rel=0.002)
        assert est.K[1, 1] == pytest.approx(true.K[1, 1], rel=0.002)
    assert abs(result.rig.baseline_mm - rig.baseline_mm) < 0.1
    assert result.rms_px < 0.3 and result.status == "pass"


def test_cli_prints_the_keys_and_writes_a_loadable_stereo_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "stereo.yaml"
    code = main(
        [
            "calibrate",
            "stereo",
            "--images",
            str(OPENCV_PAIRS),
            "--board",
            "chessboard:9x6:1",
            "--out",
            str(out),
            "--json",
        ]
    )
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    for key in ("rms_px", "left", "right", "R", "T", "per_view_rms_px", "rectified_dy_rms_px"):
        assert key in doc
    assert set(doc["left"]) >= {"K", "dist", "rms_px"}
    cal = load_stereo(out)
    assert cal.rms_px == pytest.approx(doc["rms_px"])
    assert np.allclose(cal.rig.T, doc["T"])
    assert cal.provenance["board"] == "chessboard:9x6:1"


def test_pairs_are_found_by_name(tmp_path: Path) -> None:
    for name in ("left01.jpg", "right01.jpg", "left02.jpg", "right02.jpg", "left03.jpg", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "left").mkdir()
    (tmp_path / "right").mkdir()
    (tmp_path / "left" / "a.png").write_bytes(b"")
    (tmp_path / "right" / "a.png").write_bytes(b"")
    pairs, unpaired = find_pairs(tmp_path)
    assert sorted(p.name for p in pairs) == ["01", "02", "a"]
    assert unpaired == ["left03.jpg"]


def test_too_few_views_say_what_to_change(tmp_path: Path) -> None:
    for name in ("left01.jpg", "right01.jpg", "left02.jpg", "right02.jpg"):
        shutil.copy(OPENCV_PAIRS / name, tmp_path / name)
    with pytest.raises(CalibrationError, match="too few usable stereo views: 2"):
        calibrate_stereo_dir(tmp_path, parse_board("chessboard:9x6:1"))


def test_a_board_not_found_is_named_and_the_wrong_board_fails_clearly(tmp_path: Path) -> None:
    for i in (1, 3, 4, 6):
        for side in ("left", "right"):
            shutil.copy(OPENCV_PAIRS / f"{side}{i:02d}.jpg", tmp_path / f"{side}{i:02d}.jpg")
    blank = np.full((480, 640), 128, np.uint8)
    cv2.imwrite(str(tmp_path / "right04.jpg"), blank)
    result = calibrate_stereo_dir(tmp_path, parse_board("chessboard:9x6:1"))
    assert result.views_rejected == {"04": "board not found in the right image"}
    one = tmp_path / "one"
    one.mkdir()
    for side in ("left", "right"):
        shutil.copy(OPENCV_PAIRS / f"{side}01.jpg", one / f"{side}01.jpg")
    with pytest.raises(CalibrationError, match="board not found in the left and right image"):
        calibrate_stereo_dir(one, parse_board("chessboard:7x5:1"))


@pytest.mark.parametrize(
    "text",
    ["chess:9x6:1", "chessboard:9by6:1", "chessboard:9x6", "charuco:8x6:10:12", "charuco:8x6:10:7:NOPE"],
)
def test_bad_board_specs_name_the_expected_format(text: str) -> None:
    with pytest.raises(InputError, match="expected chessboard:COLSxROWS"):
        parse_board(text)


def test_cli_refuses_an_empty_folder_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["calibrate", "stereo", "--images", str(tmp_path), "--board", "chessboard:9x6:1"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no stereo pairs found" in err[0]
