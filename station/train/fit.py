"""Train one cascade stage with the paper's multi-task loss (docs/mtcnn.md 3.1-3.2).

Loss = a_cls * CE (positives and negatives, top 70 % hardest only: online hard sample mining)
     + a_box * squared L2 over the 4 offsets (positives and part samples)
     + a_lm  * squared L2 over the 10 landmark values (landmark samples).
Task weights 1 / 0.5 / 0.5 for P-Net and R-Net, 1 / 0.5 / 1 for O-Net. SGD with momentum 0.9, batch 64,
base learning rate 0.001 (the paper), step schedule x0.1 at fixed fractions of the epochs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from station.train.samples import LABEL_LANDMARK, LABEL_NEG, LABEL_PART, LABEL_POS, SampleSet

TASK_WEIGHTS = {"pnet": (1.0, 0.5, 0.5), "rnet": (1.0, 0.5, 0.5), "onet": (1.0, 0.5, 1.0)}
OHEM_KEEP = 0.7


@dataclass(frozen=True)
class FitConfig:
    epochs: int = 10
    batch_size: int = 64
    lr: float = 0.001
    momentum: float = 0.9
    weight_decay: float = 5e-4
    lr_steps: tuple[float, ...] = (0.6, 0.85)  # fractions of the epochs where lr drops x0.1
    ohem_keep: float = OHEM_KEEP
    seed: int = 0


@dataclass
class EpochStats:
    epoch: int
    lr: float
    train_loss: float
    val_cls_acc: float
    val_recall: float
    val_box_mse: float
    val_lm_mse: float
    seconds: float


@dataclass
class FitResult:
    history: list[EpochStats] = field(default_factory=list)

    def last(self) -> dict[str, Any]:
        return vars(self.history[-1]) if self.history else {}


def to_tensor(patches: np.ndarray) -> torch.Tensor:
    """uint8 N x S x S -> float32 N x 1 x S x S normalised like the cascade ((x - 127.5) / 128).

    Channels-last: with the net in that format too, training runs 15-25 % faster on CPU (mkldnn).
    """
    x = torch.from_numpy(patches.astype(np.float32))
    return ((x - 127.5) * 0.0078125).unsqueeze(1).contiguous(memory_format=torch.channels_last)


def multitask_loss(
    prob: torch.Tensor,
    bbox: torch.Tensor,
    landmarks: torch.Tensor | None,
    labels: torch.Tensor,
    bbox_t: torch.Tensor,
    lm_t: torch.Tensor,
    weights: tuple[float, float, float],
    ohem_keep: float = OHEM_KEEP,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The paper's loss for one batch; P-Net maps (N x C x 1 x 1) are flattened to N x C first."""
    prob, bbox = prob.flatten(1), bbox.flatten(1)
    cls_mask = (labels == LABEL_POS) | (labels == LABEL_NEG)
    box_mask = (labels == LABEL_POS) | (labels == LABEL_PART)
    lm_mask = labels == LABEL_LANDMARK
    zero = prob.sum() * 0.0
    cls_loss = zero
    if bool(cls_mask.any()):
        target = (labels[cls_mask] == LABEL_POS).long()
        per = -torch.log(prob[cls_mask].gather(1, target[:, None]).squeeze(1).clamp_min(1e-10))
        k = max(1, math.ceil(per.numel() * ohem_keep))
        cls_loss = torch.topk(per, k).values.mean()
    box_loss = ((bbox[box_mask] - bbox_t[box_mask]) ** 2).sum(1).mean() if bool(box_mask.any()) else zero
    lm_loss = zero
    if landmarks is not None and bool(lm_mask.any()):
        lm_loss = ((landmarks.flatten(1)[lm_mask] - lm_t[lm_mask]) ** 2).sum(1).mean()
    a_cls, a_box, a_lm = weights
    total = a_cls * cls_loss + a_box * box_loss + a_lm * lm_loss
    parts = {"cls": float(cls_loss.detach()), "box": float(box_loss.detach()), "lm": float(lm_loss.detach())}
    return total, parts


def split(data: SampleSet, val_fraction: float, seed: int) -> tuple[SampleSet, SampleSet]:
    """Shuffled train/validation split (90/10 by default in the pipeline)."""
    order = np.random.default_rng(seed).permutation(len(data))
    n_val = round(len(data) * val_fraction)
    return data.subset(order[n_val:]), data.subset(order[:n_val])


