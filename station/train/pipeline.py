"""``station train mtcnn``: render, P-Net patches, train, mine R-Net data, train, mine O-Net data, train.

Each stage's data follows the paper: P-Net from random squares of the rendered images, R-Net and O-Net
mined from the detections of the stages before them (run through the exported ONNX models and the
measurement cascade itself, so the next stage sees exactly the crops it will see at run time), topped
up with jittered squares where mining gives too few of a kind. Rendered images and patches live in a
work folder (never committed); the out folder receives the three ONNX models, ``cascade.json`` and
``provenance.json``.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from station.errors import InputError
from station.measure.mtcnn import Cascade
from station.measure.mtcnn_boxes import fix_boxes
from station.train.evaluate import evaluate_cascade
from station.train.export import export_onnx, snap_pre_pool_prelu
from station.train.fit import FitConfig, fit, split
from station.train.lnet_fit import fit_lnet
from station.train.lnet_samples import keypoint_samples, lnet_sampling
from station.train.nets import LNet, build, parameter_count
from station.train.samples import (
    SampleSet,
    Truth,
    cut,
    flip_horizontal,
    quotas,
    random_candidates,
    select,
    squared_truth_box,
)

STAGE_SIZE_PX = {"pnet": 12, "rnet": 24, "onet": 48}
# Low thresholds when mining the next stage's data: recall matters more than precision there.
MINING_THRESHOLDS = (0.3, 0.1, 0.7)


class RenderedPairLike(Protocol):
    @property
    def left(self) -> np.ndarray: ...
    @property
    def right(self) -> np.ndarray: ...
    @property
    def truth(self) -> dict[str, Any]: ...


Renderer = Callable[[int], RenderedPairLike]


# the run-time second pass written to cascade.json (station.measure.mtcnn; chosen on the tuning sets
# 930000 / 951000 and fresh set 980000, docs/mtcnn-training.md): the models do not depend on it
SECOND_PASS_WIDE_LEVELS = (3.0, 100.0)
SECOND_PASS_MIN_SIZE_PX = 20.0
# what the measurement pipeline's cascade sets differently (measurement_cascade): R/O thresholds 0.4 and no
# L-Net passes (its toes come from the stripe; the lower thresholds measured one section fewer per bench)
MEASUREMENT_SETTINGS: dict[str, Any] = {"thresholds": [0.6, 0.4, 0.4], "keypoint_passes": []}


@dataclass
class TrainConfig:
    out_dir: Path
    work_dir: Path
    seed: int = 1
    train_pairs: int = 400
    eval_pairs: int = 100
    eval_seed: int = 900_000
    patches: dict[str, int] = field(
        default_factory=lambda: {"pnet": 150_000, "rnet": 150_000, "onet": 150_000}
    )
    epochs: dict[str, int] = field(default_factory=lambda: {"pnet": 12, "rnet": 12, "onet": 12})
    lr: float = 0.001
    batch_size: int = 64
    val_fraction: float = 0.1
    min_size_px: float | None = None
    thresholds: tuple[float, float, float] = (0.6, 0.7, 0.7)
    threads: int = 2
    command: str = ""
    # landmark samples may have key points this many crop sides outside the crop (samples.landmarks_inside),
    # and R-Net / O-Net also take them from the mined boxes, the crops the cascade really feeds them
    landmark_reach: float = 0.0
    # L-Net (station.measure.lnet): samples per training bead (0: no L-Net, the cascade as published),
    # its epochs, and the run-time passes written to cascade.json (shares of O-Net's box side)
    lnet_per_bead: int = 0
    lnet_epochs: int = 12
    keypoint_passes: tuple[float, ...] = (0.5, 0.25)


def default_renderer() -> Renderer:
    """The optical cell simulator (imported lazily: only offline tooling may use simulators)."""
    from simulators.optics import render_random_section

    def render(seed: int) -> RenderedPairLike:
        pair: RenderedPairLike = render_random_section(seed)
        return pair

    return render


class ImageStore:
    """Rendered training pairs written once as PNG + JSON under the work folder, read back per stage."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)

    def ensure(self, render: Renderer, seeds: list[int], tick: Callable[[], None]) -> list[int]:
        """Render what is missing; returns the seeds the renderer failed on (skipped, reported)."""
        failed: list[int] = []
        for seed in seeds:
            doc_path = self.folder / f"{seed:09d}.json"
            if not doc_path.is_file():
                try:
                    pair = render(seed)
                except Exception:  # a renderer bug on one seed must not end a 40-minute run
                    failed.append(seed)
                    tick()
                    continue
                cv2.imwrite(str(self.folder / f"{seed:09d}_left.png"), pair.left)
                cv2.imwrite(str(self.folder / f"{seed:09d}_right.png"), pair.right)
                doc_path.write_text(json.dumps(pair.truth))
            tick()
        return failed

    def items(self, seeds: list[int], flip_seed: int) -> Iterator[tuple[np.ndarray, Truth]]:
        """Both sides of every pair; each image flipped horizontally with probability 0.5."""
        rng = np.random.default_rng(flip_seed)
        for seed in seeds:
            doc = json.loads((self.folder / f"{seed:09d}.json").read_text())
            for side in ("left", "right"):
                path = self.folder / f"{seed:09d}_{side}.png"
                image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
                if image is None:
                    raise InputError(f"cannot read rendered image {path}")
                truth = Truth.from_json(doc, side)
                if rng.random() < 0.5:
                    image, truth = flip_horizontal(image, truth)
                yield image, truth


