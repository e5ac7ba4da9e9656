"""Render callables for the virtual camera: ``render(cam2base[, laser_on]) -> pair``.

``optics_renderer`` is the real one (the optical cell simulator, ``simulators.optics.render_pair_at``);
``pattern_renderer`` draws a cheap, pose-dependent stripe for commissioning the wire without rendering
cost.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray


def optics_renderer(
    world: Any = None, rig: Any = None, seed: int = 0, *, parallel: bool = True
) -> Callable[..., Any]:
    """Renders what the rig sees from ``cam2base`` in ``world`` (default: an empty cell); one RNG stream.

    ``parallel`` (default): the two cameras render concurrently on two threads (a camera server is its
    own device; ``simulators.optics.concurrent``), deterministic for ``seed``; False: the sequential
    render (the noise datasets have). The scene's textures and tables are built here, before the first
    trigger.
    """
    from simulators.optics import render_pair_at  # heavy: imported only when this renderer is built
    from simulators.optics.concurrent import prepare_scene
    from simulators.world import World

    world = World() if world is None else world
    prepare_scene(world)
    rng = np.random.default_rng(seed)

    def render(cam2base: NDArray[np.float64], laser_on: bool = True) -> Any:
        return render_pair_at(world, cam2base, rig, rng, laser_on=laser_on, parallel=parallel)

    return render


def pattern_renderer(image_size: tuple[int, int] = (640, 480)) -> Callable[..., Any]:
    """A horizontal stripe whose row follows the camera's z in base (1 px per mm) and column its x."""
    w, h = image_size

    def render(cam2base: NDArray[np.float64], laser_on: bool = True) -> tuple[NDArray[np.uint8], ...]:
        x_mm, _, z_mm = np.asarray(cam2base)[:3, 3]
        left = np.full((h, w), 12, np.uint8)
        if laser_on:
            row = int(np.clip(h / 2 + z_mm, 2, h - 3))
            col = int(np.clip(w / 2 + x_mm, 0, w - 1))
            left[row - 2 : row + 3, :] = 200
            left[row - 2 : row + 3, col] = 255
        right = np.roll(left, -8, axis=1)  # a fixed disparity
        return left, right

    return render
