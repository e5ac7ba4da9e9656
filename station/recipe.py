"""Seam recipes: the versioned model, parsing with file/line/field errors, and section resolution.

A recipe is data the run engine interprets (plans as data, Bluesky style). It names the part and where the
part sits in the robot base, the seams on it as polylines in the part frame, where along each seam a
section is measured (a fixed pitch), the bead expected there (nominal and tolerance bands, per seam or per
segment of a seam), the motion (speed, acceleration, approach, retract, settle) and the capture settings.

Validation runs in three stages before anything moves: parse (this module: YAML and the model, every
error with file, line and field), static checks (``station.run.plan``: workspace, limits, reachability)
and a dry run (``station.run.plan`` duration estimate, or motion only against the simulator).

Capture while moving (fly-by at a fixed pitch) is not implemented; ``motion.mode`` is the extension point:
a section list at arc-length positions works for both, only the engine's capture loop differs.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from station.errors import RecipeError
from station.geometry import FloatArray, pose_to_matrix

SCHEMA_VERSION = 1
MAX_SECTIONS_PER_SEAM = 10_000

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
MAX_COORDINATE = 1.0e5  # mm (100 m) or rad: far past any cell; squares and norms of it stay finite
# a coordinate of a point, pose or direction: a finite 1e300 would overflow the path's lengths to inf
Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE, allow_inf_nan=False)]
Vec3 = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]
Pose6 = Annotated[list[Coordinate], Field(min_length=6, max_length=6)]
Ident = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Band(_Model):
    """A tolerance band: the measured value must lie in [min, max]; either bound may be open."""

    min: FiniteFloat | None = None
    max: FiniteFloat | None = None

    @model_validator(mode="after")
    def _ordered(self) -> Band:
        if self.min is None and self.max is None:
            raise ValueError("a tolerance band needs min, max or both")
        if self.min is not None and self.max is not None and self.min > self.max:
            raise ValueError(f"min ({self.min}) must not exceed max ({self.max})")
        return self

    def contains(self, value: float) -> bool:
        return (self.min is None or value >= self.min) and (self.max is None or value <= self.max)


class Nominal(_Model):
    width_mm: PositiveFloat
    height_mm: PositiveFloat
    area_mm2: PositiveFloat | None = None


class Tolerances(_Model):
    """Width and height bands are required: a bead spec without them cannot judge a section."""

    width_mm: Band
    height_mm: Band
    area_mm2: Band | None = None
    offset_mm: Band | None = Field(
        default=None, description="signed lateral offset of the bead centre from the seam path"
    )


class BeadSpec(_Model):
    nominal: Nominal
    tolerances: Tolerances


class MeasureParams(_Model):
    min_confidence: Annotated[float, Field(ge=0, le=1)] = 0.5
    max_capture_attempts: Annotated[int, Field(ge=1, le=5)] = 2
    frame_timeout_s: PositiveFloat = 2.0
    revisit_not_measured: bool = Field(
        default=True,
        description="visit sections left not measured (no frames, low confidence) once more at the end",
    )


class Capture(_Model):
    laser_power_pct: Annotated[float, Field(gt=0, le=100)] = 80.0
    pulse_width_us: Annotated[int, Field(ge=10, le=100_000)] = 500
    strobe_us: Annotated[int, Field(ge=10, le=100_000)] = 800
    fetch: Literal["at_waypoint", "deferred"] = Field(
        default="at_waypoint",
        description="at_waypoint: wait for the frame pair before moving on (a missing pair is re-triggered); "
        "deferred: move on right after the exposure, the worker fetches the pair (faster, no re-trigger)",
    )


class Motion(_Model):
    mode: Literal["stop_and_go"] = "stop_and_go"
    speed_mm_s: PositiveFloat = 100.0
    accel_mm_s2: PositiveFloat = 500.0
    approach_mm: NonNegFloat = 50.0
    retract_mm: NonNegFloat = 50.0
    settle_s: NonNegFloat = 0.05
    joint_speed_rad_s: PositiveFloat = Field(default=0.8, description="joint move to each seam's approach")
    joint_accel_rad_s2: PositiveFloat = 1.5


class Part(_Model):
    id: Ident
    part2base: Pose6 = Field(description="part frame in the robot base: [x, y, z, rx, ry, rz] (mm, rotvec)")


class SeamPath(_Model):
    points: Annotated[list[Vec3], Field(min_length=2)] = Field(description="polyline in the part frame (mm)")
    pitch_mm: PositiveFloat = Field(description="distance between measured sections along the path")
    start_offset_mm: NonNegFloat = 0.0

    @field_validator("points")
    @classmethod
    def _distinct(cls, pts: list[list[float]]) -> list[list[float]]:
        arr = np.asarray(pts, dtype=float)
        lengths = np.linalg.norm(np.diff(arr, axis=0), axis=1)
        if np.any(lengths < 1e-6):
            i = int(np.argmax(lengths < 1e-6))
            raise ValueError(f"points {i} and {i + 1} coincide; a path segment needs a length")
        return pts


class Segment(_Model):
    """Overrides for a stretch of the seam, by arc length from the seam start."""

    from_mm: NonNegFloat
    to_mm: PositiveFloat
    bead: str | None = Field(default=None, description="name of a bead spec in `beads`")
    bead_expected: bool = True
    measure: MeasureParams | None = None

    @model_validator(mode="after")
    def _ordered(self) -> Segment:
        if self.to_mm <= self.from_mm:
            raise ValueError(f"to_mm ({self.to_mm}) must be greater than from_mm ({self.from_mm})")
        return self


class Seam(_Model):
    id: Ident
    path: SeamPath
    normal: Vec3 = Field(default=[0.0, 0.0, 1.0], description="surface normal in the part frame")
    bead: str = Field(description="name of a bead spec in `beads`")
    segments: list[Segment] = Field(default_factory=list)
    measure: MeasureParams | None = None


class Recipe(_Model):
    schema_version: Literal[1] = Field(description="recipe format version; this station reads 1")
    name: Ident
    description: str = ""
    part: Part
    motion: Motion = Field(default_factory=Motion)
    capture: Capture = Field(default_factory=Capture)
    measure: MeasureParams = Field(default_factory=MeasureParams)
    beads: dict[Ident, BeadSpec] = Field(min_length=1)
    seams: Annotated[list[Seam], Field(min_length=1)]

    @property
    def part2base(self) -> FloatArray:
        return pose_to_matrix(self.part.part2base)


def json_schema() -> dict[str, Any]:
    """JSON Schema of the recipe format, for editors (``station recipe schema``)."""
    schema = Recipe.model_json_schema()
    schema["$id"] = f"https://glue-station.local/recipe-v{SCHEMA_VERSION}.schema.json"
    schema["title"] = "Glue-bead inspection seam recipe"
    return schema


# ------------------------------------------------------------------------------------- parsing (stage 1)


def yaml_line_map(node: yaml.Node, path: tuple[Any, ...], out: dict[tuple[Any, ...], int]) -> None:
    """Record the 1-based line of every mapping key and sequence item, keyed by its path."""
    out[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = key_node.value
            out[(*path, key)] = key_node.start_mark.line + 1
            yaml_line_map(value_node, (*path, key), out)
            out[(*path, key)] = key_node.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            yaml_line_map(item, (*path, i), out)


def nearest_line(lines: dict[tuple[Any, ...], int], loc: tuple[Any, ...]) -> int | None:
    for n in range(len(loc), -1, -1):
        if loc[:n] in lines:
            return lines[loc[:n]]
    return None


def field_name(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "<top level>"


@dataclass(frozen=True)
class RecipeIssue:
    file: str
    line: int | None
    field: str
    message: str

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line is not None else self.file
        return f"{where}: {self.field}: {self.message}"


def recipe_error(issues: list[RecipeIssue]) -> RecipeError:
    first = issues[0]
    more = f" (+{len(issues) - 1} more)" if len(issues) > 1 else ""
    return RecipeError(
        f"{first}{more}",
        detail={
            "file": first.file,
            "line": first.line,
            "field": first.field,
            "issues": [i.__dict__ for i in issues],
        },
    )


@dataclass(frozen=True)
class ParsedRecipe:
    """A valid recipe with its text (hashed into every run) and the line of every field (for later checks)."""

    recipe: Recipe
    text: str
    source: str
    lines: dict[tuple[Any, ...], int]

    @property
    def sha256(self) -> str:
        return recipe_hash(self.text)

    def issue(self, loc: tuple[Any, ...], message: str) -> RecipeIssue:
        return RecipeIssue(self.source, nearest_line(self.lines, loc), field_name(loc), message)


def parse_recipe_text(text: str, source: str = "<recipe>") -> Recipe:
    """YAML text -> Recipe; every error names the file, the line and the field."""
    return parse_recipe_document(text, source).recipe


def parse_recipe_document(text: str, source: str = "<recipe>") -> ParsedRecipe:
    """Stage 1 of validation: YAML, the model and the references."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc)
        raise recipe_error([RecipeIssue(source, line, "<yaml>", f"malformed YAML: {problem}")]) from exc
    if node is None or not isinstance(doc, dict):
        raise recipe_error([RecipeIssue(source, 1, "<top level>", "expected a mapping of recipe fields")])
    lines: dict[tuple[Any, ...], int] = {}
    yaml_line_map(node, (), lines)
    version = doc.get("schema_version")
    if version != SCHEMA_VERSION:
        raise recipe_error(
            [
                RecipeIssue(
                    source,
                    nearest_line(lines, ("schema_version",)),
                    "schema_version",
                    f"expected {SCHEMA_VERSION} (this station reads recipe format {SCHEMA_VERSION}), "
                    f"got {version!r}",
                )
            ]
        )
    try:
        recipe = Recipe.model_validate(doc)
    except ValidationError as exc:
        issues = []
        for err in exc.errors(include_url=False):
            loc = tuple(err["loc"])
            msg = err["msg"]
            if err["type"] == "extra_forbidden":
                msg = "unknown field (check the spelling against `station recipe schema`)"
            elif err["type"] == "missing":
                msg = "required field is missing"
            issues.append(RecipeIssue(source, nearest_line(lines, loc), field_name(loc), msg))
        raise recipe_error(issues) from exc
    issues = [
        RecipeIssue(source, nearest_line(lines, loc), field_name(loc), msg)
        for loc, msg in check_references(recipe)
    ]
    if issues:
        raise recipe_error(issues)
    return ParsedRecipe(recipe, text, source, lines)


