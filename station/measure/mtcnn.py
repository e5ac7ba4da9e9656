"""MTCNN cascade (P-Net -> R-Net -> O-Net) with onnxruntime, following the reference MATLAB semantics.

docs/mtcnn.md 2 is the specification: image pyramid (min size, factor 0.709, ceil level sizes, INTER_AREA on
the uint8 image), box generation (stride 2, 12-pixel cell), 'Union' NMS per scale and across scales, box
regression, squaring (rerec), zero-padded crops resized with INTER_AREA, R-Net and O-Net each run once per
image on one batch, landmark decoding from the pre-regression box, final 'Min' NMS.

Internally boxes use the MATLAB convention (1-based, inclusive), so the arithmetic matches the reference
ports exactly; :meth:`Cascade.detect` returns 0-based OpenCV pixels (DESIGN.md 5). That arithmetic (NMS,
regression, squaring, crops, pyramid, stripe-band tiles) is in ``mtcnn_boxes``, where training-data
generation takes it from to square and crop exactly the way the cascade does; the in-memory rewrite of the
ONNX graphs is in ``onnx_tuning``.

Runs any model folder that follows DESIGN.md 6 (input ``image``; outputs ``prob``, ``bbox`` and optionally
``landmarks``), with 1 (mono) or 3 (RGB) input channels read from the model.

Speed (the same detections, faster):

- ``stripe_band`` (on for the bead models through ``cascade.json``, off by default): a bead box contains
  laser-stripe pixels, so each pyramid level is resampled and scanned by P-Net only on the cells whose
  windows can touch the stripe's span (band.py) widened by ``band_margin`` window sides. The scales, the
  cells' values (an even start and an even interior length keep the stride-2 grid and the ceil-mode pooling
  exact) and the boxes are those of the whole image; no stripe found: the whole image is scanned (a dim
  stripe the band finder misses is still found so), but not a frame of noise or saturation, where no pixel
  can stand out as a stripe (``stripe_can_stand_out``: 0.2-1.2 s of scan saved on such a frame).
  :meth:`Cascade.detect_in` restricts the scan to a region the same way (the stereo search).
- Per-column tiles (``band_tiles``): the band also records the stripe's rows per 16-column block, so each
  level is scanned as a staircase of column tiles, each with the rows its own columns' windows need (every
  cell touching a block once, gaps of a broken stripe bridged), not as one rectangle as tall as a tilted or
  curved stripe's whole row span. Tiles merge while one P-Net run is cheaper than two.
- Band levels are INTER_AREA resamples read off the integral image (``area_level``); R-Net / O-Net crops
  of boxes at least the patch size likewise, all at once (``crop_patches``).
- 'Union' NMS in OpenCV with identical results; R-Net / O-Net batches run in chunks of 32 (cache).
- Tuned graphs (``tune_graph``, bit-identical outputs): the sessions run an in-memory rewrite of each .onnx
  file without onnxruntime's slow PRelu kernel and without the heads the cascade does not read; P-Net's
  class and box heads are one Conv without the map-wide Softmax, which then runs once per image on the
  cells that can pass the threshold only.
- ``max_size_px`` (``cascade.json``; None by default, i.e. every level as published): levels whose P-Net
  window is larger than this are not scanned (the bead models: 2 x the widest bead).

Not the published cascade: :meth:`Cascade.detect_near` runs R-Net and O-Net alone on squares of a size the
other camera of a stereo pair has already seen, where the stripe crosses its epipolar band (half the time
of :meth:`Cascade.detect_in`; other boxes than it finds, so pipeline.py uses it only when asked).

Not the published cascade either: the second pass (``cascade.json``; off by default). Where the square
levels give no detection at all, P-Net runs once more, on two kinds of level, and R-Net and O-Net then see
the usual squared crops:

- ``wide_levels`` (stretch, min px): levels resampled ``stretch`` times coarser along the stripe, so a
  12 x 12 window frames a region ``stretch`` times longer than it is tall. Why: a flat bead (164 x 17 px)
  fills a tenth of a square window, and no P-Net square frames it; stretched 3 x it is a 55 x 17 px bead,
  the shape P-Net knows.
- ``fallback_min_size_px``: square levels for windows from this size up to under ``min_size_px``. Why: a
  bead smaller than the min size (a 0.8 mm bead, 22 px) would otherwise be "no bead", and the min size is
  what keeps the first pass fast.

Only images with no detection, and a stripe, pay for it (a bead-free image about 6 ms more), so every
detection of the first pass is unchanged.

Not the published cascade, though it finds the same: ``skip_plain_stripe`` (``cascade.json``; off by
default, and only with the stripe band). The first pass's large levels leave out the windows that see only
plain substrate: stripe blocks on the stripe's straight line, no thicker than its typical block, with no gap
(``plain_blocks``, ``busy_columns`` in band.py; ``busy_tiles``). Why: a bead lifts, bends, thickens or
breaks the stripe, so such a window cannot frame one, and it is most of every level. On the five evaluation
sets (2,800 images) every detection, box and key point is the same with and without it, while P-Net hands
R-Net a third fewer candidates.

Not the published cascade: ``stripe_keypoints`` (``cascade.json``; on in the shipped one, off in the
measurement pipeline's). Each detection's key points are taken from the laser stripe around it
(stripe_keypoints.py: toes.py's section analysis in the image plane, seeded by O-Net's points, which stay
on the detection as ``network_keypoints_px``), and its box frames them; L-Net runs only for the detections
whose stripe does not read whole from O-Net's points (``_stripe_first``). Why: the networks' points wander
along the stripe (toe p95 4-13 px on the evaluation sets), the stripe's toes do not (p95 under 3.2 px). It
costs about 0.5 ms per image. Bead boxes (``keypoint_box_margin_px``) with a key point off the image are
dropped (``_keypoints_inside``), and so is a box whose stripe shows no section over a bead it does show.
Where nothing passes O-Net, its boxes down to ``stripe_rescue_threshold`` count if their stripe shows a bead
(``_stripe_rescue``); where the stripe shows no section, O-Net must score a box ``stripe_unread_min_score``.
``detect`` bounds what R-Net and O-Net read (``MAX_RNET_INPUT``, ``MAX_ONET_INPUT``), far above a stripe
frame's counts.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnxruntime as ort

from station.errors import ErrorCode, InputError, StationError
from station.measure.band import (
    BandSettings,
    StripeBand,
    busy_columns,
    find_stripe_band,
    plain_blocks,
    stripe_can_stand_out,
)
from station.measure.lnet import LNET_FILE, KeypointNet
from station.measure.mtcnn_boxes import (
    PNET_CELL_PX,
    area_level,
    band_tiles,
    busy_tiles,
    cell_boxes,
    cells_to_level_span,
    crop_patches,
    fix_boxes,
    local_part,
    nms,
    normalise,
    pyramid_scales,
    regress,
    square_boxes,
)
from station.measure.onnx_tuning import HEADS_OUTPUT, softmax_model, tune_graph
from station.measure.stripe_bumps import bump_squares, stripe_bumps
from station.measure.stripe_keypoints import StripeKeypointSettings, StripeReading, read_stripe

STAGES = ("pnet", "rnet", "onet")
DEFAULT_FACTOR = 0.709
DEFAULT_THRESHOLDS = (0.6, 0.7, 0.7)
DEFAULT_MIN_SIZE_PX = 20.0
SETTINGS_FILE = "cascade.json"
MAX_BATCH = 32  # a batch runs in chunks this big: 100+ R-Net crops at once spill the L2 cache (+10 % time)
# P-Net cells whose logit difference is this far below the threshold's logit still get the exact Softmax:
# onnxruntime's float32 Softmax is off the exact sigmoid by ~1e-7, i.e. ~1e-6 in the logit
LOGIT_MARGIN = 1e-3
DEFAULT_BAND_MARGIN = 0.5  # stripe band: windows within this many window sides of the stripe are scanned
NEAR_SHIFT = 0.25  # detect_near: the squares beside the central one are this many sides off it
# keypoint boxes: final boxes overlapping by more than this share of the smaller one are one bead (a laser
# line crosses a seam once); on 300 rendered pairs 0.3 removed duplicates without losing a bead
KEYPOINT_BOX_NMS = 0.3
# detect's bounds on the boxes R-Net and O-Net read (``_stage2_capped``): far above a stripe frame's counts
MAX_RNET_INPUT = 400
MAX_ONET_INPUT = 100
# the bump rescue's squares O-Net reads at most (R-Net's best; two per bump, 5-10 a frame on the eval sets)
MAX_BUMP_CANDIDATES = 20
# detections whose stripes read bead spans (B to C) sharing more than this (px) are one bead (_distinct_spans)
BEAD_SPAN_OVERLAP_PX: float | None = 2.0
STRIPE_SETTINGS = StripeKeypointSettings()  # how the stripe around a detection is read (stripe_keypoints)
STRIPE_WIDER = STRIPE_SETTINGS.wider()  # ... where the first readings are not whole


_Cells = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # rows, cols, class values, box offsets


def default_model_dir() -> Path:
    """The shipped bead models (station/measure/models)."""
    return Path(__file__).resolve().parent / "models"


@dataclass(frozen=True)
class Detection:
    """One detected object in 0-based pixels: box (x1, y1, x2, y2), score, key points A..E (5 x 2)."""

    box_px: tuple[float, float, float, float]
    score: float
    keypoints_px: np.ndarray | None
    # O-Net's regressed box where ``box_px`` frames the key points instead (``keypoint_box_margin_px``)
    regressed_box_px: tuple[float, float, float, float] | None = None
    # the networks' key points (O-Net, L-Net) where ``keypoints_px`` come from the stripe (stripe_keypoints)
    network_keypoints_px: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        doc: dict[str, Any] = {"box": [float(v) for v in self.box_px], "score": float(self.score)}
        if self.keypoints_px is not None:
            doc["landmarks"] = [[float(x), float(y)] for x, y in self.keypoints_px]
        if self.network_keypoints_px is not None:  # the landmarks came from the stripe: the networks' too
            doc["network_landmarks"] = [[float(x), float(y)] for x, y in self.network_keypoints_px]
        return doc


def _grey(image: np.ndarray) -> np.ndarray:
    """A prepared image as uint8 grey (the stripe band works on grey)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return np.asarray(grey, dtype=np.uint8)


