"""Training patches: IoU bands, exact flips (B<->C, D<->E), targets that the cascade decodes back."""

from __future__ import annotations

import numpy as np
import pytest

from station.measure.mtcnn_boxes import crop_patches, regress
from station.train.samples import (
    DEFAULT_RATIO,
    LABEL_LANDMARK,
    LABEL_NEG,
    LABEL_PART,
    LABEL_POS,
    Truth,
    cut,
    flip_horizontal,
    label_by_iou,
    quotas,
    random_candidates,
    select,
    squared_truth_box,
    targets,
)

KP = np.array([[50.0, 20.0], [30.0, 25.0], [70.0, 26.0], [28.0, 27.0], [72.0, 28.0]])
TRUTH = Truth(np.array([28.0, 20.0, 72.0, 28.0]), KP)


def _image() -> np.ndarray:
    img = np.zeros((64, 100), np.uint8)
    img[25:28, :] = 220
    img[20:25, 30:70] = 120
    return img


def test_flip_mirrors_pixels_exactly_and_swaps_b_c_and_d_e() -> None:
    image = _image()
    image[3, 5] = 99
    flipped, t = flip_horizontal(image, TRUTH)
    assert flipped[3, 100 - 1 - 5] == 99
    assert t.keypoints_px is not None and t.box_px is not None
    np.testing.assert_allclose(t.keypoints_px[0], [99 - 50, 20])  # A stays A
    np.testing.assert_allclose(t.keypoints_px[1], [99 - 70, 26])  # new B is the mirrored C
    np.testing.assert_allclose(t.keypoints_px[2], [99 - 30, 25])
    np.testing.assert_allclose(t.keypoints_px[3], [99 - 72, 28])  # new D is the mirrored E
    np.testing.assert_allclose(t.keypoints_px[4], [99 - 28, 27])
    np.testing.assert_allclose(t.box_px, [99 - 72, 20, 99 - 28, 28])
    assert np.all(t.keypoints_px[1:3, 0] == np.sort(t.keypoints_px[1:3, 0]))  # B still left of C
    twice, back = flip_horizontal(*flip_horizontal(image, TRUTH))
    np.testing.assert_array_equal(twice, image)
    assert back.keypoints_px is not None
    np.testing.assert_allclose(back.keypoints_px, KP)


def test_targets_decode_back_to_the_truth_through_the_cascade_formulas() -> None:
    crops = np.array([[21.0, 1.0, 80.0, 60.0], [25.0, -5.0, 70.0, 40.0]])  # MATLAB boxes
    bbox, lm = targets(crops, TRUTH)
    decoded = regress(crops, bbox.astype(np.float64), plus_one=True) - 1.0  # cascade output is 0-based
    np.testing.assert_allclose(decoded, np.tile(TRUTH.box_px, (2, 1)), atol=1e-4)
    w = crops[:, 2] - crops[:, 0] + 1
    h = crops[:, 3] - crops[:, 1] + 1
    px = w[:, None] * lm[:, :5] + crops[:, 0:1] - 1
    py = h[:, None] * lm[:, 5:] + crops[:, 1:2] - 1
    np.testing.assert_allclose(np.stack([px, py], axis=2), np.stack([KP, KP]), atol=1e-4)


def test_labels_follow_the_iou_bands_against_the_squared_truth() -> None:
    sq = squared_truth_box(TRUTH.box_px)  # 44 x 44 around the flat bead
    assert sq[2] - sq[0] == pytest.approx(sq[3] - sq[1])
    same = sq + 1.0  # to MATLAB convention: IoU 1
    shifted = same + np.array([30.0, 0, 30, 0])  # overlap 15/45 of the side: IoU ~0.2
    partial = same + np.array([10.0, 0, 10, 0])  # IoU 35/55 ~ 0.64
    gap = same + np.array([19.0, 0, 19, 0])  # IoU 26/64 ~ 0.41 -> part;  26.5 -> gap below
    labels = label_by_iou(np.stack([same, shifted, partial, gap, same + np.array([22.0, 0, 22, 0])]), TRUTH)
    assert labels.tolist() == [LABEL_POS, LABEL_NEG, LABEL_PART, LABEL_PART, 99]
    assert label_by_iou(np.stack([same]), Truth(None, None)).tolist() == [LABEL_NEG]


def test_quotas_keep_the_papers_ratio() -> None:
    q = quotas(7000, 10)
    assert q == {"neg": 300, "pos": 100, "part": 100, "landmark": 200}
    assert sum(DEFAULT_RATIO.values()) == 7


def test_cut_gives_the_cascades_crops_with_labels_and_targets() -> None:
    rng = np.random.default_rng(0)
    image = _image()
    cands = random_candidates(image, TRUTH, rng, 300, 12)
    chosen = select(cands, TRUTH, {"neg": 5, "pos": 3, "part": 3, "landmark": 4}, rng)
    assert chosen["landmark"].shape[0] == 4 and chosen["neg"].shape[0] == 5
    data = cut(image, chosen, TRUTH, 24)
    assert data.patches.shape == (len(data), 24, 24) and data.patches.dtype == np.uint8
    first = chosen["neg"][:1]
    np.testing.assert_allclose(data.patches[0], np.rint(crop_patches(image, first, 24)[0, :, :, 0]))
    lm_rows = data.labels == LABEL_LANDMARK
    assert np.all((data.landmarks[lm_rows] > 0) & (data.landmarks[lm_rows] < 1))
    assert np.all(data.landmarks[~lm_rows] == 0) and np.all(data.bbox[data.labels == LABEL_NEG] == 0)
    assert np.any(data.bbox[data.labels == LABEL_POS] != 0)
    assert data.counts == {"neg": 5, "pos": 3, "part": 3, "landmark": 4}


def test_landmark_reach_keeps_crops_that_cut_a_toe_off_and_no_others() -> None:
    from station.train.samples import landmarks_inside

    # a square over the bead's middle (R-Net's square of a wide bead): the toes at x 28 and 72 are outside
    narrow = np.array([[35.0, 2.0, 74.0, 41.0]])  # MATLAB box, side 40: D at 28 is 0.15 sides left of it
    far = np.array([[45.0, 2.0, 84.0, 41.0]])  # D 0.4 sides left of it
    assert not landmarks_inside(narrow, TRUTH)[0]
    assert landmarks_inside(narrow, TRUTH, reach=0.3)[0]
    assert not landmarks_inside(far, TRUTH, reach=0.3)[0]
    _, lm = targets(narrow, TRUTH)
    assert lm[0, 3] < 0.0  # D's target lies left of the crop: a regression target outside [0, 1]
    rng = np.random.default_rng(1)
    boxes = np.concatenate([narrow, far])
    assert select(boxes, TRUTH, {"landmark": 2}, rng)["landmark"].shape[0] == 0
    chosen = select(boxes, TRUTH, {"landmark": 2}, rng, landmark_reach=0.3)["landmark"]
    np.testing.assert_array_equal(chosen, narrow)
