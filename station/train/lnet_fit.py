"""Train L-Net: squared L2 over the ten key-point values (the paper's landmark loss), SGD as for O-Net."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn

from station.train.fit import FitConfig, sgd_with_schedule
from station.train.lnet_samples import KeypointSamples


def to_tensor(patches: np.ndarray) -> torch.Tensor:
    """uint8 N x 5 x S x S -> float32, normalised like the cascade ((x - 127.5) / 128), channels-last."""
    x = torch.from_numpy(patches.astype(np.float32))
    return ((x - 127.5) * 0.0078125).contiguous(memory_format=torch.channels_last)


@torch.no_grad()
def mean_squared_error(net: nn.Module, data: KeypointSamples, batch_size: int = 512) -> float:
    """Mean over samples of the summed squared error of the ten values (the training loss)."""
    net.eval()
    total = 0.0
    for start in range(0, len(data), batch_size):
        out = net(to_tensor(data.patches[start : start + batch_size])).numpy()
        total += float(np.sum((out - data.targets[start : start + batch_size]) ** 2))
    return total / max(len(data), 1)


def fit_lnet(
    net: nn.Module,
    train: KeypointSamples,
    val: KeypointSamples,
    config: FitConfig,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> list[dict[str, Any]]:
    """SGD over shuffled batches with the step schedule of ``config``; returns one record per epoch."""
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    opt, sched = sgd_with_schedule(net, config)
    steps_per_epoch = max(1, math.ceil(len(train) / config.batch_size))
    total_steps = steps_per_epoch * config.epochs
    targets = torch.from_numpy(train.targets)
    history: list[dict[str, Any]] = []
    step = 0
    for epoch in range(config.epochs):
        t0 = time.perf_counter()
        net.train()
        order = rng.permutation(len(train))
        running = 0.0
        for b in range(steps_per_epoch):
            idx = order[b * config.batch_size : (b + 1) * config.batch_size]
            out = net(to_tensor(train.patches[idx]))
            loss = ((out - targets[torch.from_numpy(idx)]) ** 2).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            running += float(loss.detach())
            step += 1
            if progress is not None and (step % 20 == 0 or step == total_steps):
                progress(step, total_steps, {"loss": float(loss.detach()), "epoch": epoch + 1})
        lr_now = opt.param_groups[0]["lr"]
        sched.step()
        val_mse = mean_squared_error(net, val) if len(val) else float("nan")
        record = {
            "epoch": epoch + 1,
            "lr": lr_now,
            "train_loss": running / steps_per_epoch,
            "val_lm_mse": val_mse,
            "seconds": time.perf_counter() - t0,
        }
        history.append(record)
        if progress is not None:
            progress(step, total_steps, {**record, "epoch_end": 1.0})
    net.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]
    net.eval()
    return history
