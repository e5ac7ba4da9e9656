"""The paper's Tables 1-3 on freshly rendered sections: MAE, MRE and time per measurement, per glue, method.

Each section is rendered by the optics simulator (``simulators.optics``) with a seed derived from the
bench seed, measured by every method, and compared with the renderer's exact ground truth. Methods:

- ``ours``: cascade + the paper's refinement + key points, width, height and area from the stripe geometry;
- ``refined``: the paper's method (cascade + section 3.3 refinement + triangulation);
- ``cascade``: the cascade's key points triangulated as they are (the ablation);
- ``full-stripe``: the full-stripe reconstruction in the manner of Mao et al. (no detector).

Repeatability re-renders the same bead (same world and pose) with fresh noise and reports the pooled
standard deviation; %GRR = 6 sigma / (USL - LSL) for a +/- 1 mm tolerance. The default study is 30 beads
x 3 trials per glue: a few beads with a wide spread make most of a pooled variance, and with 5 or 10 beads
one glue's figure moved by up to a factor of two between bead sets (AIAG's 10 parts are a minimum for
studies that cost real parts). Every bead's values are in the document (``repeat_beads``), widest spread
first, so the beads that make the figure can be rendered again and looked at. MT is the median CPU time of
the measuring thread for one stereo pair through the method, everything pinned to one thread (cv2 and
onnxruntime), so a busy shared machine does not inflate it; the median wall time is reported beside it.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from station.bench.host import REFERENCE_EVERY, REFERENCE_SAMPLE_REPEATS, host_speed, reference_ms
from station.calibration.files import StereoCalibration
from station.errors import ConfigError
from station.measure.pipeline import BeadMeasurer, PipelineSettings, SectionResult

METHODS = ("ours", "refined", "cascade", "full-stripe")
GLUES = ("white", "blue", "black")
METRICS = ("width", "height")
TOLERANCE_MM = 1.0  # +/- 1 mm: the %GRR reference band
# the repeatability beads are items REPEAT_INDEX0 + j of the bench seed: the same beads whatever --n (they
# were items n + j, so a shorter run studied other beads), and never one of the n test sections
REPEAT_INDEX0 = 1_000_000

# The paper's own figures (its abstract: over its three glue colours), beside ours in every table.
PAPER = {"mae_mm": (0.67, 0.99), "mre_pct": (6.7, 9.7), "mt_ms": (106.0, 117.0)}


@dataclass
class _Sample:
    glue: str
    truth: dict[str, Any]
    results: dict[str, SectionResult] = field(default_factory=dict)
    times_ms: dict[str, float] = field(default_factory=dict)  # CPU time of the measuring thread
    wall_ms: dict[str, float] = field(default_factory=dict)
    section: int = -1  # its index in the bench (``pair_seed(seed, section)`` renders it)
    render_seed: int = -1


def machine_info() -> dict[str, Any]:
    """What the figures were measured on."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import cv2

    versions = {"python": platform.python_version(), "numpy": np.__version__, "opencv": cv2.__version__}
    try:
        import onnxruntime

        versions["onnxruntime"] = onnxruntime.__version__
    except ImportError:  # pragma: no cover - onnxruntime is a runtime dependency
        pass
    return {"cpu": model, "logical_cpus": os.cpu_count(), "threads": 1, **versions}


