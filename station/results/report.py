"""The run report a quality engineer reads: one self-contained HTML file, plus the data exports beside it.

Contents: the part verdict and why; a summary (sections by verdict, statistics and Cp/Cpk of width and
height against their bands, cycle time); plots of width, height, area and path offset along each seam with
the tolerance bands and the defects shaded; the defect list with stripe thumbnails; every section; the
calibration, model and software versions the run used. Plots are PNGs (matplotlib, Agg) embedded as data
URIs so the file opens anywhere without a network.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from station.recipe import parse_recipe_text
from station.results.exports import write_csv, write_json, write_ply
from station.results.store import Store

METRICS = (
    ("width_mm", "width (mm)"),
    ("height_mm", "height (mm)"),
    ("area_mm2", "area (mm²)"),
    ("offset_mm", "path offset (mm)"),
)
COLOURS = {"OK": "#2a9d3c", "NOK": "#d62828", "NOT_MEASURED": "#e69b14", None: "#888888"}


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return html.escape(str(v))


def _png_uri(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _bands(recipe_text: str) -> dict[str, dict[str, Any]]:
    """Per bead spec name: the band (min, max) and nominal of each metric."""
    recipe = parse_recipe_text(recipe_text, "<stored recipe>")
    out: dict[str, dict[str, Any]] = {}
    for name, spec in recipe.beads.items():
        tol = spec.tolerances
        out[name] = {
            "width_mm": (tol.width_mm, spec.nominal.width_mm),
            "height_mm": (tol.height_mm, spec.nominal.height_mm),
            "area_mm2": (tol.area_mm2, spec.nominal.area_mm2),
            "offset_mm": (tol.offset_mm, 0.0),
        }
    return out


def seam_plot_png(
    seam_id: str, rows: list[dict[str, Any]], bands: dict[str, dict[str, Any]], defects: list[dict[str, Any]]
) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [
        (metric, label)
        for metric, label in METRICS
        if any(r[metric] is not None for r in rows)
        or any(np.isfinite(_band_edge(bands, r, metric, e)) for r in rows for e in ("min", "max"))
    ] or list(METRICS[:2])
    fig, axes = plt.subplots(len(shown), 1, figsize=(9.5, 2.2 * len(shown) + 0.6), sharex=True, squeeze=False)
    axes = axes[:, 0]
    s = np.array([r["s_mm"] for r in rows], dtype=float)
    for ax, (metric, label) in zip(axes, shown, strict=True):
        # tolerance band: stepwise along the seam, since segments may use another bead spec
        lo = np.array([_band_edge(bands, r, metric, "min") for r in rows], dtype=float)
        hi = np.array([_band_edge(bands, r, metric, "max") for r in rows], dtype=float)
        nom = np.array([_nominal(bands, r, metric) for r in rows], dtype=float)
        if np.any(np.isfinite(lo)) or np.any(np.isfinite(hi)):
            vals = np.array([r[metric] if r[metric] is not None else np.nan for r in rows], dtype=float)
            finite = vals[np.isfinite(vals)]
            span_lo = (
                np.nanmin(np.concatenate([finite, lo[np.isfinite(lo)]]))
                if finite.size or np.isfinite(lo).any()
                else 0.0
            )
            span_hi = (
                np.nanmax(np.concatenate([finite, hi[np.isfinite(hi)]]))
                if finite.size or np.isfinite(hi).any()
                else 1.0
            )
            pad = 0.15 * max(span_hi - span_lo, 1e-3)
            ax.fill_between(
                s,
                np.where(np.isfinite(lo), lo, span_lo - pad),
                np.where(np.isfinite(hi), hi, span_hi + pad),
                step="mid",
                color="#2a9d3c",
                alpha=0.12,
                label="tolerance band",
            )
            ax.step(s, lo, where="mid", color="#2a9d3c", lw=0.8)
            ax.step(s, hi, where="mid", color="#2a9d3c", lw=0.8)
        if np.any(np.isfinite(nom)):
            ax.step(s, nom, where="mid", color="#555555", lw=0.8, ls="--", label="nominal")
        for d in defects:
            x0, x1 = d["detail"].get("extent_mm", [d["s_start_mm"], d["s_end_mm"]])
            ax.axvspan(x0, x1, color="#d62828" if d["kind"] != "not_measured" else "#e69b14", alpha=0.10)
        ys = [r[metric] for r in rows]
        xs_ok = [(x, y, r["verdict"]) for x, y, r in zip(s, ys, rows, strict=True) if y is not None]
        if xs_ok:
            line = np.array([np.nan if y is None else y for y in ys], dtype=float)
            ax.plot(s, line, color="#333333", lw=0.8)  # broken where nothing was measured
            ax.scatter(
                [p[0] for p in xs_ok],
                [p[1] for p in xs_ok],
                c=[COLOURS.get(p[2], "#888888") for p in xs_ok],
                s=18,
                zorder=3,
            )
        for x, r in zip(s, rows, strict=True):
            if r["status"] in ("no_bead", "not_measured") and r["bead_expected"]:
                ax.axvline(x, color=COLOURS.get(r["verdict"], "#888"), lw=1.2, alpha=0.6)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_title(f"seam {seam_id}: bead along the seam (red lines and shading: defects)")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("position along the seam s (mm)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def _band_edge(bands: dict[str, dict[str, Any]], row: dict[str, Any], metric: str, edge: str) -> float:
    band = bands.get(row["data"].get("bead", ""), {}).get(metric, (None, None))[0]
    if band is None or not row["bead_expected"]:
        return float("nan")
    v = getattr(band, edge)
    return float("nan") if v is None else float(v)


def _nominal(bands: dict[str, dict[str, Any]], row: dict[str, Any], metric: str) -> float:
    nom = bands.get(row["data"].get("bead", ""), {}).get(metric, (None, None))[1]
    return float("nan") if nom is None or not row["bead_expected"] else float(nom)


def capability(values: list[float], lo: float | None, hi: float | None) -> dict[str, float | None]:
    """Mean, standard deviation, Cp and Cpk of one characteristic against its band (SPC)."""
    arr = np.asarray(values, dtype=float)
    if arr.size < 2:
        return {
            "n": float(arr.size),
            "mean": float(arr.mean()) if arr.size else None,
            "std": None,
            "cp": None,
            "cpk": None,
        }
    mean, std = float(arr.mean()), float(arr.std(ddof=1))
    cp = (hi - lo) / (6 * std) if lo is not None and hi is not None and std > 0 else None
    sides = [
        x
        for x in (
            (hi - mean) / (3 * std) if hi is not None and std > 0 else None,
            (mean - lo) / (3 * std) if lo is not None and std > 0 else None,
        )
        if x is not None
    ]
    return {
        "n": float(arr.size),
        "mean": mean,
        "std": std,
        "min": float(arr.min()),
        "max": float(arr.max()),
        "cp": cp,
        "cpk": min(sides) if sides else None,
    }


def volume_mm3(rows: list[dict[str, Any]]) -> float | None:
    """Bead volume along a seam: the cross-section area integrated over s (trapezoids between measured
    neighbours; a stretch with no bead counts zero, a stretch not measured is left out)."""
    pts = sorted(
        (r["s_mm"], r["area_mm2"] if r["status"] == "measured" else 0.0)
        for r in rows
        if r["status"] == "no_bead" or (r["status"] == "measured" and r["area_mm2"] is not None)
    )
    if len(pts) < 2 or all(a == 0.0 for _, a in pts):
        return None
    s, a = np.array(pts).T
    return float(np.sum(0.5 * (a[1:] + a[:-1]) * np.diff(s)))


def build_report(store: Store, run_id: int, out_dir: str | Path) -> dict[str, Any]:
    """Write report.html, sections.csv, sections.json and bead.ply into ``out_dir``; return a summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run = store.run_doc(run_id)
    sections = store.sections(run_id)
    defects = store.defects(run_id)
    thumbs = {a["section_id"]: a["data"] for a in store.artefacts(run_id, "thumbnail")}
    bands = _bands(run["recipe_text"])
    files = {
        "csv": write_csv(out / "sections.csv", run_id, sections),
        "json": write_json(out / "sections.json", run, sections, defects),
        "ply": write_ply(out / "bead.ply", sections),
    }
    seams: dict[str, list[dict[str, Any]]] = {}
    for r in sections:
        seams.setdefault(r["seam_id"], []).append(r)
    plots = {
        seam: seam_plot_png(
            seam, sorted(rows, key=lambda r: r["s_mm"]), bands, [d for d in defects if d["seam_id"] == seam]
        )
        for seam, rows in seams.items()
    }
    counts = {v: sum(1 for r in sections if r["verdict"] == v) for v in ("OK", "NOK", "NOT_MEASURED")}
    volumes = {seam: volume_mm3(rows) for seam, rows in seams.items()}
    stats = {}
    for metric in ("width_mm", "height_mm", "area_mm2", "offset_mm"):
        vals = [r[metric] for r in sections if r[metric] is not None and r["bead_expected"]]
        name = next(iter(bands), None)
        band = bands[name][metric][0] if name else None
        stats[metric] = (
            capability(vals, getattr(band, "min", None), getattr(band, "max", None)) if vals else None
        )
    timing = run.get("timing") or {}
    n_done = max(1, sum(1 for r in sections if r.get("copied_from") is None))
    per_min = 60.0 * n_done / timing["total_s"] if timing.get("total_s") else None
    summary = {
        "run_id": run_id,
        "state": run["state"],
        "verdict": run["verdict"],
        "cause": run["cause"],
        "sections": len(sections),
        "planned": run["sections_planned"],
        "counts": counts,
        "defects": defects,
        "volume_mm3": volumes,
        "sections_per_min": per_min,
        "timing": timing,
        "files": {k: str(v) for k, v in files.items()},
    }
    page = _html(run, sections, defects, thumbs, plots, counts, stats, per_min, volumes)
    report_path = out / "report.html"
    report_path.write_text(page, encoding="utf-8")
    summary["files"]["html"] = str(report_path)
    return summary


