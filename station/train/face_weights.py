"""Load the original MTCNN face weights (facenet-pytorch 2.6.0 ``.pt`` files) into our plain networks.

Only for the cross-check that our networks, export and cascade are MTCNN as published
(docs/mtcnn.md 1.3-1.4). The conv kernels are copied unchanged; the first FC layer of R-Net and O-Net
is re-flattened from the ports' (W, H, C) order to our plain (C, H, W) order.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch
from torch import nn

from station.errors import InputError
from station.train.nets import build

# First FC layer after the last conv: (name, channels, height, width) of the map it flattens.
_FIRST_FC = {"rnet": ("dense4.weight", 64, 3, 3), "onet": ("dense5.weight", 128, 3, 3)}


def facenet_weights_dir() -> Path:
    """Folder of facenet-pytorch's ``{pnet,rnet,onet}.pt``, located without importing the package.

    Importing facenet_pytorch would pull in torchvision; it is installed with ``--no-deps`` for tests.
    """
    spec = importlib.util.find_spec("facenet_pytorch")
    if spec is None or not spec.submodule_search_locations:
        raise InputError(
            "facenet-pytorch 2.6.0 is not installed (pip install --no-deps facenet-pytorch==2.6.0)"
        )
    return Path(next(iter(spec.submodule_search_locations))) / "data"


def reflatten_fc(weight: torch.Tensor, channels: int, height: int, width: int) -> torch.Tensor:
    """(out, W*H*C) weight in the transposed order -> (out, C*H*W) for a plain NCHW flatten."""
    out = weight.shape[0]
    return weight.reshape(out, width, height, channels).permute(0, 3, 2, 1).reshape(out, -1).contiguous()


def load_face_net(stage: str, weights_dir: Path | None = None) -> nn.Module:
    """A 3-channel network of ``stage`` carrying the original face weights (landmark head only on O-Net)."""
    folder = weights_dir if weights_dir is not None else facenet_weights_dir()
    state = torch.load(folder / f"{stage}.pt", weights_only=True)
    if stage in _FIRST_FC:
        name, c, h, w = _FIRST_FC[stage]
        state[name] = reflatten_fc(state[name], c, h, w)
    net = build(stage, in_channels=3, landmarks=stage == "onet")
    net.load_state_dict(state, strict=True)
    return net.eval()
