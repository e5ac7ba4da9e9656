"""Training samples for L-Net, the key-point stage after O-Net (MTCNNv2's det4, docs/mtcnn.md 2 item 11).

One sample is five square patches, one around each key point A..E, stacked as channels and resized to
L-Net's input size with the cascade's own crop (``crop_patches``). The patch side is a share of the bead's
squared box side (as at run time, where it is a share of O-Net's box side); the patch centres are the truth
moved by a random offset, a mix of uniform (to bring back O-Net's far misses) and small Gaussian ones (the
last pass). Targets are the true points as fractions of each patch (``keypoint_targets``). Numpy + OpenCV.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from station.measure.mtcnn_boxes import crop_patches, keypoint_patch_boxes, keypoint_targets
from station.train.samples import Truth, squared_truth_box

LNET_SIZE_PX = 48
# patch side / bead box side, log-uniform over the range the run-time passes use (cascade.json
# keypoint_passes: a first pass about the whole box, which brings back O-Net's far misses, down to a fifth)
SIDE_SHARE = (0.15, 1.0)
BOX_SIDE_JITTER = (0.9, 1.12)  # O-Net's box side against the squared truth box's
UNIFORM_REACH = 0.32  # uniform offsets up to this share of the patch side per axis
GAUSS_SIGMA = 0.07  # small offsets: this share of the patch side


def lnet_sampling() -> dict[str, object]:
    """The patch recipe's constants, for the training cache key and the provenance."""
    return {
        "size_px": LNET_SIZE_PX,
        "side_share": list(SIDE_SHARE),
        "box_side_jitter": list(BOX_SIDE_JITTER),
        "uniform_reach": UNIFORM_REACH,
        "gauss_sigma": GAUSS_SIGMA,
    }


@dataclass
class KeypointSamples:
    """Stacked patches N x 5 x S x S (uint8) and targets N x 10 (x of each patch, then y; patch fractions)."""

    patches: np.ndarray
    targets: np.ndarray

    def __len__(self) -> int:
        return int(self.targets.shape[0])

    def subset(self, index: np.ndarray) -> KeypointSamples:
        return KeypointSamples(self.patches[index], self.targets[index])

    def save(self, path: str) -> None:
        np.savez(path, patches=self.patches, targets=self.targets)


def sample_image(
    image: np.ndarray, truth: Truth, count: int, rng: np.random.Generator, size_px: int = LNET_SIZE_PX
) -> KeypointSamples | None:
    """``count`` samples of one image's bead; None without a bead or with a non-finite truth."""
    if truth.box_px is None or truth.keypoints_px is None:
        return None
    kp = np.asarray(truth.keypoints_px, np.float64)
    if not (np.all(np.isfinite(kp)) and np.all(np.isfinite(truth.box_px))):
        return None
    sq = squared_truth_box(truth.box_px)
    bead_side = float(sq[2] - sq[0] + 1)
    log_share = rng.uniform(np.log(SIDE_SHARE[0]), np.log(SIDE_SHARE[1]), size=count)
    share = np.exp(log_share) * rng.uniform(*BOX_SIDE_JITTER, size=count)
    sides = np.maximum(12.0, np.rint(share * bead_side))
    uniform = rng.uniform(-UNIFORM_REACH, UNIFORM_REACH, size=(count, 5, 2))
    gauss = np.clip(rng.normal(0.0, GAUSS_SIGMA, size=(count, 5, 2)), -0.4, 0.4)
    pick = rng.random(count) < 0.5
    offsets = np.where(pick[:, None, None], uniform, gauss) * sides[:, None, None]
    centres = kp[None] + offsets
    boxes = keypoint_patch_boxes(centres, sides)
    patches = crop_patches(image, boxes, size_px)[..., 0]
    stacked = np.clip(np.rint(patches), 0, 255).astype(np.uint8).reshape(count, 5, size_px, size_px)
    return KeypointSamples(stacked, keypoint_targets(boxes, np.broadcast_to(kp, (count, 5, 2))))


def keypoint_samples(
    items: Iterable[tuple[np.ndarray, Truth]], per_bead: int, seed: int, tick: object = None
) -> KeypointSamples:
    """``per_bead`` samples from every bead of ``items`` (images already flipped at random upstream)."""
    rng = np.random.default_rng(seed)
    patches: list[np.ndarray] = []
    targets: list[np.ndarray] = []
    for image, truth in items:
        got = sample_image(image, truth, per_bead, rng)
        if got is not None:
            patches.append(got.patches)
            targets.append(got.targets)
        if callable(tick):
            tick()
    if not patches:
        return KeypointSamples(
            np.zeros((0, 5, LNET_SIZE_PX, LNET_SIZE_PX), np.uint8), np.zeros((0, 10), np.float32)
        )
    return KeypointSamples(np.concatenate(patches), np.concatenate(targets))
