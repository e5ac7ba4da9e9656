"""The concurrent pair (``render_pair_at(..., parallel=True)``): deterministic, own streams, same scene.

The two cameras render on two threads with one random stream per stage and camera, so the bytes cannot
equal the sequential render's (another stream order); they must not depend on thread timing, each image
must be exactly the single-camera stages run on its own streams, and the scene (truth, exposure, light,
stripe) must be the sequential render's up to noise.
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import cv2
import numpy as np
import pytest

from simulators.optics import Effects, imaging, kernels, random_section_scene, render, render_pair_at
from simulators.optics.concurrent import render_pair_concurrent, shared_worker, spawn_streams
from simulators.optics.imaging import sensor_backend, set_sensor_backend
from simulators.optics.render import (
    add_stripe,
    ambient_image,
    draw_exposure,
    draw_level,
    light_samples,
    sensor_image,
    setup_render,
    stripe_image,
)
from simulators.optics.stripe import sample_stripe
from simulators.world import height_field_backend, set_height_field_backend

SEED = 5


@pytest.fixture(scope="module")
def scene() -> tuple[object, np.ndarray, object]:
    world, cam2base, rig, _, _ = random_section_scene(9)
    return world, cam2base, rig


def test_the_concurrent_pair_is_deterministic_threaded_or_inline(scene: tuple) -> None:
    world, cam2base, rig = scene
    a = render_pair_at(world, cam2base, rig, np.random.default_rng(SEED), parallel=True)
    b = render_pair_at(world, cam2base, rig, np.random.default_rng(SEED), parallel=True)
    with ThreadPoolExecutor(1) as own:
        c = render_pair_concurrent(world, cam2base, rig, np.random.default_rng(SEED), executor=own)
    inline = render_pair_concurrent(world, cam2base, rig, np.random.default_rng(SEED), executor=None)
    for other in (b, c, inline):
        assert np.array_equal(a.left, other.left) and np.array_equal(a.right, other.right)
        assert a.truth == other.truth
    other_seed = render_pair_at(world, cam2base, rig, np.random.default_rng(SEED + 1), parallel=True)
    assert not np.array_equal(a.left, other_seed.left)  # the seed matters


def test_each_image_is_its_camera_rendered_alone_on_its_own_streams(scene: tuple) -> None:
    world, cam2base, rig = scene
    pair = render_pair_at(world, cam2base, rig, np.random.default_rng(SEED), parallel=True)
    rig_, eff, gen, c2b = setup_render(rig, None, np.random.default_rng(SEED), cam2base)
    exposure = draw_exposure(gen, eff, 1.0, 1.0)
    level = draw_level(gen, eff, None)
    streams = spawn_streams(gen)
    light = light_samples(world, c2b, rig_, sample_stripe(world, c2b, rig_), eff)
    for side, got in (("right", pair.right), ("left", pair.left)):  # either order: own streams
        e, bright = ambient_image(world, c2b, rig_, side, eff, level, 1.0, streams.get("ambient", side))
        stripe = stripe_image(world, c2b, rig_, side, light, eff, exposure, streams.get("stripe", side))
        bright = add_stripe(e, bright, stripe)
        alone = sensor_image(e, rig_, side, eff, bright, streams.get("sensor", side))
        assert np.array_equal(alone, got), side


def test_the_concurrent_pair_shows_the_sequential_scene_up_to_noise(scene: tuple) -> None:
    world, cam2base, rig = scene
    seq = render_pair_at(world, cam2base, rig, np.random.default_rng(SEED))
    par = render_pair_at(world, cam2base, rig, np.random.default_rng(SEED), parallel=True)
    assert par.truth == seq.truth  # no random numbers in the geometry
    assert par.meta == seq.meta  # exposure and light level drawn as the sequential render draws them
    assert par.visible_left is not None and seq.visible_left is not None
    assert np.array_equal(par.visible_left, seq.visible_left)
    assert not np.array_equal(par.left, seq.left)  # other noise
    for a, b in ((seq.left, par.left), (seq.right, par.right)):
        # the stripe: per column, the brightest row is the same within a pixel where it is lit
        blur_a, blur_b = (cv2.GaussianBlur(x, (0, 0), 1.5) for x in (a, b))
        floor = float(np.median(a)) + 30.0
        lit = (blur_a.max(axis=0) > floor) & (blur_b.max(axis=0) > floor)
        assert lit.sum() > 300
        rows_a = np.argmax(blur_a, axis=0)[lit].astype(int)
        rows_b = np.argmax(blur_b, axis=0)[lit].astype(int)
        assert np.median(np.abs(rows_a - rows_b)) <= 1
        assert np.mean(np.abs(rows_a - rows_b) <= 2) > 0.9


def test_without_uneven_light_the_images_agree_up_to_sensor_noise(scene: tuple) -> None:
    """The ambient light's gradients and hot spots are drawn at random per image: without them and with
    the laser off, all that differs is pixel noise, which smoothing removes."""
    world, cam2base, rig = scene
    even = Effects(ambient_unevenness=0.0)
    seq = render_pair_at(world, cam2base, rig, np.random.default_rng(SEED), effects=even, laser_on=False)
    par = render_pair_at(
        world, cam2base, rig, np.random.default_rng(SEED), effects=even, laser_on=False, parallel=True
    )
    for a, b in ((seq.left, par.left), (seq.right, par.right)):
        assert not np.array_equal(a, b)
        assert abs(float(a.mean()) - float(b.mean())) < 0.2
        blur_a = cv2.GaussianBlur(a.astype(np.float32), (0, 0), 4.0)
        blur_b = cv2.GaussianBlur(b.astype(np.float32), (0, 0), 4.0)
        assert float(np.abs(blur_a - blur_b).max()) < 2.0


def test_laser_off_pairs_are_deterministic_too(scene: tuple) -> None:
    world, cam2base, rig = scene
    a = render_pair_at(world, cam2base, rig, np.random.default_rng(3), laser_on=False, parallel=True)
    b = render_pair_concurrent(world, cam2base, rig, np.random.default_rng(3), laser_on=False, executor=None)
    assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    assert a.truth["bead_present"] is False


def test_a_render_started_on_the_worker_runs_inline_instead_of_waiting_for_itself(scene: tuple) -> None:
    world, cam2base, rig = scene
    nested = shared_worker().submit(
        render_pair_at, world, cam2base, rig, np.random.default_rng(SEED), laser_on=False, parallel=True
    )
    direct = render_pair_at(world, cam2base, rig, np.random.default_rng(SEED), laser_on=False, parallel=True)
    assert np.array_equal(nested.result(timeout=60.0).left, direct.left)


def test_the_kernels_release_the_gil() -> None:
    """The compiled height field, marches and sensor pass run while the other camera's thread works."""
    compiled = (
        kernels._height_field,
        kernels._march_hits,
        kernels._shadow_blocked,
        kernels._noise_dn,
        kernels._glue_parallax,
        kernels._glue_slopes,
        kernels._bilinear_splat,
        kernels._texel_band,
        kernels._shade_band,
        kernels._nearest_level,
    )
    for kernel in compiled:
        assert kernel.targetoptions.get("nogil") is True, kernel


