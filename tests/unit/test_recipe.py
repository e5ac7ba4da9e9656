"""Recipes: parse errors name file, line and field; static checks refuse what the cell cannot do; mutations
of a valid recipe never crash the parser."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from station.config import load_config
from station.errors import RecipeError
from station.recipe import (
    json_schema,
    load_recipe,
    parse_recipe_document,
    parse_recipe_text,
    resolve_sections,
)
from station.run.plan import plan_run, trapezoid_time_s, validate
from tests.unit.test_run_engine import CAM2TCP, CONFIG, RECIPE

REPO = Path(__file__).resolve().parents[2]


def _error(text: str) -> RecipeError:
    with pytest.raises(RecipeError) as info:
        parse_recipe_text(text, "bad.yaml")
    return info.value


def test_valid_recipe_resolves_sections_along_the_path_with_segment_overrides() -> None:
    text = RECIPE.replace(
        "path: {points: [[0, 0, 0], [200, 0, 0]], pitch_mm: 10}",
        "path: {points: [[0, 0, 0], [100, 0, 0], [100, 50, 0]], pitch_mm: 10}\n"
        "    segments: [{from_mm: 40, to_mm: 60, bead_expected: false}]",
    )
    sections = resolve_sections(parse_recipe_text(text))
    assert [s.s_mm for s in sections] == [10.0 * k for k in range(16)]
    assert [s.section_id for s in sections[:2]] == ["s1:000", "s1:001"]
    assert [s.bead_expected for s in sections[3:8]] == [True, False, False, False, True]
    assert np.allclose(sections[12].point_part_mm, [100.0, 20.0, 0.0])
    assert np.allclose(sections[12].tangent_part, [0.0, 1.0, 0.0])


@pytest.mark.parametrize(
    ("mutate", "line", "field", "words"),
    [
        (
            lambda t: t.replace("pitch_mm: 10}", "pitch_mm: 10, pich: 3}"),
            16,
            "seams[0].path.pich",
            "unknown field",
        ),
        (lambda t: t.replace("schema_version: 1", "schema_version: 2"), 2, "schema_version", "expected 1"),
        (
            lambda t: t.replace("      height_mm: {min: 2.4, max: 3.6}\n", ""),
            9,
            "beads.std.tolerances.height_mm",
            "missing",
        ),
        (lambda t: t.replace("bead: std", "bead: wide"), 15, "seams[0].bead", "unknown bead spec"),
        (
            lambda t: t.replace("width_mm: {min: 7.0, max: 9.0}", "width_mm: {min: 9.5, max: 9.0}"),
            10,
            "beads.std.tolerances.width_mm",
            "must not exceed",
        ),
        (lambda t: t.replace("speed_mm_s: 200", "speed_mm_s: -5"), 5, "motion.speed_mm_s", "greater than 0"),
        (lambda t: t.replace("[200, 0, 0]]", "[200, 0]]"), 16, "seams[0].path.points[1]", "at least 3"),
        # finite but absurd: its square overflowed the path's length to inf (numpy warned, nothing refused)
        (
            lambda t: t.replace("[200, 0, 0]]", "[2.0e+300, 0, 0]]"),
            16,
            "seams[0].path.points[1][0]",
            "less than or equal to 100000",
        ),
    ],
)
def test_invalid_recipes_name_file_line_and_field(mutate, line, field, words) -> None:  # type: ignore[no-untyped-def]
    err = _error(mutate(RECIPE))
    assert err.detail["file"] == "bad.yaml"
    assert err.detail["field"] == field
    assert err.detail["line"] == line
    assert words in str(err)


def test_malformed_yaml_names_the_line() -> None:
    err = _error(RECIPE.replace("seams:\n", "seams: [\n"))
    assert err.detail["field"] == "<yaml>"
    assert err.detail["line"] is not None and err.detail["line"] >= 14
    assert "malformed YAML" in str(err)


def test_segment_beyond_the_seam_end_is_refused() -> None:
    text = RECIPE.replace(
        "pitch_mm: 10}", "pitch_mm: 10}\n    segments: [{from_mm: 150, to_mm: 250, bead_expected: false}]"
    )
    err = _error(text)
    assert err.detail["field"] == "seams[0].segments[0].to_mm"
    assert "beyond the seam end" in str(err)


def test_missing_file_is_a_recipe_error(tmp_path: Path) -> None:
    with pytest.raises(RecipeError, match="no such recipe file"):
        load_recipe(tmp_path / "nope.yaml")


def test_json_schema_exports_and_names_the_fields() -> None:
    schema = json_schema()
    assert schema["properties"]["schema_version"]["const"] == 1
    assert {"part", "beads", "seams"} <= set(schema["required"])
    json.dumps(schema)


@pytest.fixture
def cell(tmp_path: Path):  # type: ignore[no-untyped-def]
    (tmp_path / "cell.yaml").write_text(CONFIG)
    return load_config(tmp_path / "cell.yaml").config


def test_static_checks_refuse_speed_workspace_and_unreachable_poses(cell) -> None:  # type: ignore[no-untyped-def]
    good = validate(parse_recipe_document(RECIPE, "r.yaml"), cell, CAM2TCP)
    assert good.ok, good.issues
    too_fast = validate(
        parse_recipe_document(RECIPE.replace("speed_mm_s: 200", "speed_mm_s: 900"), "r.yaml"), cell, CAM2TCP
    )
    assert [i.field for i in too_fast.issues] == ["motion.speed_mm_s"] and too_fast.issues[0].line == 5
    outside = RECIPE.replace("[450, -100, 20, 0, 0, 0.3]", "[900, -100, 20, 0, 0, 0.3]")
    bad = validate(parse_recipe_document(outside, "r.yaml"), cell, CAM2TCP)
    assert any("outside the workspace box" in i.message for i in bad.issues)
    assert bad.issues[0].field.startswith(("seams[0].path.points", "motion."))
    with pytest.raises(RecipeError):
        bad.raise_if_invalid()
    wide = cell.model_copy(
        update={
            "limits": cell.limits.model_copy(
                update={"workspace_max_mm": [5000, 5000, 5000], "workspace_min_mm": [-5000, -5000, -5000]}
            )
        }
    )
    far = RECIPE.replace("[450, -100, 20, 0, 0, 0.3]", "[2500, -100, 20, 0, 0, 0.3]")
    unreachable = validate(parse_recipe_document(far, "r.yaml"), wide, CAM2TCP)
    assert unreachable.issues and "cannot reach" in unreachable.issues[0].message


def test_plan_puts_the_view_point_on_the_seam_and_estimates_the_duration(cell) -> None:  # type: ignore[no-untyped-def]
    recipe = parse_recipe_text(RECIPE)
    plan = plan_run(recipe, cell, CAM2TCP)
    for p in plan.sections:
        cam2base = p.tcp2base @ CAM2TCP
        view_base = cam2base[:3, :3] @ np.array([0.0, 0.0, 200.0]) + cam2base[:3, 3]
        assert np.allclose(view_base, p.point_base_mm, atol=1e-9)
        assert np.allclose(cam2base[:3, :3] @ np.array([0.0, 1.0, 0.0]), p.tangent_base, atol=1e-9)
    assert [m.kind for m in plan.moves][:2] == ["approach", "section"] and plan.moves[-1].kind == "retract"
    est = plan.estimate
    # 30 mm approach + 20 x 10 mm + 30 mm retract at 200 mm/s, 1000 mm/s^2: triangular profiles
    expected = 2 * trapezoid_time_s(30.0, 200, 1000) + 20 * trapezoid_time_s(10.0, 200, 1000)
    assert est["motion_s"] == pytest.approx(expected)
    assert est["path_mm"] == pytest.approx(260.0)


def test_trapezoid_time_matches_the_closed_form() -> None:
    assert trapezoid_time_s(100.0, 100.0, 1000.0) == pytest.approx(1.0 + 0.1)
    assert trapezoid_time_s(4.0, 100.0, 1000.0) == pytest.approx(2 * np.sqrt(4.0 / 1000.0))
    assert trapezoid_time_s(0.0, 100.0, 1000.0) == 0.0


def test_the_shipped_recipes_parse() -> None:
    for path in sorted((REPO / "recipes").glob("*.yaml")):
        assert resolve_sections(load_recipe(path))


# ------------------------------------------------------------------------------------ mutation testing

_BASE = yaml.safe_load(RECIPE)
_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.lists(st.floats(-1e4, 1e4), max_size=4),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


def _paths(doc: object, prefix: tuple = ()) -> list[tuple]:  # type: ignore[type-arg]
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


_ALL_PATHS = _paths(_BASE)[1:]


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(_ALL_PATHS), _VALUES, st.booleans()), min_size=1, max_size=4))
def test_mutated_recipes_never_crash_the_parser(mutations) -> None:  # type: ignore[no-untyped-def]
    import copy

    doc = copy.deepcopy(_BASE)
    for path, value, delete in mutations:
        node = doc
        try:
            for key in path[:-1]:
                node = node[key]
            if delete and isinstance(node, dict):
                node.pop(path[-1], None)
            else:
                node[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue
    text = yaml.safe_dump(doc)
    try:
        recipe = parse_recipe_text(text, "mutant.yaml")
    except RecipeError as exc:
        assert exc.detail["file"] == "mutant.yaml"
        assert exc.detail["field"]
        return
    assert resolve_sections(recipe)


def test_the_committed_json_schema_is_current() -> None:
    committed = json.loads((REPO / "recipes" / "recipe.schema.json").read_text())
    assert committed == json.loads(json.dumps(json_schema())), "regenerate: station recipe schema --out ..."


def test_validate_cli_refuses_an_invalid_recipe_with_file_line_and_field(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    from station.cli import main

    (tmp_path / "cell.yaml").write_text(CONFIG)
    from station.calibration.files import HandEyeCalibration, StereoCalibration, save_hand_eye, save_stereo
    from tests.conftest import converging_rig

    save_stereo(tmp_path / "stereo.yaml", StereoCalibration(converging_rig(), 0.2))
    save_hand_eye(tmp_path / "hand_eye.yaml", HandEyeCalibration(CAM2TCP, "test"))
    bad = tmp_path / "bad.yaml"
    bad.write_text(RECIPE.replace("speed_mm_s: 200", "speed_mm_s: 900"))
    assert main(["validate", str(bad), "--config", str(tmp_path / "cell.yaml")]) == 2
    assert f"{bad}:5: motion.speed_mm_s" in capsys.readouterr().err
    good = tmp_path / "good.yaml"
    good.write_text(RECIPE)
    assert main(["validate", str(good), "--config", str(tmp_path / "cell.yaml"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["ok"] and len(doc["sections"]) == 21 and doc["estimate"]["total_s"] > 0
