"""The fast cascade: banded P-Net, integral-image resizes and crops, OpenCV NMS.

Each fast piece is checked against the plain computation it replaces; the banded cascade against the
whole-image cascade on rendered pairs with the shipped models (same detections, whatever the models).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from simulators.optics import SectionConfig, pair_seed, render_random_section
from station.measure import mtcnn_boxes
from station.measure.band import BandSettings, StripeBand, find_stripe_band
from station.measure.mtcnn import Cascade, default_model_dir, read_settings
from station.measure.mtcnn_boxes import (
    area_level,
    band_cells,
    band_tiles,
    cells_to_level_span,
    crop_patches,
    nms,
    nms_reference,
    pnet_map_size,
    pyramid_scales,
)
from station.train.samples import iou

RNG = np.random.default_rng(42)


def _stripe_image(height: int = 240, width: int = 300, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.normal(10.0, 3.0, (height, width))
    rows = np.arange(height)[:, None]
    centre = 110.0 + 0.1 * np.arange(width)[None, :]
    img += 200.0 * np.exp(-0.5 * ((rows - centre) / 2.0) ** 2)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------ resampling
def test_area_level_matches_opencv_inter_area_and_its_cut_is_the_cut_of_the_whole() -> None:
    image = _stripe_image()
    integral = cv2.integral(image)
    for scale in pyramid_scales(image.shape[0], image.shape[1], 12.0, 0.709)[:6]:
        hs, ws = math.ceil(image.shape[0] * scale), math.ceil(image.shape[1] * scale)
        want = cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA).astype(int)
        whole = area_level(integral, (hs, ws), (0, hs), (0, ws))
        assert whole.dtype == np.uint8 and whole.shape == (hs, ws)
        diff = np.abs(whole.astype(int) - want)
        assert diff.max() <= 1 and np.count_nonzero(diff) <= max(2, diff.size // 1000)
        r0, r1, c0, c1 = hs // 4, hs // 4 + 12, 3, ws - 5
        np.testing.assert_array_equal(area_level(integral, (hs, ws), (r0, r1), (c0, c1)), whole[r0:r1, c0:c1])


def _reference_crops(image: np.ndarray, boxes: np.ndarray, size: int) -> np.ndarray:
    """docs/mtcnn.md 2 step 7 literally: a zero canvas per box, the inside copied in, INTER_AREA."""
    img = image if image.ndim == 3 else image[:, :, None]
    h_img, w_img, ch = img.shape
    out = np.zeros((len(boxes), size, size, ch), np.float32)
    for k, (x1, y1, x2, y2) in enumerate(boxes.astype(int)):
        w, h = x2 - x1 + 1, y2 - y1 + 1
        canvas = np.zeros((h, w, ch), np.float32)
        for r in range(max(0, y1 - 1), min(h_img, y1 - 1 + h)):
            c_lo, c_hi = max(0, x1 - 1), min(w_img, x1 - 1 + w)
            if c_hi > c_lo:
                canvas[r - (y1 - 1), c_lo - (x1 - 1) : c_hi - (x1 - 1)] = img[r, c_lo:c_hi]
        out[k] = cv2.resize(canvas, (size, size), interpolation=cv2.INTER_AREA).reshape(size, size, ch)
    return out


@pytest.mark.parametrize("channels", [1, 3])
def test_crop_patches_equal_padded_canvas_crops(channels: int) -> None:
    image = _stripe_image(seed=1)
    if channels == 3:
        image = np.dstack([image, image // 2, 255 - image])
    n = 120
    x1 = RNG.integers(-60, 300, n)
    y1 = RNG.integers(-60, 240, n)
    side = RNG.integers(6, 200, n)
    boxes = np.column_stack([x1, y1, x1 + side - 1, y1 + side - 1 + RNG.integers(-1, 2, n)]).astype(float)
    for size in (24, 48):
        got = crop_patches(image, boxes, size)
        np.testing.assert_allclose(got, _reference_crops(image, boxes, size), atol=2e-3)


# ------------------------------------------------------------------------------------------------ NMS
@pytest.mark.parametrize("ties", [False, True])
def test_nms_union_equals_the_matlab_loop_including_score_ties(ties: bool) -> None:
    for trial in range(40):
        n = int(RNG.integers(1, 300))
        x1 = RNG.integers(0, 200, n).astype(float)
        y1 = RNG.integers(0, 200, n).astype(float)
        side = RNG.integers(1, 60, n)
        boxes = np.column_stack([x1, y1, x1 + side - 1, y1 + side - 1 + RNG.integers(0, 4, n)])
        raw = RNG.choice([0.7, 0.9, 1.0], n) if ties else RNG.random(n) + 0.01
        scores = raw.astype(np.float32).astype(np.float64)  # network scores are float32
        for thr in (0.5, 0.7):
            assert nms(boxes, scores, thr).tolist() == nms_reference(boxes, scores, thr).tolist(), trial


# ----------------------------------------------------------------------------------- band arithmetic
def test_pnet_on_a_band_reproduces_the_whole_levels_cells_exactly() -> None:
    cascade = Cascade(default_model_dir(), stripe_band=False)
    image = _stripe_image(seed=2)
    height, width = image.shape
    integral = cv2.integral(image)
    band = StripeBand(row0=100, row1=150, col0=40, col1=220, threshold_grey=0.0, groups_used=1)
    for scale in pyramid_scales(height, width, 14.0, 0.709):
        hs, ws = math.ceil(height * scale), math.ceil(width * scale)
        full_level = area_level(integral, (hs, ws), (0, hs), (0, ws))
        prob_full = cascade.pnet.run(mtcnn_boxes.normalise(full_level[None, :, :, None]))[0][0, 1]
        assert prob_full.shape == (pnet_map_size(hs), pnet_map_size(ws))
        margin = 0.5 * 12 / scale
        r_cells = band_cells(band.row0, band.row1, height, hs, margin)
        c_cells = band_cells(band.col0, band.col1, width, ws, margin)
        assert r_cells is not None and c_cells is not None
        rows, cols = cells_to_level_span(*r_cells, hs), cells_to_level_span(*c_cells, ws)
        level = area_level(integral, (hs, ws), rows, cols)
        prob = cascade.pnet.run(mtcnn_boxes.normalise(level[None, :, :, None]))[0][0, 1]
        want = prob_full[r_cells[0] : r_cells[1] + 1, c_cells[0] : c_cells[1] + 1]
        assert prob.shape == want.shape
        np.testing.assert_allclose(prob, want, atol=1e-5)
        # every cell whose window touches the widened band is inside the scanned cells
        step = height / hs
        for r in range(pnet_map_size(hs)):
            top, bottom = 2 * r * step, (2 * r + 12) * step
            touches = bottom > band.row0 - margin and top < band.row1 + 1 + margin
            assert touches == (r_cells[0] <= r <= r_cells[1])


# --------------------------------------------------------------------------------- settings, fallback
def test_stripe_band_is_off_by_default_and_on_for_the_shipped_bead_models(tmp_path: Path) -> None:
    assert read_settings(tmp_path)["stripe_band"] is False
    shipped = json.loads((default_model_dir() / "cascade.json").read_text())
    assert shipped["stripe_band"] is True
    assert Cascade().stripe_band is True
    assert Cascade(stripe_band=False).stripe_band is False


def test_no_stripe_scans_the_whole_image() -> None:
    cascade = Cascade(stripe_band=True)
    assert cascade.detect(np.zeros((1024, 1280), np.uint8)) == []
    assert cascade.last_band is None
    cascade.detect(_stripe_image(1024, 1280))
    assert cascade.last_band is not None
    assert cascade.detect(np.zeros((1, 40), np.uint8)) == []  # too small for a band or a pyramid


def test_a_frame_of_noise_or_saturation_is_not_scanned_but_a_dim_stripe_is() -> None:
    cascade = Cascade(stripe_band=True)
    runs: list[tuple[int, int]] = []
    scan = cascade._pnet_cells

    def spy(level: np.ndarray, r: int, c: int) -> object:
        runs.append(level.shape[:2])
        return scan(level, r, c)

    cascade._pnet_cells = spy  # type: ignore[method-assign]
    rng = np.random.default_rng(4)
    noise = rng.integers(0, 256, (1024, 1280), dtype=np.uint8)  # a failing sensor: 1.2 s of scan before
    grey_noise = np.clip(rng.normal(128, 40, (1024, 1280)), 0, 255).astype(np.uint8)
    for frame in (noise, grey_noise, np.full((1024, 1280), 255, np.uint8)):
        assert cascade.detect(frame) == [] and runs == [] and cascade.last_band is None
    # a stripe 17 grey over the background (7 % of the laser): the band finder misses it, the
    # whole-image scan finds the bead, as before
    pair = render_random_section(pair_seed(777, 0), glue="white", bead_present=True, config=SectionConfig())
    background = float(np.median(pair.left))
    dim = np.clip(background + (pair.left.astype(float) - background) * 0.07, 0, 255).astype(np.uint8)
    assert cascade.find_band(dim) is None
    found = cascade.detect(dim)
    assert runs and len(found) == 1
    assert iou(np.asarray(pair.truth["bbox_left_px"]), np.asarray([found[0].box_px]))[0] > 0.5


# ----------------------------------------------------------------------- banded == whole image, renders
@pytest.fixture(scope="module")
def cascades() -> tuple[Cascade, Cascade]:
    return Cascade(stripe_band=True), Cascade(stripe_band=False)


@pytest.mark.parametrize("seed", [880001, 880002, 880003])
def test_banded_cascade_finds_what_the_whole_image_cascade_finds(
    cascades: tuple[Cascade, Cascade], seed: int
) -> None:
    banded, whole = cascades
    glue = ("white", "blue", "black")[seed % 3]
    pair = render_random_section(seed, glue=glue, bead_present=True)
    for image in (pair.left, pair.right):
        a, b = banded.detect(image), whole.detect(image)
        assert banded.last_band is not None  # the renders have a stripe: the band was used
        # the R-Net survivors (any model keeps some on a stripe) are the same boxes
        integral = cv2.integral(image)
        r_banded = banded.stage2(image, banded.stage1(image, True, integral), integral)
        r_whole = whole.stage2(image, whole.stage1(image, None, integral), integral)
        assert len(r_banded) == len(r_whole)
        np.testing.assert_allclose(np.sort(r_banded, axis=0), np.sort(r_whole, axis=0), atol=1e-3)
        assert len(a) == len(b)
        for da, db in zip(a, b, strict=True):
            np.testing.assert_allclose(da.box_px, db.box_px, atol=1e-3)
            assert da.score == pytest.approx(db.score, abs=1e-5)
            assert da.keypoints_px is not None and db.keypoints_px is not None
            np.testing.assert_allclose(da.keypoints_px, db.keypoints_px, atol=1e-3)


def test_three_channel_models_run_banded_on_grey_and_rgb(tmp_path: Path) -> None:
    from tests.unit.test_mtcnn_cascade import _constant_models

    cascade = Cascade(_constant_models(tmp_path, 3, [0.5] * 10), min_size_px=24, stripe_band=True)
    grey = np.ascontiguousarray(_stripe_image(seed=3)[60:160, :140])  # the stripe at rows 50-64
    a = cascade.detect(grey)
    assert cascade.last_band is not None
    b = cascade.detect(np.dstack([grey] * 3))
    assert len(a) == len(b) > 0
    assert [d.box_px for d in a] == [d.box_px for d in b]
    prepared = cascade.prepare(grey)  # nets that fire everywhere: the band keeps the windows near the stripe
    assert 0 < len(cascade.stage1(prepared)) < len(cascade.stage1(prepared, band=None))


# ------------------------------------------------------------------------ per-column tiles of the band
def _shaped_stripe(kind: str, height: int = 480, width: int = 640, seed: int = 5) -> np.ndarray:
    """A stripe across the image: tilted (150 rows over the width), curved (an arc) or broken (3 pieces)."""
    rng = np.random.default_rng(seed)
    img = rng.normal(10.0, 3.0, (height, width))
    x = np.arange(width, dtype=float)
    if kind == "tilted":
        centre = 160.0 + 150.0 / width * x
    elif kind == "curved":
        centre = 300.0 - 160.0 * np.sin(np.pi * x / width)
    else:
        centre = np.where(x < 200, 150.0, np.where(x < 420, np.nan, 260.0))
        centre[(x >= 280) & (x < 330)] = 200.0  # a short middle piece between two gaps
    rows = np.arange(height)[:, None]
    line = 200.0 * np.exp(-0.5 * ((rows - centre[None, :]) / 2.0) ** 2)
    img += np.nan_to_num(line)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _window_touches(
    first_px: np.ndarray, step: float, lo: np.ndarray, hi: np.ndarray, m: float
) -> np.ndarray:
    """cells x spans: does the cell's 12-px window [2k s, (2k + 12) s) overlap [lo - m, hi + 1 + m)?"""
    top, bottom = first_px[:, None] * step, (first_px[:, None] + 12) * step
    return (bottom > lo[None, :] - m) & (top < hi[None, :] + 1 + m)


