"""The shipped bead models follow the ONNX contract (DESIGN.md 6) and carry their provenance."""

from __future__ import annotations

import json

import cv2
import numpy as np
import onnxruntime as ort
import pytest

from simulators.optics import render_random_section
from station.measure.mtcnn import Cascade, _Net, default_model_dir
from station.measure.onnx_tuning import tune_graph


def test_shipped_models_follow_the_contract() -> None:
    folder = default_model_dir()
    for stage, size in (("pnet", None), ("rnet", 24), ("onet", 48)):
        sess = ort.InferenceSession(str(folder / f"{stage}.onnx"), providers=["CPUExecutionProvider"])
        (inp,) = sess.get_inputs()
        assert inp.name == "image" and inp.shape[1] == 1
        assert [o.name for o in sess.get_outputs()] == ["prob", "bbox", "landmarks"]
        if size is None:
            assert all(isinstance(d, str) for d in (inp.shape[0], inp.shape[2], inp.shape[3]))
            prob = sess.run(["prob"], {"image": np.zeros((1, 1, 30, 44), np.float32)})[0]
            assert prob.shape == (1, 2, 10, 17)
        else:
            assert isinstance(inp.shape[0], str) and inp.shape[2:] == [size, size]
            prob = sess.run(["prob"], {"image": np.zeros((3, 1, size, size), np.float32)})[0]
            assert prob.shape == (3, 2)
        np.testing.assert_allclose(prob.sum(axis=1), 1.0, atol=1e-5)


def test_shipped_folder_has_settings_and_provenance() -> None:
    folder = default_model_dir()
    prov = json.loads((folder / "provenance.json").read_text())
    assert prov["command"].startswith("station train mtcnn")
    assert isinstance(prov["seed"], int) and prov["started_utc"] and prov["finished_utc"]
    assert 0.0 < prov["held_out"]["recall"] <= 1.0
    cascade = Cascade()
    assert cascade.channels == 1
    assert cascade.min_size_px == json.loads((folder / "cascade.json").read_text())["min_size_px"]
    assert isinstance(cascade.detect(np.zeros((96, 128), np.uint8)), list)


# ------------------------------------------------------------------------------ tuned graphs (speed)
def _op_types(model: bytes) -> list[str]:
    import onnx

    return [n.op_type for n in onnx.load_from_string(model).graph.node]


@pytest.mark.parametrize("stage", ["pnet", "rnet", "onet"])
def test_tuned_sessions_give_the_model_files_outputs_bit_for_bit(stage: str) -> None:
    path = default_model_dir() / f"{stage}.onnx"
    plain = _Net(path, 1, tune=False)
    tuned = _Net(path, 1, landmarks=stage == "onet", heads=stage == "pnet")
    model = tune_graph(
        path.read_bytes(), () if stage == "onet" else ("landmarks",), merge_heads=stage == "pnet"
    )
    ops = _op_types(model)
    assert "PRelu" not in ops and "PRelu" in _op_types(path.read_bytes())  # the rewrite happened ...
    assert ("Softmax" in ops) == (stage != "pnet")  # ... and P-Net's map-wide Softmax is gone
    assert tuned.has_heads == (stage == "pnet") and tuned.has_landmarks == (stage == "onet")
    rng = np.random.default_rng(7)
    shape = (1, 1, 57, 83) if stage == "pnet" else (40, 1, *(2 * [24 if stage == "rnet" else 48]))
    for spread in (0.3, 1.0, 3.0):  # mostly negative pre-activations ... to both signs
        batch = (rng.standard_normal(shape) * spread - 0.5).astype(np.float32)
        want, got = plain.run(batch), tuned.run(batch)
        for a, b in zip(want, got, strict=False):  # P-/R-Net: landmarks dropped from the tuned session
            np.testing.assert_array_equal(a, b)


def test_tuned_pnet_stage_gives_the_plain_sessions_boxes_exactly() -> None:
    """Merged heads, the logit pre-filter and the one Softmax run keep P-Net's candidates exactly."""
    cascade = Cascade()
    plain = Cascade()
    plain.pnet = _Net(default_model_dir() / "pnet.onnx", 1, tune=False)
    assert cascade.pnet.has_heads and not plain.pnet.has_heads
    for seed in (3, 4):
        image = render_random_section(seed).left
        integral = cv2.integral(image)
        want = plain.stage1(image, True, integral)
        got = cascade.stage1(image, True, integral)
        assert len(want) > 0
        np.testing.assert_array_equal(got, want)


def test_softmax_model_runs_the_rows_alone() -> None:
    net = _Net(default_model_dir() / "pnet.onnx", 1, heads=True)
    logits = np.array([[0.0, 0.0], [1.0, -1.0], [-30.0, 30.0]], np.float32)
    prob = net.softmax(logits)
    np.testing.assert_allclose(prob[:, 1], [0.5, 1 / (1 + np.e**2), 1.0], rtol=1e-6)
    np.testing.assert_array_equal(net.softmax(logits[1:2]), prob[1:2])
    assert net.softmax(np.zeros((0, 2), np.float32)).shape == (0, 2)


def test_tune_graph_rejects_what_is_not_a_model() -> None:
    with pytest.raises(ValueError):
        tune_graph(b"\x0f\x01")


