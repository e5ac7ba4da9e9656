"""The compiled height field (numba) gives the numbers of the numpy code it replaces.

The numpy code in ``simulators.world`` / ``simulators.optics.scene`` is the reference; the kernel must agree
to float rounding (1e-9 mm here; in practice ~1e-14) on random parts covering lines and arcs, every profile
family, every defect kind, stray blobs and curved panels, and the renderer must draw the same pair with the
same random draws.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Mapping
from typing import Any, Literal

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from simulators import world as world_mod
from simulators.backend import BackendSwitch
from simulators.optics import imaging, kernels, render_pair_at, render_random_section
from simulators.optics.dataset import random_section_scene
from simulators.optics.imaging import F32
from simulators.optics.scene import hit_part, occluded
from simulators.world import (
    DEFECT_KINDS,
    PROFILE_FAMILIES,
    ArcSegment,
    Bead,
    Blob,
    Defect,
    LineSegment,
    Part,
    Seam,
    Substrate,
    World,
    height_field_backend,
    packed_height_field,
    random_part,
    set_height_field_backend,
)
from station.geometry import FloatArray

TOL_MM = 1e-9


@pytest.fixture
def restore_backend() -> Iterator[None]:
    previous = height_field_backend()
    try:
        yield
    finally:
        set_height_field_backend("numba" if previous == "numba" else "numpy")


def _both(fn: object) -> tuple[object, object]:
    """fn() evaluated with the numpy reference, then with the kernel."""
    assert callable(fn)
    set_height_field_backend("numpy")
    ref = fn()
    set_height_field_backend("numba")
    return ref, fn()


def _assert_close(ref: FloatArray, got: FloatArray) -> None:
    ref, got = np.asarray(ref), np.asarray(got)
    assert ref.shape == got.shape
    np.testing.assert_array_equal(np.isfinite(ref), np.isfinite(got))
    fin = np.isfinite(ref)
    np.testing.assert_array_equal(ref[~fin], got[~fin])  # -inf edges / inf margins at the same points
    np.testing.assert_allclose(got[fin], ref[fin], rtol=0.0, atol=TOL_MM)


def _joint_seam() -> Seam:
    return Seam(
        (
            LineSegment((0.0, 0.0), (60.0, 0.0)),
            ArcSegment((60.0, 30.0), 30.0, -math.pi / 2, math.pi / 2),
            LineSegment((90.0, 30.0), (90.0, 120.0)),
        )
    )


def _parts() -> list[Part]:
    """Random parts, then every family (and both skews) on a line-arc-line seam with one of each defect,
    stray blobs, a cylinder panel (convex and concave), a clockwise arc, and a part without a bead."""
    rng = np.random.default_rng(7)
    parts = [random_part(rng, defect_rate_per_m=40.0) for _ in range(6)]
    defects = (
        Defect("gap", 30.0, 12.0),
        Defect("neck", 70.0, 12.0, 0.5),
        Defect("blob", 100.0, 12.0, 0.4),
        Defect("offset", 140.0, 12.0, 1.5),
    )
    assert {d.kind for d in defects} == set(DEFECT_KINDS)
    blobs = (Blob((20.0, 6.0), 2.5, 0.8), Blob((95.0, 60.0), 4.0, 1.2))
    for i, family in enumerate(PROFILE_FAMILIES):
        params = {"slumped": (4.5,), "asymmetric": (0.5, -0.6, 0.0)}.get(family, (0.5,))
        for param in params:
            bead = Bead(
                family=family,
                width_mm=7.0,
                height_mm=2.5,
                family_param=param,
                width_variation=((0.08, 60.0, 0.3), (0.03, 25.0, 1.0)),
                height_variation=((0.1, 45.0, 2.0),),
                lateral_offset_mm=0.4,
                defects=defects,
            )
            sub = Substrate("cylinder", 400.0, 0.3, convex=i % 2 == 0) if i >= 3 else Substrate()
            parts.append(Part(sub, _joint_seam(), bead, blobs=blobs if i % 2 else ()))
    clockwise = Seam((ArcSegment((0.0, -80.0), 80.0, math.pi / 2, -1.2),))
    parts.append(Part(Substrate(), clockwise, Bead(family="elliptic", width_mm=4.0, height_mm=1.5)))
    parts.append(Part(Substrate("cylinder", 300.0, 1.0), _joint_seam(), None, blobs=blobs))
    return parts


def _points_near(part: Part, rng: np.random.Generator, n: int) -> tuple[FloatArray, FloatArray]:
    s = rng.uniform(-5.0, part.seam.length_mm + 5.0, n)
    base = np.array([part.seam.point(float(v))[0] for v in s])
    return base[:, 0] + rng.normal(0.0, 4.0, n), base[:, 1] + rng.normal(0.0, 4.0, n)


@pytest.mark.parametrize("index", range(len(_parts())))
def test_kernel_height_field_equals_the_numpy_reference(index: int, restore_backend: None) -> None:
    part = _parts()[index]
    rng = np.random.default_rng(index)
    x, y = _points_near(part, rng, 900)
    x2, y2 = x[:300].reshape(20, 15), y[:300].reshape(20, 15)  # 2-D batches (rays x samples)
    few = slice(0, 40)  # fewer than 64 points: the interpolated profile falls back to the exact one
    calls = {
        "surface_z": lambda: part.surface_z(x, y),
        "surface_z_2d": lambda: part.surface_z(x2, y2),
        "bead_thickness": lambda: (part.bead_thickness(x, y),),
        "glue_exact": lambda: part.glue_thickness_and_edge(x, y),
        "glue_interp": lambda: part.glue_thickness_and_edge(x, y, 0.05),
        "glue_interp_few": lambda: part.glue_thickness_and_edge(x[few], y[few], 0.05),
        "edge": lambda: (part.glue_edge_mm(x, y),),
        "margin": lambda: (part.material_margin_mm(x, y),),
        "normals": lambda: (part.normals(x, y),),
    }
    for name, fn in calls.items():
        ref, got = _both(fn)
        assert isinstance(ref, tuple) and isinstance(got, tuple), name
        for r, g in zip(ref, got, strict=True):
            _assert_close(r, g)
    thick = part.bead_thickness(x, y)
    assert np.count_nonzero(thick > 0.0) > (50 if part.bead else 5)  # the points do reach the glue (blobs)
    assert np.count_nonzero(thick == 0.0) > 50  # and bare substrate


def test_the_comparison_notices_a_wrong_table(restore_backend: None) -> None:
    """A kernel fed a slightly different bead (one defect moved by 0.1 mm) disagrees with the reference."""
    part = _parts()[6]
    assert part.bead is not None
    moved = dataclasses.replace(
        part.bead, defects=tuple(dataclasses.replace(d, s_mm=d.s_mm + 0.1) for d in part.bead.defects)
    )
    other = Part(part.substrate, part.seam, moved, blobs=part.blobs)
    x, y = _points_near(part, np.random.default_rng(3), 2000)
    set_height_field_backend("numpy")
    ref = part.surface_z(x, y)[0]
    set_height_field_backend("numba")
    assert np.max(np.abs(other.surface_z(x, y)[0] - ref)) > 1e-4
    assert packed_height_field(part) is packed_height_field(part)  # cached per part


def _rays(part: Part, rng: np.random.Generator, n: int) -> tuple[FloatArray, FloatArray]:
    s = rng.uniform(5.0, part.seam.length_mm - 5.0)
    p, tan = part.seam.point(s)
    across = np.array([-tan[1], tan[0]])
    origin = np.array([p[0] + rng.normal(0, 5), p[1] + rng.normal(0, 5), 200.0])
    lat = np.linspace(-12.0, 12.0, n) + rng.normal(0.0, 0.01, n)
    targets = np.column_stack([p[0] + lat * across[0], p[1] + lat * across[1], np.zeros(n)])
    d = targets - origin
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.ascontiguousarray(np.broadcast_to(origin, d.shape)), d


@pytest.mark.parametrize(("index", "n_rays"), [(0, 40), (1, 700), (6, 300), (9, 1500), (12, 60)])
def test_kernel_ray_march_and_shadows_equal_the_numpy_reference(
    index: int, n_rays: int, restore_backend: None
) -> None:
    """Both batch regimes (4-way sections below 600 bracketed rays, bisection above), precise and coarse
    marches, and the shadow test from points on the surface towards a light above."""
    part = _parts()[index]
    o, d = _rays(part, np.random.default_rng(index), n_rays)
    for kwargs in ({}, {"steps": 10, "iters": 7, "precise": False}):
        ref, got = _both(lambda kw=kwargs: hit_part(part, o, d, **kw))
        assert isinstance(ref, np.ndarray) and isinstance(got, np.ndarray)
        assert np.sum(np.isfinite(ref)) > n_rays // 2
        _assert_close(ref, got)
    t = hit_part(part, o, d)
    pts = o + t[:, None] * d
    world = World(parts=(part,))
    for eye in (np.array([60.0, -40.0, 150.0]), np.array([-200.0, 30.0, 20.0])):
        ref_b, got_b = _both(lambda e=eye: occluded(world, np.eye(4), pts, e))
        np.testing.assert_array_equal(ref_b, got_b)
    # a grazing light is blocked by the bead for some of the points: the test compares both outcomes
    assert isinstance(got_b, np.ndarray) and 0 < np.count_nonzero(got_b) < len(pts)


def _pixels_ok(a: np.ndarray, b: np.ndarray) -> None:
    diff = np.abs(a.astype(np.int16) - b.astype(np.int16))
    assert diff.max() <= 1
    assert np.count_nonzero(diff) <= 0.0005 * diff.size


def _truth_close(a: object, b: object) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b)
        for k in a:
            _truth_close(a[k], b[k])
    elif isinstance(a, list | tuple):
        assert isinstance(b, list | tuple) and len(a) == len(b)
        for u, v in zip(a, b, strict=True):
            _truth_close(u, v)
    elif isinstance(a, float):
        assert isinstance(b, float) and b == pytest.approx(a, rel=1e-9, abs=1e-300)
    else:
        assert a == b


def test_rendered_pair_is_the_same_with_the_kernel(restore_backend: None) -> None:
    """End to end on a multi-segment seam: truth within 1e-9 relative, images within 1 grey level on at
    most 0.05 % of the pixels, and the random stream left in the same state (same draws)."""
    seed = next(s for s in range(1001, 1100) if len(random_section_scene(s)[0].parts[0].seam.segments) > 1)
    ref, got = _both(lambda: render_random_section(seed, bead_present=True))
    assert ref.truth["bead_present"]  # type: ignore[attr-defined]
    _truth_close(ref.truth, got.truth)  # type: ignore[attr-defined]
    _pixels_ok(ref.left, got.left)  # type: ignore[attr-defined]
    _pixels_ok(ref.right, got.right)  # type: ignore[attr-defined]

    world, cam2base, rig = random_section_scene(seed)[:3]
    states = []
    for backend in ("numpy", "numba"):
        set_height_field_backend(backend)
        rng = np.random.default_rng(5)
        render_pair_at(world, cam2base, rig, rng)
        states.append(rng.bit_generator.state)
    assert states[0] == states[1]


def test_backend_selection(monkeypatch: pytest.MonkeyPatch, restore_backend: None) -> None:
    with pytest.raises(ValueError, match="backend"):
        set_height_field_backend("fortran")  # type: ignore[arg-type]
    monkeypatch.setattr(world_mod, "_HEIGHT_FIELD_BACKEND", BackendSwitch("SIM_HEIGHT_FIELD", "height-field"))
    monkeypatch.setenv("SIM_HEIGHT_FIELD", "numpy")
    assert height_field_backend() == "numpy"
    monkeypatch.setattr(world_mod, "_HEIGHT_FIELD_BACKEND", BackendSwitch("SIM_HEIGHT_FIELD", "height-field"))
    monkeypatch.delenv("SIM_HEIGHT_FIELD")
    assert height_field_backend() == "numba"


def test_interpolation_node_search_is_searchsorted() -> None:
    """The node lookup of the interpolated profile (even spacing guess, then fixed) is numpy's searchsorted,
    at the nodes themselves and between them."""
    from simulators.optics.kernels import _node_below

    rng = np.random.default_rng(2)
    for lo, hi, step in ((0.0, 10.0, 0.05), (3.3, 187.1, 0.05), (-2.0, -1.99, 0.05), (5.0, 400.0, 0.7)):
        num = max(math.ceil((hi - lo) / step) + 1, 2)
        nodes = np.linspace(lo, hi, num)
        s = np.concatenate([rng.uniform(lo, hi, 500), nodes[:-1], np.nextafter(nodes[1:], -np.inf)])
        s = s[(s >= nodes[0]) & (s < nodes[-1])]
        want = np.searchsorted(nodes, s, side="right") - 1
        delta = (hi - lo) / (num - 1)
        got = np.array([_node_below(nodes, lo, delta, float(v)) for v in s])
        np.testing.assert_array_equal(got, want)


# ------------------------------------------------------------------------------ sensor noise and DN kernel
# ``imaging._noise_and_dn_in_bands_numpy`` (numpy + OpenCV, in bands) is the reference; the compiled pass
# must give the same bytes and leave the random generator in the same state.


@pytest.fixture
def restore_sensor_backend() -> Iterator[None]:
    previous = imaging.sensor_backend()
    try:
        yield
    finally:
        imaging.set_sensor_backend("numba" if previous == "numba" else "numpy")


FULL_WELL_E = 10500.0
DN_SCALE = (255.0 - 16.0) / FULL_WELL_E


def _sensor_inputs(
    shape: tuple[int, int], seed: int, bloom: str | None
) -> tuple[F32, F32, F32, tuple[tuple[slice, slice], F32] | None]:
    """Electrons with negative values, a saturated block beyond the clip and values at DN half-steps, a
    gain map, an offset map and (``bloom``: where) a blooming spill box clipped to the image."""
    rng = np.random.default_rng(seed)
    h, w = shape
    e = rng.normal(3000.0, 5000.0, shape).astype(np.float32)  # about 27 % negative
    e[: max(h // 4, 1), : max(w // 3, 1)] = np.float32(3.0 * FULL_WELL_E)  # beyond 1.6 x full well
    e[-1, :] = ((np.arange(w) % 40 - 5 + 0.5) / DN_SCALE).astype(np.float32)  # DN half-steps
    gain = rng.uniform(0.7, 1.3, shape).astype(np.float32)
    offset = rng.normal(16.0, 2.0, shape).astype(np.float32)
    if bloom is None:
        return e, gain, offset, None
    bh, bw = max(h // 3, 1), max(w // 4, 1)
    r0, c0 = {"top_left": (0, 0), "middle": (h // 3, w // 3), "bottom_right": (h - bh, w - bw)}[bloom]
    spill = rng.uniform(0.0, 4.0 * FULL_WELL_E, (bh, bw)).astype(np.float32)
    return e, gain, offset, ((slice(r0, r0 + bh), slice(c0, c0 + bw)), spill)


def _sensor_both(
    shape: tuple[int, int], seed: int, bloom: str | None, with_gain: bool
) -> tuple[tuple[NDArray[np.uint8], Mapping[str, Any]], tuple[NDArray[np.uint8], Mapping[str, Any]]]:
    """(DN, generator state after) from the numpy reference, then from the kernel."""
    e, gain, offset, bloom_add = _sensor_inputs(shape, seed, bloom)
    results = []
    backend: Literal["numpy", "numba"]
    for backend in ("numpy", "numba"):
        imaging.set_sensor_backend(backend)
        rng = np.random.default_rng(seed + 1)
        dn = imaging._noise_and_dn_in_bands(
            e.copy(),
            FULL_WELL_E,
            np.float32(12.0**2),
            rng,
            DN_SCALE,
            offset,
            gain if with_gain else None,
            bloom_add,
        )
        results.append((dn, rng.bit_generator.state))
    return results[0], results[1]


@pytest.mark.parametrize("shape", [(5, 7), (1, 97), (67, 131), (130, 257), (193, 1283)])
@pytest.mark.parametrize("bloom", [None, "top_left", "middle", "bottom_right"])
@pytest.mark.parametrize("with_gain", [True, False])
def test_sensor_kernel_equals_the_numpy_reference(
    shape: tuple[int, int], bloom: str | None, with_gain: bool, restore_sensor_backend: None
) -> None:
    (ref, ref_state), (got, got_state) = _sensor_both(shape, sum(shape) + len(bloom or ""), bloom, with_gain)
    assert ref.dtype == got.dtype == np.uint8 and ref.shape == got.shape == shape
    np.testing.assert_array_equal(got, ref)
    assert got_state == ref_state
    if shape[0] * shape[1] > 1000:  # both clips and the mid-range exercised
        assert ref.min() == 0 and ref.max() == 255 and 0 < float(np.mean(ref == 255)) < 0.9


def test_sensor_kernel_rounds_half_to_even_and_saturates() -> None:
    """With zero noise, DN = round_half_even(e * scale + offset) clamped to [0, 255], as OpenCV's cvRound."""
    e = np.array([[0.5, 1.5, 2.5, 3.5, -3.0, -0.5, 254.5, 255.5, 300.0, 1e6]], np.float32)
    offset = np.zeros_like(e)
    idx = np.zeros(e.shape, np.uint16)
    lut = np.zeros(4, np.float32)
    got = kernels.noise_dn(e, None, None, 1e9, 0.0, idx, lut, 1.0, offset)
    np.testing.assert_array_equal(got, [[0, 2, 2, 4, 0, 0, 254, 255, 255, 255]])


