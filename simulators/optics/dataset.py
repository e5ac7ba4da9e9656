"""Random bead sections and datasets of them (training data for the cascade, test data for measurement).

``render_random_section(seed)`` builds a random part (substrate, seam, bead family, smooth variation,
defects), picks a section, places the head the way a recipe would (laser plane perpendicular to the seam,
stand-off along the surface normal) with realistic pose scatter, and renders it with ``render_pair_at``.
The same seed gives the same images and truth.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from simulators.optics.effects import Effects
from simulators.optics.render import RenderedPair, render_pair_at
from simulators.optics.rig import Rig, RigSpec, build_rig, default_rig
from simulators.world import GLUE_KINDS, Defect, Part, World, random_part
from station.calibration.files import save_stereo
from station.errors import InputError
from station.geometry import FloatArray, compose, invert, make_transform


@dataclass(frozen=True)
class SectionConfig:
    """How random sections are drawn and rendered."""

    rig: RigSpec | None = None
    effects: Effects = field(default_factory=lambda: Effects())
    bead_present_rate: float = 0.85
    stand_off_jitter_mm: float = 12.0
    tilt_jitter_deg: float = 6.0  # about the seam direction (laser no longer normal to the surface)
    pitch_jitter_deg: float = 5.0  # about the stripe direction
    yaw_jitter_deg: float = 3.0  # laser plane not quite perpendicular to the seam
    lateral_jitter_mm: float = 12.0  # bead away from the image centre along the stripe
    part2base: tuple[float, ...] = (0.0, 0.0, 0.0, 550.0, -120.0, 80.0)  # rotvec (rad) + translation (mm)


def _rig_for(config: SectionConfig | None) -> Rig:
    if config is None or config.rig is None:
        return default_rig()
    return build_rig(config.rig)


def head_pose_at(
    part: Part, s_mm: float, stand_off_mm: float, jitter: FloatArray | None = None
) -> FloatArray:
    """``head2part`` for a section: head z into the surface normal, head y along the seam, laser plane
    perpendicular to the seam; ``jitter`` = (tilt, pitch, yaw rad, lateral mm, stand-off mm) scatter."""
    sec2part = part.seam_frame(s_mm)
    j = np.zeros(5) if jitter is None else np.asarray(jitter, dtype=np.float64)
    # head axes in the section frame (x across, y along, z normal): head z = -normal, y = along, x = y cross z
    head_axes = np.eye(4)
    head_axes[:3, 0] = [-1.0, 0.0, 0.0]
    head_axes[:3, 1] = [0.0, 1.0, 0.0]
    head_axes[:3, 2] = [0.0, 0.0, -1.0]
    head_axes[:3, 3] = [j[3], 0.0, stand_off_mm + j[4]]
    # scatter: rotate about the head's y (tilt), x (pitch) and z (yaw) around the aimed surface point
    aim = make_transform(np.zeros(3), [0.0, 0.0, stand_off_mm + j[4]])
    rot = make_transform(np.array([j[1], j[0], j[2]]), np.zeros(3))
    scatter = compose(aim, rot, invert(aim))
    return compose(sec2part, head_axes, scatter)


def _choose_section(rng: np.random.Generator, part: Part, want_bead: bool) -> tuple[Part, float]:
    """A section arclength (and the part, with a gap inserted there when no bead is wanted)."""
    bead = part.bead
    assert bead is not None
    length = part.seam.length_mm
    for _ in range(50):
        s = float(rng.uniform(15.0, max(length - 15.0, 16.0)))
        near = [d for d in bead.defects if d.kind == "gap" and abs(d.s_mm - s) < d.length_mm / 2 + 4.0]
        if want_bead and not near:
            return part, s
        if not want_bead:
            break
    if want_bead:
        # strip the gaps, the seam is too short to avoid them
        bead = dataclasses.replace(bead, defects=tuple(d for d in bead.defects if d.kind != "gap"))
        return Part(part.substrate, part.seam, bead, part.part2base, part.name), s
    gap = Defect("gap", s, float(rng.uniform(14.0, 30.0)))
    bead = dataclasses.replace(bead, defects=(*bead.defects, gap))
    return Part(part.substrate, part.seam, bead, part.part2base, part.name), s


def random_section_scene(
    seed: int,
    *,
    glue: str | None = None,
    bead_present: bool | None = None,
    config: SectionConfig | None = None,
) -> tuple[World, FloatArray, Rig, np.random.Generator, dict[str, Any]]:
    """The world, cam2base, rig and the rng for rendering of the random section ``seed``."""
    if glue is not None and glue not in GLUE_KINDS:
        raise InputError(f"glue must be one of {GLUE_KINDS} or None, got {glue!r}")
    cfg = config or SectionConfig()
    rig = _rig_for(cfg)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0B5E]))
    want_bead = bool(rng.random() < cfg.bead_present_rate) if bead_present is None else bool(bead_present)
    p = np.asarray(cfg.part2base, dtype=np.float64)
    part2base = make_transform(p[:3], p[3:])
    part = random_part(rng, glue=glue, part2base=part2base)
    part, s = _choose_section(rng, part, want_bead)
    bead = part.bead
    assert bead is not None
    jitter = np.array(
        [
            math.radians(rng.normal(0.0, cfg.tilt_jitter_deg / 2)),
            math.radians(rng.normal(0.0, cfg.pitch_jitter_deg / 2)),
            math.radians(rng.normal(0.0, cfg.yaw_jitter_deg / 2)),
            float(rng.uniform(-cfg.lateral_jitter_mm, cfg.lateral_jitter_mm)),
            float(rng.uniform(-cfg.stand_off_jitter_mm, cfg.stand_off_jitter_mm)),
        ]
    )
    head2part = head_pose_at(part, s, rig.spec.geometry.stand_off_mm, jitter)
    cam2base = compose(part.part2base, head2part, rig.cam2head)
    w, h, off = bead.profile_at(np.array([s]), part.seam.length_mm)
    info = {
        "seed": int(seed),
        "s_mm": s,
        "family": bead.family,
        "translucent": bead.translucent,
        "substrate": part.substrate.kind,
        "nominal_width_mm": float(w[0]),
        "nominal_height_mm": float(h[0]),
        "lateral_offset_mm": float(off[0]),
        "jitter": jitter.tolist(),
    }
    return World(parts=(part,)), cam2base, rig, rng, info


def render_random_section(
    seed: int,
    *,
    glue: str | None = None,
    bead_present: bool | None = None,
    config: SectionConfig | None = None,
) -> RenderedPair:
    """Render one random bead section; the same arguments give the same pair."""
    cfg = config or SectionConfig()
    world, cam2base, rig, rng, info = random_section_scene(
        seed, glue=glue, bead_present=bead_present, config=cfg
    )
    pair = render_pair_at(world, cam2base, rig, rng, effects=cfg.effects)
    return RenderedPair(
        left=pair.left,
        right=pair.right,
        truth=pair.truth,
        stereo=pair.stereo,
        cam2base=pair.cam2base,
        visible_left=pair.visible_left,
        visible_right=pair.visible_right,
        profile_cam_mm=pair.profile_cam_mm,
        boards=pair.boards,
        meta={**pair.meta, **info},
    )


def pair_seed(seed: int, index: int) -> int:
    """The section seed of dataset item ``index`` (independent streams per item)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


