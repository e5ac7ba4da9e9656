"""The section pipeline end to end: accuracy on known scenes, results for no bead, errors for bad input."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from station.bench.synthetic import PerturbedTruthDetector, render_synthetic
from station.errors import InputError
from station.measure.pipeline import BeadMeasurer, PipelineSettings, measure_pair


class ReplayedPair:
    """A detector replaying one rendered pair's detections (recorded from the shipped cascade): the left
    image's first, then the right image's (the pipeline detects left, then right); None: nothing found."""

    def __init__(self, left: Any, right: Any) -> None:
        self.left, self.right, self.calls = left, right, 0

    def detect(self, image: np.ndarray) -> list[Any]:
        self.calls += 1
        found = self.left if self.calls == 1 else self.right
        return [] if found is None else [found]


REQUIRED_KEYS = {
    "detected",
    "width_mm",
    "height_mm",
    "area_mm2",
    "keypoints_left_px",
    "keypoints_right_px",
    "keypoints_cam_mm",
    "confidence",
    "flags",
    "timing_ms",
}


def primed(pair, sigma_px: float = 1.5, seed: int = 0) -> PerturbedTruthDetector:  # type: ignore[no-untyped-def]
    det = PerturbedTruthDetector(sigma_px=sigma_px, seed=seed)
    det.prime(pair.left, pair.truth["keypoints_left_px"], pair.truth["bbox_left_px"])
    det.prime(pair.right, pair.truth["keypoints_right_px"], pair.truth["bbox_right_px"])
    return det


@pytest.fixture(scope="module")
def pairs():  # type: ignore[no-untyped-def]
    return [
        render_synthetic(31, width_mm=6.0, height_mm=1.5, shape="parabolic", centre_mm=-2.0),
        render_synthetic(32, width_mm=10.0, height_mm=3.0, shape="parabolic", centre_mm=3.0),
        render_synthetic(33, width_mm=4.0, height_mm=1.0, shape="elliptic"),
    ]


def test_ours_measures_the_known_bead(pairs) -> None:  # type: ignore[no-untyped-def]
    for pair in pairs:
        res = measure_pair(pair.left, pair.right, pair.stereo, primed(pair))
        t = pair.truth
        assert res.detected, res.flags
        assert abs(res.width_mm - t["width_mm"]) < 0.25
        assert abs(res.height_mm - t["height_mm"]) < 0.03
        assert res.area_mm2 is not None and abs(res.area_mm2 - t["area_mm2"]) < 0.05 * t["area_mm2"]
        assert 0.0 < res.confidence <= 1.0
        # the reported key points are consistent: projecting the 3D points gives the 2D ones
        assert res.keypoints_cam_mm is not None
        assert res.keypoints_left_px is not None and res.keypoints_right_px is not None
        pl, pr = pair.stereo.rig.project(res.keypoints_cam_mm)
        np.testing.assert_allclose(pl, res.keypoints_left_px, atol=1e-6)
        np.testing.assert_allclose(pr, res.keypoints_right_px, atol=1e-6)
        # the apex lies within a pixel of the true apex in both images
        assert np.linalg.norm(res.keypoints_left_px[0] - np.asarray(t["keypoints_left_px"])[0]) < 1.5


def test_refinement_improves_on_the_raw_cascade(pairs) -> None:  # type: ignore[no-untyped-def]
    errs: dict[str, list[float]] = {"cascade": [], "refined": []}
    for seed in range(3):
        for pair in pairs:
            truth_mm = np.asarray(pair.truth["keypoints_cam_mm"])
            for method in errs:
                res = measure_pair(
                    pair.left,
                    pair.right,
                    pair.stereo,
                    primed(pair, 2.0, seed),
                    PipelineSettings(method=method),
                )
                errs[method].append(float(np.mean(np.linalg.norm(res.keypoints_cam_mm - truth_mm, axis=1))))
    assert np.mean(errs["refined"]) < 0.7 * np.mean(errs["cascade"])


def test_result_document_is_json_with_the_cli_keys(pairs) -> None:  # type: ignore[no-untyped-def]
    pair = pairs[0]
    res = BeadMeasurer(pair.stereo, primed(pair)).measure(pair.left, pair.right)
    doc = json.loads(json.dumps(res.to_dict()))
    assert set(doc) >= REQUIRED_KEYS
    assert len(doc["keypoints_cam_mm"]) == 5 and len(doc["keypoints_left_px"][0]) == 2
    for stage in ("detect_left", "detect_right", "refine", "stripe", "match", "section", "total"):
        assert doc["timing_ms"][stage] >= 0.0
    assert doc["timing_ms"]["total"] >= doc["timing_ms"]["refine"]


def test_no_detection_is_a_result_not_an_error(pairs) -> None:  # type: ignore[no-untyped-def]
    pair = pairs[0]
    res = measure_pair(pair.left, pair.right, pair.stereo, PerturbedTruthDetector())  # primes nothing
    assert not res.detected
    assert res.flags == ["no_detection_left", "no_detection_right"]
    assert res.width_mm is None and res.confidence == 0.0


def test_flat_substrate_with_a_hallucinated_detection_is_no_bead() -> None:
    flat = render_synthetic(34, bead_present=False)
    bead = render_synthetic(34)
    det = PerturbedTruthDetector(sigma_px=1.0, seed=1)
    det.prime(flat.left, bead.truth["keypoints_left_px"])
    det.prime(flat.right, bead.truth["keypoints_right_px"])
    res = measure_pair(flat.left, flat.right, flat.stereo, det)
    assert not res.detected
    assert "no_bead_in_profile" in res.flags


def test_wrong_image_size_says_what_was_expected(pairs) -> None:  # type: ignore[no-untyped-def]
    pair = pairs[0]
    with pytest.raises(InputError, match=r"640 x 480 px but the stereo calibration is for 1280 x 1024"):
        measure_pair(np.zeros((480, 640), np.uint8), pair.right, pair.stereo, primed(pair))
    truncated = pair.right[: pair.right.shape[0] // 2]
    with pytest.raises(InputError, match="right image"):
        measure_pair(pair.left, truncated, pair.stereo, primed(pair))


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((0, 0), np.uint8),
        np.zeros((1024, 1280), np.float32),
        None,
        np.zeros((1024, 1280, 5), np.uint8),
    ],
    ids=["empty", "float", "none", "five-channels"],
)
def test_unusable_arrays_are_input_errors(pairs, bad) -> None:  # type: ignore[no-untyped-def]
    pair = pairs[0]
    with pytest.raises(InputError):
        measure_pair(bad, pair.right, pair.stereo, primed(pair))


@pytest.mark.parametrize("kind", ["black", "saturated", "noise"])
def test_degenerate_images_with_a_detection_give_a_clear_result(pairs, kind) -> None:  # type: ignore[no-untyped-def]
    pair = pairs[0]
    shape = pair.left.shape
    rng = np.random.default_rng(2)
    img = {
        "black": np.zeros(shape, np.uint8),
        "saturated": np.full(shape, 255, np.uint8),
        "noise": rng.integers(0, 256, shape, dtype=np.uint8),
    }[kind]
    img2 = img.copy()
    det = PerturbedTruthDetector(sigma_px=1.0)
    det.prime(img, pair.truth["keypoints_left_px"])
    det.prime(img2, pair.truth["keypoints_right_px"])
    res = measure_pair(img, img2, pair.stereo, det)
    assert not res.detected
    assert res.flags  # says why


def test_colour_images_are_converted(pairs) -> None:  # type: ignore[no-untyped-def]
    pair = pairs[0]
    left3 = np.repeat(pair.left[:, :, None], 3, axis=2)
    det = primed(pair)
    det.prime(left3, pair.truth["keypoints_left_px"])
    res = measure_pair(left3, pair.right, pair.stereo, det)
    assert res.detected


def test_unknown_method_is_refused() -> None:
    with pytest.raises(ValueError, match="method"):
        PipelineSettings(method="magic")


def test_rendered_pair_from_the_optics_simulator() -> None:
    from simulators import optics

    pair = optics.render_random_section(5, glue="white", bead_present=True)
    if pair.truth["width_mm"] is None:
        pytest.fail("the renderer gave no complete section for this seed; pick another")
    res = measure_pair(pair.left, pair.right, pair.stereo, primed(pair))
    assert res.detected, res.flags
    assert abs(res.width_mm - pair.truth["width_mm"]) < 0.4
    assert abs(res.height_mm - pair.truth["height_mm"]) < 0.1


class OneSided(PerturbedTruthDetector):
    """Finds the bead in the left image only (a miss on the right)."""

    def __init__(self, pair) -> None:  # type: ignore[no-untyped-def]
        super().__init__(sigma_px=1.0, seed=4)
        self.prime(pair.left, pair.truth["keypoints_left_px"], pair.truth["bbox_left_px"])


def test_a_bead_found_in_one_image_is_searched_for_in_the_other(pairs) -> None:  # type: ignore[no-untyped-def]
    pair = pairs[0]
    res = measure_pair(pair.left, pair.right, pair.stereo, OneSided(pair))
    assert res.detected, res.flags
    assert {"one_side_detected", "no_detection_right"} <= set(res.flags)
    assert abs(res.width_mm - pair.truth["width_mm"]) < 0.25
    assert abs(res.height_mm - pair.truth["height_mm"]) < 0.05
    # the paper's method needs both images: there it stays a miss
    paper = measure_pair(
        pair.left, pair.right, pair.stereo, OneSided(pair), PipelineSettings(method="refined")
    )
    assert not paper.detected and paper.flags == ["no_detection_right"]


def test_a_section_below_the_confidence_floor_is_not_measured(pairs) -> None:  # type: ignore[no-untyped-def]
    pair = pairs[0]
    ok = measure_pair(pair.left, pair.right, pair.stereo, primed(pair))
    assert ok.detected and 0.0 < ok.confidence < 1.0
    strict = PipelineSettings(min_confidence=min(1.0, ok.confidence + 0.05))
    res = measure_pair(pair.left, pair.right, pair.stereo, primed(pair), strict)
    assert not res.detected and "low_confidence" in res.flags
    assert res.width_mm is None and res.keypoints_cam_mm is None
    assert res.detections["rejected"]["width_mm"] == pytest.approx(ok.width_mm)


def test_a_profile_far_lower_than_the_detected_bead_is_not_measured(pairs) -> None:  # type: ignore[no-untyped-def]
    # the real case: a stripe profile of 0.6 mm where the detection framed a 5.2 mm bead (the stripe in the
    # boxes missed it); here any profile is made "too low" by asking for 1.5x the detected height
    pair = pairs[1]
    ok = measure_pair(pair.left, pair.right, pair.stereo, primed(pair))
    assert ok.detected and "profile_below_detection" not in ok.flags
    strict = PipelineSettings(min_height_ratio=1.5)
    res = measure_pair(pair.left, pair.right, pair.stereo, primed(pair), strict)
    assert not res.detected
    assert {"profile_below_detection", "low_confidence"} <= set(res.flags)
    assert res.width_mm is None and res.detections["rejected"]["height_mm"] == pytest.approx(ok.height_mm)


@pytest.mark.parametrize(
    "values", [[0.3, 0.1, 0.2, 4.0, 0.25], [1.0, 2.0], [0.5, np.nan, 0.1], [np.inf, 1.0, 2.0]]
)
def test_median_of_the_cascade_disagreements_is_numpys(values: list[float]) -> None:
    from station.measure.pipeline import _median_nan

    expected = float(np.median(values))
    got = _median_nan(np.array(values))
    assert got == expected or (np.isnan(got) and np.isnan(expected))


def test_the_working_depth_is_shared_by_equal_rig_poses_only(pairs) -> None:  # type: ignore[no-untyped-def]
    """A new calibration object with the same R and T (the bench brings one per pair) reuses the depth; a
    different pose computes its own."""
    import copy
    import dataclasses

    from station.measure import pipeline

    calib = pairs[0].stereo
    pipeline._CONVERGENCE_MM.clear()
    first = BeadMeasurer(calib, primed(pairs[0]))._convergence_mm()
    assert len(pipeline._CONVERGENCE_MM) == 1
    again = BeadMeasurer(copy.deepcopy(calib), primed(pairs[0]))._convergence_mm()
    assert again == first and len(pipeline._CONVERGENCE_MM) == 1
    rig = calib.rig
    moved = dataclasses.replace(rig, T=rig.T + np.array([0.0, 0.0, 30.0]))

    class Moved:
        rig = moved
        rms_px = calib.rms_px
        image_size_px = calib.image_size_px

    other = BeadMeasurer(Moved(), primed(pairs[0]))._convergence_mm()
    assert len(pipeline._CONVERGENCE_MM) == 2
    assert other == BeadMeasurer(Moved(), primed(pairs[0]))._axes_closest_mm()


def test_equal_calibrations_share_one_rig_object(pairs) -> None:  # type: ignore[no-untyped-def]
    """Bit-equal rigs map to the first one seen (the stages' per-rig caches are keyed on the object); a rig
    that differs anywhere, or a subclass, is kept as it is."""
    import copy
    import dataclasses

    from station.geometry import StereoRig
    from station.measure import pipeline
    from station.measure.pipeline import _shared_rig

    pipeline._RIGS.clear()
    rig = pairs[0].stereo.rig
    twin = copy.deepcopy(rig)
    assert twin is not rig and _shared_rig(rig) is _shared_rig(twin)
    first = _shared_rig(rig)
    focal = rig.left.K.copy()
    focal[0, 0] += 1e-9
    other_cam = dataclasses.replace(rig, left=dataclasses.replace(rig.left, K=focal))
    assert _shared_rig(other_cam) is other_cam
    other_pose = dataclasses.replace(rig, T=rig.T + np.array([0.0, 0.0, 1e-9]))
    assert _shared_rig(other_pose) is other_pose

    class Special(StereoRig):
        pass

    special = Special(rig.left, rig.right, rig.R, rig.T)
    assert _shared_rig(special) is special
    assert BeadMeasurer(copy.deepcopy(pairs[0].stereo), primed(pairs[0])).rig is first


def test_a_fallback_on_disagreeing_detections_is_not_measured() -> None:
    """A rendered failure (the bench's blue repeat bead, render seed 3453286611, trial 3): the stripe misses
    the bead zone, the cascade's left and right points disagree, and the fallback to them read a 5.68 mm
    bead for 8.23 mm. Now not measured. The detections are those the cascade shipped until 13 December made
    (the one retrained since finds this bead well), replayed; the shipped cascade measures all three trials
    within 0.1 mm."""
    from simulators.optics import SectionConfig, random_section_scene, render_pair_at
    from station.measure.mtcnn import Cascade, Detection

    class Replayed:
        """The earlier cascade's detections of trial 3 (key-point box, score, points, O-Net's regressed box,
        which the stripe search uses): the left image first, then the right."""

        def __init__(self) -> None:
            self.calls = 0

        def detect(self, image: np.ndarray) -> list[Detection]:
            self.calls += 1
            if self.calls == 1:
                box, score = (
                    (654.4278007373214, 496.65059393644333, 740.2918790578842, 512.9222213029861),
                    0.9939,
                )
                kp = [
                    [697.0270550847054, 508.92222130298615],
                    [658.4278007373214, 500.6642081141472],
                    [736.2850331664085, 500.92386972904205],
                    [658.4382615089417, 500.65059393644333],
                    [736.2918790578842, 500.89450722932816],
                ]
                regressed = (649.6116958637722, 494.9933238327503, 744.8458853289485, 513.1573022305965)
            else:
                box, score = (
                    (660.1743027567863, 527.2278717160225, 766.6111384630203, 544.6276340484619),
                    0.9999,
                )
                kp = [
                    [714.266342997551, 531.2278717160225],
                    [664.1743027567863, 540.6276340484619],
                    [762.6111384630203, 540.2811809778214],
                    [664.1771549284458, 540.5091780424118],
                    [762.5445889234543, 540.4024840593338],
                ]
                regressed = (652.8059183321893, 526.571017742157, 774.078288257122, 548.9481844902039)
            return [Detection(box, score, np.array(kp), regressed)]

    cfg = SectionConfig()
    world, cam2base, rig, _, _ = random_section_scene(3453286611, glue="blue", bead_present=True, config=cfg)
    cascade = Cascade(intra_op_threads=1)
    pairs = [
        render_pair_at(world, cam2base, rig, np.random.default_rng([3453286611, k + 1]), effects=cfg.effects)
        for k in range(3)
    ]
    once = PipelineSettings(roi_low_confidence_retry=False)
    bad = BeadMeasurer(pairs[2].stereo, Replayed(), once).measure(pairs[2].left, pairs[2].right)
    assert not bad.detected and {"fallback_refined", "lr_disagreement", "low_confidence"} <= set(bad.flags)
    assert abs(bad.detections["rejected"]["width_mm"] - pairs[2].truth["width_mm"]) > 1.0
    # the low-confidence second chance: the wider ROI holds the bead zone, and the stripe measures it
    again = BeadMeasurer(pairs[2].stereo, Replayed()).measure(pairs[2].left, pairs[2].right)
    assert again.detected and {"roi_widened", "lr_disagreement"} <= set(again.flags)
    assert "fallback_refined" not in again.flags
    assert again.width_mm is not None and abs(again.width_mm - pairs[2].truth["width_mm"]) < 0.1
    for pair in pairs:
        res = BeadMeasurer(pair.stereo, cascade).measure(pair.left, pair.right)
        assert res.detected and abs(res.width_mm - pair.truth["width_mm"]) < 0.1


def test_the_wider_roi_follows_a_flank_that_leaves_the_box_through_its_side() -> None:
    """A rendered failure (bench seed 20261214, section 108): O-Net read the 14.3 mm white bead's long left
    flank as a symmetric bead's and put both images' left toes 3 mm inside. Beyond the box the flank goes on
    rising in the image, so a retry that only widens the ROI along the stripe still loses the stripe through
    the box's side, 1 mm short of the toe (13.4 mm). With the retry's across margin (``roi_retry_drift``) the
    stripe reaches the substrate. The detections are the shipped cascade's of 13 December, replayed."""
    from simulators.optics import SectionConfig, render_random_section
    from station.measure.mtcnn import Detection

    left = Detection(
        (688.37, 499.7, 861.62, 527.55),
        0.9999,
        np.array([[777.33, 523.55], [692.37, 504.59], [857.61, 503.98], [692.37, 504.43], [857.62, 503.7]]),
        (680.87, 495.99, 866.85, 528.34),
    )
    right = Detection(
        (718.72, 511.36, 881.68, 538.64),
        0.9997,
        np.array([[801.14, 515.36], [722.72, 532.86], [877.68, 534.46], [722.72, 533.02], [877.68, 534.64]]),
        (706.05, 512.83, 884.71, 541.12),
    )

    pair = render_random_section(1401657360, glue="white", bead_present=True, config=SectionConfig())
    truth_mm = pair.truth["width_mm"]
    along_only = BeadMeasurer(
        pair.stereo, ReplayedPair(left, right), PipelineSettings(roi_retry_drift=0.0)
    ).measure(pair.left, pair.right)
    assert "left_substrate_not_visible" in along_only.flags or along_only.width_mm is None
    res = BeadMeasurer(pair.stereo, ReplayedPair(left, right)).measure(pair.left, pair.right)
    assert "roi_widened" in res.flags and "left_substrate_not_visible" not in res.flags
    assert res.detected and abs(res.width_mm - truth_mm) < 0.15


def test_no_bead_in_the_profile_of_a_box_framing_only_the_crown_is_measured_again_wider() -> None:
    """A rendered failure (bench seed 20261213, section 261, render seed 324331284): O-Net's left box on a
    10.5 mm white bead ends above its toes and just under its crown, so the left ROI holds the crown's flat
    stripe only and the section read "no bead". A wider ROI finds the bead. The detections are the shipped
    cascade's of 13 December, replayed."""
    from simulators.optics import SectionConfig, render_random_section
    from station.measure.mtcnn import Detection

    left = Detection(
        (395.92, 475.97, 533.31, 495.91),
        1.0,
        np.array([[466.8, 491.91], [399.92, 480.48], [529.31, 480.13], [399.92, 480.37], [529.31, 479.97]]),
        (389.21, 475.54, 534.13, 492.61),
    )
    right = Detection(
        (392.17, 544.57, 565.59, 575.64),
        1.0,
        np.array([[481.48, 548.57], [396.17, 570.65], [561.59, 571.4], [396.17, 570.88], [561.59, 571.64]]),
        (386.65, 548.55, 567.44, 576.3),
    )

    pair = render_random_section(324331284, glue="white", bead_present=True, config=SectionConfig())
    once = BeadMeasurer(
        pair.stereo, ReplayedPair(left, right), PipelineSettings(roi_retry_along=0.0)
    ).measure(pair.left, pair.right)
    assert not once.detected and "no_bead_in_profile" in once.flags
    res = BeadMeasurer(pair.stereo, ReplayedPair(left, right)).measure(pair.left, pair.right)
    assert res.detected and "roi_widened" in res.flags
    assert abs(res.width_mm - pair.truth["width_mm"]) < 0.2
    assert abs(res.height_mm - pair.truth["height_mm"]) < 0.1


def test_a_one_sided_section_at_low_but_sufficient_confidence_is_reported() -> None:
    """A 20.2 mm black bead found in the right image only (bench seed 31337, section 32): measured one-sided
    at confidence 0.089, 0.003 mm off. Under the 0.1 floor used until 13 December it was not reported. The
    right detection is the shipped cascade's, replayed."""
    from simulators.optics import SectionConfig, render_random_section
    from station.measure.mtcnn import Detection

    right = Detection(
        (440.6, 511.28, 780.57, 545.79),
        1.0,
        np.array([[606.33, 515.28], [444.6, 541.47], [776.56, 541.35], [444.6, 541.79], [776.57, 541.58]]),
        (426.38, 500.67, 799.42, 566.05),
    )

    pair = render_random_section(1739223629, glue="black", bead_present=True, config=SectionConfig())
    res = BeadMeasurer(pair.stereo, ReplayedPair(None, right)).measure(pair.left, pair.right)
    assert res.detected and "one_side_detected" in res.flags
    assert 0.05 <= res.confidence < 0.1
    assert abs(res.width_mm - pair.truth["width_mm"]) < 0.1
    old_floor = BeadMeasurer(
        pair.stereo, ReplayedPair(None, right), PipelineSettings(min_confidence=0.1)
    ).measure(pair.left, pair.right)
    assert not old_floor.detected and "low_confidence" in old_floor.flags


def test_a_fallback_whose_refined_points_find_no_stripe_is_not_measured() -> None:
    """A rendered failure (bench seed 20261213, section 251, render seed 2652915082): an 11.7 x 5.9 mm black
    bead whose crown the stripe does not show ("bead_zone_unseen"). Both boxes frame its foot only, so the
    fallback to the paper's refined points read 1.06 mm high; their apex has no stripe under it. The
    detections are the shipped cascade's of 13 December (the left one from its wide levels), replayed."""
    from simulators.optics import SectionConfig, render_random_section
    from station.measure.mtcnn import Detection

    left = Detection(
        (702.82, 507.61, 914.37, 516.76),
        0.8268,
        np.array([[813.64, 512.07], [706.84, 512.64], [910.37, 511.68], [706.82, 512.76], [910.37, 511.61]]),
        (683.55, 488.85, 921.72, 536.34),
    )
    right = Detection(
        (721.11, 525.36, 933.0, 539.36),
        0.9599,
        np.array([[821.42, 529.36], [725.12, 535.05], [929.0, 535.36], [725.11, 535.17], [929.0, 535.35]]),
        (711.25, 509.84, 942.72, 557.42),
    )

    pair = render_random_section(2652915082, glue="black", bead_present=True, config=SectionConfig())
    res = BeadMeasurer(pair.stereo, ReplayedPair(left, right)).measure(pair.left, pair.right)
    assert {"fallback_refined", "keypoint_off_stripe"} <= set(res.flags)
    assert not res.detected and res.width_mm is None
    rejected = res.detections["rejected"]
    assert rejected["height_mm"] < 0.5 * pair.truth["height_mm"]  # kept, and as wrong as it was


def test_roi_across_margin_grows_with_the_drift_over_the_along_widening() -> None:
    from station.measure.stripe import stripe_roi

    box = (100.0, 200.0, 300.0, 240.0)  # 200 x 40 px
    assert stripe_roi(box, "columns", 0.3, 0.15) == pytest.approx((40.0, 194.0, 360.0, 246.0))
    # 60 px along each side at slope 0.5: 30 px more across each side
    assert stripe_roi(box, "columns", 0.3, 0.15, 0.0, 0.5) == pytest.approx((40.0, 164.0, 360.0, 276.0))
    rows = stripe_roi(box, "rows", 0.3, 0.15, 0.0, 0.5)
    assert rows == pytest.approx((100.0 - 30.0 - 6.0, 188.0, 336.0, 252.0))


def test_a_side_without_substrate_is_measured_again_with_a_wider_roi() -> None:
    """A rendered failure (the bench's white repeat bead, render seed 4096829735, trial 2): both cascade boxes
    end short of the 12.9 mm bead's right toe (the right image's by 57 px), so the stripe ROI cuts the
    substrate there and the toe landed 0.9 mm inside (0.3 mm since the seed zone grows over the flank,
    ``ToeSettings.zone_growth_passes``). Measured once more with a wider ROI it is found. The detections are
    the shipped cascade's of 13 December, replayed."""
    from simulators.optics import SectionConfig, random_section_scene, render_pair_at
    from station.measure.mtcnn import Detection

    left = Detection(
        (334.0247505903244, 552.338306427002, 513.8760786056519, 585.0809216499329),
        0.9989,
        np.array(
            [
                [416.56258726119995, 581.0809216499329],
                [338.02495473623276, 556.531497001648],
                [509.87607860565186, 556.9960556030273],
                [338.0247505903244, 556.338306427002],
                [509.8753991127014, 556.7494950294495],
            ]
        ),
        (327.295476436615, 545.700391292572, 526.3363264799118, 587.2341585159302),
    )
    right = Detection(
        (350.2803363800049, 455.2284870147705, 508.4421501159668, 484.6342315673828),
        0.9982,
        np.array(
            [
                [423.6684684753418, 459.2284870147705],
                [354.2803363800049, 480.45277404785156],
                [504.4387397766113, 479.46326065063477],
                [354.2828426361084, 480.6342315673828],
                [504.4421501159668, 479.6263618469238],
            ]
        ),
        (349.3752727508545, 455.65807342529297, 522.0992584228516, 486.61817169189453),
    )

    cfg = SectionConfig()
    world, cam2base, rig, _, _ = random_section_scene(4096829735, glue="white", bead_present=True, config=cfg)
    pair = render_pair_at(world, cam2base, rig, np.random.default_rng([4096829735, 2]), effects=cfg.effects)
    truth_mm = pair.truth["width_mm"]
    once = BeadMeasurer(
        pair.stereo, ReplayedPair(left, right), PipelineSettings(roi_retry_along=0.0)
    ).measure(pair.left, pair.right)
    assert "right_substrate_not_visible" in once.flags and truth_mm - once.width_mm > 0.25
    res = BeadMeasurer(pair.stereo, ReplayedPair(left, right)).measure(pair.left, pair.right)
    assert "roi_widened" in res.flags and "right_substrate_not_visible" not in res.flags
    assert res.detected and abs(res.width_mm - truth_mm) < 0.2


def test_an_opencv_refusal_inside_the_measurement_is_a_failed_result(pairs, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """An OpenCV error deep in a stage (cv2.remap once refused over a thousand run ends in one ROI) ends that
    section as ``measurement_failed`` with the error kept, not the run with a traceback."""
    import cv2

    import station.measure.pipeline as pipeline_mod

    def refuse(*args: object, **kwargs: object) -> None:
        raise cv2.error("remap: dst.rows < SHRT_MAX")

    monkeypatch.setattr(pipeline_mod, "extract_centres", refuse)
    pair = pairs[0]
    res = BeadMeasurer(pair.stereo, primed(pair)).measure(pair.left, pair.right)
    assert not res.detected and res.flags == ["measurement_failed"]
    assert "remap" in res.detections["error"]


def test_a_low_confidence_section_gets_one_more_look_with_the_wider_roi() -> None:
    """Bench seed 20261215, section 59: a black 11.0 x 1.76 mm bead. Both boxes end short of its long dim
    left flank, so the toe sat on the flank near the ROI's end and the section read 9.31 mm at confidence
    0.03 (not measured). Once more with the wider ROI it reads within 0.1 mm, confidently enough."""
    from simulators.optics import SectionConfig, pair_seed, render_random_section
    from station.measure.mtcnn import measurement_cascade

    pair = render_random_section(
        pair_seed(20261215, 59), glue="black", bead_present=True, config=SectionConfig()
    )
    cascade = measurement_cascade()
    off = BeadMeasurer(pair.stereo, cascade, PipelineSettings(roi_low_confidence_retry=False))
    first = off.measure(pair.left, pair.right)
    assert not first.detected and "low_confidence" in first.flags and "roi_widened" not in first.flags
    assert first.detections["rejected"]["width_mm"] < pair.truth["width_mm"] - 1.0
    again = BeadMeasurer(pair.stereo, cascade).measure(pair.left, pair.right)
    assert again.detected and "roi_widened" in again.flags and again.confidence >= 0.05
    assert again.width_mm is not None and abs(again.width_mm - pair.truth["width_mm"]) < 0.1
    assert again.height_mm is not None and abs(again.height_mm - pair.truth["height_mm"]) < 0.05