def make_detector(
    model_dir: str | None,
    *,
    fallback_sigma_px: float,
    seed: int,
    stand_in: bool = False,
    keypoint_passes: Sequence[float] | None = None,
    stripe_keypoints: bool | None = None,
) -> tuple[Any, str]:
    """The cascade from ``model_dir`` (or the shipped models) as the pipeline runs it
    (``measurement_cascade``; ``keypoint_passes``: L-Net passes instead of none; ``stripe_keypoints``: the
    key points from the stripe, stripe_keypoints.py); without models, or
    with ``stand_in``, the perturbed-truth stand-in (true key points + ``fallback_sigma_px`` noise).

    Returns (detector, description). The stand-in is said so in every output: its figures show the
    measurement stages with an unbiased coarse stage, not the product.
    """
    from station.measure.mtcnn import default_model_dir, measurement_cascade

    if stand_in:
        from station.bench.synthetic import PerturbedTruthDetector

        return PerturbedTruthDetector(sigma_px=fallback_sigma_px, seed=seed), (
            f"perturbed-truth(sigma={fallback_sigma_px} px; requested)"
        )
    path = Path(model_dir) if model_dir else default_model_dir()
    if all((path / f"{n}.onnx").is_file() for n in ("pnet", "rnet", "onet")):
        options: dict[str, Any] = {}
        notes = []
        if keypoint_passes is not None:
            options["keypoint_passes"] = tuple(keypoint_passes)
            notes.append(f"L-Net passes {list(keypoint_passes)}")
        if stripe_keypoints is not None:
            options["stripe_keypoints"] = stripe_keypoints
            notes.append(f"stripe key points {'on' if stripe_keypoints else 'off'}")
        name = f"mtcnn:{path}" + (f" ({', '.join(notes)})" if notes else "")
        return measurement_cascade(path, **options), name
    if model_dir:
        raise ConfigError(f"{path}: no pnet.onnx, rnet.onnx and onet.onnx there (the cascade's model folder)")
    from station.bench.synthetic import PerturbedTruthDetector

    return PerturbedTruthDetector(sigma_px=fallback_sigma_px, seed=seed), (
        f"perturbed-truth(sigma={fallback_sigma_px} px; no cascade models found)"
    )


class MemoDetector:
    """Runs the wrapped detector once per image and replays the result to every method of the bench.

    The methods that use the detector all see the same detections (they are deterministic), the cascade
    runs once per image instead of once per method, and its CPU time per pair is recorded so that every
    method's MT includes it exactly once (``pair_detect_ms``).
    """

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self._cache: dict[Any, Any] = {}
        self.pair_detect_ms = 0.0

    def prime(self, image: Any, keypoints_px: Any, box_px: Any = None) -> None:
        prime = getattr(self.inner, "prime", None)
        if prime is not None:
            prime(image, keypoints_px, box_px)

    def new_pair(self) -> None:
        self._cache.clear()
        self.pair_detect_ms = 0.0

    def detect(self, image: Any) -> Any:
        from station.bench.synthetic import PerturbedTruthDetector

        key = PerturbedTruthDetector.fingerprint(image)
        if key not in self._cache:
            c0 = time.thread_time()
            self._cache[key] = self.inner.detect(image)
            self.pair_detect_ms += 1e3 * (time.thread_time() - c0)
        return self._cache[key]

    def detect_in(self, image: Any, region_px: Any, window_px: Any = None) -> Any:
        """The stereo search of the pipeline (the right image inside the left box's epipolar band)."""
        inner = getattr(self.inner, "detect_in", None)
        if inner is None:
            return self.detect(image)
        window = None if window_px is None else tuple(float(v) for v in window_px)
        args = (region_px,) if window is None else (region_px, window)
        return self._cached("in", inner, image, args)

    def detect_near(self, image: Any, region_px: Any, side_px: float) -> Any:
        """The pipeline's ``stereo_near`` shortcut (R-Net / O-Net on squares where the band crosses)."""
        inner = getattr(self.inner, "detect_near", None)
        if inner is None:
            return []
        return self._cached("near", inner, image, (region_px, float(side_px)))

    def _cached(self, kind: str, call: Any, image: Any, args: tuple[Any, ...]) -> Any:
        from station.bench.synthetic import PerturbedTruthDetector

        key = (kind, PerturbedTruthDetector.fingerprint(image), repr(args))
        if key not in self._cache:
            c0 = time.thread_time()
            self._cache[key] = call(image, *args)
            self.pair_detect_ms += 1e3 * (time.thread_time() - c0)
        return self._cache[key]


def _measurable(truth: dict[str, Any]) -> bool:
    """A render with a bead whose truth has finite width and height (a NaN truth would poison the means)."""
    width, height = truth.get("width_mm"), truth.get("height_mm")
    return bool(truth.get("bead_present")) and all(
        v is not None and np.isfinite(float(v)) for v in (width, height)
    )


def _measure(
    method: str, measurer: dict[str, BeadMeasurer], calib: StereoCalibration, left: Any, right: Any
) -> SectionResult:
    if method == "full-stripe":
        from station.measure.baselines.full_stripe import measure_full_stripe

        return measure_full_stripe(left, right, calib)
    return measurer[method].measure(left, right)


