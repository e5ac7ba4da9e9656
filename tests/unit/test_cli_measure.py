"""``station measure`` on a rendered pair with known truth, and its refusals of bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from simulators.optics import render_random_section
from station.calibration.files import save_stereo
from station.cli import main


def _write_pair(tmp_path: Path, seed: int) -> tuple[Path, Path, Path, dict[str, object]]:
    pair = render_random_section(seed, glue="white", bead_present=True)
    left, right, stereo = tmp_path / "0000_L.png", tmp_path / "0000_R.png", tmp_path / "stereo.yaml"
    cv2.imwrite(str(left), pair.left)
    cv2.imwrite(str(right), pair.right)
    save_stereo(stereo, pair.stereo)
    return left, right, stereo, pair.truth


def test_measures_a_rendered_bead_close_to_its_truth(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    left, right, stereo, truth = _write_pair(tmp_path, seed=11)
    assert main(["measure", str(left), str(right), "--stereo", str(stereo), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["detected"] is True
    assert abs(doc["width_mm"] - truth["width_mm"]) < 0.5
    assert abs(doc["height_mm"] - truth["height_mm"]) < 0.3
    assert len(doc["keypoints_left_px"]) == 5


def test_a_truncated_image_is_refused_naming_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    left, right, stereo, _ = _write_pair(tmp_path, seed=12)
    right.write_bytes(right.read_bytes()[:200])
    assert main(["measure", str(left), str(right), "--stereo", str(stereo)]) == 2
    err = capsys.readouterr().err
    assert str(right) in err and "right image" in err


def test_a_missing_calibration_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    left, right, _, _ = _write_pair(tmp_path, seed=13)
    assert main(["measure", str(left), str(right), "--stereo", str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml" in capsys.readouterr().err
