"""``station mtcnn detect|eval``: the documented JSON, the RGB path for 3-channel models, and refusals."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import matplotlib.cbook
import numpy as np
import pytest
import torch

from station.cli import main
from station.measure import mtcnn
from station.measure.mtcnn import Cascade, default_model_dir, read_settings
from station.train.export import export_cascade
from station.train.face_weights import load_face_net
from station.train.samples import iou

# docs/mtcnn.md 4.3: the reference detection on grace_hopper.jpg (0-based), landmarks x then y.
FACE_BOX = np.array([175.65, 117.01, 356.03, 336.52])
FACE_POINTS = np.array([[220.82, 309.42, 268.28, 232.92, 305.94], [192.31, 185.10, 237.75, 278.53, 274.14]]).T
FACE_ARGS = ["--min-size", "20", "--thresholds", "0.6", "0.7", "0.7", "--factor", "0.709"]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny dataset written by the real `station sim render` verb."""
    out = tmp_path_factory.mktemp("render") / "data"
    assert main(["sim", "render", "--out", str(out), "--n", "4", "--seed", "7310"]) == 0
    return out


@pytest.fixture(scope="module")
def face_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The original MTCNN face weights (3-channel) through our export."""
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("face")
    export_cascade({s: load_face_net(s) for s in ("pnet", "rnet", "onet")}, folder)
    return folder


def _run_json(argv: list[str], capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    assert main(argv) == 0
    doc: dict[str, Any] = json.loads(capsys.readouterr().out)
    return doc


def _truths(folder: Path) -> dict[str, dict[str, Any]]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("[0-9]*.json"))}


def test_registering_the_verb_imports_no_cascade_runtime() -> None:
    code = (
        "import sys, station.cli.mtcnn; "
        "heavy = [m for m in ('onnxruntime', 'cv2', 'torch') if m in sys.modules]; "
        "assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_detect_prints_zero_based_boxes_and_five_landmarks_inside_the_image(
    rendered: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    found = 0
    for stem, truth in _truths(rendered).items():
        if not truth["bead_present"]:
            continue
        image_path = rendered / f"{stem}_L.png"
        doc = _run_json(["mtcnn", "detect", str(image_path), "--json"], capsys)
        assert list(doc) == ["detections"]
        width, height = truth["image_size"]
        for det in doc["detections"]:
            # the shipped cascade reports the stripe's key points and the networks' beside them
            assert sorted(det) in (
                ["box", "landmarks", "score"],
                ["box", "landmarks", "network_landmarks", "score"],
            )
            x1, y1, x2, y2 = det["box"]
            assert 0.0 <= x1 < x2 <= width - 1 and 0.0 <= y1 < y2 <= height - 1
            assert 0.0 < det["score"] <= 1.0
            assert np.asarray(det["landmarks"]).shape == (5, 2)
        if doc["detections"]:
            best = doc["detections"][0]
            assert iou(np.asarray(truth["bbox_left_px"]), np.asarray([best["box"]]))[0] >= 0.5
            error_px = np.linalg.norm(
                np.asarray(best["landmarks"]) - np.asarray(truth["keypoints_left_px"]), axis=1
            )
            assert np.median(error_px) < 15.0  # the right points in 0-based pixels, not merely five numbers
            grey = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
            assert grey is not None
            direct = [d.to_dict() for d in Cascade(default_model_dir()).detect(grey)]
            assert doc["detections"] == direct  # JSON round-trips floats exactly
            found += 1
            break
    assert found == 1, "no rendered bead was detected by the shipped models"


def test_detect_without_json_prints_a_readable_summary(
    rendered: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    image = rendered / "0000_L.png"
    assert main(["mtcnn", "detect", str(image), "--thresholds", "0.6", "0.7", "0.7"]) == 0
    out = capsys.readouterr().out
    assert "detection(s) in" in out and str(image) in out and "1-channel" in out
    passes = read_settings(default_model_dir())["keypoint_passes"]
    assert f"L-Net passes {passes}" in out  # which key points these are
    assert main(["mtcnn", "detect", str(image), "--keypoint-passes"]) == 0
    assert "O-Net points" in capsys.readouterr().out


def test_three_channel_models_get_the_image_in_rgb_and_find_grace_hopper(
    face_models: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    path = str(matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False))
    seen: list[np.ndarray] = []
    real = mtcnn.Cascade.detect

    def spy(self: Cascade, image_u8: np.ndarray) -> list[mtcnn.Detection]:
        seen.append(image_u8)
        return real(self, image_u8)

    monkeypatch.setattr(mtcnn.Cascade, "detect", spy)
    doc = _run_json(["mtcnn", "detect", "--models", str(face_models), *FACE_ARGS, path, "--json"], capsys)
    bgr = cv2.imread(path)
    assert bgr is not None
    np.testing.assert_array_equal(seen[0], cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    assert len(doc["detections"]) == 1
    face = doc["detections"][0]
    # BGR instead of RGB moves the box by 2-7 px and the landmarks by up to 5 px: 1 px tells them apart.
    np.testing.assert_allclose(face["box"], FACE_BOX, atol=1.0)
    np.testing.assert_allclose(face["landmarks"], FACE_POINTS, atol=1.0)


def test_eval_reports_recall_precision_per_point_errors_and_time(
    rendered: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc = _run_json(["mtcnn", "eval", "--data", str(rendered), "--json"], capsys)
    truths = _truths(rendered)
    assert doc["pairs"] == 4 and doc["images"] == 8
    assert doc["beads"] == 2 * sum(bool(t["bead_present"]) for t in truths.values())
    assert 0.0 <= doc["recall"] <= 1.0 and 0.0 <= doc["precision"] <= 1.0
    assert doc["recall"] > 0.0
    assert sorted(doc["keypoint_error_px"]) == ["A", "B", "C", "D", "E"]
    for stats in doc["keypoint_error_px"].values():
        assert 0.0 <= stats["median_px"] <= stats["p95_px"] <= stats["max_px"]
        for part in ("along", "across"):  # the parts of a distance are no larger than it
            assert 0.0 <= stats[f"{part}_median_px"] <= stats[f"{part}_p95_px"] <= stats["max_px"]
    assert doc["time_per_image_ms"]["median"] > 0.0 and doc["cpu_time_per_image_ms"]["median"] > 0.0
    assert doc["thresholds"] == read_settings(default_model_dir())["thresholds"] and doc["match_iou"] == 0.5
    glues = {t["glue"] for t in truths.values() if t["bead_present"]}
    assert glues <= set(doc["per_glue"])
    assert sum(g["beads"] for g in doc["per_glue"].values()) == doc["beads"]

    assert main(["mtcnn", "eval", "--data", str(rendered), "--limit", "1"]) == 0
    out = capsys.readouterr().out
    assert "2 images (1 pairs" in out and "recall" in out and "median" in out


def test_eval_echoes_the_plain_stripe_skip_and_finds_the_same_without_it(
    rendered: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    on = _run_json(["mtcnn", "eval", "--data", str(rendered), "--json"], capsys)
    args = ["mtcnn", "eval", "--data", str(rendered), "--skip-plain-stripe", "off", "--json"]
    off = _run_json(args, capsys)
    assert on["skip_plain_stripe"] is True and off["skip_plain_stripe"] is False
    for key in ("beads", "detections", "recall", "precision", "keypoint_error_px"):
        assert on[key] == off[key]
    with pytest.raises(SystemExit) as exit_info:
        main(["mtcnn", "eval", "--data", str(rendered), "--skip-plain-stripe", "maybe"])
    assert exit_info.value.code == 2 and "--skip-plain-stripe" in capsys.readouterr().err


def test_eval_with_stripe_keypoints_reports_them_and_the_networks_own(
    rendered: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    off = _run_json(["mtcnn", "eval", "--data", str(rendered), "--stripe-keypoints", "off", "--json"], capsys)
    on = _run_json(["mtcnn", "eval", "--data", str(rendered), "--json"], capsys)  # the shipped default
    assert off["stripe_keypoints"] is False and on["stripe_keypoints"] is True
    assert off["network_keypoint_error_px"] == off["keypoint_error_px"]  # off: the networks' points
    # the stripe read from O-Net's points: L-Net ran for none of these beads (it runs where that fails)
    onet_only = ["--keypoint-passes", "--stripe-keypoints", "off"]
    onet = _run_json(["mtcnn", "eval", "--data", str(rendered), *onet_only, "--json"], capsys)
    assert on["network_keypoint_error_px"] == onet["keypoint_error_px"]
    assert onet["keypoint_error_px"] != off["keypoint_error_px"]
    assert on["keypoint_error_px"] != on["network_keypoint_error_px"]
    # the toes from the stripe: every one within a pixel, and the worst of them better than the networks'
    worst = {
        doc["stripe_keypoints"]: [doc["keypoint_error_px"][p]["max_px"] for p in "BCDE"] for doc in (on, off)
    }
    assert max(worst[True]) < 1.0 and max(worst[True]) < max(worst[False])
    assert main(["mtcnn", "eval", "--data", str(rendered)]) == 0
    out = capsys.readouterr().out
    assert "from the stripe" in out and "the networks' own key points" in out


def test_unreadable_or_missing_image_is_an_input_error_naming_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not a png at all")
    assert main(["mtcnn", "detect", str(broken), "--json"]) == 2
    err = capsys.readouterr().err
    assert str(broken) in err and "INPUT" in err and len(err.strip().splitlines()) == 1
    assert main(["mtcnn", "detect", str(tmp_path / "absent.png")]) == 2
    assert "absent.png" in capsys.readouterr().err


def test_bad_thresholds_and_cascade_settings_are_refused(
    rendered: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    image = str(rendered / "0000_L.png")
    assert main(["mtcnn", "detect", image, "--thresholds", "0.6", "1.5", "0.7"]) == 2
    assert "--thresholds" in capsys.readouterr().err
    assert main(["mtcnn", "detect", image, "--thresholds", "nan", "0.7", "0.7"]) == 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:  # argparse: two values for three stages
        main(["mtcnn", "detect", image, "--thresholds", "0.6", "0.7"])
    assert exit_info.value.code == 2
    assert main(["mtcnn", "detect", image, "--factor", "1.2"]) == 2
    assert "factor" in capsys.readouterr().err
    assert main(["mtcnn", "detect", image, "--keypoint-passes", "0.5", "3"]) == 2
    assert "--keypoint-passes" in capsys.readouterr().err
    assert main(["mtcnn", "detect", image, "--wide-levels", "3"]) == 2
    assert "--wide-levels" in capsys.readouterr().err
    assert main(["mtcnn", "detect", image, "--wide-levels", "1", "100"]) == 2
    assert "wide_levels" in capsys.readouterr().err
    assert main(["mtcnn", "detect", image, "--fallback-min-size", "5"]) == 2
    assert "fallback_min_size_px" in capsys.readouterr().err


def test_wide_levels_on_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from simulators.optics import pair_seed, render_random_section

    # tuning set 930000 item 171: a flat white bead (80 x 13 px) that only the wide levels frame
    image = tmp_path / "flat.png"
    cv2.imwrite(str(image), render_random_section(pair_seed(930000, 171), glue=None).right)
    assert len(_run_json(["mtcnn", "detect", str(image), "--json"], capsys)["detections"]) == 1
    off = _run_json(
        [
            "mtcnn",
            "detect",
            str(image),
            "--wide-levels",
            "--fallback-min-size",
            "0",
            "--stripe-keypoints",
            "off",
            "--json",
        ],
        capsys,
    )
    assert off["detections"] == []


def test_detect_with_no_keypoint_passes_prints_o_nets_points(
    rendered: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    stem = next(k for k, t in _truths(rendered).items() if t["bead_present"])
    image = str(rendered / f"{stem}_L.png")
    doc = _run_json(["mtcnn", "detect", image, "--keypoint-passes", "--json"], capsys)
    grey = cv2.imread(image, cv2.IMREAD_GRAYSCALE)
    assert grey is not None
    published = [d.to_dict() for d in Cascade(default_model_dir(), keypoint_passes=()).detect(grey)]
    assert published and doc["detections"] == published


def test_eval_refuses_missing_and_empty_folders_and_unreadable_images(
    rendered: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["mtcnn", "eval", "--data", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert "nowhere" in err and "station sim render" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["mtcnn", "eval", "--data", str(empty)]) == 2
    assert "NNNN.json" in capsys.readouterr().err
    copy = tmp_path / "copy"
    shutil.copytree(rendered, copy)
    (copy / "0000_R.png").write_bytes(b"\x89PNG truncated")
    assert main(["mtcnn", "eval", "--data", str(copy), "--limit", "1"]) == 2
    assert str(copy / "0000_R.png") in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "0000.json").write_text(json.dumps({"bead_present": True, "bbox_left_px": [1, 2, 3, 4]}))
    assert main(["mtcnn", "eval", "--data", str(bad)]) == 2
    assert "keypoints_left_px" in capsys.readouterr().err
    (copy / "0000_R.png").unlink()
    assert main(["mtcnn", "eval", "--data", str(copy), "--limit", "1"]) == 2
    err = capsys.readouterr().err
    assert "missing image" in err and "0000_R.png" in err


def test_a_missing_model_file_is_a_config_error_naming_it(
    rendered: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    models = tmp_path / "models"
    models.mkdir()
    for name in ("pnet.onnx", "rnet.onnx"):
        shutil.copy(default_model_dir() / name, models / name)
    for verb in (["detect", str(rendered / "0000_L.png")], ["eval", "--data", str(rendered)]):
        assert main(["mtcnn", *verb, "--models", str(models)]) == 2
        err = capsys.readouterr().err
        assert "CONFIG" in err and str(models / "onet.onnx") in err
    assert main(["mtcnn", "detect", str(rendered / "0000_L.png"), "--models", str(tmp_path / "none")]) == 2
    assert "pnet.onnx" in capsys.readouterr().err