class StageCache:
    """Trained stages kept in the work folder, keyed by everything that determines them.

    A stage is reused only when its own settings and every upstream stage's key are identical, so a
    rerun that changes only O-Net settings retrains only O-Net and still equals a run from scratch.
    """

    def __init__(self, folder: Path) -> None:
        self.folder = folder

    @staticmethod
    def key(stage: str, config: TrainConfig, min_size_px: float, upstream: str) -> str:
        doc = {
            "stage": stage,
            "seed": config.seed,
            "pairs": config.train_pairs,
            "patches": config.patches[stage],
            "epochs": config.epochs[stage],
            "lr": config.lr,
            "batch": config.batch_size,
            "val": config.val_fraction,
            "min_size_px": min_size_px,
            "upstream": upstream,
        }
        if config.landmark_reach:  # absent when 0: the keys of earlier runs stay valid
            doc["landmark_reach"] = config.landmark_reach
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]

    def restore(self, stage: str, key: str, models_dir: Path) -> dict[str, Any] | None:
        onnx_path = self.folder / f"{stage}-{key}.onnx"
        record_path = self.folder / f"{stage}-{key}.json"
        if not (onnx_path.is_file() and record_path.is_file()):
            return None
        (models_dir / f"{stage}.onnx").write_bytes(onnx_path.read_bytes())
        record: dict[str, Any] = json.loads(record_path.read_text())
        return record

    def store(self, stage: str, key: str, models_dir: Path, record: dict[str, Any]) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / f"{stage}-{key}.onnx").write_bytes((models_dir / f"{stage}.onnx").read_bytes())
        (self.folder / f"{stage}-{key}.json").write_text(json.dumps(record, default=float))


def squared_bead_sides_px(items: list[tuple[np.ndarray, Truth]]) -> list[float]:
    """Side of every bead's squared truth box (px) in the training items (a flip keeps the side)."""
    return [
        float(sq[2] - sq[0] + 1)
        for _, truth in items
        if truth.box_px is not None
        for sq in [squared_truth_box(truth.box_px)]
    ]


def derive_min_size_px(sides_px: list[float]) -> float:
    """Smallest squared bead side in the training images x 0.8 (bounded below by the 12-px cell)."""
    return max(12.0, float(np.floor(0.8 * min(sides_px)))) if sides_px else 20.0


