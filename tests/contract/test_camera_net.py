"""Trigger on the IO board emulator -> the virtual camera renders -> NetStereoCamera gets that pair."""

from __future__ import annotations

import statistics
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.camera.net import NetStereoCamera
from drivers.io_board import SerialIOBoard
from simulators.camera import VirtualStereoCameraServer
from simulators.camera.renderers import pattern_renderer
from simulators.io_board import IOBoardEmulator
from station.errors import CommError
from station.geometry import make_transform
from station.interfaces import StereoCamera
from tests.contract.io_fixtures import connected_board, running_emulator


class MovingPose:
    """A pose source that moves 1 mm in z per call, so each pair shows which pose it was rendered at."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self) -> np.ndarray:
        self.calls += 1
        return make_transform(np.zeros(3), [0.0, 0.0, float(self.calls)])


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[IOBoardEmulator]:
    with running_emulator("socket", tmp_path) as emu:
        yield emu


@pytest.fixture
def pose() -> MovingPose:
    return MovingPose()


@pytest.fixture
def server(emulator: IOBoardEmulator, pose: MovingPose) -> Iterator[VirtualStereoCameraServer]:
    srv = VirtualStereoCameraServer(
        pose,
        pattern_renderer((160, 120)),
        laser_source=lambda: emulator.last_trigger_power_pct > 0,
        exposure_us=400,
    )
    srv.attach(emulator)
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture
def board(emulator: IOBoardEmulator) -> Iterator[SerialIOBoard]:
    with connected_board(emulator) as b:
        yield b


@pytest.fixture
def camera(server: VirtualStereoCameraServer) -> Iterator[NetStereoCamera]:
    cam = NetStereoCamera(server.url, timeout_s=2.0)
    try:
        yield cam
    finally:
        cam.close()


def _stripe_row(image: np.ndarray) -> int:
    return int(np.argmax(image[:, 5]))


def test_triggered_pair_is_the_one_for_that_trigger(board: SerialIOBoard, camera: NetStereoCamera) -> None:
    assert isinstance(camera, StereoCamera)
    board.set_laser(True, 70.0)
    events = []
    for _ in range(3):
        events.append(board.trigger(200, 0))
        time.sleep(0.001)
    for n, event in reversed(list(enumerate(events, start=1))):  # any order: looked up by id
        pair = camera.wait_pair(event.trigger_id, timeout_s=2.0)
        assert pair.trigger_id == event.trigger_id
        assert pair.left.shape == (120, 160) and pair.right.dtype == np.uint8
        assert _stripe_row(pair.left) + 2 == 60 + n  # stripe centre row: rendered at trigger n's pose
        assert pair.meta["cam2base"][2][3] == n
        assert pair.meta["t_board_us"] == event.t_board_us
        assert abs(pair.t_exposure_s - event.t_host_s) < 0.05  # same instant, two clocks
        assert pair.exposure_us == 400


def test_laser_off_trigger_renders_dark(board: SerialIOBoard, camera: NetStereoCamera) -> None:
    event = board.trigger(200, 0)
    assert event.laser_power_pct == 0.0
    assert camera.wait_pair(event.trigger_id, timeout_s=2.0).left.max() < 50


def test_frame_timeout_is_a_comm_error(camera: NetStereoCamera) -> None:
    with pytest.raises(CommError, match="timeout") as info:
        camera.wait_pair(999, timeout_s=0.05)
    assert info.value.detail["server_code"] == "timeout"


def test_dropped_frame_times_out_and_next_one_arrives(
    board: SerialIOBoard, camera: NetStereoCamera, server: VirtualStereoCameraServer
) -> None:
    server.drop_next(1)
    lost = board.trigger(100, 0)
    time.sleep(0.001)
    kept = board.trigger(100, 0)
    with pytest.raises(CommError):
        camera.wait_pair(lost.trigger_id, timeout_s=0.1)
    assert camera.wait_pair(kept.trigger_id, timeout_s=2.0).trigger_id == kept.trigger_id
    assert server.counters["dropped"] == 1


def test_mismatched_trigger_id_is_refused(
    board: SerialIOBoard, camera: NetStereoCamera, server: VirtualStereoCameraServer
) -> None:
    event = board.trigger(100, 0)
    server.mislabel_next(1)
    with pytest.raises(CommError, match="asked for trigger") as info:
        camera.wait_pair(event.trigger_id, timeout_s=2.0)
    assert info.value.detail["received_trigger_id"] == event.trigger_id + 1
    assert camera.wait_pair(event.trigger_id, timeout_s=2.0).trigger_id == event.trigger_id


def test_client_side_deadline_when_server_stalls(emulator: IOBoardEmulator) -> None:
    """A server that accepts but never answers: the client's own deadline fires."""
    import socket

    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    try:
        with pytest.raises(CommError, match=r"cannot reach|no reply"):
            NetStereoCamera(f"tcp://127.0.0.1:{listener.getsockname()[1]}", timeout_s=0.2)
    finally:
        listener.close()