@pytest.mark.parametrize("kind", ["tilted", "curved", "broken"])
def test_tiles_scan_every_cell_touching_the_stripe_exactly_once(kind: str) -> None:
    image = _shaped_stripe(kind)
    height, width = image.shape
    band = find_stripe_band(image)
    assert band is not None and band.blocks is not None
    blocks = band.blocks.astype(float)
    saved = []
    for scale in pyramid_scales(height, width, 30.0, 0.709):
        hs, ws = math.ceil(height * scale), math.ceil(width * scale)
        margin = 0.5 * 12 / scale
        n_r, n_c = pnet_map_size(hs), pnet_map_size(ws)
        count = np.zeros((n_r, n_c), int)
        for (r0, r1), (c0, c1) in band_tiles(band, (height, width), (hs, ws), margin):
            count[r0 : r1 + 1, c0 : c1 + 1] += 1
        assert count.max() <= 1  # no cell twice
        rows_hit = _window_touches(2.0 * np.arange(n_r), height / hs, blocks[:, 2], blocks[:, 3], margin)
        cols_hit = _window_touches(2.0 * np.arange(n_c), width / ws, blocks[:, 0], blocks[:, 1], margin)
        touching = np.einsum("rb,cb->rc", rows_hit.astype(int), cols_hit.astype(int)) > 0
        assert np.all(count[touching] == 1)  # every cell whose window touches a piece of the stripe
        r_cells = band_cells(band.row0, band.row1, height, hs, margin)
        c_cells = band_cells(band.col0, band.col1, width, ws, margin)
        assert r_cells is not None and c_cells is not None
        rect = np.zeros_like(count)
        rect[r_cells[0] : r_cells[1] + 1, c_cells[0] : c_cells[1] + 1] = 1
        assert np.all(count <= rect)  # never more than the one rectangle
        saved.append(1.0 - count.sum() / rect.sum())
        if kind == "broken":  # the gaps' columns keep the rows of the pieces on both sides
            gap = (2 * np.arange(n_c) * width / ws > 335) & ((2 * np.arange(n_c) + 12) * width / ws < 415)
            assert np.all(count[:, gap].sum(axis=0) > 0)
    assert saved[0] > 0.2  # the finest level: a staircase of tiles, not the rectangle