def test_sensor_kernel_dn_step_is_opencvs_fused_add_weighted() -> None:
    """Near DN half-steps, where one rounding (fused multiply-add) and two differ: the kernel's DN equals
    ``cv2.addWeighted(..., dtype=CV_8U)`` everywhere (SIMD body and scalar tail: odd length)."""
    rng = np.random.default_rng(21)
    n = 20_001
    offset = rng.uniform(0.0, 20.0, (1, n)).astype(np.float32)
    half_steps = rng.integers(0, 250, n) + 0.5 - offset[0].astype(np.float64)
    e = (half_steps / DN_SCALE + rng.normal(0.0, 1e-3, n)).astype(np.float32).reshape(1, n)
    two_step = np.clip(np.rint(e * np.float32(DN_SCALE) + offset), 0, 255).astype(np.uint8)
    want = np.asarray(cv2.addWeighted(e, DN_SCALE, offset, 1.0, 0.0, dtype=cv2.CV_8U), np.uint8)
    assert int(np.count_nonzero(two_step != want)) > 100  # the inputs do tell one rounding from two
    lut = np.zeros(4, np.float32)  # no noise: the kernel's DN step alone
    got = kernels.noise_dn(e, None, None, 1e9, 0.0, np.zeros(e.shape, np.uint16), lut, DN_SCALE, offset)
    np.testing.assert_array_equal(got, want)


