"""From a recipe and a cell to a motion plan; static checks (stage 2) and the duration estimate (stage 3).

Each section's TCP pose follows from three things: the section's place on the seam (point, tangent,
surface normal, in the base through ``part2base``), where the rig wants the seam in its camera frame (the
config's ``view``), and the hand-eye ``cam2tcp``. The view frame in the camera and the seam frame on the
part are made to coincide: ``cam2base = seam2base @ inv(view2cam)``, ``tcp2base = cam2base @ inv(cam2tcp)``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from station.config import CellConfig, Limits, View, workspace_contains
from station.errors import RecipeError
from station.geometry import FloatArray, invert, make_transform, transform_points
from station.recipe import ParsedRecipe, Recipe, RecipeIssue, SectionSpec, recipe_error, resolve_sections


def _frame(x_axis: FloatArray, z_axis: FloatArray, origin: FloatArray) -> FloatArray:
    """Right-handed frame with x along ``x_axis`` and z along ``z_axis`` made orthogonal to it."""
    x = np.asarray(x_axis, dtype=float)
    x = x / np.linalg.norm(x)
    z = np.asarray(z_axis, dtype=float)
    z = z - np.dot(z, x) * x
    z = z / np.linalg.norm(z)
    y = np.cross(z, x)
    return make_transform(np.column_stack([x, y, z]), origin)


def view2cam(view: View) -> FloatArray:
    return _frame(
        np.asarray(view.seam_direction_cam),
        np.asarray(view.surface_normal_cam),
        np.asarray(view.point_cam_mm),
    )


@dataclass(frozen=True)
class PlannedSection:
    spec: SectionSpec
    tcp2base: FloatArray
    point_base_mm: FloatArray
    tangent_base: FloatArray
    normal_base: FloatArray

    @property
    def lateral_base(self) -> FloatArray:
        """Unit vector across the seam on the surface: offsets of the bead centre are measured along it."""
        out: FloatArray = np.cross(self.normal_base, self.tangent_base)
        return out


@dataclass(frozen=True)
class Move:
    kind: Literal["approach", "section", "retract"]
    tcp2base: FloatArray
    section: int | None = None  # index into Plan.sections
    seam_index: int = 0


@dataclass
class Plan:
    recipe: Recipe
    sections: list[PlannedSection]
    moves: list[Move]
    estimate: dict[str, float] = field(default_factory=dict)

    def path_points_mm(self) -> FloatArray:
        return np.array([m.tcp2base[:3, 3] for m in self.moves])

    def moves_for(self, todo: set[int]) -> list[Move]:
        return build_moves(self.recipe, self.sections, todo)

    def pitch_by_seam(self) -> dict[str, float]:
        return {s.id: s.path.pitch_mm for s in self.recipe.seams}


def plan_run(recipe: Recipe, config: CellConfig, cam2tcp: FloatArray) -> Plan:
    part2base = recipe.part2base
    v2c = view2cam(config.view)
    tcp_from_cam = invert(np.asarray(cam2tcp, dtype=float))
    planned: list[PlannedSection] = []
    for spec in resolve_sections(recipe):
        p = transform_points(part2base, spec.point_part_mm)[0]
        t = part2base[:3, :3] @ spec.tangent_part
        n = part2base[:3, :3] @ spec.normal_part
        seam2base = _frame(t, n, p)
        cam2base = seam2base @ invert(v2c)
        planned.append(PlannedSection(spec, cam2base @ tcp_from_cam, p, t, n))
    moves = build_moves(recipe, planned, None)
    plan = Plan(recipe, planned, moves)
    plan.estimate = estimate_duration(plan, config.measure.capture_overhead_s)
    return plan


def build_moves(recipe: Recipe, planned: list[PlannedSection], todo: set[int] | None) -> list[Move]:
    """Approach, sections, retract per seam; with ``todo`` only those sections (a resumed run)."""
    moves: list[Move] = []
    m = recipe.motion
    for seam_index in range(len(recipe.seams)):
        idx = [
            i
            for i, s in enumerate(planned)
            if s.spec.seam_index == seam_index and (todo is None or i in todo)
        ]
        if not idx:
            continue
        first, last = planned[idx[0]], planned[idx[-1]]
        moves.append(
            Move("approach", _offset(first.tcp2base, first.normal_base, m.approach_mm), None, seam_index)
        )
        moves.extend(Move("section", planned[i].tcp2base, i, seam_index) for i in idx)
        moves.append(
            Move("retract", _offset(last.tcp2base, last.normal_base, m.retract_mm), None, seam_index)
        )
    return moves


def _offset(tcp2base: FloatArray, direction: FloatArray, distance_mm: float) -> FloatArray:
    out = np.array(tcp2base, dtype=float)
    out[:3, 3] += distance_mm * np.asarray(direction, dtype=float)
    return out


def trapezoid_time_s(distance_mm: float, speed_mm_s: float, accel_mm_s2: float) -> float:
    """Time of a rest-to-rest linear move with a trapezoidal (or triangular) speed profile."""
    if distance_mm <= 0:
        return 0.0
    if distance_mm >= speed_mm_s**2 / accel_mm_s2:
        return distance_mm / speed_mm_s + speed_mm_s / accel_mm_s2
    return 2.0 * math.sqrt(distance_mm / accel_mm_s2)


def estimate_duration(plan: Plan, capture_overhead_s: float) -> dict[str, float]:
    """Pure motion and settle time of the plan (from its first approach), and the total with capture."""
    m = plan.recipe.motion
    pts = plan.path_points_mm()
    motion_s = sum(
        trapezoid_time_s(float(np.linalg.norm(b - a)), m.speed_mm_s, m.accel_mm_s2)
        for a, b in itertools.pairwise(pts)
    )
    n = len(plan.sections)
    settle_s = n * m.settle_s
    path_mm = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))) if len(pts) > 1 else 0.0
    return {
        "sections": float(n),
        "path_mm": path_mm,
        "motion_s": motion_s,
        "settle_s": settle_s,
        "motion_and_settle_s": motion_s + settle_s,
        "capture_s": n * capture_overhead_s,
        "total_s": motion_s + settle_s + n * capture_overhead_s,
    }


# ------------------------------------------------------------------------------------------ static checks


def _section_loc(spec: SectionSpec) -> tuple[Any, ...]:
    return ("seams", spec.seam_index, "path", "points", spec.path_segment)


def check_limits(parsed: ParsedRecipe, limits: Limits) -> list[RecipeIssue]:
    m = parsed.recipe.motion
    issues = []
    if m.speed_mm_s > limits.max_speed_mm_s:
        issues.append(
            parsed.issue(
                ("motion", "speed_mm_s"),
                f"{m.speed_mm_s} mm/s exceeds the cell's max_speed_mm_s {limits.max_speed_mm_s}",
            )
        )
    if m.accel_mm_s2 > limits.max_accel_mm_s2:
        issues.append(
            parsed.issue(
                ("motion", "accel_mm_s2"),
                f"{m.accel_mm_s2} mm/s^2 exceeds the cell's max_accel_mm_s2 {limits.max_accel_mm_s2}",
            )
        )
    return issues


def check_workspace(parsed: ParsedRecipe, plan: Plan, limits: Limits) -> list[RecipeIssue]:
    issues = []
    inside = workspace_contains(limits, plan.path_points_mm())
    for move, ok in zip(plan.moves, inside, strict=True):
        if ok:
            continue
        xyz = np.round(move.tcp2base[:3, 3], 1).tolist()
        if move.section is not None:
            spec = plan.sections[move.section].spec
            loc = _section_loc(spec)
            what = f"section {spec.section_id} (s = {spec.s_mm:.1f} mm)"
        else:
            loc = ("motion", f"{move.kind}_mm")
            what = f"the {move.kind} point of seam {plan.recipe.seams[move.seam_index].id}"
        issues.append(
            parsed.issue(
                loc,
                f"{what}: TCP at {xyz} mm is outside the workspace box "
                f"{limits.workspace_min_mm}..{limits.workspace_max_mm}",
            )
        )
    return issues


def check_reachability(
    parsed: ParsedRecipe, plan: Plan, config: CellConfig, step_mm: float = 20.0
) -> list[RecipeIssue]:
    """Every target and points along every linear move must have an inverse-kinematics solution."""
    from station.kinematics import get_model, reachable

    model = get_model(config.robot.model)
    tcp2flange = config.tcp2flange
    issues = []
    previous: FloatArray | None = None
    for move in plan.moves:
        targets = [move.tcp2base]
        if previous is not None:
            d = float(np.linalg.norm(move.tcp2base[:3, 3] - previous[:3, 3]))
            for f in np.linspace(0.0, 1.0, max(2, math.ceil(d / step_mm) + 1))[1:-1]:
                mid = np.array(move.tcp2base)
                mid[:3, 3] = (1 - f) * previous[:3, 3] + f * move.tcp2base[:3, 3]
                targets.append(mid)
        previous = move.tcp2base
        bad = [t for t in targets if not reachable(model, t, tcp2flange)]
        if not bad:
            continue
        xyz = np.round(bad[0][:3, 3], 1).tolist()
        if move.section is not None:
            spec = plan.sections[move.section].spec
            loc, what = _section_loc(spec), f"section {spec.section_id} (s = {spec.s_mm:.1f} mm)"
        else:
            loc = ("motion", f"{move.kind}_mm")
            what = f"the {move.kind} of seam {plan.recipe.seams[move.seam_index].id}"
        issues.append(
            parsed.issue(loc, f"{what}: {config.robot.model} cannot reach the TCP pose at {xyz} mm")
        )
    return issues


@dataclass
class ValidationReport:
    plan: Plan
    issues: list[RecipeIssue]

    @property
    def ok(self) -> bool:
        return not self.issues

    def raise_if_invalid(self) -> None:
        if self.issues:
            raise recipe_error(self.issues)

    def summary(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "recipe": self.plan.recipe.name,
            "part": self.plan.recipe.part.id,
            "seams": [s.id for s in self.plan.recipe.seams],
            "issues": [str(i) for i in self.issues],
            "estimate": self.plan.estimate,
            "path_tcp_mm": np.round(self.plan.path_points_mm(), 3).tolist(),
            "sections": [
                {
                    "id": p.spec.section_id,
                    "s_mm": p.spec.s_mm,
                    "point_base_mm": np.round(p.point_base_mm, 3).tolist(),
                    "bead_expected": p.spec.bead_expected,
                    "bead": p.spec.bead_name,
                }
                for p in self.plan.sections
            ],
        }


def validate(parsed: ParsedRecipe, config: CellConfig, cam2tcp: FloatArray) -> ValidationReport:
    """Stages 2 and 3: limits, workspace and reachability on the plan, then the duration estimate."""
    try:
        plan = plan_run(parsed.recipe, config, cam2tcp)
    except RecipeError:
        raise
    issues = check_limits(parsed, config.limits)
    issues += check_workspace(parsed, plan, config.limits)
    if not issues:
        issues += check_reachability(parsed, plan, config)
    return ValidationReport(plan, issues)