def test_tiles_reproduce_the_whole_levels_boxes_in_its_cell_order() -> None:
    cascade = Cascade(default_model_dir(), stripe_band=True, thresholds=[0.05, 0.7, 0.7])
    image = _shaped_stripe("curved", seed=6)
    height, width = image.shape
    integral = cv2.integral(image)
    band = find_stripe_band(image)
    assert band is not None
    split = 0
    for scale in pyramid_scales(height, width, 30.0, 0.709)[:5]:
        hs, ws = math.ceil(height * scale), math.ceil(width * scale)
        tiles = band_tiles(band, (height, width), (hs, ws), 0.5 * 12 / scale)
        split += len(tiles) > 1
        full = area_level(integral, (hs, ws), (0, hs), (0, ws))
        prob, reg = cascade.pnet.run(mtcnn_boxes.normalise(full[None, :, :, None]))[:2]
        masked = np.zeros_like(prob[0, 1])
        parts = []
        for (r0, r1), (c0, c1) in tiles:
            masked[r0 : r1 + 1, c0 : c1 + 1] = prob[0, 1, r0 : r1 + 1, c0 : c1 + 1]
            level = area_level(
                integral, (hs, ws), cells_to_level_span(r0, r1, hs), cells_to_level_span(c0, c1, ws)
            )
            parts.append(cascade._pnet_boxes(level, scale, r0, c0))
        got = np.concatenate(parts)
        got = got[np.lexsort((got[:, 0], got[:, 1]))]
        want = mtcnn_boxes.generate_boxes(masked, reg[0], scale, 0.05)
        assert got.shape == want.shape and got.shape[0] > 0
        np.testing.assert_allclose(got, want, atol=1e-5)
    assert split >= 1  # the curve was cut into several tiles on the finest level


