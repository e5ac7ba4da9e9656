"""Key points from the stripe of one image (``stripe_keypoints``): toes and apex as the image shows them."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from simulators.optics import SectionConfig, pair_seed, render_random_section
from simulators.optics.render import RenderedPair
from station.errors import InputError
from station.measure.mtcnn import Cascade, default_model_dir, read_settings
from station.measure.stripe_keypoints import (
    StripeKeypointSettings,
    StripeReading,
    keypoints_from_stripe,
    read_stripe,
)

GLUES = ("white", "blue", "black")


@cache
def _pair(i: int) -> RenderedPair:
    return render_random_section(
        pair_seed(7, i), glue=GLUES[i % 3], bead_present=True, config=SectionConfig()
    )


def _truth(pair: RenderedPair) -> tuple[np.ndarray, tuple[float, float, float, float], np.ndarray]:
    truth = np.asarray(pair.truth["keypoints_left_px"], dtype=np.float64)
    along = (truth[4] - truth[3]) / np.linalg.norm(truth[4] - truth[3])
    box = tuple(float(v) for v in pair.truth["bbox_left_px"])
    return truth, box, along  # type: ignore[return-value]


def _rnet(cascade: Cascade, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The prepared image, its integral and R-Net's boxes, as ``detect``'s first pass makes them."""
    import cv2

    image = cascade.prepare(frame)
    integral = cv2.integral(image)
    boxes = cascade.stage2(image, cascade.stage1(image, cascade.find_band(image), integral), integral)
    return image, integral, boxes


