"""ReplayStereoCamera serves what the station's Recorder wrote (DESIGN.md 6 recording format)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivers.camera.replay import ReplayStereoCamera
from station.errors import CommError, InputError
from station.interfaces import FramePair, StereoCamera, TriggerEvent
from station.run.recording import Recorder


def _record(folder: Path, trigger_ids: list[int]) -> list[FramePair]:
    recorder = Recorder(folder)
    pairs = []
    rng = np.random.default_rng(3)
    for seq, tid in enumerate(trigger_ids):
        pair = FramePair(
            trigger_id=tid,
            left=rng.integers(0, 255, (24, 32), dtype=np.uint8),
            right=rng.integers(0, 255, (24, 32), dtype=np.uint8),
            t_exposure_s=100.0 + seq,
            exposure_us=300,
        )
        event = TriggerEvent(tid, 1000 * tid, 100.0 + seq, 80.0, 200)
        recorder.write_capture(
            seq=seq,
            section_id=f"s{seq}",
            event=event,
            pair=pair,
            tcp2base=np.eye(4),
            measurement={"ok": True},
        )
        pairs.append(pair)
    return pairs


def test_serves_recorded_pairs_by_trigger_id(tmp_path: Path) -> None:
    recorded = _record(tmp_path / "rec", [5, 6, 7])
    cam = ReplayStereoCamera(str(tmp_path / "rec"))
    assert isinstance(cam, StereoCamera)
    for original in reversed(recorded):
        pair = cam.wait_pair(original.trigger_id, timeout_s=1.0)
        assert np.array_equal(pair.left, original.left) and np.array_equal(pair.right, original.right)
        assert pair.t_exposure_s == original.t_exposure_s and pair.exposure_us == 300
        assert pair.meta["recorded"]["section_id"].startswith("s")
    with pytest.raises(CommError, match="no capture of trigger 1"):
        cam.wait_pair(1, timeout_s=1.0)
    cam.close()


def test_order_matching_relabels_and_runs_out(tmp_path: Path) -> None:
    recorded = _record(tmp_path / "rec", [40, 41])
    cam = ReplayStereoCamera(str(tmp_path / "rec"), match="order")
    first = cam.wait_pair(1, timeout_s=1.0)
    assert first.trigger_id == 1 and np.array_equal(first.left, recorded[0].left)
    assert first.meta["recorded"]["trigger_id"] == 40
    assert np.array_equal(cam.wait_pair(2, timeout_s=1.0).right, recorded[1].right)
    with pytest.raises(CommError, match="no capture left"):
        cam.wait_pair(3, timeout_s=1.0)


def test_bad_recordings_name_file_and_field(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"events\.jsonl"):
        ReplayStereoCamera(str(tmp_path))
    (tmp_path / "events.jsonl").write_text('{"trigger_id": 1, "left": "a.png"}\n')
    with pytest.raises(InputError, match="field 'right'"):
        ReplayStereoCamera(str(tmp_path))
    (tmp_path / "events.jsonl").write_text("not json\n")
    with pytest.raises(InputError, match=":1:"):
        ReplayStereoCamera(str(tmp_path))
    (tmp_path / "events.jsonl").write_text(
        json.dumps({"trigger_id": 1, "left": "a.png", "right": "b.png"}) + "\n"
    )
    cam = ReplayStereoCamera(str(tmp_path))
    with pytest.raises(InputError, match=r"a\.png"):
        cam.wait_pair(1, timeout_s=1.0)
    with pytest.raises(InputError, match="match"):
        ReplayStereoCamera(str(tmp_path), match="random")