def test_detect_in_the_whole_image_is_detect_and_moves_the_blocks() -> None:
    cascade = Cascade(stripe_band=True)
    pair = render_random_section(880004, glue="white", bead_present=True)
    image = pair.left
    found = cascade.detect(image)
    band = cascade.last_band
    assert band is not None and band.blocks is not None
    h, w = image.shape
    assert [d.box_px for d in cascade.detect_in(image, (0, 0, w - 1, h - 1))] == [d.box_px for d in found]
    x1, y1 = 40, 30
    cascade.detect_in(image, (x1, y1, w - 1, h - 1))
    moved = cascade.last_band
    assert moved is not None and moved.blocks is not None
    local = find_stripe_band(np.ascontiguousarray(image[y1:, x1:]))
    assert local is not None and local.blocks is not None
    np.testing.assert_array_equal(moved.blocks, local.blocks + np.array([x1, x1, y1, y1]))


@pytest.mark.parametrize(("stripe_grey", "found"), [(73, False), (74, True)])
def test_stripe_pixels_lie_strictly_above_a_fractional_noise_floor(stripe_grey: int, found: bool) -> None:
    rng = np.random.default_rng(3)
    image = rng.choice(np.array([48, 50, 52], np.uint8), size=(120, 160), p=[0.3, 0.4, 0.3])
    image[60:63, 20:140] = stripe_grey  # noise floor: median 50 + 8 x 1.4826 x MAD 2 = 73.72
    band = find_stripe_band(image, BandSettings(tail_pct=None))  # the floor itself, not its tail's cap
    assert (band is not None) == found
    if band is not None:
        assert band.threshold_grey == pytest.approx(50 + 8 * 1.4826 * 2)
        assert (band.row0, band.row1, band.col0, band.col1) == (60, 62, 20, 139)


