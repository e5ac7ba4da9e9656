"""The virtual camera with its default renderer (the optical cell simulator), end to end over the wire.

The default renderer renders the two cameras concurrently (``render_pair_at(..., parallel=True)``), so
the served pair is exactly that render for the server's seed.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from drivers.camera.net import NetStereoCamera
from simulators.camera import VirtualStereoCameraServer
from simulators.optics import random_section_scene, render_pair_at
from tests.contract.io_fixtures import connected_board, running_emulator


def test_default_renderer_serves_the_rendered_scene(tmp_path: Path) -> None:
    world, cam2base, rig, _, _ = random_section_scene(7)
    with running_emulator("socket", tmp_path) as emulator, connected_board(emulator) as board:
        server = VirtualStereoCameraServer(
            lambda: cam2base,
            world=world,
            rig=rig,
            seed=11,
            laser_source=lambda: emulator.last_trigger_power_pct > 0,
        )
        server.attach(emulator)
        server.start()
        camera = NetStereoCamera(server.url, timeout_s=2.0)
        try:
            board.set_laser(True, 100.0)
            t0 = time.monotonic()
            event = board.trigger(300, 0)
            pair = camera.wait_pair(event.trigger_id, timeout_s=30.0)
            print(
                f"\ntrigger -> pair, optics renderer {pair.left.shape}: "
                f"{(time.monotonic() - t0) * 1e3:.0f} ms"
            )
        finally:
            camera.close()
            server.stop()
    expected = render_pair_at(world, cam2base, rig, np.random.default_rng(11), laser_on=True, parallel=True)
    assert pair.trigger_id == event.trigger_id
    assert np.array_equal(pair.left, expected.left) and np.array_equal(pair.right, expected.right)
    assert pair.meta["truth"]["image_size"] == list(expected.truth["image_size"])
    assert pair.meta["truth"]["keypoints_left_px"] == expected.truth["keypoints_left_px"]
    assert pair.left.flags.writeable  # the client's images are its own