# --- the compiled passes that take work off the GIL-holding numpy steps: the same bytes as those steps


@pytest.fixture
def backends() -> Iterator[None]:
    heights, sensor = height_field_backend(), sensor_backend()
    try:
        yield
    finally:
        set_height_field_backend("numba" if heights == "numba" else "numpy")
        set_sensor_backend("numba" if sensor == "numba" else "numpy")


def test_the_compiled_bilinear_splat_equals_the_bincount_reference(backends: None) -> None:
    rng = np.random.default_rng(1)
    for k, n in ((1, 4000), (2, 7), (4, 1)):
        p = rng.uniform(-3.0, 60.0, (n, 2))  # some spots partly outside the layer
        p[0] = (20.3, 17.8)  # one well inside
        e = rng.uniform(0.0, 500.0, n)
        args = (p, e, 2, 3, k, 50 // k + 1, 40 // k + 1)
        set_sensor_backend("numba")
        compiled = imaging._bilinear_layer(*args)
        set_sensor_backend("numpy")
        reference = imaging._bilinear_layer(*args)
        assert compiled.dtype == np.float32 and np.array_equal(compiled, reference), k
        assert reference.sum() > 0


def test_the_compiled_texel_wrap_equals_the_numpy_passes(backends: None) -> None:
    res = np.random.default_rng(2).uniform(-3000.0, 3000.0, (64, 80, 4)).astype(np.float32)
    field = np.empty((64, 80), np.float32)
    mu, mv = kernels.texel_band(res, 512, field)
    ru, rv = render._wrapped_texel_maps(res, 512)
    assert np.array_equal(mu, ru) and np.array_equal(mv, rv) and np.array_equal(field, res[..., 3])
    assert float(mu.min()) >= 0.0 and float(mu.max()) <= 512.0


def test_the_compiled_glue_layer_equals_its_numpy_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    """``_glue_layer`` in two compiled passes against its numpy steps around the compiled height field."""
    calls: list[tuple[Any, ...]] = []
    original = render._glue_layer

    def record(*args: Any) -> tuple[np.ndarray, np.ndarray]:
        calls.append(args)
        return original(*args)

    monkeypatch.setattr(render, "_glue_layer", record)
    world, cam2base, rig, _, _ = random_section_scene(8)
    render_pair_at(world, cam2base, rig, 0)
    assert calls
    for args in calls:
        monkeypatch.setattr(render, "FUSED_GLUE_LAYER", True)
        cover, value = original(*args)
        monkeypatch.setattr(render, "FUSED_GLUE_LAYER", False)
        ref_cover, ref_value = original(*args)
        assert np.array_equal(cover, ref_cover) and np.array_equal(value, ref_value)
        assert (cover > 0).sum() > 100


def test_the_compiled_texture_bands_equal_the_numpy_steps(backends: None) -> None:
    """``_textured_in_bands`` with its two compiled passes per band against its numpy steps."""
    rng = np.random.default_rng(4)
    shape = (30, 37)  # a coarse grid, interpolated to 70 x 90 (two bands and a part of one)
    grids = (
        rng.uniform(0.1, 0.9, shape[0] * shape[1]),
        rng.uniform(-9000.0, 9000.0, shape[0] * shape[1]),  # texel u, v: many tiles away
        rng.uniform(-9000.0, 9000.0, shape[0] * shape[1]),
        rng.uniform(0.5, 1.5, shape[0] * shape[1]),
    )
    mx, my = render._grid_maps(90, 70, 12 / 2.4)
    tex = rng.uniform(0.2, 2.0, (64, 64)).astype(np.float32)
    set_height_field_backend("numba")
    amb, field = render._textured_in_bands(grids, shape, mx, my, tex)
    set_height_field_backend("numpy")
    ref_amb, ref_field = render._textured_in_bands(grids, shape, mx, my, tex)
    assert amb.dtype == np.float32 and np.array_equal(amb, ref_amb)
    assert np.array_equal(field, ref_field)
    assert float(np.std(amb)) > 0.05  # textured, not blank


def test_the_compiled_sigma_levels_equal_argmin(backends: None) -> None:
    """Spots go to the nearest level in log space, the first of ties, as ``argmin`` picks."""
    logs = np.log(imaging.SIGMA_LEVELS_PX)
    between = 0.5 * (logs[:-1] + logs[1:])  # ties in exact arithmetic, near-ties in floats
    rng = np.random.default_rng(3)
    log_sigma = np.concatenate([between, logs, rng.uniform(-2.0, 4.0, 500), [np.nan, -np.inf, np.inf]])
    set_sensor_backend("numba")
    compiled = imaging._nearest_level(log_sigma)
    set_sensor_backend("numpy")
    reference = imaging._nearest_level(log_sigma)
    assert np.array_equal(compiled, reference)
    assert np.array_equal(reference, np.abs(log_sigma[:, None] - logs[None, :]).argmin(axis=1))
    assert set(reference.tolist()) == set(range(len(logs)))