def _html(
    run: dict[str, Any],
    sections: list[dict[str, Any]],
    defects: list[dict[str, Any]],
    thumbs: dict[str, bytes],
    plots: dict[str, bytes],
    counts: dict[str, int],
    stats: dict[str, Any],
    per_min: float | None,
    volumes: dict[str, float | None],
) -> str:
    verdict = run["verdict"] or run["state"].upper()
    colour = {"OK": "#2a9d3c", "NOK": "#d62828"}.get(run["verdict"] or "", "#e69b14")
    timing = run.get("timing") or {}
    estimate = run.get("estimate") or {}
    cause = run.get("cause")
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>Run {run['id']} – {html.escape(run['recipe_name'])} – {html.escape(verdict)}</title>",
        "<style>body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:1100px}"
        "table{border-collapse:collapse;margin:8px 0 18px}td,th{border:1px solid #ccc;padding:3px 8px;"
        "font-size:13px;text-align:right}th{background:#f2f2f2}td.l,th.l{text-align:left}"
        ".badge{display:inline-block;padding:6px 18px;border-radius:6px;color:#fff;font-size:28px;"
        "font-weight:700}.OK{color:#2a9d3c}.NOK{color:#d62828}.NOT_MEASURED{color:#e69b14}"
        "img.plot{max-width:100%;border:1px solid #ddd}img.thumb{height:90px;margin-right:4px}"
        "h2{border-bottom:2px solid #eee;padding-bottom:4px;margin-top:28px}</style></head><body>",
        f"<h1>Bead inspection – part {html.escape(run['part_id'])}</h1>",
        f"<p><span class='badge' style='background:{colour}' id='verdict'>{html.escape(verdict)}</span></p>",
        "<table>",
        f"<tr><th class='l'>run</th><td class='l'>{run['id']}"
        + (f" (resumes run {run['resumed_from']})" if run.get("resumed_from") else "")
        + "</td></tr>",
        f"<tr><th class='l'>recipe</th><td class='l'>{html.escape(run['recipe_name'])} "
        f"({html.escape(str(run.get('recipe_source') or ''))}, sha256 {run['recipe_sha256'][:16]})</td></tr>",
        f"<tr><th class='l'>state</th><td class='l'>{html.escape(run['state'])}</td></tr>",
        f"<tr><th class='l'>started / ended</th><td class='l'>{run['started_at']} / "
        f"{run.get('ended_at') or '–'}</td></tr>",
        f"<tr><th class='l'>sections</th><td class='l'>{len(sections)} of {run['sections_planned']}: "
        f"<span class='OK'>{counts['OK']} OK</span>, <span class='NOK'>{counts['NOK']} NOK</span>, "
        f"<span class='NOT_MEASURED'>{counts['NOT_MEASURED']} not measured</span></td></tr>",
        f"<tr><th class='l'>defects</th><td class='l'>{len(defects)}</td></tr>",
    ]
    vol = ", ".join(f"{html.escape(k)} {v:.0f} mm³" for k, v in volumes.items() if v is not None)
    if vol:
        parts.append(
            f"<tr><th class='l'>bead volume</th><td class='l'>{vol} (area integrated along s)</td></tr>"
        )
    if cause:
        parts.append(
            f"<tr><th class='l'>cause</th><td class='l'>{html.escape(str(cause.get('code')))}: "
            f"{html.escape(str(cause.get('message')))}</td></tr>"
        )
    if timing.get("total_s"):
        parts.append(
            f"<tr><th class='l'>cycle time</th><td class='l'>{timing['total_s']:.1f} s"
            f" ({_fmt(per_min, 1)} sections/min; estimate of pure motion and settle "
            f"{_fmt(estimate.get('motion_and_settle_s'), 1)} s"
            + (f", ratio {timing['overhead_ratio']:.3f}" if timing.get("overhead_ratio") else "")
            + ")</td></tr>"
        )
    parts.append("</table>")

    parts.append(
        "<h2>Statistics</h2><table><tr><th class='l'>characteristic</th><th>n</th><th>mean</th>"
        "<th>std</th><th>min</th><th>max</th><th>Cp</th><th>Cpk</th></tr>"
    )
    for metric, label in METRICS:
        st = stats.get(metric)
        if not st:
            continue
        parts.append(
            f"<tr><td class='l'>{label}</td><td>{int(st['n'])}</td><td>{_fmt(st.get('mean'))}</td>"
            f"<td>{_fmt(st.get('std'))}</td><td>{_fmt(st.get('min'))}</td><td>{_fmt(st.get('max'))}</td>"
            f"<td>{_fmt(st.get('cp'), 2)}</td><td>{_fmt(st.get('cpk'), 2)}</td></tr>"
        )
    parts.append("</table>")

    parts.append("<h2>Along the seam</h2>")
    for seam, png in plots.items():
        parts.append(
            f"<p><img class='plot' alt='plots of seam {html.escape(seam)}' src='{_png_uri(png)}'></p>"
        )

    parts.append("<h2>Defects</h2>")
    if not defects:
        parts.append("<p>None.</p>")
    else:
        parts.append(
            "<table id='defects'><tr><th class='l'>kind</th><th class='l'>seam</th><th>from (mm)</th>"
            "<th>to (mm)</th><th>length (mm)</th><th class='l'>worst</th><th class='l'>sections</th>"
            "<th class='l'>stripe images</th></tr>"
        )
        for d in defects:
            worst = "; ".join(
                f"{m} {w['value']:.3f} ({w['section']})" for m, w in d["detail"].get("worst", {}).items()
            )
            imgs = "".join(
                f"<img class='thumb' alt='{html.escape(s)}' src='{_png_uri(thumbs[s])}'>"
                for s in d["sections"][:4]
                if s in thumbs
            )
            parts.append(
                f"<tr><td class='l NOK'>{html.escape(d['kind'])}</td>"
                f"<td class='l'>{html.escape(d['seam_id'])}</td>"
                f"<td>{d['s_start_mm']:.1f}</td><td>{d['s_end_mm']:.1f}</td>"
                f"<td>{d['detail'].get('length_mm', 0.0):.1f}</td>"
                f"<td class='l'>{html.escape(worst) or '–'}</td>"
                f"<td class='l'>{html.escape(', '.join(d['sections']))}</td><td class='l'>{imgs}</td></tr>"
            )
        parts.append("</table>")

    parts.append(
        "<h2>Sections</h2><table id='sections'><tr><th class='l'>section</th><th>s (mm)</th>"
        "<th class='l'>status</th><th class='l'>verdict</th><th>width</th><th>height</th><th>area</th>"
        "<th>offset</th><th>confidence</th><th class='l'>failed checks</th></tr>"
    )
    for r in sections:
        fails = ", ".join(sorted({f"{f.get('kind')}:{f.get('metric')}" for f in r["failures"]}))
        parts.append(
            f"<tr><td class='l'>{html.escape(r['section_id'])}</td><td>{r['s_mm']:.1f}</td>"
            f"<td class='l'>{html.escape(r['status'])}</td>"
            f"<td class='l {r['verdict'] or ''}'>{_fmt(r['verdict'])}</td>"
            f"<td>{_fmt(r['width_mm'])}</td><td>{_fmt(r['height_mm'])}</td><td>{_fmt(r['area_mm2'], 2)}</td>"
            f"<td>{_fmt(r['offset_mm'])}</td><td>{_fmt(r['confidence'], 2)}</td>"
            f"<td class='l'>{html.escape(fails)}</td></tr>"
        )
    parts.append("</table>")

    parts.append("<h2>Calibration, models and software</h2><pre>")
    parts.append(
        html.escape(
            yaml.safe_dump(
                {
                    "calibration": run.get("calibration"),
                    "versions": run.get("versions"),
                    "devices": (run.get("config") or {}).get("devices"),
                },
                sort_keys=False,
            )
        )
    )
    parts.append(
        "</pre><p style='color:#888;font-size:12px'>Exports beside this file: sections.csv, "
        "sections.json, bead.ply (base frame, mm).</p></body></html>"
    )
    return "\n".join(parts)
