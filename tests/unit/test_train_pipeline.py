"""Training smoke test: tiny rendered-like data, a few steps, export, and the cascade runs the result."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from station.measure.mtcnn import Cascade, default_model_dir, measurement_cascade
from station.train.pipeline import TrainConfig, train_cascade
from station.train.samples import squared_truth_box


@dataclass
class _Pair:
    left: np.ndarray
    right: np.ndarray
    truth: dict[str, Any]


def _stripe(rng: np.random.Generator, width: int, height: int) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """A bright line with a bump (the bead) on a dark background, and its exact key points."""
    img = np.full((height, width), 10, np.float32)
    y0 = rng.uniform(0.45, 0.6) * height
    half = rng.uniform(0.12, 0.2) * width
    bump = rng.uniform(0.08, 0.14) * height
    cx = rng.uniform(half + 6, width - half - 6)
    xs = np.arange(0.0, width, 0.5)
    u = (xs - cx) / half
    ys = y0 - np.where(np.abs(u) < 1, bump * (1 - u**2), 0.0)
    pts = np.round(np.column_stack([xs, ys]) * 16).astype(np.int32)
    cv2.polylines(img, [pts], False, 230, thickness=2, lineType=cv2.LINE_AA, shift=4)
    kp = np.array([[cx, y0 - bump], [cx - half, y0], [cx + half, y0], [cx - half, y0], [cx + half, y0]])
    return img.astype(np.uint8), kp, [cx - half, y0 - bump, cx + half, y0]


def fake_render(seed: int) -> _Pair:
    rng = np.random.default_rng(seed)
    left, kl, bl = _stripe(rng, 160, 128)
    right, kr, br = _stripe(rng, 160, 128)
    truth = {
        "glue": "test",
        "image_size": [160, 128],
        "bead_present": True,
        "bbox_left_px": bl,
        "bbox_right_px": br,
        "keypoints_left_px": kl.tolist(),
        "keypoints_right_px": kr.tolist(),
    }
    return _Pair(left, right, truth)


def test_train_cascade_smoke_writes_a_model_folder_the_cascade_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = TrainConfig(
        out_dir=tmp_path / "models",
        work_dir=tmp_path / "work",
        seed=3,
        train_pairs=4,
        eval_pairs=0,
        patches={"pnet": 210, "rnet": 105, "onet": 70},
        epochs={"pnet": 1, "rnet": 1, "onet": 1},
        lr=0.01,
        threads=1,
        command="test",
        lnet_per_bead=3,
        lnet_epochs=1,
        keypoint_passes=(0.4, 0.2),
    )
    prov = train_cascade(config, fake_render)
    for name in ("pnet.onnx", "rnet.onnx", "onet.onnx", "lnet.onnx", "cascade.json", "provenance.json"):
        assert (config.out_dir / name).is_file()
    doc = json.loads((config.out_dir / "provenance.json").read_text())
    assert doc["command"] == "test" and doc["seed"] == 3 and doc["landmark_reach"] == 0.0
    for stage in ("pnet", "rnet", "onet"):
        counts = doc["stages"][stage]["patches"]
        assert counts["neg"] > 0 and counts["pos"] > 0 and counts["landmark"] > 0
        assert doc["stages"][stage]["val"] > 0
    assert doc["held_out"] == {}
    assert doc["stages"]["lnet"]["samples"] == 3 * 8 and doc["stages"]["lnet"]["val"] > 0
    assert doc["cascade"]["keypoint_passes"] == [0.4, 0.2]
    # the settings file has every key the shipped one has, and the same measurement cascade
    written = json.loads((config.out_dir / "cascade.json").read_text())
    shipped = json.loads((default_model_dir() / "cascade.json").read_text())
    assert set(written) == set(shipped) and written["measurement"] == shipped["measurement"]
    assert measurement_cascade(config.out_dir).thresholds == (0.6, 0.4, 0.4)
    cascade = Cascade(config.out_dir)
    assert cascade.lnet is not None and cascade.keypoint_passes == (0.4, 0.2)
    assert cascade.channels == 1
    assert cascade.min_size_px == prov["cascade"]["min_size_px"] >= 12
    # the largest pyramid window kept: twice the widest (squared) bead, a multiple of 50 px
    widest_px = max(
        float(sq[2] - sq[0] + 1)
        for i in range(4)
        for side in ("left", "right")
        for sq in [squared_truth_box(np.asarray(fake_render(3_000_000 + i).truth[f"bbox_{side}_px"]))]
    )
    assert cascade.max_size_px is not None and cascade.max_size_px % 50 == 0
    assert 2 * widest_px <= cascade.max_size_px < 2 * widest_px + 50
    assert cascade.stripe_band and cascade.band_margin == 0.0
    assert cascade.has_second_pass and cascade.wide_levels == (3.0, 100.0)  # as the shipped models run
    assert cascade.keypoint_box_margin_px is not None and cascade.keypoint_box_margin_px >= 0.0
    assert isinstance(cascade.detect(fake_render(99).left), list)
    # rendered images are cached in the work folder, never in the model folder
    assert len(list((config.work_dir / "images").glob("*_left.png"))) == 4
    # a rerun with identical settings reuses every trained stage; a changed O-Net retrains only O-Net
    again = train_cascade(config, fake_render)
    assert all(again["stages"][s].get("reused_from_cache") for s in ("pnet", "rnet", "onet", "lnet"))
    config.epochs["onet"] = 2
    third = train_cascade(config, fake_render)
    assert third["stages"]["rnet"].get("reused_from_cache")
    assert not third["stages"]["onet"].get("reused_from_cache")
    assert len(third["stages"]["onet"]["history"]) == 2
    assert third["stages"]["lnet"].get("reused_from_cache")  # L-Net trains on the truth, not on O-Net
    # a change to the patch recipe retrains L-Net (its constants are part of the key)
    import station.train.lnet_samples as recipe

    monkeypatch.setattr(recipe, "UNIFORM_REACH", 0.4)
    changed = train_cascade(config, fake_render)
    assert not changed["stages"]["lnet"].get("reused_from_cache")
    assert changed["stages"]["lnet"]["sampling"]["uniform_reach"] == 0.4
    # without L-Net the out folder loses its old lnet.onnx: it would run beside stages it was not made with
    config.lnet_per_bead = 0
    fourth = train_cascade(config, fake_render)
    assert "lnet" not in fourth["stages"] and not (config.out_dir / "lnet.onnx").exists()
    assert Cascade(config.out_dir).lnet is None


def test_train_verb_registers_without_importing_torch() -> None:
    code = (
        "import sys, argparse; import station.cli.train as t; p = argparse.ArgumentParser(); "
        "t.register(p.add_subparsers()); assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    out = subprocess.run(
        [sys.executable, "-m", "station.cli", "train", "mtcnn", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    assert "--out" in out and "--patches" in out


def test_the_keypoint_box_margin_is_how_far_the_truth_boxes_reach_beyond_the_key_points() -> None:
    from station.train.pipeline import derive_keypoint_box_margin_px
    from station.train.samples import Truth

    rng = np.random.default_rng(0)
    items = []
    for _ in range(5):
        kp = rng.uniform(100, 300, (5, 2))
        box = np.concatenate([kp.min(axis=0) - 4.0, kp.max(axis=0) + 4.0])
        items.append((np.zeros((2, 2), np.uint8), Truth(box, kp)))
    items.append((np.zeros((2, 2), np.uint8), Truth(None, None)))  # a gap image counts for nothing
    assert derive_keypoint_box_margin_px(items) == 4.0
    assert derive_keypoint_box_margin_px(items[-1:]) is None
    # a truth with a NaN toe and box (a render bug, fixed since) counts for nothing either, not as NaN
    broken = Truth(np.full(4, np.nan), np.vstack([kp[:3], [np.nan, np.nan], kp[4:]]))
    assert derive_keypoint_box_margin_px([*items, (np.zeros((2, 2), np.uint8), broken)]) == 4.0


def test_snapping_stores_a_pre_pool_prelu_slope_a_hair_under_zero_as_zero() -> None:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from station.train.export import snap_pre_pool_prelu

    def model(slopes: list[float], pooled: bool) -> bytes:
        nodes = [helper.make_node("PRelu", ["x", "a"], ["y"])]
        if pooled:
            nodes.append(helper.make_node("MaxPool", ["y"], ["z"], kernel_shape=[2, 2], strides=[2, 2]))
        out = "z" if pooled else "y"
        graph = helper.make_graph(
            nodes,
            "g",
            [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 4, 4])],
            [helper.make_tensor_value_info(out, TensorProto.FLOAT, None)],
            [numpy_helper.from_array(np.array(slopes, np.float32).reshape(2, 1, 1), "a")],
        )
        return helper.make_model(graph).SerializeToString()

    def slopes_of(data: bytes) -> np.ndarray:
        return numpy_helper.to_array(onnx.load_from_string(data).graph.initializer[0]).ravel()

    snapped, n = snap_pre_pool_prelu(model([-6.8e-5, 0.2], pooled=True))
    assert n == 1 and slopes_of(snapped).tolist() == [0.0, np.float32(0.2)]
    for kept in (
        model([-0.1, 0.2], pooled=True),
        model([-6.8e-5, -0.1], pooled=True),
        model([-6.8e-5, 0.2], pooled=False),
    ):
        # a real negative slope, one that would still leave a negative, or no pool after it: unchanged
        assert snap_pre_pool_prelu(kept) == (kept, 0)


def test_landmark_reach_is_part_of_every_stage_key_and_absent_keys_stay_valid(tmp_path: Path) -> None:
    from dataclasses import replace

    from station.train.pipeline import StageCache

    base = TrainConfig(out_dir=tmp_path / "m", work_dir=tmp_path / "w")
    reach = replace(base, landmark_reach=0.3)
    for stage in ("pnet", "rnet", "onet"):
        assert StageCache.key(stage, base, 30.0, "") != StageCache.key(stage, reach, 30.0, "")
    # a run without the setting keeps the key it had before the setting existed
    doc = {
        "stage": "onet",
        "seed": base.seed,
        "pairs": base.train_pairs,
        "patches": base.patches["onet"],
        "epochs": base.epochs["onet"],
        "lr": base.lr,
        "batch": base.batch_size,
        "val": base.val_fraction,
        "min_size_px": 30.0,
        "upstream": "",
    }
    old_key = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]
    assert StageCache.key("onet", base, 30.0, "") == old_key


def test_train_refuses_a_landmark_reach_outside_0_1_before_any_work(tmp_path: Path) -> None:
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "station.cli",
            "train",
            "mtcnn",
            "--out",
            str(tmp_path / "m"),
            "--landmark-reach",
            "1.5",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode != 0 and "--landmark-reach must lie in [0, 1]" in run.stderr
    assert not (tmp_path / "m").exists()
