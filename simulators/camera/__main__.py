"""``python -m simulators.camera``: an IO board emulator and the virtual stereo camera in one process.

For commissioning the station's ``io_board`` and ``net`` camera backends without the whole cell: the
camera renders a pair on every trigger of the emulated board, from a fixed head pose. Prints one JSON line
with both URLs (``{"io_board": ..., "camera": ...}``), then serves until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import Any
from urllib.parse import urlparse

import numpy as np

from simulators.camera.renderers import pattern_renderer
from simulators.camera.server import VirtualStereoCameraServer
from simulators.io_board import IOBoardEmulator


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m simulators.camera", description=__doc__)
    parser.add_argument("--listen", default="tcp://127.0.0.1:0", help="camera server address (port 0 = free)")
    parser.add_argument(
        "--io-listen", default="socket://127.0.0.1:0", help="IO board emulator: socket:// or pty"
    )
    parser.add_argument("--watchdog-ms", type=int, default=500)
    parser.add_argument("--renderer", choices=("optics", "pattern"), default="optics")
    parser.add_argument("--seed", type=int, default=0, help="scene and noise seed of the optics renderer")
    args = parser.parse_args(argv)
    where = urlparse(args.listen)
    if where.scheme != "tcp" or not where.hostname or where.port is None:
        print(f"--listen: expected tcp://HOST:PORT, got {args.listen!r}", file=sys.stderr)
        return 2
    render: Any
    if args.renderer == "optics":
        from simulators.camera.renderers import optics_renderer
        from simulators.optics import random_section_scene

        world, cam2base, rig, _, _ = random_section_scene(args.seed)
        render = optics_renderer(world, rig, args.seed)
    else:
        cam2base = np.eye(4)
        render = pattern_renderer()
    board = IOBoardEmulator(args.io_listen, watchdog_ms=args.watchdog_ms)
    camera = VirtualStereoCameraServer(
        lambda: cam2base,
        render,
        laser_source=lambda: board.last_trigger_power_pct > 0,
        host=where.hostname,
        port=where.port,
    )
    camera.attach(board)
    try:
        io_url = board.start()
        cam_url = camera.start()
    except (OSError, ValueError) as exc:
        print(f"virtual camera: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"io_board": io_url, "camera": cam_url}), flush=True)
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    try:
        while not done.wait(0.5):
            pass
    finally:
        camera.stop()
        board.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
