"""The renderer's fast paths give the same numbers as the straightforward code they replace.

A cascade is trained on rendered images, so speed-ups must not change what the renderer draws. Each fast
path is checked bit for bit against a plain reference kept here (the code as it was before the speed-up),
on small inputs, including the corner cases that made the fast path delicate.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import cv2
import numpy as np
import pytest

from simulators.optics import Effects, default_rig, render_pair_at, render_random_section
from simulators.optics.dataset import random_section_scene
from simulators.optics.imaging import (
    _normal_lut,
    dn_with_offset,
    fixed_pattern,
    pixel_gain,
    roi_in_box,
    roi_of,
    row_dot,
    row_norm,
    sensor_to_dn,
    splat,
    splat_box,
    uniform_u16,
)
from simulators.optics.render import _remap_wrapped
from simulators.optics.rig import CameraSpec
from simulators.optics.scene import BISECT_ITERS, FALSI_ITERS, MARCH_STEPS, hit_part
from simulators.world import (
    ArcSegment,
    Bead,
    CalibrationBoard,
    LineSegment,
    Part,
    Seam,
    SegmentPlan,
    Substrate,
    World,
    board_facing,
    interp_many,
    random_part,
    random_seam,
    set_height_field_backend,
)
from station.geometry import FloatArray, compose, invert, make_transform

# ------------------------------------------------------------------------------------------ references


def _gap(part: Part, pts: FloatArray) -> FloatArray:
    z, _ = part.surface_z(pts[..., 0], pts[..., 1])
    out: FloatArray = pts[..., 2] - z
    return out


def hit_part_reference(part: Part, o: FloatArray, d: FloatArray) -> FloatArray:
    """The ray march as first written: full closest-point searches, every bracket end re-evaluated."""
    t_sub = part.substrate.intersect(o, d)
    hmax = part.max_bead_height_mm()
    finite = np.isfinite(t_sub)
    out = np.full(len(o), np.inf)
    out[finite] = t_sub[finite]
    if not np.any(finite) or hmax <= 0.0:
        return out
    idx = np.flatnonzero(finite)
    oo, dd, ts = o[idx], d[idx], t_sub[idx]
    rate = np.maximum(-dd[:, 2], 0.08)
    t_top = np.maximum(ts - 1.25 * (hmax + 0.1) / rate - 0.2, 0.0)
    p_sub = oo + ts[:, None] * dd
    speed_xy = np.linalg.norm(dd[:, :2], axis=1)
    margin = part.material_margin_mm(p_sub[:, 0], p_sub[:, 1])
    near = margin - (ts - t_top) * speed_xy < 0.05
    if not np.any(near):
        return out
    idx, oo, dd, ts, t_top = idx[near], oo[near], dd[near], ts[near], t_top[near]
    margin, speed_xy = margin[near], speed_xy[near]
    frac = np.linspace(0.0, 1.0, MARCH_STEPS)
    tt = t_top[:, None] + (ts - t_top)[:, None] * frac[None, :]
    pts = oo[:, None, :] + tt[..., None] * dd[:, None, :]
    z_rel = pts[..., 2] - part.substrate.height_mm(pts[..., 0], pts[..., 1])
    low = (z_rel <= hmax) & (margin[:, None] - (ts[:, None] - tt) * speed_xy[:, None] < 0.05)
    below = np.zeros(z_rel.shape, dtype=bool)
    if np.any(low):
        below[low] = _gap(part, pts[low]) <= 0.0
    below[:, -1] = True
    k = np.argmax(below, axis=1)
    rows = np.arange(len(idx))
    hi = tt[rows, k]
    lo = np.where(k > 0, tt[rows, np.maximum(k - 1, 0)], hi)
    active = k > 0
    if np.any(active):
        lo_a, hi_a, oa, da = lo[active], hi[active], oo[active], dd[active]
        m = 3 if len(lo_a) < 600 else 1
        frac_m = np.arange(1, m + 1) / (m + 1)
        rows_a = np.arange(len(lo_a))
        for _ in range(math.ceil(BISECT_ITERS / math.log2(m + 1))):
            grid = lo_a[:, None] + (hi_a - lo_a)[:, None] * frac_m[None, :]
            inside = _gap(part, oa[:, None, :] + grid[..., None] * da[:, None, :]) <= 0.0
            hit = inside.any(axis=1)
            first = np.argmax(inside, axis=1)
            new_lo = np.where(first > 0, grid[rows_a, np.maximum(first - 1, 0)], lo_a)
            hi_a = np.where(hit, grid[rows_a, first], hi_a)
            lo_a = np.where(hit, new_lo, grid[:, -1])
        g_lo = _gap(part, oa + lo_a[:, None] * da)
        g_hi = _gap(part, oa + hi_a[:, None] * da)
        side = np.zeros(len(lo_a), dtype=np.int8)
        for _ in range(FALSI_ITERS):
            denom = g_lo - g_hi
            x = np.where(
                denom > 0, lo_a + (hi_a - lo_a) * g_lo / np.where(denom > 0, denom, 1.0), 0.5 * (lo_a + hi_a)
            )
            x = np.clip(x, lo_a, hi_a)
            g = _gap(part, oa + x[:, None] * da)
            inside = g <= 0.0
            hi_a = np.where(inside, x, hi_a)
            g_hi = np.where(inside, g, np.where(side == 1, 0.5 * g_hi, g_hi))
            lo_a = np.where(inside, lo_a, x)
            g_lo = np.where(inside, np.where(side == -1, 0.5 * g_lo, g_lo), g)
            side = np.where(inside, 1, -1).astype(np.int8)
        hi[active] = hi_a
    out[idx] = hi
    return out


def dn_reference(e: np.ndarray, scale: float, offset: np.ndarray) -> np.ndarray:
    e = e.copy()
    cv2.scaleAdd(e, scale, offset, dst=e)
    cv2.max(e, 0.0, dst=e)
    return np.asarray(cv2.convertScaleAbs(e))


# --------------------------------------------------------------------------------------------- tests


def _joint_seam() -> Seam:
    """Line, arc, line: points near the joints have two nearly equally close segments."""
    return Seam(
        (
            LineSegment((0.0, 0.0), (60.0, 0.0)),
            ArcSegment((60.0, 30.0), 30.0, -math.pi / 2, math.pi / 2),
            LineSegment((90.0, 30.0), (90.0, 120.0)),
        )
    )


@pytest.mark.parametrize("seed", range(6))
def test_planned_closest_point_search_equals_the_full_search(seed: int) -> None:
    rng = np.random.default_rng(seed)
    seam = _joint_seam() if seed == 0 else random_seam(rng)
    s_all = rng.uniform(0.0, seam.length_mm, 400)
    base = np.array([seam.point(float(s))[0] for s in s_all])
    x = base[:, 0] + rng.normal(0.0, 4.0, len(s_all))
    y = base[:, 1] + rng.normal(0.0, 4.0, len(s_all))
    radius = rng.uniform(0.0, 3.0, len(x))
    plan = seam.segment_plan(x, y, radius)
    if len(seam.segments) > 1:
        assert np.any(plan.index >= 0) and (seed != 0 or np.any(plan.index < 0))  # both kinds occur
    # anywhere within the radius (the plan's promise), 2-D batches (rays x samples) included
    ang = rng.uniform(0, 2 * np.pi, (len(x), 3))
    rad = radius[:, None] * rng.uniform(0, 1, (len(x), 3))
    px, py = x[:, None] + rad * np.cos(ang), y[:, None] + rad * np.sin(ang)
    s_ref, d_ref = seam.closest(px, py)
    s_fast, d_fast = seam.closest(px, py, plan)
    np.testing.assert_array_equal(s_fast, s_ref)
    np.testing.assert_array_equal(d_fast, d_ref)
    sub = np.flatnonzero(rng.random(len(x)) < 0.3)
    s_sub, d_sub = seam.closest(px[sub], py[sub], plan.take(sub))
    np.testing.assert_array_equal(s_sub, s_ref[sub])
    np.testing.assert_array_equal(d_sub, d_ref[sub])


def test_a_wrong_plan_would_be_noticed() -> None:
    """The comparison above can fail: forcing the wrong segment changes the answer."""
    seam = _joint_seam()
    x, y = np.array([30.0]), np.array([1.0])  # next to the first line, far from the last one
    wrong = SegmentPlan.from_index(np.array([2]))
    assert not np.array_equal(seam.closest(x, y, wrong)[0], seam.closest(x, y)[0])


def _random_rays(rng: np.random.Generator, part: Part, n: int) -> tuple[FloatArray, FloatArray]:
    """Rays from about 200 mm above the seam, fanned across it (part frame)."""
    s = rng.uniform(5.0, part.seam.length_mm - 5.0)
    p, tan = part.seam.point(s)
    across = np.array([-tan[1], tan[0]])
    origin = np.array([p[0], p[1], 0.0]) + np.array([*(rng.normal(0, 5, 2)), 200.0])
    lat = np.linspace(-12.0, 12.0, n) + rng.normal(0.0, 0.01, n)
    targets = np.column_stack([p[0] + lat * across[0], p[1] + lat * across[1], np.zeros(n)])
    d = targets - origin
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.ascontiguousarray(np.broadcast_to(origin, d.shape)), d


@pytest.fixture(params=["numpy", "numba"])
def height_field(request: pytest.FixtureRequest) -> Iterator[str]:
    """Run with the numpy height field (where the segment plans live) and with the compiled one."""
    previous = set_height_field_backend(request.param)
    try:
        yield str(request.param)
    finally:
        set_height_field_backend("numba" if previous == "numba" else "numpy")


@pytest.mark.parametrize(
    ("seed", "n_rays"), [(1, 40), (2, 300), (4, 40), (4, 2000), (5, 1500), (6, 120), (6, 1000)]
)
def test_ray_march_equals_the_reference_march(seed: int, n_rays: int, height_field: str) -> None:
    """Bisection (600 rays or more reach the glue) and 4-way sections (fewer), segment plans (multi-segment
    seams: seeds 4 and 6), bracket ends reused by the regula falsi; numpy and compiled march."""
    rng = np.random.default_rng(seed)
    part = random_part(rng, defect_rate_per_m=20.0)
    if seed == 4:  # a joint between an arc and lines right under the rays
        part = Part(Substrate(), _joint_seam(), Bead(width_mm=8.0, height_mm=3.0, family="elliptic"))
    o, d = _random_rays(rng, part, n_rays)
    ref = hit_part_reference(part, o, d)
    fast = hit_part(part, o, d)
    assert np.sum(np.isfinite(ref)) > n_rays // 2
    np.testing.assert_array_equal(fast, ref)


def test_uniform_u16_is_numpys_integer_stream_and_leaves_the_same_state() -> None:
    for pre in ("fresh", "odd32", "even32", "double", "small-int"):
        for shape in [(64,), (65,), (37, 53), (3, 7, 5), (256, 300)]:
            a, b = np.random.default_rng(7), np.random.default_rng(7)
            for g in (a, b):
                if pre == "odd32":
                    g.integers(0, 2**31, size=3, dtype=np.uint32)  # leaves a 32-bit half buffered
                elif pre == "even32":
                    g.integers(0, 2**31, size=4, dtype=np.uint32)
                elif pre == "double":
                    g.random(5)
                elif pre == "small-int":
                    g.integers(0, 3)
            ref = a.integers(0, 65536, size=shape, dtype=np.uint16)
            fast = uniform_u16(b, shape)
            assert fast.dtype == np.uint16 and fast.shape == ref.shape
            np.testing.assert_array_equal(fast, ref)
            assert a.bit_generator.state == b.bit_generator.state, (pre, shape)
            np.testing.assert_array_equal(
                a.integers(0, 65536, 9, dtype=np.uint16), b.integers(0, 65536, 9, dtype=np.uint16)
            )
            assert a.random() == b.random()


def test_interp_many_is_np_interp_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    for _ in range(30):
        lo = rng.uniform(0, 300)
        hi = lo + rng.uniform(0.01, 80)
        xp = np.linspace(lo, hi, max(math.ceil((hi - lo) / 0.05) + 1, 2))
        x = rng.uniform(lo - 0.5, hi + 0.5, 3000)
        x[:4] = [lo, hi, xp[len(xp) // 2], xp[1]]  # on nodes, and both ends exactly
        fps = tuple(np.sin(xp * rng.uniform(0.01, 1.0)) * 5.0 + rng.normal() for _ in range(3))
        for fp, got in zip(fps, interp_many(x, xp, fps), strict=True):
            np.testing.assert_array_equal(got, np.interp(x, xp, fp))


def test_padded_texture_remap_equals_border_wrap() -> None:
    rng = np.random.default_rng(4)
    tex = rng.random((64, 64), dtype=np.float32)
    n = np.float32(64.0)
    u = rng.uniform(0, 64, (50, 70)).astype(np.float32)
    v = rng.uniform(0, 64, (50, 70)).astype(np.float32)
    u[:, :5] = np.nextafter(n, np.float32(0))  # the last texel: interpolates towards texel 0
    u[:, 5:8] = n  # exactly n: what the wrap arithmetic can round up to
    v[:3] = np.float32(63.5)
    u[:, 8] = 0.0
    want = cv2.remap(tex, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    np.testing.assert_array_equal(_remap_wrapped(tex, u, v), want)
    u[0, 0] = np.float32(-1e-5)  # outside [0, n]: the plain wrapping remap
    want = cv2.remap(tex, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    np.testing.assert_array_equal(_remap_wrapped(tex, u, v), want)


def test_one_pass_dn_conversion_equals_the_three_pass_reference() -> None:
    rng = np.random.default_rng(5)
    scale = (255.0 - 16.0) / 10500.0
    e = (rng.normal(2000.0, 4000.0, (200, 300))).astype(np.float32)
    e[:20] = ((np.arange(20 * 300).reshape(20, 300) % 600 - 100) / scale).astype(np.float32)  # halves
    offset = rng.normal(16.0, 2.0, e.shape).astype(np.float32)
    got = dn_with_offset(e, scale, offset)
    np.testing.assert_array_equal(got, dn_reference(e, scale, offset))
    assert got.min() == 0 and got.max() == 255  # both clips exercised


def test_box_splat_and_its_roi_match_the_full_frame_versions() -> None:
    rng = np.random.default_rng(6)
    shape = (240, 320)
    px = np.column_stack([rng.uniform(-5, 330, 300), rng.uniform(60, 90, 300)])  # some off the image
    energy = rng.uniform(0.0, 50.0, 300)
    sigma = rng.uniform(0.5, 12.0, 300)
    full = splat(shape, px, energy, sigma)
    box, where = splat_box(shape, px, energy, sigma, margin_px=6)
    assert where is not None
    rebuilt = np.zeros(shape, np.float32)
    rebuilt[where] = box
    np.testing.assert_array_equal(rebuilt, full)
    for threshold in (0.0, 1e-3, 0.5):
        assert roi_in_box(box, where, threshold, 6, shape) == roi_of(full, threshold, 6)


def test_rendering_with_segment_plans_disabled_gives_the_same_pair(
    monkeypatch: pytest.MonkeyPatch, height_field: str
) -> None:
    """End to end: a multi-segment seam rendered with and without the closest-segment plans (the numpy
    height field's; the compiled one takes none, and must not be changed by disabling them)."""
    seed = next(s for s in range(1001, 1100) if len(random_section_scene(s)[0].parts[0].seam.segments) > 1)
    fast = render_random_section(seed, bead_present=True)

    def no_plan(self: Seam, x: FloatArray, y: FloatArray, radius_mm: FloatArray) -> SegmentPlan:
        return SegmentPlan.from_index(np.full(np.size(x), -1, dtype=np.int64))

    monkeypatch.setattr(Seam, "segment_plan", no_plan)
    plain = render_random_section(seed, bead_present=True)
    np.testing.assert_array_equal(fast.left, plain.left)
    np.testing.assert_array_equal(fast.right, plain.right)
    assert fast.truth == plain.truth


def _board_scene(shift_x_mm: float) -> World:
    board = board_facing(np.eye(4), CalibrationBoard(), 200.0)
    moved = compose(make_transform(np.zeros(3), [shift_x_mm, 0.0, 0.0]), board.board2base)
    return World(boards=(CalibrationBoard(**{**board.__dict__, "board2base": moved}),))


@pytest.mark.parametrize("shift_x_mm", [95.0, 400.0])
def test_a_board_out_of_view_renders_as_the_general_path_does(
    shift_x_mm: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The cell's board is mostly out of view at bead waypoints: its shortcut must not change the pair."""
    import simulators.optics.render as render_mod

    calls: list[bool] = []
    decide = render_mod._board_out_of_view

    def spy(*args: object) -> bool:
        calls.append(decide(*args))  # type: ignore[arg-type]
        return calls[-1]

    monkeypatch.setattr(render_mod, "_board_out_of_view", spy)
    fast = render_pair_at(_board_scene(shift_x_mm), np.eye(4), None, 3, laser_on=False, ambient_fullwell=0.6)
    assert calls == [True, True]  # both cameras took the shortcut
    monkeypatch.setattr(render_mod, "_board_out_of_view", lambda *args: False)
    plain = render_pair_at(_board_scene(shift_x_mm), np.eye(4), None, 3, laser_on=False, ambient_fullwell=0.6)
    np.testing.assert_array_equal(fast.left, plain.left)
    np.testing.assert_array_equal(fast.right, plain.right)


def test_a_board_in_view_is_never_taken_for_out_of_view() -> None:
    import simulators.optics.render as render_mod

    rig = default_rig()
    for shift in (0.0, 30.0):
        board = _board_scene(shift).boards[0]
        tex_f = render_mod._prefiltered(board)
        _, margin = render_mod._board_tex(board)
        mm_per_texel = board.square_mm / max(round(board.square_mm / render_mod.BOARD_MM_PER_TEXEL), 4)
        board2cam = compose(invert(np.eye(4)), board.board2base)
        visible = render_pair_at(_board_scene(shift), np.eye(4), rig, 0, laser_on=False).boards[0]
        assert np.any(visible.visible_left)
        assert not render_mod._board_out_of_view(
            rig.left, invert(board2cam), margin, mm_per_texel, tex_f.shape
        )


def sensor_reference(
    e: np.ndarray, spec: CameraSpec, rng: np.random.Generator, gain: np.ndarray
) -> np.ndarray:
    """The default sensor chain as first written: whole-frame passes, 16-bit uniforms from rng.integers."""
    fw = np.float32(spec.full_well_e)
    _, offset = fixed_pattern(spec)
    e = e * gain
    cv2.min(e, 1.6 * float(fw), dst=e)
    sd = np.asarray(cv2.max(e, 0.0), dtype=np.float32)
    sd += np.float32(spec.read_noise_e**2)
    np.sqrt(sd, out=sd)
    sd *= np.take(_normal_lut(), rng.integers(0, 65536, size=e.shape, dtype=np.uint16))
    e += sd
    scale = (255.0 - spec.black_level_dn) / spec.full_well_e
    return dn_reference(e, scale, offset)


def test_banded_sensor_equals_the_whole_frame_reference() -> None:
    rig = default_rig()
    spec = rig.camera_spec("left")
    effects = Effects().model_copy(update={"blooming": False})
    gain = pixel_gain(rig.left, spec, effects)
    assert gain is not None
    rng = np.random.default_rng(8)
    h, w = gain.shape
    e = rng.uniform(0.0, 1.2 * spec.full_well_e, (h, w)).astype(np.float32)  # some pixels saturate
    want = sensor_reference(e, spec, np.random.default_rng(9), gain)
    got = sensor_to_dn(e.copy(), spec, effects, np.random.default_rng(9), None, gain_map=gain)
    np.testing.assert_array_equal(got, want)
    # with the bright part bounded (empty here: nothing to bloom) the gain goes into the bands too
    none = (slice(0, 0), slice(0, 0))
    got = sensor_to_dn(e.copy(), spec, effects, np.random.default_rng(9), none, gain_map=gain)
    np.testing.assert_array_equal(got, want)


def test_blooming_inside_the_bright_box_equals_blooming_found_over_the_whole_frame() -> None:
    rig = default_rig()
    spec = rig.camera_spec("right")
    effects = Effects()
    gain = pixel_gain(rig.right, spec, effects)
    assert gain is not None
    rng = np.random.default_rng(10)
    e = rng.uniform(0.0, 0.5 * spec.full_well_e, gain.shape).astype(np.float32)
    e[400:430, 600:700] = np.float32(3.0 * spec.full_well_e)  # a saturated stripe: blooms over tens of rows
    box = (slice(300, 560), slice(520, 800))
    whole = sensor_to_dn(e.copy(), spec, effects, np.random.default_rng(11), None, gain_map=gain)
    banded = sensor_to_dn(e.copy(), spec, effects, np.random.default_rng(11), box, gain_map=gain)
    np.testing.assert_array_equal(banded, whole)
    no_bloom = effects.model_copy(update={"blooming": False})
    plain = sensor_to_dn(e.copy(), spec, no_bloom, np.random.default_rng(11), box, gain_map=gain)
    assert np.count_nonzero(plain != whole) > 100  # blooming did something to compare


def test_banded_textured_layer_equals_the_whole_image_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The part fills the view in a random section: the banded texture path; forcing the general path
    (coverage map remapped and multiplied, field remapped alone) must give the same pair."""
    import simulators.optics.render as render_mod

    taken: list[bool] = []
    keeps = render_mod._remap_keeps_ones

    def spy(mx: np.ndarray, my: np.ndarray, shape: tuple[int, int]) -> bool:
        taken.append(keeps(mx, my, shape))
        return taken[-1]

    monkeypatch.setattr(render_mod, "_remap_keeps_ones", spy)
    banded = render_random_section(1003)
    assert taken == [True, True]
    monkeypatch.setattr(render_mod, "_remap_keeps_ones", lambda *args: False)
    general = render_random_section(1003)
    np.testing.assert_array_equal(banded.left, general.left)
    np.testing.assert_array_equal(banded.right, general.right)


def test_row_norms_and_dots_sum_as_numpy_does_on_every_layout() -> None:
    """numpy sums a short row left to right: ``(x*x + y*y) + z*z``; the column-wise versions must give its
    bits on contiguous, strided, Fortran-ordered and reversed arrays, with inf, nan and signed zeros."""
    rng = np.random.default_rng(12)
    base = rng.standard_normal((5000, 4)) * rng.uniform(1e-3, 1e4, (5000, 1))
    base[:4, 0] = (np.nan, np.inf, -0.0, 0.0)
    layouts = {
        "contiguous": np.ascontiguousarray(base[:, :3]),
        "strided view": base[:, :3],
        "fortran": np.asfortranarray(base[:, :3]),
        "every other row": base[::2, :3],
        "reversed columns": base[:, 2::-1],
        "two columns": base[:, 1:3],
    }
    for name, a in layouts.items():
        with np.errstate(invalid="ignore"):
            assert np.array_equal(row_norm(a), np.linalg.norm(a, axis=1), equal_nan=True), name
            if a.shape[1] == 3:
                b = a[::-1] * 0.37
                got, want = row_dot(a, b), np.sum(a * b, axis=1)
                assert np.array_equal(got, want, equal_nan=True), name
                assert np.array_equal(np.signbit(got), np.signbit(want)), name
    # the order matters: summing right to left differs in many rows, so the test above can fail
    a = layouts["contiguous"][4:]
    right_first = np.sqrt(a[:, 0] * a[:, 0] + (a[:, 1] * a[:, 1] + a[:, 2] * a[:, 2]))
    assert np.sum(right_first != np.linalg.norm(a, axis=1)) > 100