def derive_max_size_px(sides_px: list[float]) -> float | None:
    """Twice the widest squared bead side in the training images, up to a multiple of 50 px.

    Pyramid levels whose P-Net window is larger than that cannot produce a bead box the later stages keep,
    so the cascade skips them (``max_size_px`` in cascade.json); None when there is no bead to size it by.
    """
    return float(50.0 * np.ceil(2.0 * max(sides_px) / 50.0)) if sides_px else None


def derive_keypoint_box_margin_px(items: list[tuple[np.ndarray, Truth]]) -> float | None:
    """How far the training beads' truth boxes reach beyond their five key points (px, median over sides).

    The bead box is the stripe's extent around the key points, so the cascade can put its final box there
    (``keypoint_box_margin_px`` in cascade.json): O-Net's landmarks place a flat bead's box better than its
    box regression from a square crop does. None when no training bead has both. A truth with a non-finite
    value has no reach (one render of 3,000 had a NaN toe, and the median became NaN).
    """
    reach = [
        [kp[:, 0].min() - box[0], kp[:, 1].min() - box[1], box[2] - kp[:, 0].max(), box[3] - kp[:, 1].max()]
        for _, truth in items
        if truth.box_px is not None and truth.keypoints_px is not None
        for box, kp in [(np.asarray(truth.box_px, float), np.asarray(truth.keypoints_px, float))]
        if np.all(np.isfinite(box)) and np.all(np.isfinite(kp))
    ]
    return round(float(np.median(reach)), 1) if reach else None


def stage_samples(
    stage: str,
    items: list[tuple[np.ndarray, Truth]],
    total: int,
    seed: int,
    min_side_px: float,
    cascade: Cascade | None,
    tick: Callable[[], None],
    landmark_reach: float = 0.0,
) -> SampleSet:
    """Patches for one stage: P-Net from random squares; R/O-Net mined from ``cascade`` then topped up.

    With ``landmark_reach`` > 0 the mined boxes give landmark samples too (see TrainConfig)."""
    rng = np.random.default_rng(seed)
    size = STAGE_SIZE_PX[stage]
    quota = quotas(total, len(items))
    parts: list[SampleSet] = []
    for image, truth in items:
        chosen: dict[str, np.ndarray] = {k: np.zeros((0, 4)) for k in quota}
        if cascade is not None:
            boxes = cascade.stage1(image)
            if stage == "onet":
                boxes = fix_boxes(cascade.stage2(image, boxes))
            boxes = boxes[:, :4]
            boxes = boxes[(boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])]
            wanted = quota if landmark_reach > 0 else {k: v for k, v in quota.items() if k != "landmark"}
            mined = select(boxes, truth, wanted, rng, landmark_reach)
            chosen.update(mined)
        remaining = {k: quota[k] - chosen[k].shape[0] for k in quota}
        if any(v > 0 for v in remaining.values()):
            candidates = random_candidates(image, truth, rng, 200, min_side_px)
            extra = select(candidates, truth, remaining, rng, landmark_reach)
            chosen = {k: np.concatenate([chosen[k], extra[k]]) for k in quota}
        parts.append(cut(image, chosen, truth, size))
        tick()
    return SampleSet.concat(parts, size)


def _console() -> Console:
    return Console(stderr=True)