def read_settings(model_dir: Path) -> dict[str, Any]:
    """Cascade defaults shipped beside the models (``cascade.json``), else the MATLAB demo's defaults.

    The bead models record the min size that suits the bead sizes they were trained on, and switch the
    stripe band on (P-Net only where a window can touch the laser stripe; off for other models, e.g. faces).
    """
    settings: dict[str, Any] = {
        "min_size_px": DEFAULT_MIN_SIZE_PX,
        "thresholds": list(DEFAULT_THRESHOLDS),
        "factor": DEFAULT_FACTOR,
        "stripe_band": False,
        "band_margin": DEFAULT_BAND_MARGIN,
        "max_size_px": None,
        "keypoint_box_margin_px": None,
        "keypoint_passes": [],
        "wide_levels": [],
        "fallback_min_size_px": None,
        "skip_plain_stripe": False,
        "stripe_keypoints": False,
        "stripe_rescue_threshold": None,
        "stripe_unread_min_score": 0.0,
        "measurement": {},
    }
    path = model_dir / SETTINGS_FILE
    if path.is_file():
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise StationError(f"cannot read {path}: {exc}", code=ErrorCode.CONFIG, device="mtcnn") from exc
        if not isinstance(doc, dict):
            raise StationError(f"{path}: expected a JSON object", code=ErrorCode.CONFIG, device="mtcnn")
        keys = (
            "min_size_px",
            "thresholds",
            "factor",
            "stripe_band",
            "band_margin",
            "max_size_px",
            "keypoint_box_margin_px",
            "keypoint_passes",
            "wide_levels",
            "fallback_min_size_px",
            "skip_plain_stripe",
            "stripe_keypoints",
            "stripe_rescue_threshold",
            "stripe_unread_min_score",
            "measurement",
        )
        settings.update({k: doc[k] for k in keys if k in doc})
    return settings


