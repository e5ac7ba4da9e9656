"""Cascade semantics (docs/mtcnn.md 2): NMS, squaring, fix, padding, pyramid, box generation, batching."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from station.errors import ErrorCode, InputError, StationError
from station.measure import mtcnn
from station.measure.mtcnn import Cascade
from station.measure.mtcnn_boxes import (
    crop_patches,
    fix_boxes,
    generate_boxes,
    nms,
    pyramid_scales,
    regress,
    square_boxes,
)
from station.train.export import export_cascade
from station.train.nets import build

torch.set_num_threads(1)  # the CI machine has 2 shared cores: oversubscribing costs 3x


def test_nms_union_and_min_differ_for_a_nested_box() -> None:
    boxes = np.array([[0.0, 0, 99, 99], [0, 0, 49, 49]])  # +1 areas: 10000 and 2500, inside each other
    scores = np.array([0.9, 0.8])
    assert nms(boxes, scores, 0.3, "Union").tolist() == [0, 1]  # IoU 0.25 <= 0.3: both kept
    assert nms(boxes, scores, 0.3, "Min").tolist() == [0]  # intersection / min area = 1.0


def test_nms_is_greedy_highest_score_first_and_keeps_overlap_equal_to_threshold() -> None:
    boxes = np.array([[0.0, 0, 9, 9], [5, 0, 14, 9], [10, 0, 19, 9]])
    scores = np.array([0.5, 0.9, 0.6])
    # box 1 (best) overlaps both others by IoU 50/150 = 1/3; box 0 and 2 do not overlap each other
    assert nms(boxes, scores, 0.3, "Union").tolist() == [1]
    assert nms(boxes, scores, 1 / 3, "Union").tolist() == [1, 2, 0]


def test_square_boxes_recentre_to_the_longer_side_without_plus_one() -> None:
    sq = square_boxes(np.array([[10.0, 20.0, 30.0, 24.0]]))
    np.testing.assert_allclose(sq, [[10.0, 12.0, 30.0, 32.0]])


def test_fix_truncates_toward_zero() -> None:
    np.testing.assert_array_equal(fix_boxes(np.array([[-1.7, 2.7, -0.2, 3.2]])), [[-1.0, 2.0, -0.0, 3.0]])


def test_regress_uses_plus_one_widths_only_after_pnet() -> None:
    box = np.array([[1.0, 1.0, 10.0, 20.0]])
    off = np.array([[0.1, -0.1, 0.2, 0.05]])
    np.testing.assert_allclose(regress(box, off, plus_one=True), [[2.0, -1.0, 12.0, 21.0]])
    np.testing.assert_allclose(regress(box, off, plus_one=False), [[1.9, -0.9, 11.8, 20.95]])


def test_crop_patches_zero_pads_outside_the_image_in_raw_pixels() -> None:
    image = np.full((20, 30), 200, np.uint8)
    image[0, 0] = 7
    # MATLAB box columns -3..8, rows 1..12 (1-based): 4 columns left of the image
    patch = crop_patches(image, np.array([[-3.0, 1.0, 8.0, 12.0]]), 12)[0, :, :, 0]
    assert patch.shape == (12, 12)
    assert np.all(patch[:, :4] == 0.0)
    assert patch[0, 4] == 7.0
    assert np.all(patch[1:, 4:] == 200.0)


def test_pyramid_for_vga_at_min_size_20_has_ten_levels() -> None:
    scales = pyramid_scales(480, 640, 20, 0.709)
    assert len(scales) == 10
    assert (int(np.ceil(480 * scales[0])), int(np.ceil(640 * scales[0]))) == (288, 384)
    assert (int(np.ceil(480 * scales[-1])), int(np.ceil(640 * scales[-1]))) == (14, 18)


def test_generate_boxes_maps_cells_with_stride_2_and_keeps_each_cells_own_regression() -> None:
    prob = np.zeros((3, 4))
    prob[2, 1] = 0.9  # exactly one passing cell: the MATLAB port's flipud must not happen
    reg = np.zeros((4, 3, 4))
    reg[:, 2, 1] = [0.1, 0.2, 0.3, 0.4]
    reg[:, 0, 2] = [9, 9, 9, 9]
    rows = generate_boxes(prob, reg, scale=0.5, threshold=0.6)
    np.testing.assert_allclose(rows, [[6.0, 10.0, 28.0, 32.0, 0.9, 0.1, 0.2, 0.3, 0.4]])
    assert generate_boxes(prob, reg, 0.5, 0.9).shape == (1, 9)  # >= at P-Net


def _constant_models(folder: Path, channels: int, landmarks: list[float], onet_logit: float = 5.0) -> Path:
    """Networks whose outputs ignore the image: prob ~0.993, zero box offsets, fixed landmarks."""
    nets: dict[str, Any] = {}
    for stage in ("pnet", "rnet", "onet"):
        net = build(stage, in_channels=channels, landmarks=True)
        with torch.no_grad():
            for p in net.parameters():
                p.zero_()
            names = {
                "pnet": ("conv4_1", "conv4_3"),
                "rnet": ("dense5_1", "dense5_3"),
                "onet": ("dense6_1", "dense6_3"),
            }
            cls, lm = (getattr(net, n) for n in names[stage])
            cls.bias[1] = onet_logit if stage == "onet" else 5.0
            lm.bias[:] = torch.tensor(landmarks)
        nets[stage] = net
    export_cascade(nets, folder)
    return folder


@pytest.fixture(scope="module")
def constant_mono(tmp_path_factory: pytest.TempPathFactory) -> Path:
    lm = [0.1, 0.3, 0.5, 0.7, 0.9, 0.2, 0.4, 0.6, 0.8, 0.5]
    return _constant_models(tmp_path_factory.mktemp("const1"), 1, lm)


def test_rnet_and_onet_run_once_per_image_on_one_batch(
    constant_mono: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cascade = Cascade(constant_mono, min_size_px=24, thresholds=(0.6, 0.7, 0.7))
    calls: list[tuple[int, tuple[int, ...]]] = []
    real = mtcnn._Net.run

    def spy(self: Any, batch: np.ndarray) -> list[np.ndarray]:
        calls.append((id(self), batch.shape))
        return real(self, batch)

    real_heads = mtcnn._Net.run_heads

    def spy_heads(self: Any, batch: np.ndarray) -> np.ndarray:
        calls.append((id(self), batch.shape))
        return real_heads(self, batch)

    monkeypatch.setattr(mtcnn._Net, "run", spy)
    monkeypatch.setattr(mtcnn._Net, "run_heads", spy_heads)  # P-Net (merged heads)
    image = np.random.default_rng(0).integers(0, 255, (60, 80), dtype=np.uint8)
    found = cascade.detect(image)
    n_levels = len(pyramid_scales(60, 80, 24, 0.709))
    assert [c[0] for c in calls].count(id(cascade.pnet)) == n_levels
    r_calls = [s for i, s in calls if i == id(cascade.rnet)]
    o_calls = [s for i, s in calls if i == id(cascade.onet)]
    assert len(r_calls) == 1 and r_calls[0][1:] == (1, 24, 24) and r_calls[0][0] > 1
    assert len(o_calls) == 1 and o_calls[0][1:] == (1, 48, 48)
    assert len(found) >= 1


def test_landmarks_decode_from_the_box_in_zero_based_pixels(constant_mono: Path) -> None:
    cascade = Cascade(constant_mono, min_size_px=24)
    image = np.full((60, 80), 90, np.uint8)
    found = cascade.detect(image)
    assert found
    p = np.array([0.1, 0.3, 0.5, 0.7, 0.9, 0.2, 0.4, 0.6, 0.8, 0.5])
    for det in found:
        x1, y1, x2, y2 = det.box_px  # zero offsets: final box = O-Net input box
        assert det.keypoints_px is not None
        np.testing.assert_allclose(det.keypoints_px[:, 0], x1 + (x2 - x1 + 1) * p[:5], atol=1e-4)
        np.testing.assert_allclose(det.keypoints_px[:, 1], y1 + (y2 - y1 + 1) * p[5:], atol=1e-4)
        assert x1 == int(x1) and y2 == int(y2)  # fixed before O-Net, offsets zero
    assert [d.score for d in found] == sorted((d.score for d in found), reverse=True)


def test_final_min_nms_leaves_no_box_mostly_inside_another(constant_mono: Path) -> None:
    found = Cascade(constant_mono, min_size_px=24).detect(np.zeros((60, 80), np.uint8))
    boxes = np.array([d.box_px for d in found])
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            kept = nms(boxes[[i, j]], np.array([1.0, 0.5]), 0.7, "Min")
            assert kept.tolist() == [0, 1]


def test_onet_threshold_is_applied_with_strict_greater(tmp_path: Path) -> None:
    models = _constant_models(tmp_path, 1, [0.5] * 10, onet_logit=0.0)  # O-Net prob exactly 0.5
    assert (
        Cascade(models, min_size_px=24, thresholds=(0.6, 0.7, 0.5)).detect(np.zeros((40, 40), np.uint8)) == []
    )
    assert Cascade(models, min_size_px=24, thresholds=(0.6, 0.7, 0.49)).detect(np.zeros((40, 40), np.uint8))


def test_three_channel_models_take_grey_and_rgb_images(tmp_path: Path) -> None:
    models = _constant_models(tmp_path, 3, [0.5] * 10)
    cascade = Cascade(models, min_size_px=24)
    assert cascade.channels == 3
    grey = np.full((40, 50), 30, np.uint8)
    a = cascade.detect(grey)
    b = cascade.detect(np.dstack([grey] * 3))
    assert len(a) == len(b) > 0
    assert a[0].box_px == b[0].box_px


def test_settings_file_beside_the_models_sets_the_defaults(constant_mono: Path, tmp_path: Path) -> None:
    for name in ("pnet.onnx", "rnet.onnx", "onet.onnx"):
        (tmp_path / name).write_bytes((constant_mono / name).read_bytes())
    (tmp_path / "cascade.json").write_text(json.dumps({"min_size_px": 40, "thresholds": [0.5, 0.6, 0.65]}))
    cascade = Cascade(tmp_path)
    assert cascade.min_size_px == 40 and cascade.thresholds == (0.5, 0.6, 0.65) and cascade.factor == 0.709
    assert Cascade(tmp_path, min_size_px=30).min_size_px == 30


def test_bad_inputs_and_missing_models_raise_station_errors(constant_mono: Path, tmp_path: Path) -> None:
    cascade = Cascade(constant_mono, min_size_px=24)
    with pytest.raises(InputError):
        cascade.detect(np.zeros((30, 30), np.float32))
    with pytest.raises(InputError):
        Cascade(constant_mono, thresholds=(0.5, 0.5))
    with pytest.raises(StationError) as err:
        Cascade(tmp_path)
    assert err.value.code is ErrorCode.CONFIG
    assert "pnet.onnx" in str(err.value)


def test_detection_serialises_to_the_cli_document(constant_mono: Path) -> None:
    det = Cascade(constant_mono, min_size_px=24).detect(np.zeros((40, 40), np.uint8))[0]
    doc = det.to_dict()
    assert sorted(doc) == ["box", "landmarks", "score"]
    assert len(doc["landmarks"]) == 5 and all(len(p) == 2 for p in doc["landmarks"])


def test_max_size_skips_the_levels_whose_window_is_larger(
    constant_mono: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    windows: list[int] = []
    real = mtcnn._Net.run_heads

    def spy(self: Any, batch: np.ndarray) -> np.ndarray:
        windows.append(batch.shape[2])
        return real(self, batch)

    monkeypatch.setattr(mtcnn._Net, "run_heads", spy)
    image = np.full((120, 160), 60, np.uint8)
    scales = pyramid_scales(120, 160, 24, 0.709)
    Cascade(constant_mono, min_size_px=24).stage1(image)
    assert len(windows) == len(scales)  # default: every level (MTCNN as published)
    windows.clear()
    capped = Cascade(constant_mono, min_size_px=24, max_size_px=50)
    boxes = capped.stage1(image)
    assert len(windows) == sum(12 / s <= 50 for s in scales) < len(scales)
    assert windows == [int(np.ceil(120 * s)) for s in scales[: len(windows)]]
    assert len(boxes) > 0
    with pytest.raises(InputError):
        Cascade(constant_mono, min_size_px=24, max_size_px=20)


def test_keypoint_boxes_frame_the_landmarks_with_the_margin_and_merge_duplicates(
    constant_mono: Path, tmp_path: Path
) -> None:
    image = np.full((60, 80), 90, np.uint8)
    plain = Cascade(constant_mono, min_size_px=24).detect(image)
    assert len(plain) > 1  # constant nets: many final boxes, each with its own landmarks
    boxed = Cascade(constant_mono, min_size_px=24, keypoint_box_margin_px=3.0).detect(image)
    assert 1 <= len(boxed) < len(plain)
    for det in boxed:
        kp = det.keypoints_px
        assert kp is not None
        np.testing.assert_allclose(det.box_px, [*(kp.min(axis=0) - 3.0), *(kp.max(axis=0) + 3.0)], atol=1e-9)
    boxes = np.array([d.box_px for d in boxed]) + 1.0
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):  # no two left that overlap by more than 30 % of the smaller
            assert nms(boxes[[i, j]], np.array([1.0, 0.5]), mtcnn.KEYPOINT_BOX_NMS, "Min").tolist() == [0, 1]
    # the setting comes from cascade.json; absent means O-Net's own boxes (MTCNN as published)
    for name in ("pnet.onnx", "rnet.onnx", "onet.onnx"):
        (tmp_path / name).write_bytes((constant_mono / name).read_bytes())
    (tmp_path / "cascade.json").write_text(json.dumps({"min_size_px": 24, "keypoint_box_margin_px": 3.0}))
    assert Cascade(tmp_path).keypoint_box_margin_px == 3.0
    assert Cascade(constant_mono).keypoint_box_margin_px is None
    with pytest.raises(InputError, match="keypoint_box_margin_px"):
        Cascade(constant_mono, keypoint_box_margin_px=-1.0)


def test_detect_bounds_the_boxes_rnet_and_onet_read(monkeypatch: pytest.MonkeyPatch) -> None:
    """A frame that is no laser stripe (full-height bright bars) gives P-Net thousands of boxes: R-Net and
    O-Net read only the best scored, so the frame costs a bounded time; a stripe frame is not touched."""
    from simulators.optics import render_random_section

    bars = np.tile((np.arange(1280) % 40 < 3).astype(np.uint8) * 255, (1024, 1))
    cascade = mtcnn.Cascade()
    seen: dict[str, list[int]] = {"rnet": [], "onet": []}
    stage2, stage3 = mtcnn.Cascade.stage2, mtcnn.Cascade.stage3

    def count2(
        self: mtcnn.Cascade, image: np.ndarray, boxes: np.ndarray, *a: object, **k: object
    ) -> np.ndarray:
        seen["rnet"].append(len(boxes))
        return stage2(self, image, boxes, *a, **k)  # type: ignore[arg-type]

    def count3(self: mtcnn.Cascade, image: np.ndarray, boxes: np.ndarray, *a: object, **k: object) -> object:
        seen["onet"].append(len(boxes))
        return stage3(self, image, boxes, *a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(mtcnn.Cascade, "stage2", count2)
    monkeypatch.setattr(mtcnn.Cascade, "stage3", count3)
    cascade.detect(bars)
    assert max(seen["rnet"]) == mtcnn.MAX_RNET_INPUT  # P-Net found more than the cap
    assert max(seen["onet"]) <= mtcnn.MAX_ONET_INPUT
    image = render_random_section(20261213).left
    capped = cascade.detect(image)
    monkeypatch.setattr(mtcnn, "MAX_RNET_INPUT", 10**6)
    monkeypatch.setattr(mtcnn, "MAX_ONET_INPUT", 10**6)
    uncapped = cascade.detect(image)
    assert len(capped) == len(uncapped) >= 1
    np.testing.assert_array_equal(capped[0].box_px, uncapped[0].box_px)
