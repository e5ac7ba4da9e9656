"""The shipped bead models follow the ONNX contract (DESIGN.md 6) and carry their provenance."""

from __future__ import annotations

import json

import numpy as np
import onnxruntime as ort

from station.measure.mtcnn import Cascade, default_model_dir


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
