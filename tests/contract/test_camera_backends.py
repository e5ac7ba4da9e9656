"""One StereoCamera contract, run on every camera backend that can run here (net, replay)."""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest

from drivers.camera.net import NetStereoCamera
from drivers.camera.replay import ReplayStereoCamera
from simulators.camera import VirtualStereoCameraServer
from simulators.camera.renderers import pattern_renderer
from station.errors import CommError
from station.interfaces import FramePair, StereoCamera, TriggerEvent
from station.run.recording import Recorder
from tests.contract.io_fixtures import connected_board, running_emulator

Fire = Callable[[], int]


def _net(stack: ExitStack, tmp_path: Path) -> tuple[StereoCamera, Fire]:
    emulator = stack.enter_context(running_emulator("socket", tmp_path))
    board = stack.enter_context(connected_board(emulator))
    server = stack.enter_context(VirtualStereoCameraServer(lambda: np.eye(4), pattern_renderer((96, 64))))
    server.attach(emulator)
    camera = NetStereoCamera(server.url)
    stack.callback(camera.close)

    def fire() -> int:
        time.sleep(0.001)  # past the previous pulse
        return board.trigger(100, 0).trigger_id

    return camera, fire


def _replay(stack: ExitStack, tmp_path: Path) -> tuple[StereoCamera, Fire]:
    recorder = Recorder(tmp_path / "rec")
    rng = np.random.default_rng(0)
    for seq in range(4):
        tid = seq + 1
        images = rng.integers(0, 255, (2, 64, 96), dtype=np.uint8)
        pair = FramePair(tid, images[0], images[1], t_exposure_s=float(seq), exposure_us=200)
        recorder.write_capture(
            seq=seq,
            section_id=f"s{seq}",
            event=TriggerEvent(tid, tid * 1000, float(seq)),
            pair=pair,
            tcp2base=np.eye(4),
            measurement={},
        )
    camera = ReplayStereoCamera(str(tmp_path / "rec"))
    stack.callback(camera.close)
    counter = itertools.count(1)
    return camera, lambda: next(counter)


@pytest.fixture(params=["net", "replay"])
def backend(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[StereoCamera, Fire]]:
    with ExitStack() as stack:
        yield {"net": _net, "replay": _replay}[request.param](stack, tmp_path)


def test_pairs_come_by_trigger_id(backend: tuple[StereoCamera, Fire]) -> None:
    camera, fire = backend
    assert isinstance(camera, StereoCamera)
    ids = [fire() for _ in range(3)]
    for tid in reversed(ids):
        pair = camera.wait_pair(tid, timeout_s=2.0)
        assert pair.trigger_id == tid
        assert pair.left.dtype == np.uint8 and pair.left.ndim == 2 and pair.left.shape == pair.right.shape
        assert np.isfinite(pair.t_exposure_s)


def test_a_trigger_without_frames_is_a_comm_error(backend: tuple[StereoCamera, Fire]) -> None:
    camera, _ = backend
    with pytest.raises(CommError):
        camera.wait_pair(10_000, timeout_s=0.05)
