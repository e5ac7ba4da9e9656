"""Export trained networks to ONNX following DESIGN.md 6.

Input ``image`` (float32 NCHW, (x - 127.5) / 128); outputs ``prob``, ``bbox`` and, where the network
has the head, ``landmarks``. P-Net gets dynamic batch/height/width, R-Net and O-Net a dynamic batch.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import nn

OPSET = 17


class _Heads(nn.Module):
    """Drops the missing landmark output so the ONNX graph lists only real outputs."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        prob, bbox, lm = self.net(x)
        return (prob, bbox) if lm is None else (prob, bbox, lm)


def export_onnx(net: nn.Module, stage: str, path: Path) -> Path:
    """Write one stage's network to ``path`` (in eval mode, on the CPU)."""
    net = net.eval().cpu()
    size = int(getattr(net, "input_size_px", 12))
    channels = int(getattr(net, "in_channels", 1))
    wrapped = _Heads(net).eval()  # export restores the wrapper's mode recursively: keep it eval
    dummy = torch.zeros(1, channels, size, size)
    with torch.no_grad():
        outputs = wrapped(dummy)
    names = ["prob", "bbox", "landmarks"][: len(outputs)]
    if stage == "pnet":
        axes: dict[str, dict[int, str]] = {"image": {0: "n", 2: "h", 3: "w"}}
        axes.update({n: {0: "n", 2: "oh", 3: "ow"} for n in names})
        dummy = torch.zeros(1, channels, 24, 30)
    else:
        axes = {"image": {0: "n"}}
        axes.update({n: {0: "n"} for n in names})
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapped,
            (dummy,),
            str(path),
            input_names=["image"],
            output_names=names,
            dynamic_axes=axes,
            opset_version=OPSET,
            dynamo=False,
        )
    return path


def export_cascade(nets: dict[str, nn.Module], out_dir: Path) -> list[Path]:
    """Export ``{'pnet': ..., 'rnet': ..., 'onet': ...}`` into ``out_dir`` as the cascade's model folder."""
    return [export_onnx(nets[s], s, out_dir / f"{s}.onnx") for s in ("pnet", "rnet", "onet")]
