"""The right image is searched first where the left box can appear (PipelineSettings.stereo_search)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from simulators.optics import render_random_section
from station.bench.synthetic import PerturbedTruthDetector, render_synthetic
from station.measure.mtcnn import Cascade
from station.measure.pipeline import BeadMeasurer, PipelineSettings


class RegionSpy:
    """A detector with ``detect_in`` that records its calls; the region search finds if ``region_finds``."""

    def __init__(self, inner: PerturbedTruthDetector, region_finds: bool, near_finds: bool = False) -> None:
        self.inner = inner
        self.region_finds = region_finds
        self.near_finds = near_finds
        self.calls: list[tuple[str, Any]] = []
        self.windows: list[tuple[float, float] | None] = []
        self.sides: list[float] = []

    def detect(self, image: np.ndarray) -> Any:
        self.calls.append(("detect", None))
        return self.inner.detect(image)

    def detect_in(
        self,
        image: np.ndarray,
        region_px: tuple[float, float, float, float],
        window_px: tuple[float, float] | None = None,
    ) -> Any:
        self.calls.append(("detect_in", region_px))
        self.windows.append(window_px)
        return self.inner.detect(image) if self.region_finds else []

    def detect_near(
        self, image: np.ndarray, region_px: tuple[float, float, float, float], side_px: float
    ) -> Any:
        self.calls.append(("detect_near", region_px))
        self.sides.append(side_px)
        return self.inner.detect(image) if self.near_finds else []


@pytest.fixture(scope="module")
def pair():  # type: ignore[no-untyped-def]
    return render_synthetic(41, width_mm=6.0, height_mm=1.5, shape="parabolic", centre_mm=1.0)


def _spy(pair, region_finds: bool, near_finds: bool = False) -> RegionSpy:  # type: ignore[no-untyped-def]
    det = PerturbedTruthDetector(sigma_px=1.0, seed=0)
    det.prime(pair.left, pair.truth["keypoints_left_px"], pair.truth["bbox_left_px"])
    det.prime(pair.right, pair.truth["keypoints_right_px"], pair.truth["bbox_right_px"])
    return RegionSpy(det, region_finds, near_finds)


BAND_ONLY = PipelineSettings(stereo_near=False)  # the epipolar band search without the R/O-Net shortcut


def test_the_right_search_region_holds_the_true_right_box_and_skips_the_whole_image(pair) -> None:  # type: ignore[no-untyped-def]
    spy = _spy(pair, region_finds=True)
    res = BeadMeasurer(pair.stereo, spy, BAND_ONLY).measure(pair.left, pair.right)
    assert res.detected
    assert [c[0] for c in spy.calls] == ["detect", "detect_in"]
    x1, y1, x2, y2 = spy.calls[1][1]
    bx1, by1, bx2, by2 = pair.truth["bbox_right_px"]
    assert x1 <= bx1 and y1 <= by1 and x2 >= bx2 and y2 >= by2
    # the pyramid levels searched bracket the bead's size as the right camera sees it
    window = spy.windows[0]
    assert window is not None
    right_side = max(bx2 - bx1, by2 - by1)
    assert window[0] < right_side < window[1] and window[1] / window[0] == pytest.approx(4.0)


def test_a_miss_in_the_region_falls_back_to_the_whole_right_image(pair) -> None:  # type: ignore[no-untyped-def]
    spy = _spy(pair, region_finds=False)
    res = BeadMeasurer(pair.stereo, spy, BAND_ONLY).measure(pair.left, pair.right)
    assert [c[0] for c in spy.calls] == ["detect", "detect_in", "detect"]
    assert res.detected and "one_side_detected" not in res.flags


def test_switched_off_or_without_detect_in_the_whole_image_is_searched(pair) -> None:  # type: ignore[no-untyped-def]
    spy = _spy(pair, region_finds=True)
    BeadMeasurer(pair.stereo, spy, PipelineSettings(stereo_search=False)).measure(pair.left, pair.right)
    assert [c[0] for c in spy.calls] == ["detect", "detect"]
    plain = _spy(pair, region_finds=True).inner  # PerturbedTruthDetector has no detect_in
    assert BeadMeasurer(pair.stereo, plain).measure(pair.left, pair.right).detected


def test_cascade_detect_in_keeps_to_windows_that_touch_the_region(tmp_path: Path) -> None:
    from tests.unit.test_mtcnn_cascade import _constant_models  # nets that fire on every window

    cascade = Cascade(_constant_models(tmp_path, 1, [0.5] * 10), min_size_px=24, stripe_band=False)
    image = np.full((200, 260), 40, np.uint8)
    region = (150.0, 60.0, 170.0, 75.0)
    found = cascade.detect_in(image, region)
    assert found
    for det in found:  # zero box offsets: the final boxes are P-Net windows, squared
        x1, y1, x2, y2 = det.box_px
        # within the band margin (half a window) of the region; the MATLAB box of a cell lies up to about
        # 1/scale (a tenth of the window) right of and below the pixels the cell actually reads
        reach = 0.5 * (x2 - x1 + 1) + 0.15 * (x2 - x1 + 1)
        assert x2 >= region[0] - reach and x1 <= region[2] + reach
        assert y2 >= region[1] - reach and y1 <= region[3] + reach
    centres = [(d.box_px[0] + d.box_px[2]) / 2 for d in cascade.detect(image)]
    assert min(centres) < 100.0  # the whole image has windows far from the region
    assert cascade.detect_in(image, (2000.0, 10.0, 2100.0, 20.0)) == []  # outside the image


def _first_detected(cascade: Cascade, side: str) -> tuple[Any, list[Any]]:
    """The first of 10 white-glue renders in whose ``side`` image the shipped cascade finds a bead."""
    for seed in range(881230, 881240):
        pair = render_random_section(seed, glue="white", bead_present=True)
        found = cascade.detect(pair.right if side == "right" else pair.left)
        if found:
            return pair, found
    pytest.fail("the shipped models found no bead in 10 white-glue renders")


def test_cascade_detect_in_the_box_region_finds_the_whole_image_detection() -> None:
    cascade = Cascade()
    pair, whole = _first_detected(cascade, "right")
    x1, y1, x2, y2 = whole[0].box_px
    inside = cascade.detect_in(pair.right, (x1 - 20, y1 - 200, x2 + 20, y2 + 200))
    assert inside and np.allclose(inside[0].box_px, whole[0].box_px, atol=1e-3)
    assert cascade.detect_in(pair.right, (0, 0, 60, 60)) == []


@pytest.mark.parametrize("seed", [882001, 882002])
def test_stereo_search_measures_what_the_whole_image_search_measures(seed: int) -> None:
    cascade = Cascade()
    pair = render_random_section(seed, glue=("white", "blue", "black")[seed % 3], bead_present=True)
    results = [
        BeadMeasurer(pair.stereo, cascade, PipelineSettings(stereo_search=flag, stereo_near=False)).measure(
            pair.left, pair.right
        )
        for flag in (True, False)
    ]
    a, b = results
    assert a.detected == b.detected
    assert a.detections.get("right") == b.detections.get("right")
    if a.detected:
        assert a.width_mm == pytest.approx(b.width_mm, abs=1e-9)
        assert a.height_mm == pytest.approx(b.height_mm, abs=1e-9)


def test_stereo_near_tries_rnet_onet_first_with_the_left_box_side_then_the_band_search(pair) -> None:  # type: ignore[no-untyped-def]
    near = PipelineSettings()  # on by default
    spy = _spy(pair, region_finds=True, near_finds=True)
    assert BeadMeasurer(pair.stereo, spy, near).measure(pair.left, pair.right).detected
    assert [c[0] for c in spy.calls] == ["detect", "detect_near"]
    left_box = spy.inner.detect(pair.left)[0].box_px
    assert spy.sides == [pytest.approx(max(left_box[2] - left_box[0], left_box[3] - left_box[1]) + 1.0)]
    miss = _spy(pair, region_finds=True, near_finds=False)
    assert BeadMeasurer(pair.stereo, miss, near).measure(pair.left, pair.right).detected
    assert [c[0] for c in miss.calls] == ["detect", "detect_near", "detect_in"]
    assert miss.calls[1][1] == miss.calls[2][1]  # the same epipolar region
    off = _spy(pair, region_finds=True, near_finds=True)
    BeadMeasurer(pair.stereo, off, BAND_ONLY).measure(pair.left, pair.right)
    assert [c[0] for c in off.calls] == ["detect", "detect_in"]


def _stripe_image() -> np.ndarray:
    """A dark frame with a 3-px bright horizontal stripe at rows 120..122."""
    image = np.full((240, 320), 20, np.uint8)
    image[120:123, :] = 200
    return image


def test_detect_near_runs_rnet_and_onet_on_five_squares_at_the_stripe_without_pnet(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from station.measure import mtcnn
    from tests.unit.test_mtcnn_cascade import _constant_models  # nets that fire on every window

    cascade = Cascade(_constant_models(tmp_path, 1, [0.5] * 10), min_size_px=24, stripe_band=True)
    batches: list[tuple[int, ...]] = []
    real_run = mtcnn._Net.run

    def spy(self: Any, batch: np.ndarray) -> list[np.ndarray]:
        batches.append(batch.shape)
        return real_run(self, batch)

    def no_pnet(self: Any, batch: np.ndarray) -> np.ndarray:
        raise AssertionError("P-Net must not run")

    monkeypatch.setattr(mtcnn._Net, "run", spy)
    monkeypatch.setattr(mtcnn._Net, "run_heads", no_pnet)
    region, side = (140.0, 20.0, 200.0, 220.0), 40.0
    found = cascade.detect_near(_stripe_image(), region, side)
    assert found and found[0].keypoints_px is not None
    assert batches[0] == (5, 1, 24, 24) and batches[1][1:] == (1, 48, 48)
    # zero box offsets: the boxes are the squares; the middle one is centred on the stripe in the region
    centres = np.array([[(d.box_px[0] + d.box_px[2]) / 2, (d.box_px[1] + d.box_px[3]) / 2] for d in found])
    sides = np.array([d.box_px[2] - d.box_px[0] + 1 for d in found])
    assert np.all(np.abs(sides - side) <= 1.0)
    assert np.all(np.abs(centres - [170.0, 121.0]) <= mtcnn.NEAR_SHIFT * side + 1.0)
    assert cascade.detect_near(np.full((240, 320), 20, np.uint8), region, side) == []  # no stripe there
    assert cascade.detect_near(_stripe_image(), (400.0, 20.0, 500.0, 220.0), side) == []  # outside


def test_local_part_crops_equal_the_whole_image_crops() -> None:
    from station.measure.mtcnn_boxes import crop_patches, local_part

    rng = np.random.default_rng(5)
    image = rng.integers(0, 256, (120, 150), dtype=np.uint8)
    groups = [
        [[30, 40, 70, 80, 1], [50, 45, 61, 56, 1]],  # inside; one smaller than a patch (resized alone)
        [[-10, -5, 20, 25, 1], [5, 8, 40, 30, 1]],  # over the top-left corner: zero padding
        [[130, 100, 170, 140, 1]],  # over the bottom-right corner
    ]
    for group in groups:
        boxes = np.array(group, float)
        part, offset, integral = local_part(image, boxes)
        assert part.shape[0] * part.shape[1] < image.size / 4
        for size in (24, 48):
            whole = crop_patches(image, boxes, size)
            local = crop_patches(part, boxes - offset, size, integral)
            np.testing.assert_allclose(local, whole, atol=1e-3)


def test_cascade_detect_near_finds_the_bead_detect_in_finds() -> None:
    cascade = Cascade()
    pair, left = _first_detected(cascade, "left")
    region = BeadMeasurer(pair.stereo, cascade).transfer_box(left[0].box_px, "left")
    assert region is not None
    x1, y1, x2, y2 = left[0].box_px
    side = max(x2 - x1, y2 - y1) + 1.0
    banded = cascade.detect_in(pair.right, region, (side / 2, side * 2))
    near = cascade.detect_near(pair.right, region, side)
    assert banded and near and near[0].keypoints_px is not None
    a, b = banded[0].box_px, near[0].box_px
    inter = max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    assert inter / union > 0.5
