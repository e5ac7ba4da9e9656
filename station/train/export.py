"""Export trained networks to ONNX following DESIGN.md 6.

Input ``image`` (float32 NCHW, (x - 127.5) / 128); outputs ``prob``, ``bbox`` and, where the network
has the head, ``landmarks`` (L-Net, the optional key-point stage: ``landmarks`` only). P-Net gets dynamic
batch/height/width, R-Net, O-Net and L-Net a dynamic batch.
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
        out = self.net(x)
        if isinstance(out, torch.Tensor):  # L-Net: the landmark head only
            return (out,)
        prob, bbox, lm = out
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
    names = ["landmarks"] if len(outputs) == 1 else ["prob", "bbox", "landmarks"][: len(outputs)]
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


# A pre-pool PReLU slope in (-SNAP_SLOPE, 0) is stored as 0 (snap_pre_pool_prelu).
SNAP_SLOPE = 1e-3


def snap_pre_pool_prelu(model: bytes, tolerance: float = SNAP_SLOPE) -> tuple[bytes, int]:
    """The model with every negative PReLU slope above ``-tolerance`` that feeds a MaxPool set to 0, and the
    number of slopes changed.

    Why: the cascade's runtime pools before a PReLU whose slopes are all >= 0 (exact: a non-decreasing
    function commutes with max; station.measure.onnx_tuning), on a quarter of the values. SGD leaves the
    odd slope a hair under zero (one of R-Net's 28 conv1 slopes at -6.8e-5 in the 13 December training),
    and that one slope cost the rewrite and 1.2 ms per image. Such a slope changes a negative input x by
    under 1e-3 |x|, so it is stored as what it is: zero.
    """
    import onnx
    from onnx import numpy_helper

    graph = onnx.load_from_string(model)
    users: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.graph.node:
        for name in node.input:
            users.setdefault(name, []).append(node)
    inits = {t.name: t for t in graph.graph.initializer}
    changed = 0
    for node in graph.graph.node:
        if node.op_type != "PRelu" or node.input[1] not in inits:
            continue
        if not any(u.op_type == "MaxPool" for u in users.get(node.output[0], [])):
            continue
        tensor = inits[node.input[1]]
        slopes = numpy_helper.to_array(tensor).copy()
        snap = (slopes < 0) & (slopes > -tolerance)
        if snap.any() and not (slopes[~snap] < 0).any():  # only where it makes every slope >= 0
            slopes[snap] = 0
            tensor.CopyFrom(numpy_helper.from_array(slopes, tensor.name))
            changed += int(snap.sum())
    return (graph.SerializeToString() if changed else model), changed