def test_rnet_channels_are_padded_to_the_blocked_layout_with_the_same_bits() -> None:
    import onnx
    from onnx import numpy_helper

    path = default_model_dir() / "rnet.onnx"
    padded = onnx.load_from_string(tune_graph(path.read_bytes(), ("landmarks",), pad_channels=True))
    weights = {i.name: numpy_helper.to_array(i) for i in padded.graph.initializer}
    convs = [n for n in padded.graph.node if n.op_type == "Conv"]
    w1, w2 = weights[convs[0].input[1]], weights[convs[1].input[1]]
    assert w1.shape[0] == 32 and w2.shape[1] == 32  # 28 filters + 4 zero ones, and their zero weights
    assert not w1[28:].any() and not w2[:, 28:].any()
    plain = _Net(path, 1, tune=False)
    fast = _Net(path, 1, landmarks=False)
    batch = np.random.default_rng(11).standard_normal((33, 1, 24, 24)).astype(np.float32)
    for a, b in zip(plain.run(batch), fast.run(batch), strict=False):
        np.testing.assert_array_equal(a, b)


def test_keypoint_boxes_change_the_detected_box_but_not_the_measurement(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    """The pipeline frames its stripe search with O-Net's regressed box either way, so switching the bead
    box to the key points (better recall at IoU 0.5) leaves every measured figure as it was."""
    from station.measure.pipeline import BeadMeasurer

    plain_dir = tmp_path_factory.mktemp("plain")
    framed_dir = tmp_path_factory.mktemp("framed")
    settings = json.loads((default_model_dir() / "cascade.json").read_text())
    for folder, margin in ((plain_dir, None), (framed_dir, 4.0)):
        for name in ("pnet.onnx", "rnet.onnx", "onet.onnx"):
            (folder / name).write_bytes((default_model_dir() / name).read_bytes())
        doc = {k: v for k, v in settings.items() if k != "keypoint_box_margin_px"}
        if margin is not None:
            doc["keypoint_box_margin_px"] = margin
        (folder / "cascade.json").write_text(json.dumps(doc))
    plain, framed = Cascade(plain_dir), Cascade(framed_dir)
    assert plain.keypoint_box_margin_px is None and framed.keypoint_box_margin_px == 4.0
    measured = 0
    for seed in (11, 12, 13, 14):
        pair = render_random_section(seed, bead_present=True)
        dets = framed.detect(pair.left)
        for det in dets:
            assert det.keypoints_px is not None and det.regressed_box_px is not None
            hull = [*(det.keypoints_px.min(axis=0) - 4.0), *(det.keypoints_px.max(axis=0) + 4.0)]
            np.testing.assert_allclose(det.box_px, hull, atol=1e-9)
        if dets:
            assert dets[0].regressed_box_px == plain.detect(pair.left)[0].box_px
        a = BeadMeasurer(pair.stereo, plain).measure(pair.left, pair.right)
        b = BeadMeasurer(pair.stereo, framed).measure(pair.left, pair.right)
        assert a.detected == b.detected and a.flags == b.flags
        if a.detected:
            measured += 1
            assert a.width_mm == pytest.approx(b.width_mm, abs=1e-9)
            assert a.height_mm == pytest.approx(b.height_mm, abs=1e-9)
    assert measured >= 2


# ------------------------------------------------------------------------------ L-Net (key-point stage)
def test_shipped_lnet_follows_its_contract_and_its_tuned_session_the_file() -> None:
    from station.measure.mtcnn import _session, measurement_cascade

    path = default_model_dir() / "lnet.onnx"
    plain = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (inp,) = plain.get_inputs()
    assert inp.name == "image" and inp.shape[1:] == [5, 48, 48] and isinstance(inp.shape[0], str)
    assert [o.name for o in plain.get_outputs()] == ["landmarks"]
    batch = np.random.default_rng(3).standard_normal((4, 5, 48, 48)).astype(np.float32)
    tuned = _session(tune_graph(path.read_bytes()), "lnet", 1)
    want = plain.run(["landmarks"], {"image": batch})[0]
    assert np.array_equal(tuned.run(["landmarks"], {"image": batch})[0], want)
    settings = json.loads((default_model_dir() / "cascade.json").read_text())
    assert Cascade().keypoint_passes == tuple(settings["keypoint_passes"]) and Cascade().lnet is not None
    assert measurement_cascade().keypoint_passes == () and measurement_cascade().lnet is None


def test_shipped_lnet_brings_the_toes_closer_to_the_truth_than_o_net() -> None:
    from station.measure.mtcnn import measurement_cascade

    with_lnet, onet_only = Cascade(), measurement_cascade()
    errors: dict[str, list[float]] = {"lnet": [], "onet": []}
    for seed in range(20261300, 20261312):
        pair = render_random_section(seed)
        if not pair.truth.get("bead_present", True):
            continue
        truth = np.asarray(pair.truth["keypoints_left_px"])
        for name, cascade in (("lnet", with_lnet), ("onet", onet_only)):
            found = cascade.detect(pair.left)
            if found and found[0].keypoints_px is not None:
                errors[name].extend(np.linalg.norm(found[0].keypoints_px[1:] - truth[1:], axis=1).tolist())
    assert len(errors["lnet"]) >= 24 and len(errors["onet"]) >= 24
    assert np.median(errors["lnet"]) < 0.75 * np.median(errors["onet"])
