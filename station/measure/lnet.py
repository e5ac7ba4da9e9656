"""L-Net, the optional key-point stage after O-Net (ours, after MTCNNv2's det4; docs/mtcnn-training.md).

Why: O-Net reads a bead through a 48 x 48 square of its whole box, so a 220-px bead's toe is placed from
pixels 4.6 source pixels wide, and O-Net's key-point error grows with the bead (about one O-Net pixel).
L-Net reads five square patches, one around each of O-Net's points, each a share of the box side
(``keypoint_passes`` in cascade.json, e.g. 0.5 then 0.25: a first pass that brings back far misses, a
second at close to source resolution), and moves each point to where it sees it. The patches are the
cascade's own zero-padded crops, stacked as channels. Runs only where the model folder has ``lnet.onnx``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnxruntime as ort

from station.errors import ErrorCode, StationError
from station.measure.mtcnn_boxes import (
    crop_patches,
    decode_keypoint_patches,
    keypoint_patch_boxes,
    local_part,
    normalise,
)

LNET_FILE = "lnet.onnx"
KEYPOINTS = 5


class KeypointNet:
    """The L-Net session (built once) and its passes over O-Net's key points."""

    def __init__(self, session: ort.InferenceSession, path: Path, image_channels: int) -> None:
        self.session = session
        inputs = session.get_inputs()
        outputs = [o.name for o in session.get_outputs()]
        if len(inputs) != 1 or inputs[0].name != "image" or outputs != ["landmarks"]:
            raise StationError(
                f"{path}: L-Net must have one input 'image' and one output 'landmarks', got "
                f"{[i.name for i in inputs]} -> {outputs}",
                code=ErrorCode.CONFIG,
                device="mtcnn",
            )
        shape = inputs[0].shape
        if not (len(shape) == 4 and all(isinstance(d, int) for d in shape[1:]) and shape[2] == shape[3]):
            raise StationError(
                f"{path}: L-Net input must be N x C x S x S with fixed C and S, got {shape}",
                code=ErrorCode.CONFIG,
                device="mtcnn",
            )
        self.size_px = int(shape[2])
        if int(shape[1]) != KEYPOINTS * image_channels:
            raise StationError(
                f"{path}: L-Net takes {inputs[0].shape[1]} channels, expected {KEYPOINTS} patches x "
                f"{image_channels} image channels",
                code=ErrorCode.CONFIG,
                device="mtcnn",
            )

    def refine(
        self,
        image: np.ndarray,
        boxes: np.ndarray,
        points_px: np.ndarray,
        shares: Sequence[float],
        integral: np.ndarray | None = None,
    ) -> np.ndarray:
        """O-Net's points (N x 5 x 2, 0-based) after one L-Net pass per share of the box side.

        ``boxes``: O-Net's final boxes (N x >= 4, MATLAB 1-based), whose longer side sets the patch side.
        ``integral``: the whole image's (``cv2.integral``); without it each pass crops from the image part
        its patches cover (the same pixels, without a whole-image integral).
        """
        n = points_px.shape[0]
        if n == 0 or not shares:
            return points_px
        box_side = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) + 1.0
        points = np.asarray(points_px, np.float64)
        size = self.size_px
        for share in shares:
            patch_boxes = keypoint_patch_boxes(points, share * box_side)
            if integral is None:
                part, offset, part_integral = local_part(image, patch_boxes)
                raw = crop_patches(part, patch_boxes - offset[:, :4], size, part_integral)
            else:
                raw = crop_patches(image, patch_boxes, size, integral)
            crops = normalise(raw)  # (N*5) x C x S x S
            batch = np.ascontiguousarray(crops.reshape(n, -1, size, size))
            (offsets,) = self.session.run(["landmarks"], {"image": batch})
            points = decode_keypoint_patches(patch_boxes, np.asarray(offsets, np.float64))
        return points
