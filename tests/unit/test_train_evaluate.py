"""Detection figures: recall/precision at IoU 0.5 and key-point error per point, rendered-folder reader."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import pytest

from station.errors import InputError
from station.measure.mtcnn import Cascade, Detection
from station.train.evaluate import evaluate_cascade, iter_dataset
from station.train.samples import Truth

KP = np.array([[50.0, 20.0], [30.0, 25.0], [70.0, 26.0], [28.0, 27.0], [72.0, 28.0]])


class _Scripted:
    """Returns the scripted detections in order, one list per image."""

    def __init__(self, answers: list[list[Detection]]) -> None:
        self.answers = answers

    def detect(self, image: np.ndarray) -> list[Detection]:
        return self.answers.pop(0)


def test_recall_precision_and_per_point_errors() -> None:
    truth = Truth(np.array([28.0, 20.0, 72.0, 28.0]), KP)
    good = Detection(
        (28.0, 20.0, 72.0, 29.0), 0.99, KP + np.array([[1.0, 0.0], [0, 2], [0, 0], [3, 4], [0, 0]])
    )
    wrong_place = Detection((200.0, 200.0, 240.0, 210.0), 0.95, KP)
    cascade = _Scripted([[wrong_place, good], [], [wrong_place]])
    image = np.zeros((64, 100), np.uint8)
    items = [("a", image, truth), ("b", image, truth), ("c", image, Truth(None, None))]
    doc = evaluate_cascade(cast(Cascade, cascade), items)
    assert doc["beads"] == 2 and doc["images"] == 3
    assert doc["recall"] == pytest.approx(0.5)
    assert doc["detections"] == 3 and doc["false_detections"] == 2
    assert doc["precision"] == pytest.approx(1 / 3)
    assert doc["missed"] == ["b"]
    errs = doc["keypoint_error_px"]
    assert errs["A"]["median_px"] == pytest.approx(1.0)
    assert errs["B"]["median_px"] == pytest.approx(2.0)
    assert errs["D"]["max_px"] == pytest.approx(5.0)
    assert errs["C"]["p95_px"] == 0.0
    assert doc["missed_count"] == 1 and "per_group" not in doc


def test_point_errors_split_along_and_across_the_toe_line() -> None:
    truth = Truth(
        np.array([0.0, 0.0, 100.0, 20.0]), np.array([[50, 0], [10, 20], [90, 20], [0, 20], [100, 20]], float)
    )
    # A moved 3 px along the (horizontal) toe line and 0.5 px across it; D moved 4 px across
    moved = truth.keypoints_px + np.array([[3.0, 0.5], [0, 0], [0, 0], [0, -4.0], [0, 0]])
    found = Detection((0.0, 0.0, 100.0, 20.0), 0.9, moved)
    doc = evaluate_cascade(cast(Cascade, _Scripted([[found]])), [("a", np.zeros((30, 110), np.uint8), truth)])
    a, d = doc["keypoint_error_px"]["A"], doc["keypoint_error_px"]["D"]
    assert a["along_median_px"] == pytest.approx(3.0) and a["across_median_px"] == pytest.approx(0.5)
    assert a["median_px"] == pytest.approx(np.hypot(3.0, 0.5))
    assert d["along_median_px"] == pytest.approx(0.0) and d["across_median_px"] == pytest.approx(4.0)
    # a tilted toe line: the parts follow it
    tilt = np.array([[0.8, -0.6], [0.6, 0.8]])  # rotation
    truth_t = Truth(truth.box_px, truth.keypoints_px @ tilt.T)
    found_t = Detection(found.box_px, 0.9, moved @ tilt.T)
    doc = evaluate_cascade(
        cast(Cascade, _Scripted([[found_t]])), [("b", np.zeros((30, 110), np.uint8), truth_t)]
    )
    assert doc["keypoint_error_px"]["A"]["along_median_px"] == pytest.approx(3.0)
    assert doc["keypoint_error_px"]["A"]["across_median_px"] == pytest.approx(0.5)


def test_per_group_recall_and_precision() -> None:
    truth = Truth(np.array([28.0, 20.0, 72.0, 28.0]), KP)
    good = Detection((28.0, 20.0, 72.0, 29.0), 0.99, KP)
    wrong_place = Detection((200.0, 200.0, 240.0, 210.0), 0.95, KP)
    cascade = _Scripted([[good], [wrong_place], [good, wrong_place], []])
    image = np.zeros((64, 100), np.uint8)
    items = [
        ("w1", image, truth),
        ("w2", image, truth),
        ("b1", image, truth),
        ("b2", image, Truth(None, None)),
    ]
    groups = {"w1": "white", "w2": "white", "b1": "black", "b2": "black"}
    doc = evaluate_cascade(cast(Cascade, cascade), items, groups=groups)
    white, black = doc["per_group"]["white"], doc["per_group"]["black"]
    assert white["beads"] == 2 and white["recall"] == pytest.approx(0.5) and white["precision"] == 0.5
    assert black["beads"] == 1 and black["recall"] == 1.0 and black["precision"] == 0.5
    assert white["false_detections"] == 1 and black["false_detections"] == 1


def test_iter_dataset_reads_both_sides_in_the_renderer_layout(tmp_path: Path) -> None:
    doc: dict[str, Any] = {
        "bead_present": True,
        "bbox_left_px": [1, 2, 3, 4],
        "bbox_right_px": [5, 6, 7, 8],
        "keypoints_left_px": KP.tolist(),
        "keypoints_right_px": (KP + 1).tolist(),
    }
    (tmp_path / "000000.json").write_text(json.dumps(doc))
    for side in ("L", "R"):
        cv2.imwrite(str(tmp_path / f"000000_{side}.png"), np.full((8, 9), 7, np.uint8))
    (tmp_path / "000001.json").write_text(json.dumps(doc))  # older layout beside it
    for side in ("left", "right"):
        cv2.imwrite(str(tmp_path / f"000001_{side}.png"), np.full((8, 9), 7, np.uint8))
    items = list(iter_dataset(tmp_path))
    assert [name for name, _, _ in items] == ["000000_left", "000000_right", "000001_left", "000001_right"]
    assert items[1][1].shape == (8, 9)
    right = items[1][2]
    assert right.keypoints_px is not None and right.box_px is not None
    np.testing.assert_allclose(right.keypoints_px, KP + 1)
    np.testing.assert_allclose(right.box_px, [5, 6, 7, 8])
    with pytest.raises(InputError):
        list(iter_dataset(tmp_path / "missing"))


def test_every_missed_image_is_listed() -> None:
    from station.train.evaluate import evaluate_cascade
    from station.train.samples import Truth

    class Blind:
        def detect(self, image: np.ndarray) -> list[Any]:
            return []

    truth = Truth(np.array([10.0, 10.0, 40.0, 30.0]), np.full((5, 2), 20.0))
    items = [(f"img{i}", np.zeros((50, 50), np.uint8), truth) for i in range(25)]
    doc = evaluate_cascade(Blind(), items)  # type: ignore[arg-type]
    assert doc["missed_count"] == 25 and doc["missed"] == [f"img{i}" for i in range(25)]