# --------------------------------------------------------------------------------------------------- runtime
def _session(model: bytes, label: str, intra_op_threads: int) -> ort.InferenceSession:
    """An onnxruntime session on one thread without spinning (the spinning threads fight the Python glue)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(model, sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types; wrap at the boundary
        raise StationError(
            f"cannot load ONNX model {label}: {exc}", code=ErrorCode.CONFIG, device="mtcnn"
        ) from exc


def _same_outputs(a: ort.InferenceSession, b: ort.InferenceSession) -> bool:
    """Do two sessions of one net give identical outputs on a fixed random batch (both signs, 3 scales)?"""
    (inp,) = a.get_inputs()
    dims = [d if isinstance(d, int) else 24 for d in inp.shape]
    dims[0] = 6
    rng = np.random.default_rng(20261213)
    batch = (
        rng.standard_normal(dims) * np.array([0.3, 1.0, 3.0]).repeat(2)[:, None, None, None] - 0.3
    ).astype(np.float32)
    names = [o.name for o in a.get_outputs()]
    if names != [o.name for o in b.get_outputs()]:
        return False
    return all(
        np.array_equal(x, y)
        for x, y in zip(a.run(names, {inp.name: batch}), b.run(names, {inp.name: batch}), strict=True)
    )


class _Net:
    """One stage's session plus the output names it has (landmarks optional).

    The session runs the tuned graph (``tune_graph``; ``tune`` False: the file as it is). ``landmarks``
    False drops the landmark head (P-Net and R-Net: the cascade reads the key points from O-Net only).
    ``heads`` (P-Net): one merged class / box head without the map-wide Softmax, see :meth:`run_heads`;
    :meth:`run` still returns ``prob`` and ``bbox`` as the model file would.
    """

    def __init__(
        self,
        path: Path,
        intra_op_threads: int,
        landmarks: bool = True,
        heads: bool = False,
        tune: bool = True,
    ) -> None:
        if not path.is_file():
            raise StationError(f"missing model file {path}", code=ErrorCode.CONFIG, device="mtcnn")
        drop = () if landmarks else ("landmarks",)
        try:
            model = path.read_bytes()
            padded = tune_graph(model, drop, merge_heads=heads, pad_channels=True) if tune else model
            if tune:
                model = tune_graph(model, drop, merge_heads=heads)
        except (OSError, ValueError, IndexError, UnicodeDecodeError) as exc:
            raise StationError(
                f"cannot read ONNX model {path}: {exc}", code=ErrorCode.CONFIG, device="mtcnn"
            ) from exc
        self.session = _session(model, str(path), intra_op_threads)
        if padded != model:  # keep the padded graph only where it computes the same bits here
            candidate = _session(padded, str(path), intra_op_threads)
            if _same_outputs(self.session, candidate):
                self.session = candidate
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or inputs[0].name != "image":
            raise StationError(f"{path}: expected one input named 'image'", code=ErrorCode.CONFIG)
        self.channels = int(inputs[0].shape[1])
        names = [o.name for o in self.session.get_outputs()]
        self.has_heads = HEADS_OUTPUT in names
        if not self.has_heads and ("prob" not in names or "bbox" not in names):
            raise StationError(
                f"{path}: outputs must include 'prob' and 'bbox', got {names}", code=ErrorCode.CONFIG
            )
        self.has_landmarks = "landmarks" in names
        first = [HEADS_OUTPUT] if self.has_heads else ["prob", "bbox"]
        self.outputs = first + (["landmarks"] if self.has_landmarks else [])
        self._softmax = _session(softmax_model(), "softmax", 1) if self.has_heads else None

    def run(self, batch: np.ndarray) -> list[np.ndarray]:
        """``prob``, ``bbox`` (and ``landmarks``) of a batch; big batches in chunks of MAX_BATCH."""
        if self.has_heads:
            heads, *rest = (np.asarray(v) for v in self.session.run(self.outputs, {"image": batch}))
            logits = heads[:, :2]
            flat = np.ascontiguousarray(np.moveaxis(logits, 1, -1).reshape(-1, 2))
            prob = np.moveaxis(self.softmax(flat).reshape(*logits.shape[:1], *logits.shape[2:], 2), -1, 1)
            return [np.ascontiguousarray(prob), heads[:, 2:], *rest]
        if batch.shape[0] <= MAX_BATCH:
            return [np.asarray(v) for v in self.session.run(self.outputs, {"image": batch})]
        results: list[list[np.ndarray]] = [[] for _ in self.outputs]
        for start in range(0, batch.shape[0], MAX_BATCH):
            chunk = self.session.run(self.outputs, {"image": batch[start : start + MAX_BATCH]})
            for store, value in zip(results, chunk, strict=True):
                store.append(np.asarray(value))
        return [np.concatenate(r, axis=0) for r in results]

    def run_heads(self, batch: np.ndarray) -> np.ndarray:
        """A merged-head P-Net's output: N x 6 x H x W, the 2 class logits then the 4 box offsets."""
        return np.asarray(self.session.run([HEADS_OUTPUT], {"image": batch})[0])

    def softmax(self, logits: np.ndarray) -> np.ndarray:
        """Class probabilities of n x 2 logits, as the model's own Softmax computes them (bit for bit)."""
        if self._softmax is None:
            raise StationError("this net has no merged heads", code=ErrorCode.CONFIG, device="mtcnn")
        if logits.shape[0] == 0:
            return np.zeros((0, 2), np.float32)
        return np.asarray(self._softmax.run(["prob"], {"logits": logits.astype(np.float32, copy=False)})[0])