def train_cascade(config: TrainConfig, render: Renderer | None = None) -> dict[str, Any]:
    """Train P-, R- and O-Net from scratch and write the model folder; returns the provenance document."""
    torch.set_num_threads(config.threads)
    cv2.setNumThreads(1)
    started = datetime.now(UTC)
    t_start = time.perf_counter()
    render = render or default_renderer()
    store = ImageStore(config.work_dir / "images")
    seeds = [config.seed * 1_000_000 + i for i in range(config.train_pairs)]
    timings: dict[str, float] = {}
    stages: dict[str, Any] = {}
    models_dir = config.work_dir / "models"
    models_dir.mkdir(parents=True, exist_ok=True)
    console = _console()
    columns = (
        TextColumn("{task.description:<26}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[info]}"),
    )
    with Progress(*columns, console=console, transient=False) as progress:
        t0 = time.perf_counter()
        task = progress.add_task("render training pairs", total=len(seeds), info="")
        render_failures = store.ensure(render, seeds, lambda: progress.advance(task))
        seeds = [s for s in seeds if s not in set(render_failures)]
        timings["render_s"] = time.perf_counter() - t0
        items = list(store.items(seeds, flip_seed=config.seed))
        for stage in ("pnet", "rnet", "onet"):  # placeholders so mining can open the folder; overwritten
            export_onnx(build(stage), stage, models_dir / f"{stage}.onnx")
        bead_sides_px = squared_bead_sides_px(items)
        min_size = config.min_size_px or derive_min_size_px(bead_sides_px)
        cache = StageCache(config.work_dir / "cache")
        upstream = ""
        for k, stage in enumerate(("pnet", "rnet", "onet")):
            upstream = cache.key(stage, config, min_size, upstream)
            record = cache.restore(stage, upstream, models_dir)
            if record is not None:
                progress.console.log(f"{stage}: identical stage found in the work folder cache, reused")
                stages[stage] = {**record, "reused_from_cache": True}
                continue
            t0 = time.perf_counter()
            cascade = None
            if stage != "pnet":
                cascade = Cascade(models_dir, min_size_px=min_size, thresholds=MINING_THRESHOLDS)
            task = progress.add_task(f"{stage}: patches", total=len(items), info="")
            data = stage_samples(
                stage,
                items,
                config.patches[stage],
                config.seed + 17 * k,
                min_size,
                cascade,
                lambda task=task: progress.advance(task),  # type: ignore[misc]
                config.landmark_reach,
            )
            timings[f"{stage}_samples_s"] = time.perf_counter() - t0
            (config.work_dir / "patches").mkdir(exist_ok=True)
            data.save(str(config.work_dir / "patches" / f"{stage}.npz"))
            train, val = split(data, config.val_fraction, config.seed)
            net = build(stage, in_channels=1, landmarks=True)
            fc = FitConfig(
                epochs=config.epochs[stage], batch_size=config.batch_size, lr=config.lr, seed=config.seed
            )
            t0 = time.perf_counter()
            steps = max(1, -(-len(train) // fc.batch_size)) * fc.epochs
            task = progress.add_task(f"{stage}: train", total=steps, info="")

            def on_step(stage: str, step: int, total: int, info: dict[str, float], task: Any = task) -> None:
                if "epoch_end" in info:
                    progress.console.log(
                        f"{stage} epoch {int(info['epoch'])}: loss {info['loss']:.4f}"
                        f" val acc {info['val_acc']:.4f} recall {info['val_recall']:.4f}"
                        f" box {info['val_box']:.4f} lm {info['val_lm']:.5f}"
                    )
                    return
                progress.update(
                    task,
                    completed=step,
                    info=f"ep {int(info['epoch'])} loss {info['loss']:.3f} cls {info['cls']:.3f} "
                    f"box {info['box']:.4f} lm {info['lm']:.4f}",
                )

            result = fit(net, stage, train, val, fc, on_step)
            timings[f"{stage}_train_s"] = time.perf_counter() - t0
            last = result.last()
            progress.update(
                task,
                info=f"val acc {last['val_cls_acc']:.4f} recall {last['val_recall']:.4f} "
                f"box {last['val_box_mse']:.4f} lm {last['val_lm_mse']:.5f}",
            )
            export_onnx(net, stage, models_dir / f"{stage}.onnx")
            stages[stage] = {
                "parameters": parameter_count(net),
                "patches": data.counts,
                "train": len(train),
                "val": len(val),
                "epochs": fc.epochs,
                "train_s": round(timings[f"{stage}_train_s"], 1),
                "samples_s": round(timings[f"{stage}_samples_s"], 1),
                "history": [asdict(h) for h in result.history],
            }
            cache.store(stage, upstream, models_dir, stages[stage])
        shipped = ["pnet", "rnet", "onet"]
        if config.lnet_per_bead > 0:
            stages["lnet"] = _lnet_stage(config, items, cache, models_dir, progress, timings)
            shipped.append("lnet")
        else:
            (models_dir / "lnet.onnx").unlink(missing_ok=True)
        for stage in shipped:  # the models as shipped: slopes a hair under 0 stored as 0
            path = models_dir / f"{stage}.onnx"
            snapped, n_snapped = snap_pre_pool_prelu(path.read_bytes())
            path.write_bytes(snapped)
            stages[stage]["snapped_prelu_slopes"] = n_snapped
        settings = {
            "min_size_px": min_size,
            "thresholds": list(config.thresholds),
            "factor": 0.709,
            "stripe_band": True,  # bead models: P-Net only where a window can touch the laser stripe
            "band_margin": 0.0,  # only windows touching the stripe span (no detection lost, 500 pairs)
            "max_size_px": derive_max_size_px(bead_sides_px),
            "keypoint_box_margin_px": derive_keypoint_box_margin_px(items),
            "keypoint_passes": list(config.keypoint_passes) if config.lnet_per_bead > 0 else [],
            # the second pass where nothing is framed: flat beads and beads under the min size
            "wide_levels": list(SECOND_PASS_WIDE_LEVELS),
            "fallback_min_size_px": SECOND_PASS_MIN_SIZE_PX,
            "skip_plain_stripe": True,  # no window that sees only plain substrate (same detections, faster)
            "stripe_keypoints": True,  # the stripe's key points (stripe_keypoints.py), ~0.5 ms per image
            # where nothing passes O-Net: its boxes down to this score whose stripe shows a bead
            "stripe_rescue_threshold": 0.02,
            "stripe_unread_min_score": 0.8,  # ... and where it shows none, O-Net must score the box this high
            "measurement": MEASUREMENT_SETTINGS,
        }
        (models_dir / "cascade.json").write_text(json.dumps(settings, indent=2) + "\n")
        metrics: dict[str, Any] = {}
        if config.eval_pairs > 0:
            t0 = time.perf_counter()
            task = progress.add_task("evaluate held-out pairs", total=config.eval_pairs * 2, info="")
            cascade = Cascade(models_dir)
            metrics = evaluate_cascade(cascade, _held_out(render, config, lambda: progress.advance(task)))
            timings["eval_s"] = time.perf_counter() - t0
    config.out_dir.mkdir(parents=True, exist_ok=True)
    for name in ("pnet.onnx", "rnet.onnx", "onet.onnx", "cascade.json"):
        (config.out_dir / name).write_bytes((models_dir / name).read_bytes())
    if config.lnet_per_bead > 0:
        (config.out_dir / "lnet.onnx").write_bytes((models_dir / "lnet.onnx").read_bytes())
    else:
        (config.out_dir / "lnet.onnx").unlink(missing_ok=True)  # a stale L-Net would run with new stages
    timings["total_s"] = time.perf_counter() - t_start
    provenance = {
        "command": config.command,
        "started_utc": started.isoformat(timespec="seconds"),
        "finished_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "seed": config.seed,
        "train_pairs": config.train_pairs,
        "train_seeds": [seeds[0], seeds[-1]] if seeds else [],
        "eval_pairs": config.eval_pairs,
        "eval_seed": config.eval_seed,
        "lr": config.lr,
        "batch_size": config.batch_size,
        "landmark_reach": config.landmark_reach,
        "lnet_per_bead": config.lnet_per_bead,
        "lnet_epochs": config.lnet_epochs,
        "threads": config.threads,
        "cascade": settings,
        "render_failures": render_failures,
        "timings_s": {k: round(v, 1) for k, v in timings.items()},
        "stages": stages,
        "held_out": metrics,
        "host": {"python": sys.version.split()[0], "torch": torch.__version__, "machine": platform.machine()},
    }
    (config.out_dir / "provenance.json").write_text(json.dumps(provenance, indent=2, default=float) + "\n")
    return provenance


def _lnet_stage(
    config: TrainConfig,
    items: list[tuple[np.ndarray, Truth]],
    cache: StageCache,
    models_dir: Path,
    progress: Progress,
    timings: dict[str, float],
) -> dict[str, Any]:
    """Train L-Net on patches around the training beads' true points (it needs no upstream stage)."""
    doc = {
        "stage": "lnet",
        "seed": config.seed,
        "pairs": config.train_pairs,
        "per_bead": config.lnet_per_bead,
        "epochs": config.lnet_epochs,
        "lr": config.lr,
        "batch": config.batch_size,
        "val": config.val_fraction,
        "sampling": lnet_sampling(),  # the patch recipe: a change to it retrains L-Net
    }
    key = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]
    record = cache.restore("lnet", key, models_dir)
    if record is not None:
        progress.console.log("lnet: identical stage found in the work folder cache, reused")
        return {**record, "reused_from_cache": True}
    t0 = time.perf_counter()
    task = progress.add_task("lnet: patches", total=len(items), info="")
    data = keypoint_samples(items, config.lnet_per_bead, config.seed + 17 * 3, lambda: progress.advance(task))
    timings["lnet_samples_s"] = time.perf_counter() - t0
    order = np.random.default_rng(config.seed).permutation(len(data))
    n_val = round(len(data) * config.val_fraction)
    train, val = data.subset(order[n_val:]), data.subset(order[:n_val])
    net = LNet()
    fc = FitConfig(epochs=config.lnet_epochs, batch_size=config.batch_size, lr=config.lr, seed=config.seed)
    steps = max(1, -(-len(train) // fc.batch_size)) * fc.epochs
    task = progress.add_task("lnet: train", total=steps, info="")

    def on_step(step: int, total: int, info: dict[str, float]) -> None:
        if "epoch_end" in info:
            progress.console.log(
                f"lnet epoch {int(info['epoch'])}: loss {info['train_loss']:.5f}"
                f" val lm {info['val_lm_mse']:.5f}"
            )
            return
        progress.update(task, completed=step, info=f"ep {int(info['epoch'])} loss {info['loss']:.4f}")

    t0 = time.perf_counter()
    history = fit_lnet(net, train, val, fc, on_step)
    timings["lnet_train_s"] = time.perf_counter() - t0
    export_onnx(net, "lnet", models_dir / "lnet.onnx")
    record = {
        "parameters": parameter_count(net),
        "samples": len(data),
        "sampling": lnet_sampling(),
        "train": len(train),
        "val": len(val),
        "epochs": fc.epochs,
        "train_s": round(timings["lnet_train_s"], 1),
        "samples_s": round(timings["lnet_samples_s"], 1),
        "history": history,
    }
    cache.store("lnet", key, models_dir, record)
    return record


def _held_out(
    render: Renderer, config: TrainConfig, tick: Callable[[], None]
) -> Iterator[tuple[str, np.ndarray, Truth]]:
    """Fresh pairs from a seed range never used in training."""
    for i in range(config.eval_pairs):
        seed = config.eval_seed + i
        try:
            pair = render(seed)
        except Exception:  # counted by the caller through the image count; a renderer bug is not ours
            tick()
            tick()
            continue
        for side, image in (("left", pair.left), ("right", pair.right)):
            yield f"{seed}_{side}", image, Truth.from_json(pair.truth, side)
            tick()
