"""Datasets on disk: ``station sim render`` and ``write_dataset`` write NNNN_L/NNNN_R/NNNN.json + stereo.yaml,
``read_dataset`` reads them back, and the same seed writes the same bytes."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from simulators.optics import TRUTH_KEYS, default_rig, read_dataset, render_random_section
from simulators.optics.dataset import pair_names, pair_seed, stem_width
from station.calibration.files import load_stereo
from station.cli import main
from station.errors import InputError


def test_names_have_four_digits_and_grow_past_9999() -> None:
    assert pair_names(7) == ("0007_L.png", "0007_R.png", "0007.json")
    assert stem_width(0) == 4 and stem_width(9999) == 4
    assert stem_width(10000) == 5
    assert pair_names(10000, stem_width(10000))[0] == "10000_L.png"
    assert pair_names(42, stem_width(12345))[2] == "00042.json"


def test_station_sim_render_is_reproducible_and_reads_back(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["--n", "2", "--seed", "5", "--glue", "blue", "--json"]
    assert main(["sim", "render", "--out", str(tmp_path / "a"), *args]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["count"] == 2 and doc["glue"] == "blue"
    assert main(["sim", "render", "--out", str(tmp_path / "b"), *args]) == 0
    names = sorted(f.name for f in (tmp_path / "a").iterdir())
    assert names == ["0000.json", "0000_L.png", "0000_R.png", "0001.json", "0001_L.png", "0001_R.png",
                     "stereo.yaml"]  # fmt: skip
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    st = load_stereo(tmp_path / "a" / "stereo.yaml")
    true_rig = default_rig().stereo_rig
    assert np.allclose(st.rig.R, true_rig.R, atol=1e-12) and np.allclose(st.rig.T, true_rig.T, atol=1e-9)
    items = list(read_dataset(tmp_path / "a"))
    assert len(items) == 2
    for i, (left, right, truth) in enumerate(items):
        assert left.shape == (1024, 1280) and right.dtype == np.uint8
        assert tuple(truth) == TRUTH_KEYS and truth["glue"] == "blue"
        # the files hold exactly what the renderer made for item i
        again = render_random_section(pair_seed(5, i), glue="blue")
        assert np.array_equal(left, again.left) and np.array_equal(right, again.right)
        assert truth == json.loads(json.dumps(again.truth))


def test_station_sim_render_takes_the_cell_rig_config(tmp_path: Path) -> None:
    rig_yaml = tmp_path / "rig.yaml"
    rig_yaml.write_text("rig:\n  laser:\n    fan_angle_deg: 24.0\n", encoding="utf-8")
    world_yaml = tmp_path / "world.yaml"
    world_yaml.write_text("rig: rig.yaml\nseed: 3\n", encoding="utf-8")
    out = tmp_path / "ds"
    assert main(["sim", "render", "--out", str(out), "--n", "0", "--config", str(world_yaml)]) == 0
    assert (out / "stereo.yaml").exists()
    bad = tmp_path / "bad.yaml"
    bad.write_text("rig:\n  laser:\n    fan_angle_deg: -3\n", encoding="utf-8")
    assert main(["sim", "render", "--out", str(out), "--n", "1", "--config", str(bad)]) == 2
    assert main(["sim", "render", "--out", str(out), "--n", "-1"]) == 2


def test_read_dataset_accepts_the_old_names_and_rejects_broken_folders(tmp_path: Path) -> None:
    img = np.full((4, 6), 9, np.uint8)
    cv2.imwrite(str(tmp_path / "000003_left.png"), img)
    cv2.imwrite(str(tmp_path / "000003_right.png"), img + 1)
    (tmp_path / "000003.json").write_text(json.dumps({"bead_present": False}), encoding="utf-8")
    ((left, right, truth),) = list(read_dataset(tmp_path))
    assert int(left[0, 0]) == 9 and int(right[0, 0]) == 10 and truth == {"bead_present": False}
    with pytest.raises(InputError):
        list(read_dataset(tmp_path / "missing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError):
        list(read_dataset(tmp_path / "empty"))
    (tmp_path / "000004.json").write_text("{}", encoding="utf-8")
    with pytest.raises(InputError, match="000004"):
        list(read_dataset(tmp_path))
