"""The paper's multi-task loss: OHEM 70 % on classification, masks per sample type, task weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from station.train.fit import TASK_WEIGHTS, FitConfig, fit, multitask_loss, split
from station.train.nets import PNet
from station.train.samples import LABEL_LANDMARK, LABEL_NEG, LABEL_PART, LABEL_POS, SampleSet

torch.set_num_threads(1)  # the CI machine has 2 shared cores: oversubscribing costs 3x


def test_task_weights_are_the_papers() -> None:
    assert TASK_WEIGHTS == {"pnet": (1.0, 0.5, 0.5), "rnet": (1.0, 0.5, 0.5), "onet": (1.0, 0.5, 1.0)}


def test_ohem_keeps_the_hardest_70_percent_of_pos_and_neg_only() -> None:
    p1 = torch.tensor([0.9, 0.8, 0.6, 0.3, 0.1, 0.05, 0.5, 0.5, 0.5, 0.5, 0.01])
    prob = torch.stack([1 - p1, p1], dim=1)
    labels = torch.tensor([LABEL_POS] * 4 + [LABEL_NEG] * 2 + [LABEL_NEG] * 4 + [LABEL_PART])
    labels[6:10] = torch.tensor([LABEL_NEG, LABEL_NEG, LABEL_POS, LABEL_POS])
    bbox = torch.zeros(11, 4)
    _, parts = multitask_loss(prob, bbox, None, labels, bbox, torch.zeros(11, 10), (1.0, 0.0, 0.0), 0.7)
    target = (labels[:10] == LABEL_POS).long()
    per = -torch.log(prob[:10].gather(1, target[:, None]).squeeze(1))
    want = torch.sort(per, descending=True).values[:7].mean()  # ceil(0.7 * 10) = 7
    assert parts["cls"] == pytest.approx(float(want), rel=1e-6)


def test_box_loss_uses_pos_and_part_and_landmark_loss_only_landmark_samples() -> None:
    labels = torch.tensor([LABEL_POS, LABEL_PART, LABEL_NEG, LABEL_LANDMARK])
    prob = torch.tensor([[0.5, 0.5]] * 4)
    bbox = torch.zeros(4, 4)
    bbox_t = torch.tensor([[1.0, 0, 0, 0], [0, 2.0, 0, 0], [100.0, 0, 0, 0], [100.0, 0, 0, 0]])
    lm = torch.zeros(4, 10)
    lm_t = torch.zeros(4, 10)
    lm_t[3, 0] = 3.0
    lm_t[0, 0] = 50.0  # a positive's landmark target is ignored
    total, parts = multitask_loss(prob, bbox, lm, labels, bbox_t, lm_t, (1.0, 0.5, 1.0))
    assert parts["box"] == pytest.approx((1.0 + 4.0) / 2)
    assert parts["lm"] == pytest.approx(9.0)
    assert float(total) == pytest.approx(parts["cls"] + 0.5 * 2.5 + 9.0, rel=1e-6)


def _toy_set(n: int, seed: int) -> SampleSet:
    """Bright centre = object, dark = background: learnable in a few steps."""
    rng = np.random.default_rng(seed)
    labels = rng.choice([LABEL_POS, LABEL_NEG], n).astype(np.int8)
    patches = rng.integers(0, 60, (n, 12, 12)).astype(np.uint8)
    patches[labels == LABEL_POS, 3:9, 3:9] = 230
    return SampleSet(patches, labels, np.zeros((n, 4), np.float32), np.zeros((n, 10), np.float32))


def test_fit_learns_a_separable_toy_task_with_sgd_and_the_schedule() -> None:
    torch.manual_seed(0)
    train, val = split(_toy_set(320, 1), 0.1, seed=0)
    assert len(train) == 288 and len(val) == 32
    steps: list[int] = []
    result = fit(
        PNet(1),
        "pnet",
        train,
        val,
        FitConfig(epochs=4, lr=0.01, lr_steps=(0.5,)),
        lambda s, step, total, info: steps.append(step),
    )
    assert [h.lr for h in result.history] == pytest.approx([0.01, 0.01, 0.001, 0.001])
    assert result.history[-1].val_cls_acc >= 0.95
    assert steps[-1] == 4 * 5
