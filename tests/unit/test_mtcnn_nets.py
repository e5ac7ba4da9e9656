"""Our P/R/O-Net are MTCNN as published: layer shapes, parameter counts, ceil pooling, ONNX parity."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from station.train.export import export_onnx
from station.train.nets import ONet, PNet, RNet, build, parameter_count

torch.set_num_threads(1)  # the CI machine has 2 shared cores: oversubscribing costs 3x


@pytest.mark.parametrize(
    ("stage", "published"),
    [("pnet", 6_632), ("rnet", 100_178), ("onet", 389_040)],
)
def test_parameter_counts_match_the_released_caffe_models(stage: str, published: int) -> None:
    # the released det1/det2 deploy nets have no landmark head, det3 has one
    net = build(stage, in_channels=3, landmarks=stage == "onet")
    assert parameter_count(net) == published


def test_landmark_heads_and_mono_input_change_only_the_expected_layers() -> None:
    # +10 x (32 + 1) for P-Net's 1x1 conv head, -2 input channels x conv1 kernels
    assert parameter_count(PNet(1, True)) == 6_632 + 330 - 2 * 10 * 9
    assert parameter_count(RNet(1, True)) == 100_178 + 1_290 - 2 * 28 * 9
    assert parameter_count(ONet(1, True)) == 389_040 - 2 * 32 * 9


@pytest.mark.parametrize("height", [12, 13, 24, 31, 100])
def test_pnet_map_size_follows_ceil_pooling(height: int) -> None:
    prob, bbox, lm = PNet(1)(torch.zeros(1, 1, height, 2 * height))
    rows = int(np.ceil((height - 2) / 2)) - 4
    cols = int(np.ceil((2 * height - 2) / 2)) - 4
    assert prob.shape == (1, 2, rows, cols)
    assert bbox.shape == (1, 4, rows, cols)
    assert lm is not None and lm.shape == (1, 10, rows, cols)
    assert torch.allclose(prob.sum(1), torch.ones(1, rows, cols))


def test_fc_input_sizes_576_and_1152_need_ceil_mode() -> None:
    assert RNet(1).dense4.in_features == 576
    assert ONet(1).dense5.in_features == 1152
    floor_pool = torch.nn.MaxPool2d(3, 2, ceil_mode=False)
    # the same R-Net trunk with floor pooling would give 64 x 2 x 2 = 256 features
    x = floor_pool(torch.zeros(1, 28, 22, 22))
    x = floor_pool(torch.zeros(1, 48, x.shape[2] - 2, x.shape[3] - 2))
    assert 64 * (x.shape[2] - 1) * (x.shape[3] - 1) == 256


def _run(path: Path, x: np.ndarray) -> dict[str, np.ndarray]:
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(names, {"image": x}), strict=True))


def test_onnx_export_matches_torch_with_dynamic_pnet_size_and_batch(tmp_path: Path) -> None:
    torch.manual_seed(3)
    rng = np.random.default_rng(3)
    for stage, shapes in (
        ("pnet", [(1, 1, 12, 12), (2, 1, 37, 53)]),
        ("rnet", [(1, 1, 24, 24), (5, 1, 24, 24)]),
        ("onet", [(1, 1, 48, 48), (3, 1, 48, 48)]),
    ):
        net = build(stage, in_channels=1, landmarks=True).eval()
        path = export_onnx(net, stage, tmp_path / f"{stage}.onnx")
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        assert [i.name for i in sess.get_inputs()] == ["image"]
        assert [o.name for o in sess.get_outputs()] == ["prob", "bbox", "landmarks"]
        for shape in shapes:
            x = rng.uniform(-1, 1, shape).astype(np.float32)
            got = _run(path, x)
            with torch.no_grad():
                want = net(torch.from_numpy(x))
            for name, ref in zip(("prob", "bbox", "landmarks"), want, strict=True):
                assert ref is not None
                np.testing.assert_allclose(got[name], ref.numpy(), atol=2e-5, rtol=1e-4)


def test_nets_without_landmark_head_export_two_outputs(tmp_path: Path) -> None:
    path = export_onnx(RNet(3, landmarks=False), "rnet", tmp_path / "rnet.onnx")
    out = _run(path, np.zeros((2, 3, 24, 24), np.float32))
    assert sorted(out) == ["bbox", "prob"]
    assert out["prob"].shape == (2, 2)
