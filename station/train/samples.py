"""Training patches for one cascade stage, cut from rendered stripe images (docs/mtcnn.md 3.2-3.3).

Sample types by IoU with the *squared* ground-truth box (the cascade squares every candidate, so a wide
flat bead must be compared square to square): negatives < 0.3, positives > 0.65, part 0.4-0.65, landmark
samples (jittered squares with IoU > 0.65 and all five points inside the crop). Box targets point at the
tight ground-truth box; landmark targets are normalised by the crop side. Crops are MATLAB boxes
(1-based, inclusive) cut with the cascade's own ``crop_patches`` so training and inference see the same
pixels. Numpy + OpenCV only: no torch here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from station.measure.mtcnn_boxes import crop_patches, square_boxes

LABEL_NEG = 0
LABEL_POS = 1
LABEL_PART = -1
LABEL_LANDMARK = -2
KINDS = {"neg": LABEL_NEG, "pos": LABEL_POS, "part": LABEL_PART, "landmark": LABEL_LANDMARK}
# The paper's total ratio negative : positive : part : landmark.
DEFAULT_RATIO = {"neg": 3.0, "pos": 1.0, "part": 1.0, "landmark": 2.0}
NEG_IOU = 0.3
PART_IOU = 0.4
POS_IOU = 0.65
# Horizontal flip: A stays, B <-> C, D <-> E.
FLIP_ORDER = (0, 2, 1, 4, 3)


@dataclass(frozen=True)
class Truth:
    """One image's bead in 0-based pixels: tight box (x1, y1, x2, y2) and key points A..E, or no bead."""

    box_px: np.ndarray | None
    keypoints_px: np.ndarray | None

    @staticmethod
    def from_json(doc: dict[str, object], side: str) -> Truth:
        if not doc.get("bead_present", True):
            return Truth(None, None)
        box = np.asarray(doc[f"bbox_{side}_px"], dtype=np.float64).reshape(4)
        kp = np.asarray(doc[f"keypoints_{side}_px"], dtype=np.float64).reshape(5, 2)
        return Truth(box, kp)


@dataclass
class SampleSet:
    """Patches (N x S x S uint8) with labels and targets (bbox N x 4, landmarks N x 10: x1..x5, y1..y5)."""

    patches: np.ndarray
    labels: np.ndarray
    bbox: np.ndarray
    landmarks: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)

    @staticmethod
    def empty(size_px: int) -> SampleSet:
        return SampleSet(
            np.zeros((0, size_px, size_px), np.uint8),
            np.zeros(0, np.int8),
            np.zeros((0, 4), np.float32),
            np.zeros((0, 10), np.float32),
        )

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    @staticmethod
    def concat(parts: Sequence[SampleSet], size_px: int) -> SampleSet:
        if not parts:
            return SampleSet.empty(size_px)
        out = SampleSet(
            np.concatenate([p.patches for p in parts]),
            np.concatenate([p.labels for p in parts]),
            np.concatenate([p.bbox for p in parts]),
            np.concatenate([p.landmarks for p in parts]),
        )
        out.counts = {k: int(np.sum(out.labels == v)) for k, v in KINDS.items()}
        return out

    def subset(self, index: np.ndarray) -> SampleSet:
        out = SampleSet(self.patches[index], self.labels[index], self.bbox[index], self.landmarks[index])
        out.counts = {k: int(np.sum(out.labels == v)) for k, v in KINDS.items()}
        return out

    def save(self, path: str) -> None:
        np.savez(path, patches=self.patches, labels=self.labels, bbox=self.bbox, landmarks=self.landmarks)

    @staticmethod
    def load(path: str) -> SampleSet:
        with np.load(path) as z:
            out = SampleSet(z["patches"], z["labels"], z["bbox"], z["landmarks"])
        out.counts = {k: int(np.sum(out.labels == v)) for k, v in KINDS.items()}
        return out


def flip_horizontal(image: np.ndarray, truth: Truth) -> tuple[np.ndarray, Truth]:
    """Mirror the image exactly (x -> W - 1 - x) and the truth with it, swapping B <-> C and D <-> E."""
    width = image.shape[1]
    flipped = np.ascontiguousarray(image[:, ::-1])
    if truth.box_px is None or truth.keypoints_px is None:
        return flipped, truth
    x1, y1, x2, y2 = truth.box_px
    box = np.array([width - 1 - x2, y1, width - 1 - x1, y2])
    kp = truth.keypoints_px[list(FLIP_ORDER)].copy()
    kp[:, 0] = width - 1 - kp[:, 0]
    return flipped, Truth(box, kp)


def iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one box with many (same corner convention, +1 areas as the cascade's NMS)."""
    xx1 = np.maximum(box[0], boxes[:, 0])
    yy1 = np.maximum(box[1], boxes[:, 1])
    xx2 = np.minimum(box[2], boxes[:, 2])
    yy2 = np.minimum(box[3], boxes[:, 3])
    inter = np.maximum(0.0, xx2 - xx1 + 1) * np.maximum(0.0, yy2 - yy1 + 1)
    a = (box[2] - box[0] + 1) * (box[3] - box[1] + 1)
    b = (boxes[:, 2] - boxes[:, 0] + 1) * (boxes[:, 3] - boxes[:, 1] + 1)
    return np.asarray(inter / (a + b - inter))


def squared_truth_box(box_px: np.ndarray) -> np.ndarray:
    """The ground-truth box squared by the cascade's rerec (0-based)."""
    return np.asarray(square_boxes(box_px[None, :].astype(np.float64))[0])


def squares_matlab(cx: np.ndarray, cy: np.ndarray, side: np.ndarray) -> np.ndarray:
    """Integer square MATLAB boxes (1-based, inclusive) of the given centres (0-based px) and sides."""
    side_i = np.maximum(np.round(side), 1.0)
    c0 = np.round(cx - (side_i - 1) / 2.0)
    r0 = np.round(cy - (side_i - 1) / 2.0)
    return np.column_stack([c0 + 1, r0 + 1, c0 + side_i, r0 + side_i])


def targets(boxes_matlab: np.ndarray, truth: Truth) -> tuple[np.ndarray, np.ndarray]:
    """Box offsets and normalised landmarks of crops relative to the truth, matching the cascade's decode.

    With c0 = x1 - 1 (the crop's first 0-based column) and w = x2 - x1 + 1: the cascade's bbreg gives
    x1' = c0 + dx1 * w and x2' = (x2 - 1) + dx2 * w, and landmarks px = c0 + w * p.
    """
    n = boxes_matlab.shape[0]
    if truth.box_px is None or truth.keypoints_px is None:
        return np.zeros((n, 4), np.float32), np.zeros((n, 10), np.float32)
    c0 = boxes_matlab[:, 0] - 1
    r0 = boxes_matlab[:, 1] - 1
    c1 = boxes_matlab[:, 2] - 1
    r1 = boxes_matlab[:, 3] - 1
    w = boxes_matlab[:, 2] - boxes_matlab[:, 0] + 1
    h = boxes_matlab[:, 3] - boxes_matlab[:, 1] + 1
    gx1, gy1, gx2, gy2 = truth.box_px
    bbox = np.column_stack([(gx1 - c0) / w, (gy1 - r0) / h, (gx2 - c1) / w, (gy2 - r1) / h])
    kp = truth.keypoints_px
    lm = np.column_stack(
        [(kp[None, :, 0] - c0[:, None]) / w[:, None], (kp[None, :, 1] - r0[:, None]) / h[:, None]]
    )
    return bbox.astype(np.float32), lm.astype(np.float32)


def label_by_iou(boxes_matlab: np.ndarray, truth: Truth) -> np.ndarray:
    """Sample kind per box: LABEL_NEG/POS/PART, or 99 inside the deliberate 0.3-0.4 gap."""
    if truth.box_px is None:
        return np.full(boxes_matlab.shape[0], LABEL_NEG, np.int8)
    overlap = iou(squared_truth_box(truth.box_px), boxes_matlab - 1.0)
    labels = np.full(boxes_matlab.shape[0], 99, np.int8)
    labels[overlap < NEG_IOU] = LABEL_NEG
    labels[(overlap >= PART_IOU) & (overlap <= POS_IOU)] = LABEL_PART
    labels[overlap > POS_IOU] = LABEL_POS
    return labels


def landmarks_inside(boxes_matlab: np.ndarray, truth: Truth, reach: float = 0.0) -> np.ndarray:
    """True where all five key points fall inside the crop, or at most ``reach`` crop sides beyond it.

    ``reach`` > 0 keeps crops that cut a toe off as landmark samples. A bead's toes are the ends of its
    box, so every crop narrower than the bead (R-Net's squares of wide, flat beads are) loses them; an O-Net
    that never saw such a crop put both toes 20-30 px inside the bead on all of the misses of a tuning set.
    """
    if truth.keypoints_px is None:
        return np.zeros(boxes_matlab.shape[0], bool)
    _, lm = targets(boxes_matlab, truth)
    return np.all((lm > -reach) & (lm < 1.0 + reach), axis=1)


def random_candidates(
    image: np.ndarray, truth: Truth, rng: np.random.Generator, count: int, min_side_px: float
) -> np.ndarray:
    """Candidate squares for one image: jittered around the bead, random, and centred on bright stripe pixels.

    Random and stripe-centred squares give the negatives (including the hard ones: stripe on bare
    substrate); jittered ones give positives, part and landmark samples.
    """
    height, width = image.shape[:2]
    parts: list[np.ndarray] = []
    n_each = max(count // 3, 1)
    max_side = max(min(height, width) / 2.0, min_side_px + 1)
    side = rng.uniform(min_side_px, max_side, n_each)
    parts.append(squares_matlab(rng.uniform(0, width, n_each), rng.uniform(0, height, n_each), side))
    bright = np.argwhere(image >= max(np.percentile(image, 99.5), 1))
    ref_side = max_side / 2
    if truth.box_px is not None:
        sq = squared_truth_box(truth.box_px)
        ref_side = float(sq[2] - sq[0] + 1)
        cx, cy = (sq[0] + sq[2]) / 2.0, (sq[1] + sq[3]) / 2.0
        js = rng.uniform(0.8, 1.25, n_each) * ref_side
        jx = cx + rng.uniform(-0.2, 0.2, n_each) * ref_side
        jy = cy + rng.uniform(-0.2, 0.2, n_each) * ref_side
        parts.append(squares_matlab(jx, jy, js))
        # "near" negatives: similar size, shifted by up to one box side
        ns = rng.uniform(0.6, 1.4, n_each // 2 + 1) * ref_side
        nx = cx + rng.uniform(-1.0, 1.0, ns.size) * ref_side
        ny = cy + rng.uniform(-1.0, 1.0, ns.size) * ref_side
        parts.append(squares_matlab(nx, ny, ns))
    if bright.shape[0]:
        pick = bright[rng.integers(0, bright.shape[0], n_each)]
        bs = np.clip(rng.uniform(0.4, 1.6, n_each) * ref_side, min_side_px, max_side)
        parts.append(squares_matlab(pick[:, 1].astype(float), pick[:, 0].astype(float), bs))
    boxes = np.concatenate(parts)
    return boxes[(boxes[:, 2] - boxes[:, 0] + 1) >= min_side_px]


def select(
    boxes_matlab: np.ndarray,
    truth: Truth,
    quota: dict[str, int],
    rng: np.random.Generator,
    landmark_reach: float = 0.0,
) -> dict[str, np.ndarray]:
    """Up to ``quota[kind]`` candidates of each kind (landmark: positives with all five points inside the
    crop or within ``landmark_reach`` crop sides of it, :func:`landmarks_inside`)."""
    labels = label_by_iou(boxes_matlab, truth)
    pools = {
        "neg": boxes_matlab[labels == LABEL_NEG],
        "pos": boxes_matlab[labels == LABEL_POS],
        "part": boxes_matlab[labels == LABEL_PART],
    }
    positives = boxes_matlab[labels == LABEL_POS]
    pools["landmark"] = positives[landmarks_inside(positives, truth, landmark_reach)]
    chosen: dict[str, np.ndarray] = {}
    for kind, pool in pools.items():
        n = min(int(quota.get(kind, 0)), pool.shape[0])
        chosen[kind] = pool[rng.choice(pool.shape[0], n, replace=False)] if n else np.zeros((0, 4))
    return chosen


def cut(image: np.ndarray, chosen: dict[str, np.ndarray], truth: Truth, size_px: int) -> SampleSet:
    """Crop the chosen boxes (the cascade's crop) and attach labels and targets."""
    parts: list[SampleSet] = []
    for kind, boxes in chosen.items():
        if boxes.shape[0] == 0:
            continue
        patches = crop_patches(image, boxes, size_px)[..., 0]
        bbox, lm = targets(boxes, truth)
        if kind == "neg":
            bbox[:] = 0.0
        if kind != "landmark":
            lm[:] = 0.0
        else:
            bbox[:] = 0.0
        parts.append(
            SampleSet(
                np.clip(np.rint(patches), 0, 255).astype(np.uint8),
                np.full(boxes.shape[0], KINDS[kind], np.int8),
                bbox,
                lm,
            )
        )
    return SampleSet.concat(parts, size_px)


def quotas(total: int, images: int, ratio: dict[str, float] | None = None) -> dict[str, int]:
    """Per-image quota of each kind so that ``images`` images give about ``total`` patches in the ratio."""
    r = ratio or DEFAULT_RATIO
    s = sum(r.values())
    return {k: max(1, int(np.ceil(total * v / s / max(images, 1)))) for k, v in r.items()}