class Cascade:
    """P-Net, R-Net and O-Net sessions built once; :meth:`detect` runs one image through all three."""

    def __init__(
        self,
        model_dir: Path | str | None = None,
        *,
        min_size_px: float | None = None,
        thresholds: Sequence[float] | None = None,
        factor: float | None = None,
        intra_op_threads: int = 1,
        stripe_band: bool | None = None,
        band_margin: float | None = None,
        max_size_px: float | None = None,
        keypoint_box_margin_px: float | None = None,
        keypoint_passes: Sequence[float] | None = None,
        wide_levels: Sequence[float] | None = None,
        fallback_min_size_px: float | None = None,
        skip_plain_stripe: bool | None = None,
        stripe_keypoints: bool | None = None,
        stripe_rescue_threshold: float | None = None,
        stripe_unread_min_score: float | None = None,
    ) -> None:
        folder = Path(model_dir) if model_dir is not None else default_model_dir()
        defaults = read_settings(folder)
        min_size_px = float(defaults["min_size_px"] if min_size_px is None else min_size_px)
        thresholds = tuple(defaults["thresholds"] if thresholds is None else thresholds)
        factor = float(defaults["factor"] if factor is None else factor)
        stripe_band = bool(defaults["stripe_band"] if stripe_band is None else stripe_band)
        band_margin = float(defaults["band_margin"] if band_margin is None else band_margin)
        max_size = defaults["max_size_px"] if max_size_px is None else max_size_px
        kp_margin = (
            defaults["keypoint_box_margin_px"] if keypoint_box_margin_px is None else keypoint_box_margin_px
        )
        passes = tuple(defaults["keypoint_passes"] if keypoint_passes is None else keypoint_passes)
        wide = tuple(defaults["wide_levels"] if wide_levels is None else wide_levels)
        fallback_min = (
            defaults["fallback_min_size_px"] if fallback_min_size_px is None else fallback_min_size_px
        )
        skip_plain = defaults["skip_plain_stripe"] if skip_plain_stripe is None else skip_plain_stripe
        if not isinstance(skip_plain, bool):
            raise InputError(f"skip_plain_stripe must be true or false, got {skip_plain!r}")
        from_stripe = defaults["stripe_keypoints"] if stripe_keypoints is None else stripe_keypoints
        if not isinstance(from_stripe, bool):
            raise InputError(f"stripe_keypoints must be true or false, got {from_stripe!r}")
        rescue = _onet_score(
            defaults["stripe_rescue_threshold"]
            if stripe_rescue_threshold is None
            else stripe_rescue_threshold,
            "stripe_rescue_threshold",
            nullable=True,
        )
        unread_min = _onet_score(
            defaults["stripe_unread_min_score"]
            if stripe_unread_min_score is None
            else stripe_unread_min_score,
            "stripe_unread_min_score",
        )
        if not all(isinstance(v, int | float) and 0.05 <= float(v) <= 1.0 for v in passes):
            raise InputError(f"keypoint_passes must be shares of the box side in [0.05, 1], got {passes}")
        if kp_margin is not None and not 0.0 <= float(kp_margin) <= 50.0:
            raise InputError(f"keypoint_box_margin_px must lie in [0, 50] px, got {kp_margin}")
        if max_size is not None and not float(max_size) >= min_size_px:
            raise InputError(f"max_size_px must be >= min_size_px ({min_size_px}), got {max_size}")
        if wide and not (
            len(wide) == 2
            and all(isinstance(v, int | float) for v in wide)
            and 1.0 < float(wide[0]) <= 8.0
            and float(wide[1]) >= PNET_CELL_PX
        ):
            raise InputError(
                "wide_levels must be [] or [stretch in (1, 8], smallest window along the stripe >= "
                f"{PNET_CELL_PX} px], got {list(wide)}"
            )
        if fallback_min is not None and not (
            isinstance(fallback_min, int | float)
            and (fallback_min == 0 or float(fallback_min) >= PNET_CELL_PX)
        ):
            raise InputError(
                f"fallback_min_size_px must be null, 0 (off) or at least {PNET_CELL_PX} px (at or above "
                f"min_size_px it adds nothing), got {fallback_min!r}"
            )
        if not 0.0 <= band_margin <= 10.0:
            raise InputError(f"band_margin must lie in [0, 10] window sides, got {band_margin}")
        if len(thresholds) != 3:
            raise InputError(f"thresholds must be 3 values (P R O), got {list(thresholds)}")
        if min_size_px < PNET_CELL_PX:
            raise InputError(f"min_size_px must be >= {PNET_CELL_PX}, got {min_size_px}")
        if not 0.0 < factor < 1.0:
            raise InputError(f"factor must lie in (0, 1), got {factor}")
        self.model_dir = folder
        self.min_size_px = float(min_size_px)
        self.thresholds = tuple(float(t) for t in thresholds)
        self.factor = float(factor)
        self.stripe_band = stripe_band
        self.band_margin = band_margin
        # levels whose P-Net window is larger than this (source px) are not scanned; None: all (MTCNN)
        self.max_size_px = None if max_size is None else float(max_size)
        # final box = key-point hull + this margin (None: O-Net's regressed box, MTCNN as published)
        self.keypoint_box_margin_px = None if kp_margin is None else float(kp_margin)
        # extra levels resampled ``stretch`` times coarser along the stripe, for windows at least ``min px``
        # long there: a 12 x 12 window then frames a bead ``stretch`` times wider than it is tall. () : none
        self.wide_levels: tuple[float, ...] = (float(wide[0]), float(wide[1])) if wide else ()
        # ... and the square windows from this size up to under min_size_px (None: none)
        self.fallback_min_size_px = float(fallback_min) if fallback_min else None
        self.band_settings = BandSettings()
        # with the stripe band: P-Net leaves out the windows that see only plain, straight substrate stripe
        self.skip_plain_stripe = skip_plain and stripe_band
        # key points from the stripe of the image (stripe_keypoints.py) where it shows the section
        self.stripe_keypoints = from_stripe
        # where nothing passes O-Net: its boxes down to this score, if their stripe shows a bead (None: off)
        self.stripe_rescue_threshold = rescue
        # ... and a detection whose stripe shows no section counts from this O-Net score up
        self.stripe_unread_min_score = 0.0 if unread_min is None else unread_min
        t1 = self.thresholds[0]
        self._logit_cut = math.log(t1 / (1.0 - t1)) - LOGIT_MARGIN if 0.0 < t1 < 1.0 else -math.inf
        self.last_band: StripeBand | None = None  # the band the last stage1 used (None: whole image)
        self.pnet, self.rnet, self.onet = (
            _Net(folder / f"{s}.onnx", intra_op_threads, landmarks=s == "onet", heads=s == "pnet")
            for s in STAGES
        )
        self.channels = self.pnet.channels
        if {self.rnet.channels, self.onet.channels} != {self.channels}:
            raise StationError(
                f"{folder}: the three models disagree on the channel count", code=ErrorCode.CONFIG
            )
        # L-Net passes over O-Net's key points (shares of the box side); () or no lnet.onnx: as published
        self.lnet: KeypointNet | None = None
        self.keypoint_passes: tuple[float, ...] = ()
        lnet_path = folder / LNET_FILE
        if passes and lnet_path.is_file() and self.onet.has_landmarks:
            try:
                tuned = tune_graph(lnet_path.read_bytes())  # exact, as for the other stages
            except (OSError, ValueError, IndexError, UnicodeDecodeError) as exc:
                raise StationError(
                    f"cannot read ONNX model {lnet_path}: {exc}", code=ErrorCode.CONFIG, device="mtcnn"
                ) from exc
            session = _session(tuned, str(lnet_path), intra_op_threads)
            self.lnet = KeypointNet(session, lnet_path, self.channels)
            self.keypoint_passes = tuple(float(v) for v in passes)

    @property
    def has_second_pass(self) -> bool:
        """Whether an image where nothing is framed is scanned once more (smaller and wider windows)."""
        return bool(self.wide_levels) or (
            self.fallback_min_size_px is not None and self.fallback_min_size_px < self.min_size_px
        )

    # -- stages (public so training can mine the detections of the earlier stages) --------------------
    def prepare(self, image: np.ndarray) -> np.ndarray:
        """Check the image and bring it to the model's channel count (grey or RGB), uint8."""
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise InputError("image must be a uint8 H x W (mono) or H x W x 3 array")
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[:, :, 0]
        if self.channels == 1:
            return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if image.ndim == 2:
            return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
        return image

    def find_band(self, image: np.ndarray) -> StripeBand | None:
        """The laser stripe's span in a prepared image (None: no stripe found, or the option is off)."""
        if not self.stripe_band or image.shape[0] < 2:
            return None
        return find_stripe_band(_grey(image), self.band_settings)

    def stage1(
        self,
        image: np.ndarray,
        band: StripeBand | bool | None = True,
        integral: np.ndarray | None = None,
        window_px: tuple[float, float] | None = None,
        second: bool = False,
    ) -> np.ndarray:
        """P-Net over the pyramid -> calibrated, squared, fixed boxes (N x 5: x1 y1 x2 y2 score, 1-based).

        With ``stripe_band`` on, each level is resampled and scanned only where a window can touch the
        stripe (``band``: True finds it here, a StripeBand is used as given, None scans the whole image;
        True on a frame of noise or saturation, where no stripe can stand out, scans nothing).
        The pyramid scales, the cells' values and the box arithmetic are those of the whole image.
        ``integral``: ``cv2.integral(image)`` if the caller has it. ``window_px`` (smallest, largest): scan
        only the levels whose P-Net window side lies in that range (a bead whose size is already known).
        ``second``: scan the second pass's levels (``fallback_min_size_px``, ``wide_levels``) instead.
        """
        if band is True:
            band = self.find_band(image)
            no_stripe = band is None and self.stripe_band and image.shape[0] >= 2
            if no_stripe and not stripe_can_stand_out(_grey(image), self.band_settings):
                self.last_band = None
                return np.zeros((0, 5))  # noise or saturation: no stripe, so no bead to scan for
        elif band is False:
            band = None
        self.last_band = band
        height, width = image.shape[:2]
        if band is not None and integral is None:
            integral = cv2.integral(image)
        # P-Net on every tile of every level first, keeping the cells that can pass the threshold, so that
        # one Softmax run gives all their probabilities (merged heads: P-Net returns logits)
        tiles: list[tuple[int, tuple[float, float], _Cells]] = []
        busy = None
        if self.skip_plain_stripe and not second and band is not None and band.blocks is not None:
            plain = plain_blocks(band.blocks)
            busy = busy_columns(band, plain) if plain.any() else None
        for k, (sy, sx) in enumerate(self._levels(height, width, band, window_px, second)):
            hs, ws = math.ceil(height * sy), math.ceil(width * sx)
            if band is None or integral is None:
                level = cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA)
                tiles.append((k, (sy, sx), self._pnet_cells(level, 0, 0)))
                continue
            margin = self.band_margin * PNET_CELL_PX / max(sy, sx)
            if busy is None:
                level_tiles = band_tiles(band, (height, width), (hs, ws), margin)
            else:
                level_tiles = busy_tiles(band, busy, (height, width), (hs, ws), margin)
            for r_cells, c_cells in level_tiles:
                rows = cells_to_level_span(*r_cells, hs)
                cols = cells_to_level_span(*c_cells, ws)
                level = area_level(integral, (hs, ws), rows, cols)
                tiles.append((k, (sy, sx), self._pnet_cells(level, r_cells[0], c_cells[0])))
        scores = self._pnet_scores([t[2] for t in tiles])
        found: list[np.ndarray] = []
        per_level: list[np.ndarray] = []
        for n, (k, (sy, sx), cells) in enumerate(tiles):
            passing = scores[n] >= self.thresholds[0]
            if np.any(passing):
                c_rows, c_cols, _, offsets = cells
                per_level.append(
                    cell_boxes(c_rows[passing], c_cols[passing], scores[n][passing], offsets[passing], sy, sx)
                )
            if n + 1 == len(tiles) or tiles[n + 1][0] != k:  # the level's last tile
                if per_level:
                    boxes = np.concatenate(per_level, axis=0) if len(per_level) > 1 else per_level[0]
                    if len(per_level) > 1:  # the whole map's row-major cell order (NMS breaks ties by it)
                        boxes = boxes[np.lexsort((boxes[:, 0], boxes[:, 1]))]
                    found.append(boxes[nms(boxes[:, :4], boxes[:, 4], 0.5, "Union")])
                per_level = []
        if not found:
            return np.zeros((0, 5))
        boxes = np.concatenate(found, axis=0)
        boxes = boxes[nms(boxes[:, :4], boxes[:, 4], 0.7, "Union")]
        calibrated = regress(boxes[:, :4], boxes[:, 5:9], plus_one=False)
        return np.column_stack([fix_boxes(square_boxes(calibrated)), boxes[:, 4]])

    def _levels(
        self,
        height: int,
        width: int,
        band: StripeBand | None,
        window_px: tuple[float, float] | None,
        second: bool,
    ) -> list[tuple[float, float]]:
        """The pyramid's (row scale, column scale) pairs: MTCNN's square levels, or the second pass's.

        The second pass (where the first framed nothing) scans the square levels for windows from
        ``fallback_min_size_px`` up to under ``min_size_px``, then the wide levels: the square level's scale
        across the stripe and 1 / stretch of it along the stripe (along the columns unless the band is
        taller than wide), for windows from ``wide_levels``' min to ``max_size_px`` long there.
        ``window_px`` (smallest, largest) keeps the levels whose window side (along the stripe, for the wide
        ones) lies in that range.
        """
        along_rows = band is not None and band.height_px > band.width_px
        if not second:
            return self._scan(height, width, self.min_size_px, (1.0, 0.0), along_rows, window_px)
        levels: list[tuple[float, float]] = []
        if self.fallback_min_size_px is not None:
            small = self._scan(height, width, self.fallback_min_size_px, (1.0, 0.0), along_rows, window_px)
            levels += [lv for lv in small if PNET_CELL_PX / lv[0] < self.min_size_px]
        if self.wide_levels:
            stretch = (self.wide_levels[0], self.wide_levels[1])
            levels += self._scan(height, width, self.min_size_px, stretch, along_rows, window_px)
        return levels

    def _scan(
        self,
        height: int,
        width: int,
        min_size_px: float,
        stretch: tuple[float, float],
        along_rows: bool,
        window_px: tuple[float, float] | None,
    ) -> list[tuple[float, float]]:
        """The levels of one pyramid from ``min_size_px``; ``stretch`` (times, min window px along the
        stripe) makes them wide, (1, 0) leaves them square."""
        times, min_along_px = stretch
        levels: list[tuple[float, float]] = []
        for scale in pyramid_scales(height, width, min_size_px, self.factor):
            side = PNET_CELL_PX / scale * times  # along the stripe
            if self.max_size_px is not None and side > self.max_size_px:
                break  # the scales fall: every later window is larger still
            if side < min_along_px or (window_px is not None and not window_px[0] <= side <= window_px[1]):
                continue
            level = (scale / times, scale) if along_rows else (scale, scale / times)
            if min(math.ceil(height * level[0]), math.ceil(width * level[1])) >= PNET_CELL_PX:
                levels.append(level)
        return levels

    def _pnet_cells(self, level: np.ndarray, r_first: int, c_first: int) -> _Cells:
        """P-Net on (a part of) one pyramid level -> the cells that may pass the P-Net threshold.

        Returns rows and columns in the whole level's map, the cells' class values (n x 2: logits with
        merged heads, else probabilities) and box offsets (n x 4). With logits the cells kept are those
        within LOGIT_MARGIN of the threshold's logit, a superset of the passing ones (the probability
        is a monotone function of the logit difference); :meth:`_pnet_scores` decides.
        """
        level = level.reshape(level.shape[0], level.shape[1], -1)
        batch = normalise(level[None])
        if self.pnet.has_heads:
            heads = self.pnet.run_heads(batch)[0]
            rows, cols = np.nonzero(heads[1] - heads[0] >= self._logit_cut)
            return rows + r_first, cols + c_first, heads[:2, rows, cols].T, heads[2:6, rows, cols].T
        prob, reg = self.pnet.run(batch)[:2]
        rows, cols = np.nonzero(prob[0, 1] >= self.thresholds[0])
        return rows + r_first, cols + c_first, prob[0][:, rows, cols].T, reg[0][:, rows, cols].T

    def _pnet_boxes(self, level: np.ndarray, scale: float, r_first: int, c_first: int) -> np.ndarray:
        """P-Net on (a part of) one pyramid level -> generate_boxes rows in the whole level's cells."""
        cells = self._pnet_cells(level, r_first, c_first)
        score = self._pnet_scores([cells])[0]
        passing = score >= self.thresholds[0]
        rows, cols, _, offsets = cells
        return cell_boxes(rows[passing], cols[passing], score[passing], offsets[passing], scale)

    def _pnet_scores(self, cells: list[_Cells]) -> list[np.ndarray]:
        """The P-Net probability of each tile's kept cells (one Softmax run for all with merged heads)."""
        if not self.pnet.has_heads:
            return [c[2][:, 1] for c in cells]
        logits = [c[2] for c in cells]
        if not logits:
            return []
        prob = self.pnet.softmax(np.concatenate(logits, axis=0))[:, 1]
        return np.split(prob, np.cumsum([len(v) for v in logits])[:-1])

    def _stage2_capped(self, image: np.ndarray, boxes: np.ndarray, integral: np.ndarray) -> np.ndarray:
        """R-Net on at most MAX_RNET_INPUT of P-Net's boxes, O-Net's input at most MAX_ONET_INPUT boxes, the
        best scored of each.

        Why: every wait has a deadline. A frame that is not a laser stripe (32 full-height bright bars) gave
        P-Net 6,620 boxes, R-Net 2,733, and took 2.5 s; rendered stripe frames give at most 193 and 12
        (1,200 images), and the sixteen evaluation sets (9,600 images) keep every detection and key point.
        """
        if boxes.shape[0] > MAX_RNET_INPUT:
            boxes = boxes[np.argsort(-boxes[:, 4], kind="stable")[:MAX_RNET_INPUT]]
        found = self.stage2(image, boxes, integral)
        return found[:MAX_ONET_INPUT]  # stage2's NMS order: highest score first

    def stage2(
        self,
        image: np.ndarray,
        boxes: np.ndarray,
        integral: np.ndarray | None = None,
        threshold: float | None = None,
    ) -> np.ndarray:
        """R-Net on one batch of 24 x 24 crops -> regressed, squared boxes (N x 5, 1-based, not yet fixed);
        ``threshold``: R-Net's score threshold instead of the second of ``thresholds``."""
        if boxes.shape[0] == 0:
            return np.zeros((0, 5))
        prob, reg = self.rnet.run(normalise(crop_patches(image, boxes, 24, integral)))[:2]
        score = prob[:, 1]
        keep = score > (self.thresholds[1] if threshold is None else threshold)
        kept, score, reg = boxes[keep, :4], score[keep], reg[keep]
        order = nms(kept, score, 0.7, "Union")
        kept, score, reg = kept[order], score[order], reg[order]
        return np.column_stack([square_boxes(regress(kept, reg, plus_one=True)), score])

    def stage3(
        self,
        image: np.ndarray,
        boxes: np.ndarray,
        integral: np.ndarray | None = None,
        threshold: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """O-Net on one batch of 48 x 48 crops -> final boxes (N x 5, 1-based) and key points (N x 5 x 2);
        ``threshold``: O-Net's score threshold instead of the third of ``thresholds``."""
        if boxes.shape[0] == 0:
            return np.zeros((0, 5)), (np.zeros((0, 5, 2)) if self.onet.has_landmarks else None)
        fixed = fix_boxes(boxes[:, :4])
        out = self.onet.run(normalise(crop_patches(image, fixed, 48, integral)))
        prob, reg = out[0], out[1]
        score = prob[:, 1]
        keep = score > (self.thresholds[2] if threshold is None else threshold)
        kept, score, reg = fixed[keep], score[keep], reg[keep]
        points: np.ndarray | None = None
        if self.onet.has_landmarks:
            lm = out[2][keep]
            w = (kept[:, 2] - kept[:, 0] + 1)[:, None]
            h = (kept[:, 3] - kept[:, 1] + 1)[:, None]
            px = w * lm[:, :5] + kept[:, 0:1] - 1
            py = h * lm[:, 5:] + kept[:, 1:2] - 1
            points = np.stack([px, py], axis=2)
        final = regress(kept, reg, plus_one=True)
        order = nms(final, score, 0.7, "Min")
        final, score = final[order], score[order]
        if points is not None:
            points = points[order]
        return np.column_stack([final, score]), points

    def _final(self, boxes: np.ndarray, points: np.ndarray | None) -> list[Detection]:
        """O-Net's output as detections; with ``keypoint_box_margin_px`` each box frames its key points.

        Why: the bead box is where the stripe runs around its key points, and for a flat bead (160 x 25 px)
        O-Net's landmarks place it better than its box regression from a 160-px square crop does. Boxes of
        one bead then overlap and are merged (``KEYPOINT_BOX_NMS``); O-Net's own box stays on the detection
        (``regressed_box_px``) for a caller that wants its wider reach.
        """
        if self.keypoint_box_margin_px is None or points is None or points.shape[0] == 0:
            return _detections(boxes, points)
        framed, keep = self._framed(boxes, points)
        return [
            replace(det, regressed_box_px=_box_0based(boxes[k]))
            for k, det in zip(keep, _detections(framed, points, keep), strict=True)
        ]

    def _framed(
        self, boxes: np.ndarray, points: np.ndarray, merge: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Boxes framing their key points (1-based, with the scores; O-Net's own without a margin) and the
        rows kept (``merge``: one per bead, ``KEYPOINT_BOX_NMS``), highest score first."""
        if self.keypoint_box_margin_px is None:
            framed = np.array(boxes[:, :5], dtype=np.float64)
        else:
            margin = self.keypoint_box_margin_px
            hull = np.column_stack([points.min(axis=1) - margin, points.max(axis=1) + margin]) + 1.0
            framed = np.column_stack([hull, boxes[:, 4]])
        if not merge:
            return framed, np.arange(len(framed))
        if self.keypoint_box_margin_px is None:
            return framed, np.argsort(-framed[:, 4], kind="stable")
        return framed, nms(framed, framed[:, 4], KEYPOINT_BOX_NMS, "Min")  # highest score first

    def detect(self, image_u8: np.ndarray) -> list[Detection]:
        """Detections in 0-based pixels, highest score first."""
        return self._detect(self.prepare(image_u8), True)

    def detect_in(
        self,
        image_u8: np.ndarray,
        region_px: tuple[float, float, float, float],
        window_px: tuple[float, float] | None = None,
    ) -> list[Detection]:
        """Detections whose P-Net windows can touch ``region_px`` (x1, y1, x2, y2, 0-based, inclusive).

        For a search already narrowed down, e.g. where a box seen by the other camera of a stereo pair can
        appear (pipeline.py). The whole cascade runs as in :meth:`detect`, on the same pyramid, with P-Net
        restricted to the region (to the laser stripe inside it with ``stripe_band``; the whole region when
        no stripe is found there) and, with ``window_px`` (smallest, largest side), to the pyramid levels
        whose window could frame a bead of the size the other camera saw.
        """
        image = self.prepare(image_u8)
        height, width = image.shape[:2]
        x1, y1 = max(0, math.floor(region_px[0])), max(0, math.floor(region_px[1]))
        x2, y2 = min(width - 1, math.ceil(region_px[2])), min(height - 1, math.ceil(region_px[3]))
        if x2 < x1 or y2 < y1:
            return []
        band = StripeBand(row0=y1, row1=y2, col0=x1, col1=x2, threshold_grey=0.0, groups_used=0)
        if self.stripe_band and y2 > y1:
            local = find_stripe_band(_grey(image)[y1 : y2 + 1, x1 : x2 + 1], self.band_settings)
            if local is not None:
                band = replace(
                    local,
                    row0=local.row0 + y1,
                    row1=local.row1 + y1,
                    col0=local.col0 + x1,
                    col1=local.col1 + x1,
                    blocks=None if local.blocks is None else local.blocks + np.array([x1, x1, y1, y1]),
                )
        return self._detect(image, band, window_px)

    def detect_near(
        self, image_u8: np.ndarray, region_px: tuple[float, float, float, float], side_px: float
    ) -> list[Detection]:
        """R-Net and O-Net only, on a few squares of side ``side_px`` around the stripe in ``region_px``.

        Why: in a stereo pair the other camera has already framed the bead, so its size is known and the
        epipolar band (``region_px``, 0-based, inclusive) crosses the stripe where the bead is; P-Net's scan
        of the band's pyramid levels is then not needed (pipeline.py's ``stereo_near`` tries this first and
        falls back to :meth:`detect_in`). The squares sit at the centre of the stripe's span inside the
        region and NEAR_SHIFT sides off it in each direction; R-Net regresses them onto the bead as it does
        P-Net's boxes. The crops are cut from the image part the boxes cover (no whole-image integral). Not
        MTCNN as published: [] when no stripe is found in the region, or nothing passes R-Net and O-Net.
        """
        image = self.prepare(image_u8)
        height, width = image.shape[:2]
        x1, y1 = max(0, math.floor(region_px[0])), max(0, math.floor(region_px[1]))
        x2, y2 = min(width - 1, math.ceil(region_px[2])), min(height - 1, math.ceil(region_px[3]))
        if x2 <= x1 or y2 <= y1 or not side_px >= PNET_CELL_PX:
            return []
        band = find_stripe_band(
            np.ascontiguousarray(_grey(image)[y1 : y2 + 1, x1 : x2 + 1]), self.band_settings
        )
        if band is None:
            return []
        cx = x1 + 0.5 * (band.col0 + band.col1) + 1.0  # MATLAB 1-based, as the stages compute
        cy = y1 + 0.5 * (band.row0 + band.row1) + 1.0
        step = NEAR_SHIFT * side_px
        shifts = np.array([[0.0, 0.0], [step, 0.0], [-step, 0.0], [0.0, step], [0.0, -step]])
        first = np.column_stack([cx + shifts[:, 0], cy + shifts[:, 1]]) - 0.5 * side_px
        boxes = np.column_stack([first, first + side_px - 1.0, np.ones(len(shifts))])
        boxes[:, :4] = fix_boxes(boxes[:, :4])
        window, offset, integral = local_part(image, boxes)
        boxes = self.stage2(window, boxes - offset, integral) + offset
        points: np.ndarray | None = None
        if boxes.shape[0] > 0:
            window, offset, integral = local_part(image, fix_boxes(boxes))
            boxes, points = self.stage3(window, boxes - offset, integral)
            boxes = boxes + offset
            if points is not None:
                points = points + offset[0, :2].reshape(1, 1, 2)
        return self.keypoints(image, boxes, points)

    def _detect(
        self, image: np.ndarray, band: StripeBand | bool | None, window_px: tuple[float, float] | None = None
    ) -> list[Detection]:
        integral = cv2.integral(image)  # shared: banded pyramid levels and the R-Net / O-Net crops
        candidates = self._stage2_capped(image, self.stage1(image, band, integral, window_px), integral)
        boxes, points = self.stage3(image, candidates, integral)
        # nothing framed: smaller and wider windows, along the stripe (a frame without one, black or flat,
        # has no bead for them to find, and would pay 75 ms for the whole image's scan)
        stripe_seen = self.last_band is not None or not self.stripe_band
        if boxes.shape[0] == 0 and self.has_second_pass and stripe_seen:
            found = self._stage2_capped(
                image, self.stage1(image, self.last_band, integral, window_px, second=True), integral
            )
            boxes, points = self.stage3(image, found, integral)
            candidates = np.vstack([candidates, found])
        detections = self.keypoints(image, boxes, points, integral)
        if detections or self.stripe_rescue_threshold is None or not self.stripe_keypoints:
            return detections
        rescued = self._stripe_rescue(image, candidates, integral) if candidates.size else []
        if rescued or self.last_band is None:
            return rescued
        return self._bump_rescue(image, integral, window_px)

    def _stripe_rescue(
        self, image: np.ndarray, candidates: np.ndarray, integral: np.ndarray
    ) -> list[Detection]:
        """Where nothing passes O-Net: R-Net's boxes that O-Net scores down to ``stripe_rescue_threshold``,
        kept only where the stripe around them shows a bead's section.

        Why: O-Net scores small flat beads (2-4 mm wide, 0.3-0.7 mm high: 45-65 x 10-13 px) 0.02-0.21, under
        its threshold, and they were 12 of the 21 misses on ten sets. The stripe is evidence of its own: on
        those sets every box so rescued whose stripe showed a section framed a bead (9 of them, IoU
        0.8-0.98), and every box on a frame without a bead (7) or on the wrong part of one showed none.
        """
        boxes, points = self.stage3(image, candidates, integral, threshold=self.stripe_rescue_threshold)
        if points is None:
            return []
        return [
            det
            for det in self.keypoints(image, boxes, points, integral)
            if det.network_keypoints_px is not None
        ]

    def _bump_rescue(
        self, image: np.ndarray, integral: np.ndarray, window_px: tuple[float, float] | None = None
    ) -> list[Detection]:
        """Where even the rescue finds nothing: squares on the places the stripe leaves its line
        (stripe_bumps.py), regressed by R-Net whatever its score and judged as the rescue judges;
        ``window_px`` (smallest, largest side) keeps the squares of a bead of a known size, as in detect_in.

        Why: the beads the networks miss most are tiny (0.7-3.3 mm wide, 0.2-0.7 mm high): no P-Net window
        frames them, yet O-Net scores a square on one 0.6-0.98. On twenty-two evaluation sets this found 14
        of the 39 beads missed, with no false detection. Only images where nothing else is found pay (about
        a quarter: frames without a bead), about 1.2 ms each: +0.04 ms at the median, +0.3 ms on average.
        """
        assert self.last_band is not None
        squares = bump_squares(stripe_bumps(_grey(image), self.last_band))
        if window_px is not None:
            side = squares[:, 2] - squares[:, 0] + 1.0
            squares = squares[(side >= window_px[0]) & (side <= window_px[1])]
        if not squares.size:
            return []
        squares[:, :4] = fix_boxes(squares[:, :4])
        regressed = self.stage2(image, squares, integral, threshold=0.0)[:MAX_BUMP_CANDIDATES]
        return self._stripe_rescue(image, regressed, integral)

    def keypoints(
        self,
        image: np.ndarray,
        boxes: np.ndarray,
        points: np.ndarray | None,
        integral: np.ndarray | None = None,
    ) -> list[Detection]:
        """O-Net's boxes (1-based, with scores) and key points as the detections :meth:`detect` returns,
        with their final key points: L-Net's passes over O-Net's points, then the boxes framed by them
        (``keypoint_box_margin_px``); with ``stripe_keypoints``, the stripe's points instead."""
        if not self.stripe_keypoints or points is None or points.shape[0] == 0:
            found = self._final(boxes, self.refine_keypoints(image, boxes, points, integral))
        else:
            found = self._stripe_first(image, boxes, points, integral)
        if self.keypoint_box_margin_px is None:
            return found
        return [det for det in found if _keypoints_inside(det, image.shape[1], image.shape[0])]

    def _stripe_first(
        self, image: np.ndarray, boxes: np.ndarray, points: np.ndarray, integral: np.ndarray | None
    ) -> list[Detection]:
        """The key points from the stripe, read from O-Net's; L-Net only where that reading is not whole.

        Why: L-Net's two passes over every detection cost about 1 ms an image; from O-Net's points the
        stripe reads 95 % of the detections whole (in the ROI, crown seen: ``StripeReading.complete``), with
        the key points L-Net's seeds give (medians within 0.05 px, eight evaluation sets). For the rest
        (mostly a box O-Net left short of a long dim flank, or of a tall black bead's crown) L-Net's points
        reach further: the stripe is read again from them, and where that is not whole either, once more
        in the wider ROI. Where no reading shows a section, L-Net's points stand, as without the stage.
        Boxes framing one bead's points are then merged as ``_final`` merges them, and the boxes whose
        stripe shows no section are judged (below).
        """
        framed, rows = self._framed(boxes, points)
        grey = _grey(image)
        networks = {int(k): points[k] for k in rows}  # each bead's networks' points: O-Net's, or L-Net's
        first = {k: self._read_stripe(grey, framed[k], networks[k]) for k in networks}
        found = {k: r.points_px for k, r in first.items() if r is not None and r.complete}
        again = np.array([k for k in networks if k not in found], dtype=np.intp)
        if again.size:
            seeds, seed_boxes = points[again], framed[again]
            readings = [first[int(k)] for k in again]
            if self.lnet is not None:
                refined = self.refine_keypoints(image, boxes[again], seeds, integral)
                assert refined is not None
                seeds = refined
                seed_boxes, _ = self._framed(boxes[again], seeds, merge=False)
                readings = [self._read_stripe(grey, b, p) for b, p in zip(seed_boxes, seeds, strict=True)]
            for j, k in enumerate(again.tolist()):
                networks[k] = seeds[j]
                reading = readings[j]
                if reading is None or not reading.complete:
                    # a box short of a tall bead's crown (black glue) or of a long flank: the ROI widened
                    reading = self._read_stripe(grey, seed_boxes[j], seeds[j], wider=True) or reading
                if reading is not None:
                    found[k] = reading.points_px
        kp = np.array([found.get(int(k), networks[int(k)]) for k in rows], dtype=np.float64)
        final, _ = self._framed(framed[rows], kp, merge=False)  # 1-based, O-Net's scores
        keep = nms(final, final[:, 4], KEYPOINT_BOX_NMS, "Min")  # highest score first
        # a box whose stripe shows no section, overlapping one whose stripe shows the bead, frames a part
        # of that bead's stripe again (ten sets: one such box, no true bead); one that overlaps none counts
        # only from O-Net's ``stripe_unread_min_score`` up: the stripe is evidence of its own (thirteen
        # sets: 9 of 18 such false detections scored under 0.8, and 1 of 33 such true beads, 0.69)
        read = _distinct_spans([i for i in keep if int(rows[i]) in found], kp)
        keep = np.array(
            [
                i
                for i in keep
                if i in read
                or (
                    int(rows[i]) not in found
                    and final[i, 4] >= self.stripe_unread_min_score
                    and not any(_overlap(final[i], final[j]) for j in read)
                )
            ],
            dtype=np.intp,
        )
        regressed = self.keypoint_box_margin_px is not None
        return [
            replace(
                det,
                regressed_box_px=_box_0based(boxes[k]) if regressed else None,
                network_keypoints_px=None if k not in found else networks[k].astype(np.float64),
            )
            for k, det in zip(rows[keep].tolist(), _detections(final, kp, keep), strict=True)
        ]

    def _read_stripe(
        self, grey: np.ndarray, box: np.ndarray, points: np.ndarray, wider: bool = False
    ) -> StripeReading | None:
        """The stripe around one detection (``box``: 1-based) read from ``points`` (stripe_keypoints.py);
        ``wider``: in the wider ROI of ``StripeKeypointSettings.wider``."""
        x1, y1, x2, y2 = (float(v) - 1.0 for v in box[:4])
        settings = STRIPE_WIDER if wider else STRIPE_SETTINGS
        return read_stripe(grey, (x1, y1, x2, y2), np.asarray(points, dtype=np.float64), settings)

    def refine_keypoints(
        self,
        image: np.ndarray,
        boxes: np.ndarray,
        points: np.ndarray | None,
        integral: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """O-Net's key points after the L-Net passes (unchanged without L-Net); see station.measure.lnet."""
        if self.lnet is None or points is None or points.shape[0] == 0:
            return points
        return self.lnet.refine(image, boxes, points, self.keypoint_passes, integral)


# cascade.json "measurement": what the measurement pipeline's cascade sets differently (measurement_cascade)
MEASUREMENT_KEYS = ("thresholds", "keypoint_passes", "min_size_px", "stripe_keypoints")


def measurement_cascade(model_dir: Path | str | None = None, **settings: Any) -> Cascade:
    """The cascade as the measurement pipeline runs it: one thread, and the settings of cascade.json's
    ``measurement`` object over the detector's (without one: no L-Net passes, the networks' key points).
    ``settings`` override both (a cell config's ``measure.params.cascade``).

    Why: the pipeline locates the toes and the apex from the stripe itself (toes.py) and needs the
    cascade's points only as a start. With L-Net's two passes (300 sections, seed 20261213) no ``ours``
    width or height MAE moved by more than 2 um, while the time per pair went from 19.2-19.7 to 21.8-22.3
    ms (the target is 20 ms). The lower R/O-Net thresholds that find more beads with L-Net made ``ours``
    measure one section fewer on each of two benches, at 0.4-0.7 ms more per pair. The paper's chain
    (``refined``) and the cascade alone do gain from L-Net (white width MAE 0.48 -> 0.33 mm):
    ``station bench accuracy --keypoint-passes`` shows it.
    """
    folder = Path(model_dir) if model_dir is not None else default_model_dir()
    overrides = read_settings(folder)["measurement"]
    if not isinstance(overrides, dict) or not set(overrides) <= set(MEASUREMENT_KEYS):
        raise StationError(
            f"{folder / SETTINGS_FILE}: field 'measurement' must be an object with some of "
            f"{', '.join(MEASUREMENT_KEYS)}, got {overrides!r}",
            code=ErrorCode.CONFIG,
            device="mtcnn",
        )
    options: dict[str, Any] = {
        "intra_op_threads": 1,
        "keypoint_passes": (),
        "stripe_keypoints": False,
        **overrides,
        **settings,
    }
    return Cascade(folder, **options)


def _onet_score(value: Any, name: str, nullable: bool = False) -> float | None:
    """A setting that is an O-Net score in [0, 1] (or null where ``nullable``), as a float."""
    if value is None and nullable:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= float(value) <= 1.0:
        expected = "null or an O-Net score in [0, 1]" if nullable else "an O-Net score in [0, 1]"
        raise InputError(f"{name} must be {expected}, got {value!r}")
    return float(value)


def _distinct_spans(order: list[int], points: np.ndarray) -> list[int]:
    """The detections (indices into ``points``, N x 5 x 2, highest score first) whose stripe-read bead spans
    share no more than BEAD_SPAN_OVERLAP_PX with a higher-scored one's.

    Why: B and C are where the stripe leaves the substrate for the bead, so two beads' spans are disjoint; a
    lower-scored box whose reading reaches into a found bead's span has read that bead's flank as the side
    of a bead of its own (nineteen evaluation sets: four such second detections, each beside a found bead).
    """
    if BEAD_SPAN_OVERLAP_PX is None:
        return order
    kept: list[int] = []
    for i in order:
        if not any(_span_overlap_px(points[j], points[i]) > BEAD_SPAN_OVERLAP_PX for j in kept):
            kept.append(i)
    return kept


def _span_overlap_px(first: np.ndarray, second: np.ndarray) -> float:
    """How far (px) the B-C spans of two key-point sets (A..E, 5 x 2) overlap along the first's D -> E."""
    d, e = first[3], first[4]
    axis = e - d
    length = float(np.hypot(axis[0], axis[1]))
    if not length > 0.0:
        return 0.0
    axis = axis / length
    a0, a1 = sorted(float((p - d) @ axis) for p in first[1:3])
    b0, b1 = sorted(float((p - d) @ axis) for p in second[1:3])
    return min(a1, b1) - max(a0, b0)


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two boxes (x1, y1, x2, y2, inclusive) share a pixel."""
    return bool(min(a[2], b[2]) >= max(a[0], b[0]) and min(a[3], b[3]) >= max(a[1], b[1]))


def _keypoints_inside(det: Detection, width: int, height: int) -> bool:
    """Whether every key point lies on the image (its pixels' area, 0-based).

    Why: a bead box frames its key points, which are where the stripe is seen. Points off the image frame
    no bead this image shows: on ten evaluation sets (4,838 detections) the four such detections were each a
    second box beside a found bead, reaching 96-142 px beyond the image's edge; no true bead had one.
    """
    if det.keypoints_px is None:
        return True
    x, y = det.keypoints_px[:, 0], det.keypoints_px[:, 1]
    return bool(x.min() >= -0.5 and y.min() >= -0.5 and x.max() <= width - 0.5 and y.max() <= height - 0.5)


def _box_0based(row: np.ndarray) -> tuple[float, float, float, float]:
    x1, y1, x2, y2 = (float(v) - 1.0 for v in row[:4])
    return (x1, y1, x2, y2)


def _detections(
    boxes: np.ndarray, points: np.ndarray | None, order: np.ndarray | None = None
) -> list[Detection]:
    """Final stage rows (1-based boxes, score) and key points -> 0-based detections, highest score first
    (``order``: these rows in this order, already by score)."""
    rows = np.argsort(-boxes[:, 4], kind="stable") if order is None else order
    return [
        Detection(
            box_px=_box_0based(boxes[k]),
            score=float(boxes[k, 4]),
            keypoints_px=None if points is None else points[k].astype(np.float64),
        )
        for k in rows
    ]
