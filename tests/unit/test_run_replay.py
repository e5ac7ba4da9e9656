"""A recording made by the engine replays through the real replay camera backend and reproduces the run.

The measurer here is a deterministic function of the image alone (a bead whose width follows the stripe's
brightness), so what the replay measures can only agree with the run if the frames, the recorded poses,
the calibration copies and the recipe all come back exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from station.calibration.files import HandEyeCalibration, StereoCalibration, save_hand_eye, save_stereo
from station.errors import InputError
from station.interfaces import FramePair
from station.measure.bead import bead_height_mm, bead_width_mm
from station.run.measure import MeasureOutcome
from station.run.replay import ReplayResult, replay
from tests.conftest import converging_rig
from tests.unit.test_run_engine import CAM2TCP, Cell, Harness


def image_measurer(pair: FramePair) -> MeasureOutcome:
    level = float(pair.left[20:28].mean()) / 25.0  # 200 -> 8 mm
    c = np.array([0.0, 0.0, 200.0])
    half = np.array([level / 2, 0.0, 0.0])
    kp = np.array([c - np.array([0.0, 3.0, 0.0]), c - half, c + half, c - half, c + half])
    return MeasureOutcome(True, kp, None, bead_width_mm(kp), bead_height_mm(kp), None, 0.9)


def _record(tmp_path: Path) -> tuple[Harness, Path]:
    save_stereo(tmp_path / "stereo.yaml", StereoCalibration(converging_rig(), 0.2))
    save_hand_eye(tmp_path / "hand_eye.yaml", HandEyeCalibration(CAM2TCP, "test"))
    h = Harness(tmp_path)
    h.measurer = image_measurer
    original = Cell.camera.on_trigger if Cell.camera else None
    assert original is not None

    def brighter(ev):  # type: ignore[no-untyped-def]
        original(ev)
        pair = h.camera.pairs.get(ev.trigger_id)
        if pair is not None and ev.trigger_id in (5, 6):
            pair.left[20:28] = 150  # two sections with a narrow bead: NOK

    h.camera.on_trigger = brighter  # type: ignore[method-assign]
    h.run(record_dir=tmp_path / "rec")
    return h, tmp_path / "rec"


def test_replay_reproduces_values_and_verdicts(tmp_path: Path) -> None:
    _, rec = _record(tmp_path)
    result = replay(rec, measurer=image_measurer)
    assert len(result.sections) == 21
    assert [r["verdict"] for r in result.sections].count("NOK") == 2
    assert result.verdicts_match and result.max_abs_diff == 0.0 and result.reproduced


def test_replay_notices_a_changed_frame(tmp_path: Path) -> None:
    import cv2

    _, rec = _record(tmp_path)
    frame = rec / "frames" / "000000_left.png"
    img = cv2.imread(str(frame), cv2.IMREAD_UNCHANGED)
    img[20:28] = 190
    cv2.imwrite(str(frame), img)
    result = replay(rec, measurer=image_measurer)
    assert not result.reproduced
    assert result.max_abs_diff == pytest.approx(0.4)


def test_a_folder_that_is_not_a_recording_is_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not a recording"):
        replay(tmp_path)


def test_rounding_differences_reproduce_and_real_ones_do_not() -> None:
    assert ReplayResult([], 1e-12, True, []).reproduced  # reordered floating-point arithmetic
    assert not ReplayResult([], 1e-3, True, []).reproduced  # a micrometre is a real change
    assert not ReplayResult([], 0.0, False, []).reproduced  # a verdict changed