def test_render_failure_and_unreachable_server(emulator: IOBoardEmulator, board: SerialIOBoard) -> None:
    def broken(cam2base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise RuntimeError("optics exploded")

    with VirtualStereoCameraServer(lambda: np.eye(4), broken) as srv:
        srv.attach(emulator)
        cam = NetStereoCamera(srv.url)
        try:
            event = board.trigger(100, 0)
            with pytest.raises(CommError, match="render_failed"):
                cam.wait_pair(event.trigger_id, timeout_s=2.0)
        finally:
            cam.close()
        url = srv.url
    with pytest.raises(CommError, match="cannot reach"):
        NetStereoCamera(url, timeout_s=0.2)
    with pytest.raises(CommError, match="tcp://"):
        NetStereoCamera("http://127.0.0.1:1")


def test_cam2tcp_composition_and_eviction(emulator: IOBoardEmulator, board: SerialIOBoard) -> None:
    cam2tcp = make_transform(np.zeros(3), [0.0, 0.0, 7.0])
    seen: list[np.ndarray] = []

    def render(cam2base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        seen.append(cam2base)
        return np.zeros((4, 4), np.uint8), np.zeros((4, 4), np.uint8)

    with VirtualStereoCameraServer(
        lambda: make_transform(np.zeros(3), [1.0, 0, 0]), render, cam2tcp=cam2tcp, buffer_pairs=2
    ) as srv:
        srv.attach(emulator)
        cam = NetStereoCamera(srv.url)
        try:
            ids = []
            for _ in range(3):
                ids.append(board.trigger(100, 0).trigger_id)
                time.sleep(0.001)
            cam.wait_pair(ids[-1], timeout_s=2.0)
            with pytest.raises(CommError, match="evicted"):
                cam.wait_pair(ids[0], timeout_s=0.5)
            assert cam.status()["rendered"] == 3
        finally:
            cam.close()
    assert np.allclose(seen[0][:3, 3], [1.0, 0.0, 7.0])


def test_trigger_to_pair_latency_figure(board: SerialIOBoard, camera: NetStereoCamera) -> None:
    """Figure for the README (trigger sent -> pair delivered, rendering included); not a pass/fail bound."""
    board.set_laser(True, 50.0)
    latencies = []
    for _ in range(10):
        t0 = time.monotonic()
        event = board.trigger(100, 0)
        camera.wait_pair(event.trigger_id, timeout_s=2.0)
        latencies.append(time.monotonic() - t0)
    print(f"\ntrigger -> pair (160 x 120 pattern): median {statistics.median(latencies) * 1e3:.2f} ms")
    assert len(latencies) == 10


def test_camera_simulator_as_a_process() -> None:
    import json
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "simulators.camera", "--renderer", "pattern"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        urls = json.loads(proc.stdout.readline())
        board = SerialIOBoard(urls["io_board"], heartbeat_ms=50)
        camera = NetStereoCamera(urls["camera"])
        try:
            board.set_laser(True, 60.0)
            event = board.trigger(100, 0)
            pair = camera.wait_pair(event.trigger_id, timeout_s=5.0)
            assert pair.trigger_id == event.trigger_id and pair.left.shape == (480, 640)
            assert pair.left.max() == 255  # laser was on: the stripe is drawn
        finally:
            camera.close()
            board.close()
    finally:
        proc.terminate()
        proc.wait(timeout=5)