def test_rendered_pair_is_bit_identical_with_the_sensor_kernel(restore_sensor_backend: None) -> None:
    """A white-glue pair (saturated stripe, blooming) and a cell view: same bytes and same draws."""
    pairs = []
    backend: Literal["numpy", "numba"]
    for backend in ("numpy", "numba"):
        imaging.set_sensor_backend(backend)
        pairs.append(render_random_section(1003, glue="white", bead_present=True))
    ref, got = pairs
    assert int(ref.left.max()) == 255  # the stripe saturates
    np.testing.assert_array_equal(got.left, ref.left)
    np.testing.assert_array_equal(got.right, ref.right)
    assert got.truth == ref.truth

    world, cam2base, rig = random_section_scene(1004)[:3]
    outs = []
    for backend in ("numpy", "numba"):
        imaging.set_sensor_backend(backend)
        rng = np.random.default_rng(8)
        pair = render_pair_at(world, cam2base, rig, rng)
        outs.append((pair.left, pair.right, rng.bit_generator.state))
    np.testing.assert_array_equal(outs[1][0], outs[0][0])
    np.testing.assert_array_equal(outs[1][1], outs[0][1])
    assert outs[1][2] == outs[0][2]


def test_sensor_backend_selection(monkeypatch: pytest.MonkeyPatch, restore_sensor_backend: None) -> None:
    with pytest.raises(ValueError, match="backend"):
        imaging.set_sensor_backend("fortran")  # type: ignore[arg-type]
    monkeypatch.setattr(imaging, "_SENSOR_BACKEND", BackendSwitch("SIM_SENSOR", "sensor"))
    monkeypatch.setenv("SIM_SENSOR", "numpy")
    assert imaging.sensor_backend() == "numpy"
    monkeypatch.setattr(imaging, "_SENSOR_BACKEND", BackendSwitch("SIM_SENSOR", "sensor"))
    monkeypatch.delenv("SIM_SENSOR")
    assert imaging.sensor_backend() == "numba"


