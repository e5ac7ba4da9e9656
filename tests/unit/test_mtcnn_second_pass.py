"""The cascade's second pass where nothing was framed: wide levels and windows under the min size."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulators.optics import pair_seed, render_random_section
from station.errors import InputError
from station.measure.band import StripeBand
from station.measure.mtcnn import Cascade, default_model_dir, read_settings
from station.measure.mtcnn_boxes import PNET_CELL_PX, cell_boxes, pyramid_scales
from station.train.samples import iou


def _band(rows: tuple[int, int], cols: tuple[int, int]) -> StripeBand:
    return StripeBand(
        row0=rows[0], row1=rows[1], col0=cols[0], col1=cols[1], threshold_grey=0.0, groups_used=0
    )


def test_wide_levels_stretch_the_window_along_the_stripe() -> None:
    cascade = Cascade(wide_levels=[3.0, 100.0], max_size_px=800.0, fallback_min_size_px=0)
    square = cascade._levels(1024, 1280, None, None, second=False)
    scales = pyramid_scales(1024, 1280, cascade.min_size_px, cascade.factor)
    assert square == [(s, s) for s in scales if PNET_CELL_PX / s <= 800.0]  # MTCNN's own levels
    across = cascade._levels(1024, 1280, _band((500, 540), (0, 1279)), None, second=True)
    assert across
    for sy, sx in across:  # a horizontal stripe: the columns are resampled 3 x coarser
        assert sx == pytest.approx(sy / 3.0)
        assert 100.0 <= PNET_CELL_PX / sx <= 800.0
        assert min(math.ceil(1024 * sy), math.ceil(1280 * sx)) >= PNET_CELL_PX
    upright = cascade._levels(1024, 1280, _band((0, 1023), (600, 640)), None, second=True)
    assert upright and all(sy == pytest.approx(sx / 3.0) for sy, sx in upright)  # a vertical stripe: rows
    # the stereo search's size range applies to the window's long side
    sized = cascade._levels(1024, 1280, None, (200.0, 400.0), second=True)
    assert sized and all(200.0 <= PNET_CELL_PX / sx <= 400.0 for _, sx in sized)
    off = Cascade(wide_levels=[], fallback_min_size_px=0)
    assert off._levels(1024, 1280, None, None, second=True) == [] and not off.has_second_pass


def test_cell_boxes_of_a_wide_level_are_wider_than_tall() -> None:
    rows, cols = np.array([3]), np.array([5])
    box = cell_boxes(rows, cols, np.array([0.9]), np.zeros((1, 4)), 0.2, 0.2 / 3.0)[0]
    assert box[3] - box[1] == pytest.approx((2 * 3 + 12) / 0.2 - (2 * 3 + 1) / 0.2, abs=1.0)
    assert (box[2] - box[0]) / (box[3] - box[1]) == pytest.approx(3.0, rel=0.05)
    same = cell_boxes(rows, cols, np.array([0.9]), np.zeros((1, 4)), 0.2)[0]
    assert np.array_equal(same, cell_boxes(rows, cols, np.array([0.9]), np.zeros((1, 4)), 0.2, 0.2)[0])


def test_a_flat_bead_no_square_window_frames_is_found_by_the_wide_pass() -> None:
    # tuning set 930000 item 171: a 4.6 x 0.8 mm white bead, 80 x 13 px in the right image
    pair = render_random_section(pair_seed(930000, 171), glue=None)
    truth = np.asarray(pair.truth["bbox_right_px"])
    # without the second pass (and the rescues, which would find it from the stripe: tested elsewhere)
    first_only = Cascade(wide_levels=[], fallback_min_size_px=0)
    first_only.stripe_rescue_threshold = None
    assert first_only.detect(pair.right) == []
    found = Cascade(wide_levels=[3.0, 100.0], fallback_min_size_px=0).detect(pair.right)
    assert len(found) == 1
    assert iou(truth, np.asarray([found[0].box_px]))[0] >= 0.8
    assert found[0].keypoints_px is not None


def test_the_wide_pass_leaves_a_found_bead_as_it_was() -> None:
    pair = render_random_section(881231, glue="white", bead_present=True)
    plain = Cascade(wide_levels=[]).detect(pair.left)
    assert plain  # the square levels find it, so the wide pass does not run
    wide = Cascade(wide_levels=[3.0, 100.0]).detect(pair.left)
    assert [d.to_dict() for d in wide] == [d.to_dict() for d in plain]


def test_the_shipped_cascade_uses_wide_levels() -> None:
    settings = read_settings(default_model_dir())
    assert Cascade().wide_levels == tuple(float(v) for v in settings["wide_levels"])
    assert len(settings["wide_levels"]) == 2
    assert Cascade().fallback_min_size_px == settings["fallback_min_size_px"] < settings["min_size_px"]


@pytest.mark.parametrize("bad", [[1.0, 100.0], [3.0], [3.0, 5.0], [9.0, 100.0], ["3", 100.0]])
def test_bad_wide_levels_name_the_setting(bad: list[object]) -> None:
    with pytest.raises(InputError, match="wide_levels"):
        Cascade(wide_levels=bad)  # type: ignore[arg-type]


def test_a_bead_under_the_min_size_is_found_by_the_second_pass_small_windows() -> None:
    # fresh set 980000 item 11: a 0.83 x 0.18 mm black bead, a 22 x 9 px box under the 36 px min size
    pair = render_random_section(pair_seed(980000, 11), glue=None)
    truth = np.asarray(pair.truth["bbox_left_px"])
    assert Cascade(fallback_min_size_px=0).detect(pair.left) == []
    found = Cascade(fallback_min_size_px=20.0).detect(pair.left)
    assert len(found) == 1 and iou(truth, np.asarray([found[0].box_px]))[0] >= 0.5


def test_the_second_pass_levels_are_the_small_squares_then_the_wide_ones() -> None:
    cascade = Cascade(min_size_px=36.0, fallback_min_size_px=20.0, wide_levels=[3.0, 100.0])
    levels = cascade._levels(1024, 1280, None, None, second=True)
    small = [lv for lv in levels if lv[0] == lv[1]]
    assert small and all(20.0 <= PNET_CELL_PX / sy < 36.0 for sy, _ in small)
    assert levels[: len(small)] == small and len(levels) > len(small)  # the wide ones follow
    assert Cascade(fallback_min_size_px=40.0, wide_levels=[]).has_second_pass is False  # above min size
    assert Cascade(min_size_px=15.0).detect(np.zeros((60, 80), np.uint8)) == []  # json's 20 > 15: no error
    with pytest.raises(InputError, match="fallback_min_size_px"):
        Cascade(fallback_min_size_px=5.0)


def test_a_frame_without_a_stripe_gets_no_second_pass() -> None:
    cascade = Cascade()
    passes: list[bool] = []
    first_stage = cascade.stage1

    def spy(*args: object, second: bool = False, **kwargs: object) -> np.ndarray:
        passes.append(second)
        return first_stage(*args, second=second, **kwargs)  # type: ignore[arg-type]

    cascade.stage1 = spy  # type: ignore[method-assign]
    assert cascade.detect(np.zeros((1024, 1280), np.uint8)) == []  # black: no stripe, no bead
    assert passes == [False]
    pair = render_random_section(pair_seed(930000, 171), glue=None)
    passes.clear()
    assert len(cascade.detect(pair.right)) == 1  # a stripe with a flat bead: both passes
    assert passes == [False, True]
