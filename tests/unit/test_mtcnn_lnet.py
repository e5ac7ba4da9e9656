"""L-Net, the key-point stage after O-Net (station.measure.lnet): patch geometry, passes, loading."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from simulators.optics import render_random_section
from station.errors import InputError, StationError
from station.measure.mtcnn import Cascade, default_model_dir
from station.measure.mtcnn_boxes import decode_keypoint_patches, keypoint_patch_boxes, keypoint_targets
from station.train.export import export_onnx
from station.train.lnet_samples import LNET_SIZE_PX, sample_image
from station.train.nets import LNet
from station.train.samples import Truth

torch.set_num_threads(1)


class ConstantLNet(nn.Module):
    """Says every point sits at (x_share, y_share) of its patch, whatever the patch shows."""

    input_size_px = LNET_SIZE_PX

    def __init__(self, x_share: float, y_share: float, in_channels: int = 5) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.register_buffer("value", torch.tensor([x_share] * 5 + [y_share] * 5, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean(dim=(1, 2, 3))[:, None] * 0.0 + self.value[None, :]


def _folder_with_lnet(tmp_path: Path, net: nn.Module, passes: list[float]) -> Path:
    """The shipped P/R/O-Net folder with ``net`` as its L-Net and ``passes`` in cascade.json."""
    folder = tmp_path / "models"
    folder.mkdir()
    for name in ("pnet.onnx", "rnet.onnx", "onet.onnx", "cascade.json"):
        shutil.copy(default_model_dir() / name, folder / name)
    settings = json.loads((folder / "cascade.json").read_text())
    settings["keypoint_passes"] = passes
    settings["stripe_keypoints"] = False  # L-Net's points as the detections' (the stripe would replace them)
    (folder / "cascade.json").write_text(json.dumps(settings))
    export_onnx(net, "lnet", folder / "lnet.onnx")
    return folder


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    return render_random_section(20261213).left


def test_patch_boxes_targets_and_decoding_are_inverse() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 300, size=(4, 5, 2))
    sides = np.array([20.0, 33.4, 7.0, 1.0])
    boxes = keypoint_patch_boxes(points, sides)
    assert boxes.shape == (20, 4)
    widths = boxes[:, 2] - boxes[:, 0] + 1
    assert widths.tolist() == np.repeat([20, 33, 7, 2], 5).tolist()  # rounded, at least 2 px
    assert np.array_equal(widths, boxes[:, 3] - boxes[:, 1] + 1)  # square
    targets = keypoint_targets(boxes, points)
    assert np.all(np.abs(targets - 0.5) <= 0.5 / np.tile(widths.reshape(4, 5), 2) + 1e-6)  # within rounding
    np.testing.assert_allclose(decode_keypoint_patches(boxes, targets.astype(np.float64)), points, atol=1e-4)


def test_one_pass_moves_each_point_by_its_share_of_the_patch(tmp_path: Path, image: np.ndarray) -> None:
    plain = Cascade(default_model_dir(), keypoint_passes=(), stripe_keypoints=False).detect(image)
    folder = _folder_with_lnet(tmp_path, ConstantLNet(0.6, 0.5), [0.5])
    cascade = Cascade(folder)
    assert cascade.lnet is not None and cascade.keypoint_passes == (0.5,)
    moved = cascade.detect(image)
    assert plain and len(moved) == len(plain)
    before, after = plain[0].keypoints_px, moved[0].keypoints_px
    assert before is not None and after is not None
    box = plain[0].regressed_box_px or plain[0].box_px
    side = round(0.5 * (max(box[2] - box[0], box[3] - box[1]) + 1))
    # the patch starts at round(x - side / 2), so x moves by 0.1 side up to the rounding (0.5 px)
    np.testing.assert_allclose(after[:, 0] - before[:, 0], 0.1 * side, atol=0.51)
    np.testing.assert_allclose(after[:, 1] - before[:, 1], 0.0, atol=0.51)


def test_passes_follow_one_another_and_none_leave_o_nets_points(tmp_path: Path, image: np.ndarray) -> None:
    plain = (
        Cascade(default_model_dir(), keypoint_passes=(), stripe_keypoints=False).detect(image)[0].keypoints_px
    )
    folder = _folder_with_lnet(tmp_path, ConstantLNet(0.5, 0.7), [0.5, 0.25])
    two = Cascade(folder).detect(image)[0].keypoints_px
    off = Cascade(folder, keypoint_passes=()).detect(image)[0].keypoints_px
    assert plain is not None and two is not None and off is not None
    np.testing.assert_array_equal(off, plain)  # no passes: MTCNN as published
    box = (
        Cascade(default_model_dir(), keypoint_passes=(), stripe_keypoints=False)
        .detect(image)[0]
        .regressed_box_px
    )
    assert box is not None
    side = max(box[2] - box[0], box[3] - box[1]) + 1
    shift = 0.2 * (round(0.5 * side) + round(0.25 * side))  # 0.7 - 0.5 of each pass's patch
    np.testing.assert_allclose(two[:, 1] - plain[:, 1], shift, atol=1.01)


def test_detect_near_refines_its_points_the_same_way(tmp_path: Path, image: np.ndarray) -> None:
    plain = Cascade(default_model_dir(), keypoint_passes=(), stripe_keypoints=False)
    shifted = Cascade(_folder_with_lnet(tmp_path, ConstantLNet(0.6, 0.5), [0.5]))
    det = plain.detect(image)[0]
    region = (det.box_px[0] - 40, det.box_px[1] - 40, det.box_px[2] + 40, det.box_px[3] + 40)
    side = det.box_px[2] - det.box_px[0]
    near_plain = plain.detect_near(image, region, side)
    near_moved = shifted.detect_near(image, region, side)
    assert near_plain and len(near_moved) == len(near_plain)
    a, b = near_plain[0].keypoints_px, near_moved[0].keypoints_px
    box = near_plain[0].regressed_box_px
    assert a is not None and b is not None and box is not None
    patch = round(0.5 * (max(box[2] - box[0], box[3] - box[1]) + 1))
    np.testing.assert_allclose(b[:, 0] - a[:, 0], 0.1 * patch, atol=0.51)


def test_an_lnet_with_the_wrong_input_is_refused_with_its_file(tmp_path: Path) -> None:
    folder = _folder_with_lnet(tmp_path, ConstantLNet(0.5, 0.5, in_channels=3), [0.5])
    with pytest.raises(StationError, match=r"lnet\.onnx.*5 patches"):
        Cascade(folder)


def test_keypoint_passes_outside_the_box_side_are_refused() -> None:
    with pytest.raises(InputError, match="keypoint_passes"):
        Cascade(default_model_dir(), keypoint_passes=(0.5, 2.0))


def test_a_folder_without_lnet_runs_the_published_cascade(tmp_path: Path, image: np.ndarray) -> None:
    folder = _folder_with_lnet(tmp_path, ConstantLNet(0.6, 0.5), [0.5])
    (folder / "lnet.onnx").unlink()
    cascade = Cascade(folder)
    assert cascade.lnet is None and cascade.keypoint_passes == ()
    got = cascade.detect(image)[0].keypoints_px
    want = (
        Cascade(default_model_dir(), keypoint_passes=(), stripe_keypoints=False).detect(image)[0].keypoints_px
    )
    assert got is not None and want is not None
    np.testing.assert_array_equal(got, want)


def test_training_samples_are_patches_around_the_truth_with_its_position_as_target() -> None:
    pair = render_random_section(7000001)
    truth = Truth.from_json(pair.truth, "left")
    got = sample_image(pair.left, truth, 16, np.random.default_rng(1))
    assert got is not None
    assert got.patches.shape == (16, 5, LNET_SIZE_PX, LNET_SIZE_PX) and got.patches.dtype == np.uint8
    assert got.targets.shape == (16, 10)
    assert np.all((got.targets > 0.05) & (got.targets < 0.95))  # offsets stay inside the patch
    assert sample_image(pair.left, Truth(None, None), 4, np.random.default_rng(1)) is None
    nan = Truth(truth.box_px, np.full((5, 2), np.nan))
    assert sample_image(pair.left, nan, 4, np.random.default_rng(1)) is None


def test_lnet_net_exports_with_the_landmarks_output_only(tmp_path: Path) -> None:
    import onnxruntime as ort

    path = export_onnx(LNet(), "lnet", tmp_path / "lnet.onnx")
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (inp,) = sess.get_inputs()
    assert inp.name == "image" and inp.shape[1:] == [5, 48, 48] and isinstance(inp.shape[0], str)
    assert [o.name for o in sess.get_outputs()] == ["landmarks"]
    out = sess.run(["landmarks"], {"image": np.zeros((3, 5, 48, 48), np.float32)})[0]
    assert out.shape == (3, 10)


def test_the_measurement_cascade_takes_cascade_jsons_measurement_settings(tmp_path: Path) -> None:
    from station.measure.mtcnn import measurement_cascade

    folder = _folder_with_lnet(tmp_path, ConstantLNet(0.6, 0.5), [0.5, 0.25])
    settings = json.loads((folder / "cascade.json").read_text())
    settings["thresholds"] = [0.6, 0.25, 0.25]
    settings["measurement"] = {"thresholds": [0.6, 0.4, 0.4]}
    (folder / "cascade.json").write_text(json.dumps(settings))
    detector = Cascade(folder)
    assert detector.thresholds == (0.6, 0.25, 0.25) and detector.keypoint_passes == (0.5, 0.25)
    measuring = measurement_cascade(folder)
    assert measuring.thresholds == (0.6, 0.4, 0.4) and measuring.lnet is None  # no passes unless asked
    assert measurement_cascade(folder, keypoint_passes=(0.5,)).keypoint_passes == (0.5,)
    # the stripe's key points: the detector's setting does not carry over, the measurement object's does
    settings["stripe_keypoints"] = True
    (folder / "cascade.json").write_text(json.dumps(settings))
    assert Cascade(folder).stripe_keypoints and not measurement_cascade(folder).stripe_keypoints
    settings["measurement"] = {"thresholds": [0.6, 0.4, 0.4], "stripe_keypoints": True}
    (folder / "cascade.json").write_text(json.dumps(settings))
    assert measurement_cascade(folder).stripe_keypoints
    settings["measurement"] = {"thresholds": [0.6, 0.4, 0.4], "factor": 0.5}
    (folder / "cascade.json").write_text(json.dumps(settings))
    with pytest.raises(StationError, match=r"cascade\.json: field 'measurement'"):
        measurement_cascade(folder)
