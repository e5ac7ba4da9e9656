"""Stereo and hand-eye files: round trips, and one test per kind of bad file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from station.calibration.files import (
    HandEyeCalibration,
    StereoCalibration,
    load_hand_eye,
    load_stereo,
    save_hand_eye,
    save_stereo,
)
from station.errors import ErrorCode, FileFieldError
from station.geometry import StereoRig, pose_to_matrix


def _write(tmp_path: Path, doc: Any, name: str = "calib.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc) if not isinstance(doc, str) else doc)
    return p


@pytest.fixture
def stereo_doc(tmp_path: Path, rig: StereoRig) -> dict[str, Any]:
    path = save_stereo(tmp_path / "good.yaml", StereoCalibration(rig, 0.21, {"source": "unit test"}))
    return dict(yaml.safe_load(path.read_text()))


@pytest.fixture
def hand_eye_doc(tmp_path: Path) -> dict[str, Any]:
    cam2tcp = pose_to_matrix([10.0, -40.0, 95.0, 0.1, -0.2, 1.5])
    path = save_hand_eye(tmp_path / "he.yaml", HandEyeCalibration(cam2tcp, "park", {"rms_mm": 0.2}))
    return dict(yaml.safe_load(path.read_text()))


def test_stereo_round_trip(tmp_path: Path, rig: StereoRig) -> None:
    path = save_stereo(tmp_path / "s.yaml", StereoCalibration(rig, 0.21, {"source": "unit test"}))
    back = load_stereo(path)
    np.testing.assert_allclose(back.rig.left.K, rig.left.K)
    np.testing.assert_allclose(back.rig.right.dist, rig.right.dist)
    np.testing.assert_allclose(back.rig.R, rig.R)
    np.testing.assert_allclose(back.rig.T, rig.T)
    assert back.rms_px == 0.21
    assert back.image_size_px == (1280, 1024)
    assert back.provenance["source"] == "unit test" and "created" in back.provenance


def test_hand_eye_round_trip(tmp_path: Path, hand_eye_doc: dict[str, Any]) -> None:
    back = load_hand_eye(_write(tmp_path, hand_eye_doc))
    np.testing.assert_allclose(back.cam2tcp, pose_to_matrix([10.0, -40.0, 95.0, 0.1, -0.2, 1.5]), atol=1e-12)
    assert back.method == "park" and back.residuals == {"rms_mm": 0.2}


def _expect(path: Path, field: str, loader: Any = load_stereo, expected: str = "") -> None:
    with pytest.raises(FileFieldError) as info:
        loader(path)
    err = info.value
    assert err.code is ErrorCode.CALIB
    assert err.path == str(path) and err.field == field
    assert str(path) in str(err) and field in str(err)
    assert expected in err.expected


def test_missing_key(tmp_path: Path, stereo_doc: dict[str, Any]) -> None:
    del stereo_doc["right"]["K"]
    _expect(_write(tmp_path, stereo_doc), "right.K", expected="present")
    del stereo_doc["T"]
    _expect(_write(tmp_path, stereo_doc), "right.K")


def test_missing_top_level_key(tmp_path: Path, stereo_doc: dict[str, Any]) -> None:
    del stereo_doc["R"]
    _expect(_write(tmp_path, stereo_doc), "R", expected="present")


def test_wrong_shape(tmp_path: Path, stereo_doc: dict[str, Any]) -> None:
    stereo_doc["T"] = [1.0, 2.0]
    _expect(_write(tmp_path, stereo_doc), "T", expected="shape [2]")


def test_wrong_dist_length(tmp_path: Path, stereo_doc: dict[str, Any]) -> None:
    stereo_doc["left"]["dist"] = [0.1, 0.0, 0.0, 0.0]
    _expect(_write(tmp_path, stereo_doc), "left.dist", expected="5")


def test_non_finite_number(tmp_path: Path, stereo_doc: dict[str, Any]) -> None:
    stereo_doc["left"]["K"][0][2] = float("nan")
    _expect(_write(tmp_path, stereo_doc), "left.K", expected="finite")


def test_non_orthonormal_rotation(tmp_path: Path, stereo_doc: dict[str, Any]) -> None:
    stereo_doc["R"][0][0] *= 1.01
    _expect(_write(tmp_path, stereo_doc), "R", expected="orthonormal")


def test_reflection_is_not_a_rotation(tmp_path: Path, stereo_doc: dict[str, Any]) -> None:
    stereo_doc["R"] = [[-1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]
    _expect(_write(tmp_path, stereo_doc), "R", expected="determinant +1")


def test_bad_image_size_and_camera_matrix(tmp_path: Path, stereo_doc: dict[str, Any]) -> None:
    doc = dict(stereo_doc, image_size=[1280.5, 1024])
    _expect(_write(tmp_path, doc), "image_size", expected="integers")
    stereo_doc["right"]["K"][2] = [0, 0, 2]
    _expect(_write(tmp_path, stereo_doc), "right.K", expected="camera matrix")


def test_text_instead_of_number(tmp_path: Path, stereo_doc: dict[str, Any]) -> None:
    stereo_doc["rms_px"] = "small"
    _expect(_write(tmp_path, stereo_doc), "rms_px", expected="number")


def test_hand_eye_missing_key(tmp_path: Path, hand_eye_doc: dict[str, Any]) -> None:
    del hand_eye_doc["method"]
    _expect(_write(tmp_path, hand_eye_doc), "method", load_hand_eye, "present")


def test_hand_eye_wrong_shape(tmp_path: Path, hand_eye_doc: dict[str, Any]) -> None:
    hand_eye_doc["cam2tcp"] = hand_eye_doc["cam2tcp"][:3]
    _expect(_write(tmp_path, hand_eye_doc), "cam2tcp", load_hand_eye, "4 x 4")


def test_hand_eye_non_finite(tmp_path: Path, hand_eye_doc: dict[str, Any]) -> None:
    hand_eye_doc["cam2tcp"][1][3] = float("inf")
    _expect(_write(tmp_path, hand_eye_doc), "cam2tcp", load_hand_eye, "finite")


def test_hand_eye_non_orthonormal(tmp_path: Path, hand_eye_doc: dict[str, Any]) -> None:
    hand_eye_doc["cam2tcp"][0][1] += 0.05
    _expect(_write(tmp_path, hand_eye_doc), "cam2tcp[:3, :3]", load_hand_eye, "orthonormal")


def test_hand_eye_bad_last_row(tmp_path: Path, hand_eye_doc: dict[str, Any]) -> None:
    hand_eye_doc["cam2tcp"][3] = [0, 0, 1, 1]
    _expect(_write(tmp_path, hand_eye_doc), "cam2tcp", load_hand_eye, "last row")


def test_missing_file_and_broken_yaml(tmp_path: Path) -> None:
    _expect(tmp_path / "nope.yaml", "<file>", expected="existing file")
    _expect(_write(tmp_path, "R: [1, 2\nT: ]"), "<yaml line 2>", expected="valid YAML")
    _expect(_write(tmp_path, "- just\n- a list\n"), "<top level>", expected="mapping")