def test_shipped_settings_scan_every_window_a_bead_can_need() -> None:
    """cascade.json's max_size_px keeps the levels whose window is up to 2 x the widest bead (250 px)."""
    settings = read_settings(default_model_dir())
    assert settings["max_size_px"] is None or settings["max_size_px"] >= 2 * 250
    assert Cascade().max_size_px == settings["max_size_px"]


def test_detect_in_with_a_window_range_scans_only_those_levels() -> None:
    cascade = Cascade(stripe_band=True)
    image = render_random_section(880004, glue="white", bead_present=True).left
    h, w = image.shape
    whole = (0.0, 0.0, w - 1.0, h - 1.0)
    found = cascade.detect_in(image, whole)
    assert found
    x1, y1, x2, y2 = found[0].box_px
    side = max(x2 - x1, y2 - y1) + 1.0
    # a range around the bead's own size keeps its detection; one that excludes every level finds nothing
    near = cascade.detect_in(image, whole, (side / 2.0, side * 2.0))
    assert near and near[0].box_px == found[0].box_px
    assert cascade.detect_in(image, whole, (1e4, 2e4)) == []
    boxes_all = cascade.stage1(cascade.prepare(image))
    boxes_near = cascade.stage1(cascade.prepare(image), window_px=(side / 2.0, side * 2.0))
    assert 0 < len(boxes_near) < len(boxes_all)  # fewer P-Net candidates: the point of the range