@torch.no_grad()
def evaluate(net: nn.Module, data: SampleSet, batch_size: int = 512) -> dict[str, float]:
    """Validation figures: classification accuracy and recall (pos/neg), box and landmark MSE."""
    net.eval()
    correct = total = tp = npos = 0
    box_err: list[float] = []
    lm_err: list[float] = []
    for start in range(0, len(data), batch_size):
        sl = slice(start, start + batch_size)
        prob, bbox, lm = net(to_tensor(data.patches[sl]))
        labels = data.labels[sl]
        p1 = prob.flatten(1)[:, 1].numpy()
        cls = (labels == LABEL_POS) | (labels == LABEL_NEG)
        pred = p1 > 0.5
        correct += int(np.sum(pred[cls] == (labels[cls] == LABEL_POS)))
        total += int(np.sum(cls))
        tp += int(np.sum(pred[labels == LABEL_POS]))
        npos += int(np.sum(labels == LABEL_POS))
        bm = (labels == LABEL_POS) | (labels == LABEL_PART)
        if bm.any():
            box_err.extend(np.sum((bbox.flatten(1).numpy()[bm] - data.bbox[sl][bm]) ** 2, axis=1).tolist())
        lmm = labels == LABEL_LANDMARK
        if lm is not None and lmm.any():
            lm_err.extend(
                np.sum((lm.flatten(1).numpy()[lmm] - data.landmarks[sl][lmm]) ** 2, axis=1).tolist()
            )
    return {
        "cls_acc": correct / max(total, 1),
        "recall": tp / max(npos, 1),
        "box_mse": float(np.mean(box_err)) if box_err else float("nan"),
        "lm_mse": float(np.mean(lm_err)) if lm_err else float("nan"),
    }


def sgd_with_schedule(
    net: nn.Module, config: FitConfig
) -> tuple[torch.optim.SGD, torch.optim.lr_scheduler.MultiStepLR]:
    """SGD with momentum and weight decay, the learning rate x0.1 at ``config.lr_steps`` of the epochs."""
    opt = torch.optim.SGD(
        net.parameters(), lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay
    )
    milestones = sorted({max(1, round(f * config.epochs)) for f in config.lr_steps if f < 1.0})
    return opt, torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=0.1)


def fit(
    net: nn.Module,
    stage: str,
    train: SampleSet,
    val: SampleSet,
    config: FitConfig,
    progress: Callable[[str, int, int, dict[str, float]], None] | None = None,
) -> FitResult:
    """SGD over shuffled batches.

    ``progress(stage, step, total_steps, info)`` is called every 20 steps and at the end of every epoch
    (then ``info`` has ``epoch_end`` and the validation figures).
    """
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    weights = TASK_WEIGHTS[stage]
    net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    opt, sched = sgd_with_schedule(net, config)
    steps_per_epoch = max(1, math.ceil(len(train) / config.batch_size))
    total_steps = steps_per_epoch * config.epochs
    labels_all = torch.from_numpy(train.labels.astype(np.int64))
    bbox_all = torch.from_numpy(train.bbox)
    lm_all = torch.from_numpy(train.landmarks)
    result = FitResult()
    step = 0
    for epoch in range(config.epochs):
        t0 = time.perf_counter()
        net.train()
        order = rng.permutation(len(train))
        running = 0.0
        for b in range(steps_per_epoch):
            idx = order[b * config.batch_size : (b + 1) * config.batch_size]
            x = to_tensor(train.patches[idx])
            prob, bbox, lm = net(x)
            ti = torch.from_numpy(idx)
            loss, parts = multitask_loss(
                prob, bbox, lm, labels_all[ti], bbox_all[ti], lm_all[ti], weights, config.ohem_keep
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
            running += float(loss.detach())
            step += 1
            if progress is not None and (step % 20 == 0 or step == total_steps):
                progress(
                    stage, step, total_steps, {"loss": float(loss.detach()), **parts, "epoch": epoch + 1}
                )
        lr_now = opt.param_groups[0]["lr"]
        sched.step()
        v = (
            evaluate(net, val)
            if len(val)
            else {
                "cls_acc": float("nan"),
                "recall": float("nan"),
                "box_mse": float("nan"),
                "lm_mse": float("nan"),
            }
        )
        if progress is not None:
            progress(
                stage,
                step,
                total_steps,
                {
                    "epoch": epoch + 1,
                    "epoch_end": 1.0,
                    "loss": running / steps_per_epoch,
                    "val_acc": v["cls_acc"],
                    "val_recall": v["recall"],
                    "val_box": v["box_mse"],
                    "val_lm": v["lm_mse"],
                },
            )
        result.history.append(
            EpochStats(
                epoch + 1,
                lr_now,
                running / steps_per_epoch,
                v["cls_acc"],
                v["recall"],
                v["box_mse"],
                v["lm_mse"],
                time.perf_counter() - t0,
            )
        )
    net.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]
    net.eval()
    return result
