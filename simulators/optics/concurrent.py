"""Render the two cameras of a pair concurrently: one worker thread plus the calling thread.

A camera server is its own device with its own cores, so a trigger's pair may use two of them: the ambient
scene of both cameras (OpenCV remaps, the compiled glue kernels: they release the GIL) runs on a worker
while the calling thread casts the laser fan, lights the stripe and splats it into both cameras; the
sensors' noise draws run on the worker (each before its camera's ambient image), the two sensors and the
truth (key points) on the caller, the left sensor first. About 23 ms of CPU per thread for a random
section, against 46 ms on one thread.

Every stage that draws random numbers has its own generator, spawned from one seed drawn from the caller's
``rng`` (after the exposure and light level, which are drawn exactly as the sequential render draws them),
so the pair does not depend on which thread runs what when: the same seed gives the same bytes, threaded
or inline (``executor=None``). The noise differs from the sequential ``render_pair_at``, whose stream
order datasets keep.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from simulators.optics.effects import Effects
from simulators.optics.imaging import draws_noise_first, substrate_texture, uniform_u16
from simulators.optics.render import (
    RenderedPair,
    add_stripe,
    ambient_image,
    assemble_pair,
    draw_exposure,
    draw_level,
    light_samples,
    prefiltered_board_texture,
    section_visibility,
    sensor_image,
    setup_render,
    stripe_image,
    wrap_padded_texture,
)
from simulators.optics.rig import Rig
from simulators.optics.stripe import sample_stripe, section_truth
from simulators.world import World, height_field_backend, packed_height_field
from station.geometry import FloatArray

T = TypeVar("T")
SIDES = ("left", "right")
STAGES = ("ambient", "stripe", "sensor")


@dataclass(frozen=True)
class Streams:
    """One generator per (stage, camera): ``streams.get("sensor", "left")``."""

    generators: dict[tuple[str, str], np.random.Generator]

    def get(self, stage: str, side: str) -> np.random.Generator:
        return self.generators[(stage, side)]


def spawn_streams(rng: np.random.Generator) -> Streams:
    """Six independent generators from one 63-bit seed drawn from ``rng`` (deterministic for its state)."""
    seed = int(rng.integers(0, 2**63 - 1, dtype=np.int64))
    children = np.random.SeedSequence(seed).spawn(len(STAGES) * len(SIDES))
    keys = [(stage, side) for stage in STAGES for side in SIDES]
    return Streams({k: np.random.default_rng(c) for k, c in zip(keys, children, strict=True)})


class _Inline(Executor):
    """Runs each task at once in the calling thread (the same results as the worker, one thread)."""

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> Future[T]:
        done: Future[T] = Future()
        try:
            done.set_result(fn(*args, **kwargs))
        except Exception as exc:  # handed to the caller by result(), as a pool would
            done.set_exception(exc)
        return done


_POOL: list[ThreadPoolExecutor] = []
_POOL_LOCK = threading.Lock()
_ON_WORKER = threading.local()


def _mark_worker() -> None:
    _ON_WORKER.active = True


def shared_worker() -> Executor:
    """The process's one render worker thread (created on first use; a daemon-like pool thread).

    A render started on the worker itself (nested) runs inline, so it never waits for its own thread.
    """
    if getattr(_ON_WORKER, "active", False):
        return _Inline()
    with _POOL_LOCK:
        if not _POOL:
            pool = ThreadPoolExecutor(1, thread_name_prefix="optics-camera", initializer=_mark_worker)
            _POOL.append(pool)
        return _POOL[0]


def prepare_scene(world: World) -> None:
    """Build the scene's cached assets now (substrate textures, the parts' kernel tables and glue height
    bounds, board textures), so that the first trigger of a camera server does not pay for them: they
    belong to the scene, like loading it, not to an image. Changes no result (the caches hold
    deterministic values)."""
    for part in world.parts:
        sub = part.substrate
        wrap_padded_texture(substrate_texture(sub.texture_seed, sub.texture_contrast, sub.brushed))
        if height_field_backend() == "numba":
            from simulators.optics.kernels import glue_height_bound

            glue_height_bound(packed_height_field(part))
    for board in world.boards:
        prefiltered_board_texture(board)


def render_pair_concurrent(
    world: World,
    cam2base: FloatArray,
    rig: Rig | None = None,
    rng: np.random.Generator | int | None = None,
    *,
    effects: Effects | None = None,
    laser_on: bool = True,
    ambient_fullwell: float | None = None,
    laser_power: float = 1.0,
    exposure_scale: float = 1.0,
    executor: Executor | str | None = "shared",
) -> RenderedPair:
    """``render_pair_at``'s pair with the cameras rendered concurrently (see the module docstring).

    ``executor``: ``"shared"`` (the process's render worker, ``shared_worker()``), any single-worker
    executor, or None to run every stage inline in this thread (the same bytes, for tests). The worker's
    tasks run in the order they are submitted (one worker), which the schedule below relies on.
    """
    if isinstance(executor, str):
        if executor != "shared":
            raise ValueError(f"executor must be 'shared', an Executor or None, got {executor!r}")
        pool = shared_worker()
    else:
        pool = executor if executor is not None else _Inline()
    rig, eff, gen, cam2base = setup_render(rig, effects, rng, cam2base)
    exposure = draw_exposure(gen, eff, laser_power, exposure_scale)
    level = draw_level(gen, eff, ambient_fullwell)
    streams = spawn_streams(gen)
    lit = laser_on and bool(world.parts or world.boards)

    def ambient(side: str) -> tuple[Any, Any]:
        rng_side = streams.get("ambient", side)
        return ambient_image(world, cam2base, rig, side, eff, level, exposure_scale, rng_side)

    def finish(side: str, amb: tuple[Any, Any], stripe: Any, noise: Any = None) -> NDArray[np.uint8]:
        e, bright = amb
        if stripe is not None:
            bright = add_stripe(e, bright, stripe)
        rng_side = streams.get("sensor", side)
        return sensor_image(e, rig, side, eff, bright, rng_side, None if noise is None else noise.result())

    if not lit:
        # no laser: one camera per thread
        right_done = pool.submit(lambda: finish("right", ambient("right"), None))
        left = finish("left", ambient("left"), None)
        right = right_done.result()
        return assemble_pair(world, cam2base, rig, None, None, left, right, exposure, level)

    # worker: the left noise draw and ambient image, then the right ones; caller: the fan, the stripe
    # light, both stripes, the left sensor (its inputs are ready first), the truth, then the right sensor
    # (whose ambient image the worker finishes last). The worker's tasks run in this order (one worker
    # thread); the two lanes take about the same CPU time and the caller waits for the worker only at the
    # very end.
    noise: dict[str, Future[NDArray[np.uint16]] | None] = {"left": None, "right": None}
    amb: dict[str, Future[tuple[Any, Any]]] = {}
    for side in SIDES:
        if draws_noise_first(eff):
            w, h = (rig.left if side == "left" else rig.right).image_size_px
            noise[side] = pool.submit(uniform_u16, streams.get("sensor", side), (h, w))
        amb[side] = pool.submit(ambient, side)
    stripe = sample_stripe(world, cam2base, rig)
    light = light_samples(world, cam2base, rig, stripe, eff)
    stripes = {
        side: stripe_image(world, cam2base, rig, side, light, eff, exposure, streams.get("stripe", side))
        for side in SIDES
    }
    left = finish("left", amb["left"].result(), stripes["left"], noise["left"])
    section = section_truth(world, cam2base, rig, stripe)
    visibility = section_visibility(world, cam2base, rig, section)
    right = finish("right", amb["right"].result(), stripes["right"], noise["right"])
    return assemble_pair(world, cam2base, rig, section, visibility, left, right, exposure, level)