def load_recipe(path: str | Path) -> Recipe:
    return read_recipe(path).recipe


def read_recipe(path: str | Path) -> ParsedRecipe:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise RecipeError(f"{p}: no such recipe file", detail={"file": str(p)}) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise RecipeError(f"{p}: cannot read the recipe ({exc})", detail={"file": str(p)}) from exc
    return parse_recipe_document(text, str(p))


def recipe_hash(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# ------------------------------------------------------------------------------- references and sections


def _polyline_length(points: FloatArray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


def check_references(recipe: Recipe) -> list[tuple[tuple[Any, ...], str]]:
    """Names that must resolve and stretches that must lie on their seam: (location, message) pairs."""
    problems: list[tuple[tuple[Any, ...], str]] = []
    seen: set[str] = set()
    for i, seam in enumerate(recipe.seams):
        if seam.id in seen:
            problems.append((("seams", i, "id"), f"duplicate seam id {seam.id!r}"))
        seen.add(seam.id)
        if seam.bead not in recipe.beads:
            problems.append(
                (("seams", i, "bead"), f"unknown bead spec {seam.bead!r}; defined: {sorted(recipe.beads)}")
            )
        normal = np.asarray(seam.normal, dtype=float)
        if np.linalg.norm(normal) < 1e-9:
            problems.append((("seams", i, "normal"), "the surface normal must not be the zero vector"))
        else:
            pts = np.asarray(seam.path.points, dtype=float)
            for j, seg in enumerate(np.diff(pts, axis=0)):
                t = seg / max(float(np.linalg.norm(seg)), 1e-12)
                if np.linalg.norm(np.cross(normal / np.linalg.norm(normal), t)) < 1e-3:
                    problems.append(
                        (("seams", i, "path", "points", j + 1), "the path runs along the surface normal here")
                    )
                    break
        length = _polyline_length(np.asarray(seam.path.points, dtype=float))
        if seam.path.start_offset_mm > length:
            problems.append(
                (("seams", i, "path", "start_offset_mm"), f"beyond the seam end ({length:.1f} mm)")
            )
        elif (length - seam.path.start_offset_mm) / seam.path.pitch_mm >= MAX_SECTIONS_PER_SEAM:
            problems.append(
                (
                    ("seams", i, "path", "pitch_mm"),
                    f"{length:.1f} mm at this pitch is more than {MAX_SECTIONS_PER_SEAM} sections",
                )
            )
        ordered = sorted(seam.segments, key=lambda s: s.from_mm)
        for j, seg in enumerate(seam.segments):
            if seg.bead is not None and seg.bead not in recipe.beads:
                problems.append((("seams", i, "segments", j, "bead"), f"unknown bead spec {seg.bead!r}"))
            if seg.to_mm > length + 1e-6:
                problems.append(
                    (
                        ("seams", i, "segments", j, "to_mm"),
                        f"beyond the seam end ({length:.1f} mm along the path)",
                    )
                )
        for a, b in itertools.pairwise(ordered):
            if b.from_mm < a.to_mm:
                j = seam.segments.index(b)
                problems.append(
                    (("seams", i, "segments", j, "from_mm"), f"overlaps the segment ending at {a.to_mm} mm")
                )
    return problems


@dataclass(frozen=True)
class SectionSpec:
    """One measured section, in the part frame: where it is on its seam and what bead it expects."""

    section_id: str
    seam_id: str
    seam_index: int
    path_segment: int
    index: int
    s_mm: float
    point_part_mm: FloatArray
    tangent_part: FloatArray
    normal_part: FloatArray
    bead_expected: bool
    bead_name: str
    bead: BeadSpec
    measure: MeasureParams


def _sample_polyline(points: FloatArray, s_values: FloatArray) -> tuple[FloatArray, FloatArray, np.ndarray]:
    seg = np.diff(points, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    idx = np.clip(np.searchsorted(cum, s_values, side="right") - 1, 0, len(seg) - 1)
    frac = (s_values - cum[idx]) / seg_len[idx]
    pts = points[idx] + frac[:, None] * seg[idx]
    tangents = seg[idx] / seg_len[idx][:, None]
    return pts, tangents, idx


def resolve_sections(recipe: Recipe) -> list[SectionSpec]:
    """Every section of every seam in run order, with the bead spec that applies there."""
    out: list[SectionSpec] = []
    for seam_index, seam in enumerate(recipe.seams):
        pts = np.asarray(seam.path.points, dtype=float)
        length = _polyline_length(pts)
        count = math.floor((length - seam.path.start_offset_mm) / seam.path.pitch_mm + 1e-9) + 1
        s_values = seam.path.start_offset_mm + seam.path.pitch_mm * np.arange(count, dtype=np.float64)
        positions, tangents, seg_idx = _sample_polyline(pts, s_values)
        n0 = np.asarray(seam.normal, dtype=float)
        for k, s in enumerate(s_values):
            t = tangents[k]
            n = n0 - np.dot(n0, t) * t
            if np.linalg.norm(n) < 1e-6:
                raise RecipeError(
                    f"seam {seam.id}: the surface normal is parallel to the path at s = {s:.1f} mm",
                    detail={"field": f"seams.{seam.id}.normal"},
                )
            n = n / np.linalg.norm(n)
            bead_name, expected = seam.bead, True
            measure = seam.measure or recipe.measure
            for seg in seam.segments:
                if seg.from_mm - 1e-9 <= s <= seg.to_mm + 1e-9:
                    bead_name = seg.bead or seam.bead
                    expected = seg.bead_expected
                    measure = seg.measure or measure
            out.append(
                SectionSpec(
                    section_id=f"{seam.id}:{k:03d}",
                    seam_id=seam.id,
                    seam_index=seam_index,
                    path_segment=int(seg_idx[k]),
                    index=k,
                    s_mm=float(s),
                    point_part_mm=positions[k],
                    tangent_part=t,
                    normal_part=n,
                    bead_expected=expected,
                    bead_name=bead_name,
                    bead=recipe.beads[bead_name],
                    measure=measure,
                )
            )
    return out