def _onet(
    cascade: Cascade, frame: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """As :func:`_rnet`, then O-Net's boxes and key points."""
    image, integral, boxes = _rnet(cascade, frame)
    boxes, points = cascade.stage3(image, boxes, integral)
    return image, integral, boxes, points


def _second(boxes: np.ndarray, dx_px: float) -> np.ndarray:
    """The first O-Net box moved ``dx_px`` along the columns, at half its score: a second detection."""
    row = boxes[:1].copy()
    row[0, [0, 2]] += dx_px
    row[0, 4] = 0.5 * boxes[0, 4]
    return row


@pytest.mark.parametrize("i", [0, 1, 2])
@pytest.mark.parametrize("outward", [True, False])
def test_points_off_along_the_stripe_come_back_to_the_toes_and_the_crown(i: int, outward: bool) -> None:
    """Seeds 6 px off along the stripe (where O-Net's points err) end within a pixel of the true toes."""
    truth, box, along = _truth(_pair(i))
    shift = np.array([5.0, -6.0, 6.0, -6.0, 6.0]) * (1.0 if outward else -1.0)
    seeds = truth + np.outer(shift, along)
    found = keypoints_from_stripe(_pair(i).left, box, seeds)
    assert found is not None
    error_px = np.linalg.norm(found - truth, axis=1)
    assert np.all(error_px[1:] < 1.0), error_px  # B, C, D, E
    assert error_px[0] < 3.0, error_px  # A, from 5 px: a crown is flat along the stripe


def test_no_stripe_or_a_plain_one_gives_no_points() -> None:
    truth, box, along = _truth(_pair(0))
    assert keypoints_from_stripe(np.zeros((1024, 1280), np.uint8), box, truth) is None
    # seeds on the substrate far beside the bead: the stripe there shows no section
    beside = truth + along * 350.0
    lo, hi = beside.min(axis=0) - 4.0, beside.max(axis=0) + 4.0
    assert keypoints_from_stripe(_pair(0).left, (lo[0], lo[1], hi[0], hi[1]), beside) is None
    assert keypoints_from_stripe(_pair(0).left, box, np.full((5, 2), np.nan)) is None
    assert keypoints_from_stripe(_pair(0).left, box, np.repeat(truth[:1], 5, axis=0)) is None  # D = E


def test_a_section_beyond_the_networks_reach_is_refused() -> None:
    """Points that would move farther than the guard allows are another feature, not this bead."""
    truth, box, along = _truth(_pair(0))
    seeds = truth + np.outer([5.0, -6.0, 6.0, -6.0, 6.0], along)
    tight = StripeKeypointSettings(max_shift_share=0.0, min_shift_px=2.0)
    assert keypoints_from_stripe(_pair(0).left, box, seeds, tight) is None
    assert keypoints_from_stripe(_pair(0).left, box, seeds) is not None


def test_the_cascade_reports_the_stripe_points_and_keeps_the_networks() -> None:
    image = _pair(0).left
    truth, _, _ = _truth(_pair(0))
    plain = Cascade(stripe_keypoints=False).detect(image)
    onet = Cascade(stripe_keypoints=False, keypoint_passes=()).detect(image)
    from_stripe = Cascade(stripe_keypoints=True).detect(image)
    assert len(plain) == len(from_stripe) >= 1
    assert plain[0].network_keypoints_px is None
    det = from_stripe[0]
    assert det.network_keypoints_px is not None and det.keypoints_px is not None
    # read from O-Net's points: L-Net did not run for it
    np.testing.assert_allclose(det.network_keypoints_px, onet[0].keypoints_px)
    assert not np.allclose(onet[0].keypoints_px, plain[0].keypoints_px)
    assert not np.allclose(det.keypoints_px, det.network_keypoints_px)
    toes_stripe = np.linalg.norm(det.keypoints_px[1:] - truth[1:], axis=1)
    toes_net = np.linalg.norm(det.network_keypoints_px[1:] - truth[1:], axis=1)
    assert toes_stripe.max() < 1.0 and toes_stripe.sum() < toes_net.sum()
    margin = read_settings(default_model_dir())["keypoint_box_margin_px"]
    np.testing.assert_allclose(det.box_px[:2], det.keypoints_px.min(axis=0) - margin)
    np.testing.assert_allclose(det.box_px[2:], det.keypoints_px.max(axis=0) + margin)
    assert det.regressed_box_px == plain[0].regressed_box_px
    doc = det.to_dict()  # `station mtcnn detect --json`: both sets of points
    np.testing.assert_allclose(doc["landmarks"], det.keypoints_px)
    np.testing.assert_allclose(doc["network_landmarks"], det.network_keypoints_px)
    assert "network_landmarks" not in plain[0].to_dict()


def test_the_option_is_on_in_the_shipped_settings_and_checked() -> None:
    assert read_settings(default_model_dir())["stripe_keypoints"] is True
    assert Cascade().stripe_keypoints is True and not Cascade(stripe_keypoints=False).stripe_keypoints
    with pytest.raises(InputError, match="stripe_keypoints"):
        Cascade(stripe_keypoints="yes")  # type: ignore[arg-type]


def test_the_stereo_search_takes_the_stripe_points_too_and_the_bench_names_the_option() -> None:
    """The pipeline's right-image searches (detect_near, detect_in) end as detect does."""
    from station.bench.accuracy import make_detector
    from station.measure.pipeline import BeadMeasurer

    pair = _pair(1)
    cascade = Cascade(stripe_keypoints=True)
    left = cascade.detect(pair.left)
    assert left and left[0].network_keypoints_px is not None
    region = BeadMeasurer(pair.stereo, cascade).transfer_box(left[0].box_px, "left")
    assert region is not None
    x1, y1, x2, y2 = left[0].box_px
    near = cascade.detect_near(pair.right, region, max(x2 - x1, y2 - y1) + 1.0)
    within = cascade.detect_in(pair.right, region)
    truth = np.asarray(pair.truth["keypoints_right_px"], dtype=np.float64)
    for found in (near, within):
        assert found and found[0].network_keypoints_px is not None and found[0].keypoints_px is not None
        assert np.linalg.norm(found[0].keypoints_px[1:] - truth[1:], axis=1).max() < 1.0
    detector, name = make_detector(None, fallback_sigma_px=1.5, seed=1, stripe_keypoints=True)
    assert detector.stripe_keypoints and "stripe key points on" in name
    plain, name = make_detector(None, fallback_sigma_px=1.5, seed=1)
    assert not plain.stripe_keypoints and name.endswith("models")


def test_lnet_runs_only_where_the_stripe_cannot_be_read_whole_from_onets_points(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A detection whose stripe does not read whole from O-Net's points gets L-Net's passes and a second
    read; where that shows no section either, L-Net's points stand as without the stage."""
    import station.measure.mtcnn as mtcnn

    image = _pair(1).left
    onet = Cascade(stripe_keypoints=False, keypoint_passes=()).detect(image)[0].keypoints_px
    plain = Cascade(stripe_keypoints=False).detect(image)[0]
    assert onet is not None and plain.keypoints_px is not None
    real = mtcnn.read_stripe
    seeds: list[np.ndarray] = []

    def incomplete_from_onet(
        grey: np.ndarray,
        box: tuple[float, float, float, float],
        points: np.ndarray,
        settings: StripeKeypointSettings | None = None,
    ) -> StripeReading | None:
        seeds.append(np.array(points))
        reading = real(grey, box, points, settings)
        if reading is not None and np.allclose(points, onet):
            return StripeReading(reading.points_px, complete=False)
        return reading

    monkeypatch.setattr(mtcnn, "read_stripe", incomplete_from_onet)
    det = Cascade(stripe_keypoints=True).detect(image)[0]
    assert len(seeds) == 2  # O-Net's points, then L-Net's
    np.testing.assert_allclose(seeds[1], plain.keypoints_px)
    assert det.network_keypoints_px is not None and det.keypoints_px is not None
    np.testing.assert_allclose(det.network_keypoints_px, plain.keypoints_px)
    assert not np.allclose(det.keypoints_px, plain.keypoints_px)

    monkeypatch.setattr(mtcnn, "read_stripe", lambda *args: None)
    unread = Cascade(stripe_keypoints=True).detect(image)[0]
    assert unread.network_keypoints_px is None
    assert unread.keypoints_px is not None
    np.testing.assert_allclose(unread.keypoints_px, plain.keypoints_px)
    np.testing.assert_allclose(unread.box_px, plain.box_px)
    assert unread.regressed_box_px == plain.regressed_box_px


def test_a_reading_cut_by_its_roi_is_incomplete() -> None:
    truth, box, _ = _truth(_pair(0))
    whole = read_stripe(_pair(0).left, box, truth)
    assert whole is not None and whole.complete
    # a box ending at the bead's middle, with no room beyond it: the section runs on out of the ROI
    x1, y1, x2, y2 = box
    short = (x1, y1, 0.5 * (x1 + x2), y2)
    tight = StripeKeypointSettings(along=0.0, min_along_px=0.0, max_shift_share=1.0)
    cut = read_stripe(_pair(0).left, short, truth, tight)
    assert cut is not None and not cut.complete  # read, but not whole: L-Net then reads it again


def test_a_reading_not_whole_from_lnets_points_is_read_again_in_the_wider_roi(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import station.measure.mtcnn as mtcnn

    image = _pair(1).left
    real = mtcnn.read_stripe
    asked: list[StripeKeypointSettings | None] = []

    def narrow_incomplete(
        grey: np.ndarray,
        box: tuple[float, float, float, float],
        points: np.ndarray,
        settings: StripeKeypointSettings | None = None,
    ) -> StripeReading | None:
        asked.append(settings)
        reading = real(grey, box, points, settings)
        if reading is not None and settings is not None and settings.across < 1.0:
            return StripeReading(reading.points_px, complete=False)
        return reading

    monkeypatch.setattr(mtcnn, "read_stripe", narrow_incomplete)
    det = Cascade(stripe_keypoints=True).detect(image)[0]
    wide = StripeKeypointSettings().wider()
    assert [s.across if s else None for s in asked] == [0.15, 0.15, wide.across]  # O-Net, L-Net, wider
    assert wide.along > StripeKeypointSettings().along
    lnet = Cascade(stripe_keypoints=False).detect(image)[0]
    assert det.network_keypoints_px is not None and lnet.keypoints_px is not None
    np.testing.assert_allclose(det.network_keypoints_px, lnet.keypoints_px)
    want = real(image, lnet.box_px, lnet.keypoints_px, wide)  # L-Net's box frames L-Net's points
    assert want is not None and det.keypoints_px is not None
    np.testing.assert_allclose(det.keypoints_px, want.points_px)


def test_a_detection_with_key_points_off_the_image_is_dropped() -> None:
    """A bead box frames its key points, which are stripe pixels: points off the image frame no bead."""

    for stripe in (False, True):
        cascade = Cascade(stripe_keypoints=stripe)
        image, integral, boxes, points = _onet(cascade, _pair(0).left)
        assert points is not None and len(boxes) >= 1
        kept = cascade.keypoints(image, boxes, points, integral)
        beside = points[:1].copy()
        beside[0, :, 0] -= beside[0, :, 0].min() + 40.0  # the same bead's shape, 40 px off the left edge
        row = _second(boxes, 0.0)
        more = cascade.keypoints(image, np.vstack([boxes, row]), np.concatenate([points, beside]), integral)
        assert len(more) == len(kept)
        np.testing.assert_allclose(more[0].box_px, kept[0].box_px)


def test_a_box_whose_stripe_shows_nothing_beside_a_read_bead_is_dropped(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """One seam crosses the laser line once: a second box over a part of a bead the stripe shows, whose own
    stripe shows no section, frames that bead's stripe again. Apart from it, it stands (if O-Net is sure
    enough of it: ``stripe_unread_min_score``, off here and tested below)."""

    import station.measure.mtcnn as mtcnn

    cascade = Cascade(stripe_keypoints=True, stripe_unread_min_score=0.0)
    image, integral, boxes, points = _onet(cascade, _pair(0).left)
    assert points is not None and len(boxes) == 1
    real = mtcnn.read_stripe
    second: list[np.ndarray] = []

    def unread_second(
        grey: np.ndarray,
        box: tuple[float, float, float, float],
        seeds: np.ndarray,
        settings: StripeKeypointSettings | None = None,
    ) -> StripeReading | None:
        if any(np.allclose(seeds, p, atol=30.0) and not np.allclose(seeds, points[0]) for p in second):
            return None
        return real(grey, box, seeds, settings)

    monkeypatch.setattr(mtcnn, "read_stripe", unread_second)
    for shift_share, kept in ((0.85, 1), (3.0, 2)):  # a share of the bead's length: overlapping, then apart
        length = float(np.ptp(points[0, :, 0]))
        other = points[:1].copy()
        other[0, :, 0] += shift_share * length
        second[:] = [other[0]]
        row = _second(boxes, shift_share * length)
        found = cascade.keypoints(image, np.vstack([boxes, row]), np.concatenate([points, other]), integral)
        assert len(found) == kept
        assert found[0].network_keypoints_px is not None  # the bead, read from the stripe, comes first


def test_a_second_box_whose_stripe_reads_into_a_found_beads_span_is_dropped(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """B and C are where the stripe leaves the substrate for the bead, so two beads' spans are disjoint. A
    lower-scored box beside a bead whose reading reaches into that bead's span (its flank read as the side
    of a bead of its own) is dropped; one whose span is clear of it stands."""

    import station.measure.mtcnn as mtcnn

    cascade = Cascade(stripe_keypoints=True, stripe_unread_min_score=0.0)
    image, integral, boxes, points = _onet(cascade, _pair(0).left)
    assert points is not None and len(boxes) == 1
    bead = cascade.keypoints(image, boxes, points, integral)[0].keypoints_px
    assert bead is not None
    span = float(bead[2, 0] - bead[1, 0])  # B left of C in this image
    real = mtcnn.read_stripe
    shift = [0.0]

    def second_reads_a_section(
        grey: np.ndarray,
        box: tuple[float, float, float, float],
        seeds: np.ndarray,
        settings: StripeKeypointSettings | None = None,
    ) -> StripeReading | None:
        if np.allclose(seeds, points[0]):
            return real(grey, box, seeds, settings)
        moved = bead.copy()
        moved[:, 0] -= shift[0]
        return StripeReading(points_px=moved, complete=True)

    monkeypatch.setattr(mtcnn, "read_stripe", second_reads_a_section)
    for overlap_px, kept in ((6.0, 1), (-6.0, 2)):  # into the bead's span, then clear of it
        shift[0] = span - overlap_px
        other = points[:1].copy()
        other[0, :, 0] -= 1.6 * span  # boxes apart: only the stripe's spans meet
        row = _second(boxes, -1.6 * span)
        found = cascade.keypoints(image, np.vstack([boxes, row]), np.concatenate([points, other]), integral)
        assert len(found) == kept
        np.testing.assert_allclose(found[0].keypoints_px, bead)  # the surer bead stands


def test_where_nothing_passes_onet_a_box_counts_only_if_its_stripe_shows_a_bead() -> None:
    """The stripe rescue: a small flat bead O-Net scores 0.21 (under its 0.25) is found where its stripe
    shows the section; a frame without a bead, where O-Net scores a box 0.12, stays empty."""

    from station.train.samples import iou

    flat = render_random_section(pair_seed(1030000, 52))  # a 4.3 x 0.74 mm blue bead, 83 x 13 px
    truth = np.asarray(flat.truth["bbox_left_px"], dtype=np.float64)
    assert Cascade(stripe_keypoints=False).detect(flat.left) == []  # the networks alone miss it
    found = Cascade().detect(flat.left)
    assert len(found) == 1 and found[0].score < 0.25 and found[0].network_keypoints_px is not None
    assert iou(truth, np.asarray([found[0].box_px]))[0] > 0.8

    empty = render_random_section(pair_seed(1040000, 77))
    assert not empty.truth["bead_present"]
    cascade = Cascade()
    image, integral, boxes = _rnet(cascade, empty.left)
    low, _ = cascade.stage3(image, boxes, integral, threshold=cascade.stripe_rescue_threshold)
    assert len(low) >= 1  # O-Net would take a box at the rescue's threshold ...
    assert cascade.detect(empty.left) == []  # ... but its stripe shows no bead


@pytest.mark.parametrize(("item", "image"), [(17, "left"), (48, "left"), (149, "right")])
def test_where_nothing_else_is_found_squares_on_the_stripes_bumps_find_a_tiny_bead(
    monkeypatch: pytest.MonkeyPatch, item: int, image: str
) -> None:
    """The bump rescue: beads of 0.7 x 0.27, 0.9 x 0.37 and 2.1 x 0.5 mm (20-43 x 10 px; white, black, blue)
    that no P-Net window frames are found from squares on where the stripe leaves its line."""
    import station.measure.mtcnn as mtcnn
    from station.train.samples import iou

    pair = render_random_section(pair_seed(1130000, item))
    frame = pair.left if image == "left" else pair.right
    truth = np.asarray(pair.truth[f"bbox_{image}_px"], dtype=np.float64)
    found = Cascade().detect(frame)
    assert len(found) == 1 and found[0].network_keypoints_px is not None
    assert iou(truth, np.asarray([found[0].box_px]))[0] > 0.8
    monkeypatch.setattr(mtcnn, "stripe_bumps", lambda grey, band: [])
    assert Cascade().detect(frame) == []  # the networks and the R-Net boxes' rescue miss it


def test_the_rescue_threshold_is_checked() -> None:
    assert read_settings(default_model_dir())["stripe_rescue_threshold"] == 0.02
    for bad in (-0.1, 1.5, "low", True):
        with pytest.raises(InputError, match="stripe_rescue_threshold"):
            Cascade(stripe_rescue_threshold=bad)  # type: ignore[arg-type]


def test_a_box_whose_stripe_shows_no_section_needs_a_surer_onet(monkeypatch: pytest.MonkeyPatch) -> None:
    import station.measure.mtcnn as mtcnn

    image = _pair(0).left
    monkeypatch.setattr(mtcnn, "read_stripe", lambda *args: None)  # no stripe reads anywhere
    best = Cascade(stripe_unread_min_score=0.0).detect(image)
    assert len(best) == 1 and best[0].network_keypoints_px is None
    score = best[0].score
    assert Cascade(stripe_unread_min_score=min(1.0, score + 1e-6)).detect(image) == []
    assert len(Cascade(stripe_unread_min_score=score).detect(image)) == 1
    assert len(Cascade(stripe_keypoints=False, stripe_unread_min_score=1.0).detect(image)) == 1  # stage off
    assert read_settings(default_model_dir())["stripe_unread_min_score"] == 0.8
    for bad in (-0.1, 1.5, "high", True):
        with pytest.raises(InputError, match="stripe_unread_min_score"):
            Cascade(stripe_unread_min_score=bad)  # type: ignore[arg-type]
