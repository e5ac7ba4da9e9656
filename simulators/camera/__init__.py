"""Virtual stereo camera: renders a frame pair per trigger and serves it (docs/camera-protocol.md)."""

from simulators.camera.server import VirtualStereoCameraServer

__all__ = ["VirtualStereoCameraServer"]