def _prime(detector: Any, pair: Any) -> None:
    prime = getattr(detector, "prime", None)
    truth = pair.truth
    if (
        prime is not None
        and truth.get("keypoints_left_px") is not None
        and truth.get("keypoints_right_px") is not None
    ):
        prime(pair.left, pair.truth["keypoints_left_px"], pair.truth["bbox_left_px"])
        prime(pair.right, pair.truth["keypoints_right_px"], pair.truth["bbox_right_px"])


def run_accuracy(
    n: int,
    seed: int,
    *,
    glues: Sequence[str] = GLUES,
    methods: Sequence[str] = METHODS,
    calibration: str = "true",
    stereo_file: str | None = None,
    model_dir: str | None = None,
    repeats: int = 3,
    repeat_sections: int = 30,
    fallback_sigma_px: float = 1.5,
    stand_in: bool = False,
    effects: dict[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
    keypoint_passes: Sequence[float] | None = None,
    stripe_keypoints: bool | None = None,
) -> dict[str, Any]:
    """Render ``n`` sections (glues in turn), measure them with every method, and tabulate.

    ``effects`` changes image-formation settings (``simulators.optics.Effects`` fields, e.g. speckle off)
    for the test set and the repeatability study alike: an error budget, which effect costs how much.
    """
    import cv2

    from simulators.optics import (
        SectionConfig,
        pair_seed,
        random_section_scene,
        render_pair_at,
        render_random_section,
    )

    cfg = SectionConfig(effects=bench_effects(effects or {}))

    cv2.setNumThreads(1)
    if not 0 <= n < REPEAT_INDEX0:
        raise ConfigError(f"--n must lie in [0, {REPEAT_INDEX0}), got {n}")
    for m in methods:
        if m not in METHODS:
            raise ConfigError(f"unknown method {m!r}; expected some of {', '.join(METHODS)}")
    for g in glues:
        if g not in GLUES:
            raise ConfigError(f"unknown glue {g!r}; expected some of {', '.join(GLUES)}")
    estimated: StereoCalibration | None = None
    estimate_info: dict[str, Any] | None = None
    if calibration == "estimated":
        if stereo_file:
            from station.calibration.files import load_stereo

            estimated = load_stereo(stereo_file)
        else:
            from station.bench.estimate import estimate_stereo

            if progress is not None:
                progress("estimating the stereo calibration from rendered ChArUco views")
            estimated, estimate_info = estimate_stereo(seed)
    elif calibration != "true":
        raise ConfigError(f"--calibration must be 'true' or 'estimated', got {calibration!r}")
    inner, detector_name = make_detector(
        model_dir,
        fallback_sigma_px=fallback_sigma_px,
        seed=seed,
        stand_in=stand_in,
        keypoint_passes=keypoint_passes,
        stripe_keypoints=stripe_keypoints,
    )
    detector = MemoDetector(inner)
    samples: list[_Sample] = []
    skipped = 0
    render_errors: list[str] = []
    measurers: dict[int, dict[str, BeadMeasurer]] = {}

    def measurers_for(calib: StereoCalibration) -> dict[str, BeadMeasurer]:
        key = id(calib) if estimated is None else 0
        if key not in measurers:
            measurers.clear()
            measurers[key] = {
                m: BeadMeasurer(calib, detector, PipelineSettings(method=m))
                for m in methods
                if m != "full-stripe"
            }
        return measurers[key]

    references_ms = [reference_ms(REFERENCE_SAMPLE_REPEATS)]  # the host's speed through the timed part
    t_start = time.perf_counter()
    for i in range(n):
        if i and i % REFERENCE_EVERY == 0:
            references_ms.append(reference_ms(REFERENCE_SAMPLE_REPEATS))
        glue = glues[i % len(glues)]
        try:
            pair = render_random_section(pair_seed(seed, i), glue=glue, bead_present=True, config=cfg)
        except Exception as exc:  # a renderer bug must not end a long run; it is counted and reported
            render_errors.append(f"section {i}: {type(exc).__name__}: {exc}")
            continue
        if not _measurable(pair.truth):
            skipped += 1
            continue
        calib = estimated if estimated is not None else pair.stereo
        sample = _Sample(glue, pair.truth, section=i, render_seed=pair_seed(seed, i))
        meas = measurers_for(calib)
        detector.new_pair()
        _prime(detector, pair)
        for m in methods:
            before = detector.pair_detect_ms  # > 0 once the cascade has run for this pair
            t0, c0 = time.perf_counter(), time.thread_time()
            res = _measure(m, meas, calib, pair.left, pair.right)
            cpu_ms = 1e3 * (time.thread_time() - c0)
            if m != "full-stripe" and before > 0.0:
                cpu_ms += detector.pair_detect_ms  # replayed detections: add the cascade's time once
            sample.times_ms[m] = cpu_ms
            sample.wall_ms[m] = 1e3 * (time.perf_counter() - t0)
            sample.results[m] = res
        samples.append(sample)
        if progress is not None and (i + 1) % max(1, n // 20) == 0:
            progress(f"{i + 1}/{n} sections ({time.perf_counter() - t_start:.0f} s)")

    references_ms.append(reference_ms(REFERENCE_SAMPLE_REPEATS))

    # --- repeatability: the same bead, fresh noise
    repeat: dict[tuple[str, str, str], list[float]] = {}
    repeat_beads: list[dict[str, Any]] = []
    for j in range(repeat_sections * len(glues) if repeats >= 2 else 0):
        glue = glues[j % len(glues)]
        sec_seed = pair_seed(seed, REPEAT_INDEX0 + j)
        try:
            world, cam2base, rig, _, _ = random_section_scene(
                sec_seed, glue=glue, bead_present=True, config=cfg
            )
        except Exception as exc:  # as above: counted, reported, the run goes on
            render_errors.append(f"repeat bead {j}: {type(exc).__name__}: {exc}")
            continue
        values: dict[tuple[str, str], list[float]] = {}
        for k in range(repeats):
            try:
                pair = render_pair_at(
                    world, cam2base, rig, np.random.default_rng([sec_seed, k + 1]), effects=cfg.effects
                )
            except Exception as exc:
                render_errors.append(f"repeat bead {j} render {k}: {type(exc).__name__}: {exc}")
                break
            if not _measurable(pair.truth):
                break
            calib = estimated if estimated is not None else pair.stereo
            meas = measurers_for(calib)
            detector.new_pair()
            _prime(detector, pair)
            for m in methods:
                res = _measure(m, meas, calib, pair.left, pair.right)
                if res.detected and res.width_mm is not None and res.height_mm is not None:
                    values.setdefault((m, "width"), []).append(res.width_mm)
                    values.setdefault((m, "height"), []).append(res.height_mm)
        for (m, metric), v in values.items():
            if len(v) >= 2:
                repeat.setdefault((glue, m, metric), []).append(float(np.var(v, ddof=1)))
        if values:
            repeat_beads.append(_repeat_bead(j, glue, sec_seed, pair.truth, repeats, values))
    if progress is not None:
        progress(f"done in {time.perf_counter() - t_start:.0f} s")
    rows = tabulate(samples, methods, glues, repeat)
    return {
        "machine": {**machine_info(), **host_speed(references_ms)},
        "detector": detector_name,
        "calibration": calibration if estimated is None else f"estimated:{stereo_file or 'rendered boards'}",
        "calibration_estimate": estimate_info,
        "n_requested": n,
        "n_measured_sections": len(samples),
        "n_skipped_no_complete_section": skipped,
        "render_errors": render_errors,
        "seed": seed,
        "effects": dict(effects or {}),
        "repeats": repeats,
        "repeat_sections_per_glue": repeat_sections,
        "paper": {k: list(v) for k, v in PAPER.items()},
        "rows": rows,
        "repeat_beads": sorted(repeat_beads, key=_spread_key, reverse=True),
        "missed_sections": missed_sections(samples, methods),
    }


def missed_sections(samples: Sequence[_Sample], methods: Sequence[str]) -> dict[str, list[dict[str, Any]]]:
    """Per method, every section it did not measure: index, render seed, truth, flags and what a
    low-confidence section would have read (``detections["rejected"]``).

    Why: a miss is a false "no bead" in the cell. Each miss can be re-rendered from its seed
    (``render_random_section(render_seed, glue=glue, bead_present=True)``) and traced to its cause."""
    out: dict[str, list[dict[str, Any]]] = {}
    for m in methods:
        rows = []
        for smp in samples:
            res = smp.results.get(m)
            if res is None or (res.detected and res.width_mm is not None and res.height_mm is not None):
                continue
            rejected = res.detections.get("rejected") if isinstance(res.detections, dict) else None
            rows.append(
                {
                    "section": smp.section,
                    "render_seed": smp.render_seed,
                    "glue": smp.glue,
                    "truth_width_mm": float(smp.truth["width_mm"]),
                    "truth_height_mm": float(smp.truth["height_mm"]),
                    "flags": list(res.flags),
                    "rejected": None if rejected is None else {k: float(v) for k, v in rejected.items()},
                }
            )
        out[m] = rows
    return out


def _repeat_bead(
    j: int,
    glue: str,
    sec_seed: int,
    truth: dict[str, Any],
    repeats: int,
    values: dict[tuple[str, str], list[float]],
) -> dict[str, Any]:
    """One bead of the repeatability study: its seed, truth and every method's values (mm) and spread.

    ``render_seed`` re-creates it: ``random_section_scene(render_seed, glue=glue, bead_present=True)``,
    then ``render_pair_at(..., np.random.default_rng([render_seed, k + 1]))`` for trial k.
    """
    doc: dict[str, Any] = {
        "bead": j,
        "glue": glue,
        "render_seed": int(sec_seed),
        "trials": repeats,
        "truth_width_mm": truth.get("width_mm"),
        "truth_height_mm": truth.get("height_mm"),
        "methods": {},
    }
    for (m, metric), v in sorted(values.items()):
        entry = doc["methods"].setdefault(m, {})
        entry[f"{metric}_mm"] = [float(x) for x in v]
        entry[f"{metric}_sigma_mm"] = float(np.std(v, ddof=1)) if len(v) >= 2 else None
        entry["measured"] = len(v)
    return doc


def _spread_key(bead: dict[str, Any]) -> float:
    """The bead's width spread for ``ours`` (else any method), for the widest-first order."""
    methods: dict[str, dict[str, Any]] = bead["methods"]
    entry: dict[str, Any] = methods.get("ours") or next(iter(methods.values()), {})
    sigma = entry.get("width_sigma_mm")
    return -1.0 if sigma is None else float(sigma)


def bench_effects(overrides: dict[str, Any]) -> Any:
    """The renderer's effects with ``overrides`` applied, validated (a clear error names the field)."""
    from pydantic import ValidationError

    from simulators.optics import Effects

    try:
        return Effects(**overrides)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors(include_url=False)
        )
        raise ConfigError(
            f"--effects: {problems} (fields of simulators.optics.Effects: {', '.join(Effects.model_fields)})"
        ) from exc


def _truth_value(truth: dict[str, Any], metric: str) -> float:
    return float(truth[f"{metric}_mm"])


def tabulate(
    samples: Sequence[_Sample],
    methods: Sequence[str],
    glues: Sequence[str],
    repeat: dict[tuple[str, str, str], list[float]],
) -> list[dict[str, Any]]:
    """One row per (glue, method, metric), plus the pooled 'all' glue."""
    rows: list[dict[str, Any]] = []
    for glue in [*glues, "all"]:
        subset = [s for s in samples if glue in ("all", s.glue)]
        for m in methods:
            times = [s.times_ms[m] for s in subset if m in s.times_ms]
            walls = [s.wall_ms[m] for s in subset if m in s.wall_ms]
            for metric in METRICS:
                err, rel = [], []
                missed = 0
                for s in subset:
                    res = s.results.get(m)
                    value = None if res is None else (res.width_mm if metric == "width" else res.height_mm)
                    if res is None or not res.detected or value is None:
                        missed += 1
                        continue
                    truth = _truth_value(s.truth, metric)
                    err.append(abs(value - truth))
                    rel.append(abs(value - truth) / truth * 100.0 if truth > 0 else np.nan)
                variances = [
                    v
                    for (g, mm, me), vs in repeat.items()
                    if mm == m and me == metric and glue in ("all", g)
                    for v in vs
                ]
                sigma = float(np.sqrt(np.mean(variances))) if variances else None
                rows.append(
                    {
                        "glue": glue,
                        "method": m,
                        "metric": metric,
                        "n": len(err),
                        "missed": missed,
                        "mae_mm": float(np.mean(err)) if err else None,
                        "mre_pct": float(np.nanmean(rel)) if err else None,
                        "p95_mm": float(np.percentile(err, 95)) if err else None,
                        "mt_ms": float(np.median(times)) if times else None,
                        "wall_ms": float(np.median(walls)) if walls else None,
                        "sigma_repeat_mm": sigma,
                        "grr_pct": None if sigma is None else 6.0 * sigma / (2.0 * TOLERANCE_MM) * 100.0,
                    }
                )
    return rows


def format_table(doc: dict[str, Any]) -> str:
    """The readable table (the README's), with the paper's figures beside ours."""

    def f(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    lines = [
        f"machine: {doc['machine']['cpu']} ({doc['machine']['logical_cpus']} logical CPUs), one thread"
        + (
            f" (host reference {doc['machine']['reference_ms']:.2f} ms, "
            f"{doc['machine']['reference_ms_range'][0]:.2f}-{doc['machine']['reference_ms_range'][1]:.2f}; "
            "lower is faster, station/bench/host.py)"
            if "reference_ms" in doc["machine"]
            else ""
        )
        + "; "
        f"detector: {doc['detector']}; calibration: {doc['calibration']}; "
        f"{doc['n_measured_sections']} sections, seed {doc['seed']}"
        + (
            "; effects changed: " + ", ".join(f"{k}={v}" for k, v in doc["effects"].items())
            if doc.get("effects")
            else ""
        ),
        "",
        "| glue | method | metric | n | missed | MAE mm | MRE % | p95 mm | MT ms (CPU) | wall ms "
        "| sigma_rep mm | %GRR |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        lines.append(
            f"| {r['glue']} | {r['method']} | {r['metric']} | {r['n']} | {r['missed']} | "
            f"{f(r['mae_mm'], '.3f')} | "
            f"{f(r['mre_pct'], '.2f')} | {f(r['p95_mm'], '.3f')} | {f(r['mt_ms'], '.1f')} | "
            f"{f(r.get('wall_ms'), '.1f')} | "
            f"{f(r['sigma_repeat_mm'], '.4f')} | {f(r['grr_pct'], '.1f')} |"
        )
    p = doc["paper"]
    lines.append(
        f"| paper | MTCNN + refinement | width, height | - | - | {p['mae_mm'][0]}-{p['mae_mm'][1]} | "
        f"{p['mre_pct'][0]}-{p['mre_pct'][1]} | - | {p['mt_ms'][0]:.0f}-{p['mt_ms'][1]:.0f} | - | - | - |"
    )
    lines.extend(_widest_spread(doc.get("repeat_beads") or []))
    lines.extend(_missed_lines(doc.get("missed_sections") or {}))
    return "\n".join(lines)


def _missed_lines(missed: dict[str, list[dict[str, Any]]], shown: int = 10) -> list[str]:
    """The sections ``ours`` did not measure, with their render seeds and flags."""
    rows = missed.get("ours") or []
    if not rows:
        return []
    out = ["", f"not measured by `ours` ({len(rows)}; section, render seed, truth, flags):"]
    for r in rows[:shown]:
        rej = r.get("rejected")
        out.append(
            f"  {r['glue']} section {r['section']} seed {r['render_seed']}: "
            f"truth {r['truth_width_mm']:.2f} x {r['truth_height_mm']:.2f} mm; {', '.join(r['flags']) or '-'}"
            + (
                ""
                if not rej
                else f"; would read {rej['width_mm']:.2f} mm at confidence {rej['confidence']:.3f}"
            )
        )
    if len(rows) > shown:
        out.append(f"  ... and {len(rows) - shown} more (JSON: missed_sections)")
    return out


def _widest_spread(beads: Sequence[dict[str, Any]], per_glue: int = 3) -> list[str]:
    """The beads with the widest width spread of ``ours`` per glue: where the repeatability goes."""
    out: list[str] = []
    for glue in GLUES:
        mine = [b for b in beads if b["glue"] == glue and "ours" in b["methods"]][:per_glue]
        if not mine:
            continue
        if not out:
            out += ["", "widest width spread of `ours` (bead, render seed, truth, trials):"]
        for b in mine:
            e = b["methods"]["ours"]
            sigma = e.get("width_sigma_mm")
            trials = ", ".join(f"{v:.3f}" for v in e.get("width_mm", []))
            missed = b["trials"] - int(e.get("measured", 0))
            out.append(
                f"  {glue} bead {b['bead']} seed {b['render_seed']}: truth {b['truth_width_mm']:.3f} mm, "
                f"trials {trials}"
                + ("" if sigma is None else f", sigma {sigma:.3f} mm")
                + (f", {missed} not measured" if missed else "")
            )
    return out
