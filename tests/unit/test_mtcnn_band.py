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

from simulators.optics import render_random_section
from station.measure import mtcnn
from station.measure.band import StripeBand
from station.measure.mtcnn import (
    Cascade,
    area_level,
    band_cells,
    cells_to_level_span,
    crop_patches,
    default_model_dir,
    nms,
    nms_reference,
    pnet_map_size,
    pyramid_scales,
    read_settings,
)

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
    for scale in pyramid_scales(*image.shape, 12.0, 0.709)[:6]:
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
        prob_full = cascade.pnet.run(mtcnn.normalise(full_level[None, :, :, None]))[0][0, 1]
        assert prob_full.shape == (pnet_map_size(hs), pnet_map_size(ws))
        margin = 0.5 * 12 / scale
        r_cells = band_cells(band.row0, band.row1, height, hs, margin)
        c_cells = band_cells(band.col0, band.col1, width, ws, margin)
        assert r_cells is not None and c_cells is not None
        rows, cols = cells_to_level_span(*r_cells, hs), cells_to_level_span(*c_cells, ws)
        level = area_level(integral, (hs, ws), rows, cols)
        prob = cascade.pnet.run(mtcnn.normalise(level[None, :, :, None]))[0][0, 1]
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