STEM_DIGITS = 4


def stem_width(last_index: int) -> int:
    """Digits of the item names: 4, or more when the last index needs them (so names sort in order)."""
    return max(STEM_DIGITS, len(str(max(int(last_index), 0))))


def pair_names(index: int, width: int = STEM_DIGITS) -> tuple[str, str, str]:
    """File names of item ``index``: ``NNNN_L.png``, ``NNNN_R.png``, ``NNNN.json``."""
    stem = f"{index:0{width}d}"
    return f"{stem}_L.png", f"{stem}_R.png", f"{stem}.json"


def write_pair(out_dir: Path, index: int, pair: RenderedPair, width: int = STEM_DIGITS) -> None:
    left, right, doc = pair_names(index, width)
    for name, image in ((left, pair.left), (right, pair.right)):
        if not cv2.imwrite(str(out_dir / name), image):
            raise InputError(f"cannot write image {out_dir / name}")
    (out_dir / doc).write_text(json.dumps(pair.truth, indent=1) + "\n", encoding="utf-8")


def read_dataset(
    out_dir: str | Path,
) -> Iterator[tuple[NDArray[np.uint8], NDArray[np.uint8], dict[str, Any]]]:
    """(left, right, truth) of every pair of a dataset folder, in index order.

    Reads the ``NNNN_L.png`` / ``NNNN_R.png`` / ``NNNN.json`` layout that ``write_dataset`` writes (any
    number of digits); older folders with ``NNNNNN_left.png`` / ``NNNNNN_right.png`` are read too.
    """
    folder = Path(out_dir)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a dataset folder")
    docs = sorted((p for p in folder.glob("*.json") if p.stem.isdigit()), key=lambda p: int(p.stem))
    if not docs:
        raise InputError(f"{folder}: no NNNN.json ground-truth files")
    for doc_path in docs:
        try:
            truth = json.loads(doc_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise InputError(f"{doc_path}: not valid JSON ({exc.msg})") from exc
        images = []
        for short, long in (("L", "left"), ("R", "right")):
            path = doc_path.with_name(f"{doc_path.stem}_{short}.png")
            if not path.exists():
                path = doc_path.with_name(f"{doc_path.stem}_{long}.png")
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(f"cannot read image {path}")
            images.append(np.asarray(img, dtype=np.uint8))
        yield images[0], images[1], truth


def write_dataset(
    out_dir: str | Path,
    count: int,
    seed: int,
    *,
    glue: str | None = None,
    config: SectionConfig | None = None,
    start: int = 0,
    workers: int = 1,
) -> Path:
    """Write ``count`` pairs (NNNN_L.png, NNNN_R.png, NNNN.json) and the true stereo.yaml.

    Names have 4 digits, more when the last index (start + count - 1) needs them. ``glue=None`` mixes the
    glue kinds; the same (count, seed) writes the same files. Item i always uses ``pair_seed(seed, i)``, so
    ``start`` lets several processes write disjoint parts of one dataset, and ``workers`` > 1 renders in that
    many processes (same files as one process).
    """
    if count < 0 or start < 0:
        raise InputError(f"count and start must be >= 0, got count={count}, start={start}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rig = _rig_for(config)
    save_stereo(out / "stereo.yaml", rig.stereo)
    indices = list(range(start, start + count))
    width = stem_width(start + count - 1)
    if workers <= 1 or count < 2:
        for i in indices:
            write_pair(out, i, render_random_section(pair_seed(seed, i), glue=glue, config=config), width)
        return out
    from concurrent.futures import ProcessPoolExecutor

    chunks = [indices[k::workers] for k in range(workers)]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [
            pool.submit(_write_items, str(out), chunk, seed, glue, config, width) for chunk in chunks if chunk
        ]
        for f in futures:
            f.result()
    return out


def _write_items(
    out_dir: str,
    indices: list[int],
    seed: int,
    glue: str | None,
    config: SectionConfig | None,
    width: int,
) -> None:
    out = Path(out_dir)
    for i in indices:
        write_pair(out, i, render_random_section(pair_seed(seed, i), glue=glue, config=config), width)
