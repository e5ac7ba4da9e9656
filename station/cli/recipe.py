"""``station recipe``: the recipe format: its JSON Schema for editors, and a recipe's sections."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _schema(args: argparse.Namespace) -> int:
    from station.recipe import json_schema

    text = json.dumps(json_schema(), indent=2) + "\n"
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
        print(f"wrote {args.out}")
    else:
        print(text, end="")
    return 0


def _sections(args: argparse.Namespace) -> int:
    from station.cli._output import emit_json
    from station.recipe import read_recipe, resolve_sections

    parsed = read_recipe(args.recipe)
    rows = [
        {
            "id": s.section_id,
            "seam": s.seam_id,
            "s_mm": s.s_mm,
            "point_part_mm": s.point_part_mm,
            "bead_expected": s.bead_expected,
            "bead": s.bead_name,
        }
        for s in resolve_sections(parsed.recipe)
    ]
    if args.json:
        emit_json({"recipe": parsed.recipe.name, "sha256": parsed.sha256, "sections": rows})
        return 0
    for r in rows:
        x, y, z = (float(v) for v in np.asarray(r["point_part_mm"]))
        print(
            f"{r['id']:>14s}  s={r['s_mm']:7.1f} mm  part ({x:8.2f}, {y:8.2f}, {z:7.2f})  "
            f"bead {r['bead']}{'' if r['bead_expected'] else ' (none expected)'}"
        )
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("recipe", help="recipe format: JSON Schema, sections of a recipe")
    verbs = p.add_subparsers(dest="recipe_verb", metavar="ACTION", required=True)
    s = verbs.add_parser("schema", help="print (or write) the JSON Schema of the recipe format")
    s.add_argument("--out", help="write to this file instead of stdout")
    s.set_defaults(handler=_schema)
    sec = verbs.add_parser("sections", help="list the sections a recipe measures (parse only)")
    sec.add_argument("recipe")
    sec.add_argument("--json", action="store_true", help="print one JSON document")
    sec.set_defaults(handler=_sections)
