"""OpenCVStereoCamera: construction errors, and software-synchronised capture from two video files."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera.opencv import OpenCVStereoCamera
from station.errors import DeviceError
from station.interfaces import StereoCamera


def _video(path: Path, levels: list[int]) -> str:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10, (64, 48), isColor=False)
    assert writer.isOpened()
    for level in levels:
        writer.write(np.full((48, 64), level, np.uint8))
    writer.release()
    return str(path)


def test_missing_devices_raise_device_error(tmp_path: Path) -> None:
    with pytest.raises(DeviceError, match="cannot open camera") as info:
        OpenCVStereoCamera(str(tmp_path / "none.avi"), str(tmp_path / "none.avi"))
    assert info.value.detail["source"].endswith("none.avi")
    with pytest.raises(DeviceError):
        OpenCVStereoCamera("/dev/video97", 98)
    with pytest.raises(DeviceError, match="trigger"):
        OpenCVStereoCamera(0, 1, trigger="sometimes")


def test_right_failure_releases_left(tmp_path: Path) -> None:
    left = _video(tmp_path / "l.avi", [10, 20])
    with pytest.raises(DeviceError, match=r"r\.avi"):
        OpenCVStereoCamera(left, str(tmp_path / "r.avi"))


def test_software_sync_pairs_frames_in_step(tmp_path: Path) -> None:
    left = _video(tmp_path / "l.avi", [40, 80, 120])
    right = _video(tmp_path / "r.avi", [200, 160, 120])
    cam = OpenCVStereoCamera(left, right, exposure_us=500)
    try:
        assert isinstance(cam, StereoCamera)
        pairs = [cam.wait_pair(tid, timeout_s=1.0) for tid in (1, 2, 3)]
    finally:
        cam.close()
    assert [p.trigger_id for p in pairs] == [1, 2, 3]
    assert all(p.left.ndim == 2 and p.left.dtype == np.uint8 for p in pairs)
    means = [(float(p.left.mean()), float(p.right.mean())) for p in pairs]
    for (ml, mr), (el, er) in zip(means, [(40, 200), (80, 160), (120, 120)], strict=True):
        assert abs(ml - el) < 6 and abs(mr - er) < 6
    assert pairs[0].meta["mode"] == "software"


@pytest.mark.hardware
def test_hardware_triggered_pair_from_real_cameras() -> None:
    """On the cell: two V4L2 cameras in external-trigger mode, fired by the IO board (needs hardware)."""
    import os

    from drivers.io_board import SerialIOBoard

    board = SerialIOBoard(os.environ["STATION_IO_URL"])
    cam = OpenCVStereoCamera(
        os.environ.get("STATION_CAM_LEFT", "0"), os.environ.get("STATION_CAM_RIGHT", "1"), trigger="hardware"
    )
    try:
        event = board.trigger(200, 0)
        pair = cam.wait_pair(event.trigger_id, timeout_s=1.0)
        assert pair.meta["skew_s"] < cam.sync_tolerance_s
    finally:
        cam.close()
        board.close()