@pytest.mark.parametrize("index", range(len(_parts())))
def test_the_glue_height_bound_holds_everywhere(index: int) -> None:
    """The marches skip points above ``_glue_cap``: it must bound the glue thickness at every point (every
    family, defect, taper and blob), and stay close to it on the bead's crest, or the marches would gain
    nothing."""
    part = _parts()[index]
    tables = world_mod.packed_height_field(part)
    bound = kernels.glue_height_bound(tables)
    rng = np.random.default_rng(100 + index)
    x, y = _points_near(part, rng, 4000)
    thick = kernels.height_field(x, y, tables, kernels.MODE_SURFACE, 0.0)[1]
    if part.bead is None:
        assert bound[2] == 0 and np.isinf(bound[3])  # no bead: the marches evaluate every point
        return
    s = kernels.height_field(x, y, tables, kernels.MODE_CLOSEST, 0.0)[0]
    cap = np.array(
        [
            kernels._glue_cap(bound, tables[4], float(a), float(b), float(c))
            for a, b, c in zip(s, x, y, strict=True)
        ]
    )
    assert np.all(thick <= cap), float(np.max(thick - cap))
    on = thick > 0.05
    assert np.count_nonzero(on) > 100
    # a useful bound: about the glue's height on the crest (the flanks are lower than the crest)
    assert float(np.percentile(cap[on] / thick[on], 5)) < 1.05
