"""The accuracy bench: its arithmetic on known samples, a tiny real run, and the CLI verb."""

from __future__ import annotations

import json

import numpy as np
import pytest

from station.bench.accuracy import PAPER, _Sample, format_table, missed_sections, run_accuracy, tabulate
from station.cli import main
from station.errors import ConfigError
from station.measure.pipeline import SectionResult


def sample(glue: str, width: float, height: float, true_w: float, true_h: float, t_ms: float) -> _Sample:
    s = _Sample(glue, {"width_mm": true_w, "height_mm": true_h})
    s.results["ours"] = SectionResult(detected=True, method="ours", width_mm=width, height_mm=height)
    s.times_ms["ours"] = t_ms
    return s


def test_tabulate_computes_mae_mre_mt_and_grr() -> None:
    samples = [
        sample("white", 5.1, 2.0, 5.0, 2.1, 10.0),
        sample("white", 4.8, 2.2, 5.0, 2.0, 30.0),
        sample("blue", 9.0, 3.0, 10.0, 3.0, 20.0),
    ]
    missed = _Sample("blue", {"width_mm": 4.0, "height_mm": 1.0})
    missed.results["ours"] = SectionResult(detected=False, method="ours")
    missed.times_ms["ours"] = 1.0
    samples.append(missed)
    repeat = {("white", "ours", "width"): [0.01**2, 0.03**2]}
    rows = {(r["glue"], r["metric"]): r for r in tabulate(samples, ["ours"], ["white", "blue"], repeat)}
    w = rows[("white", "width")]
    assert w["n"] == 2 and w["missed"] == 0
    assert w["mae_mm"] == pytest.approx(0.15)
    assert w["mre_pct"] == pytest.approx(3.0)
    assert w["mt_ms"] == pytest.approx(20.0)
    sigma = np.sqrt((0.01**2 + 0.03**2) / 2)
    assert w["sigma_repeat_mm"] == pytest.approx(sigma)
    assert w["grr_pct"] == pytest.approx(6 * sigma / 2.0 * 100)
    b = rows[("blue", "width")]
    assert b["n"] == 1 and b["missed"] == 1 and b["mae_mm"] == pytest.approx(1.0)
    assert rows[("blue", "height")]["sigma_repeat_mm"] is None
    assert rows[("all", "width")]["n"] == 3


def test_missed_sections_name_each_miss_with_its_seed_flags_and_rejected_values() -> None:
    found = sample("white", 5.1, 2.0, 5.0, 2.1, 10.0)
    lost = _Sample("blue", {"width_mm": 4.0, "height_mm": 1.0}, section=7, render_seed=1234)
    lost.results["ours"] = SectionResult(
        detected=False,
        method="ours",
        flags=["low_confidence", "one_side_detected"],
        detections={"rejected": {"width_mm": 4.2, "height_mm": 1.1, "confidence": 0.03}},
    )
    lost.results["cascade"] = SectionResult(detected=True, method="cascade", width_mm=4.1, height_mm=1.0)
    found.results["cascade"] = SectionResult(detected=False, method="cascade", flags=["no_detection_left"])
    missed = missed_sections([found, lost], ["ours", "cascade"])
    (ours,) = missed["ours"]
    assert (ours["section"], ours["render_seed"], ours["glue"]) == (7, 1234, "blue")
    assert ours["flags"] == ["low_confidence", "one_side_detected"]
    assert ours["rejected"] == {"width_mm": 4.2, "height_mm": 1.1, "confidence": 0.03}
    assert [m["flags"] for m in missed["cascade"]] == [["no_detection_left"]]
    assert missed["cascade"][0]["rejected"] is None


def test_tiny_bench_run_renders_measures_and_formats() -> None:
    doc = run_accuracy(2, 5, glues=("white",), methods=("ours", "cascade"), repeats=2, repeat_sections=1)
    assert doc["n_measured_sections"] + doc["n_skipped_no_complete_section"] == 2
    assert doc["machine"]["logical_cpus"] >= 1
    low, high = doc["machine"]["reference_ms_range"]  # the host's speed, sampled before and after
    assert 0.0 < low <= doc["machine"]["reference_ms"] <= high
    assert doc["paper"]["mae_mm"] == list(PAPER["mae_mm"])
    methods = {r["method"] for r in doc["rows"]}
    assert methods == {"ours", "cascade"}
    json.dumps(doc)
    text = format_table(doc)
    assert "| paper |" in text and "| white | ours | width |" in text
    assert f"host reference {doc['machine']['reference_ms']:.2f} ms" in text
    assert set(doc["missed_sections"]) == {"ours", "cascade"}
    for m in doc["missed_sections"]["ours"]:
        assert f"section {m['section']} seed {m['render_seed']}" in text
    # the repeatability study's bead is recorded with what re-creates it, and its spread is the table's
    (bead,) = doc["repeat_beads"]
    ours = bead["methods"]["ours"]
    row = next(r for r in doc["rows"] if (r["glue"], r["method"], r["metric"]) == ("white", "ours", "width"))
    if ours["measured"] >= 2:
        assert ours["width_sigma_mm"] == pytest.approx(float(np.std(ours["width_mm"], ddof=1)))
        assert row["sigma_repeat_mm"] == pytest.approx(ours["width_sigma_mm"])
        assert f"white bead 0 seed {bead['render_seed']}" in text
    from simulators.optics import random_section_scene, render_pair_at

    world, cam2base, rig, _, _ = random_section_scene(bead["render_seed"], glue="white", bead_present=True)
    again = render_pair_at(world, cam2base, rig, np.random.default_rng([bead["render_seed"], 1]))
    assert again.truth["width_mm"] == pytest.approx(bead["truth_width_mm"])


def test_bench_refuses_unknown_names_and_a_missing_estimate() -> None:
    with pytest.raises(ConfigError, match="method"):
        run_accuracy(1, 0, methods=("nope",))
    with pytest.raises(ConfigError, match="glue"):
        run_accuracy(1, 0, glues=("green",))
    with pytest.raises(ConfigError, match="calibration"):
        run_accuracy(1, 0, calibration="guessed")


def test_cli_verb_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["bench", "accuracy", "--help"])
    assert exc.value.code == 0
    assert "--calibration" in capsys.readouterr().out


def test_cli_reports_a_bad_model_dir(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:  # type: ignore[no-untyped-def]
    code = main(["bench", "accuracy", "--n", "1", "--models", str(tmp_path), "--quiet", "--json"])
    assert code == 2
    assert "pnet.onnx" in capsys.readouterr().err


def test_effects_reach_every_render_of_the_bench_and_bad_ones_are_named(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import simulators.optics as optics

    seen: list[object] = []
    real_section, real_pair = optics.render_random_section, optics.render_pair_at

    def section(*args: object, **kwargs: object) -> object:
        seen.append(kwargs["config"].effects)  # type: ignore[attr-defined]
        return real_section(*args, **kwargs)  # type: ignore[arg-type]

    def pair_at(*args: object, **kwargs: object) -> object:
        seen.append(kwargs["effects"])
        return real_pair(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(optics, "render_random_section", section)
    monkeypatch.setattr(optics, "render_pair_at", pair_at)
    doc = run_accuracy(
        1,
        5,
        glues=("black",),
        methods=("ours",),
        repeats=2,
        repeat_sections=1,
        effects={"speckle": False, "exposure_jitter": 0.0},
    )
    assert len(seen) == 3  # the test section and both trials of the repeat bead
    assert all(not e.speckle and e.exposure_jitter == 0.0 and e.shot_noise for e in seen)  # type: ignore[attr-defined]
    assert doc["effects"] == {"speckle": False, "exposure_jitter": 0.0}
    assert "effects changed: speckle=False, exposure_jitter=0.0" in format_table(doc)
    with pytest.raises(ConfigError, match="spekle"):
        run_accuracy(1, 5, effects={"spekle": False})
    with pytest.raises(ConfigError, match="speckle_contrast"):
        run_accuracy(1, 5, effects={"speckle_contrast": 2.0})


def test_cli_effects_are_name_value_pairs() -> None:
    from station.cli.bench import _effects

    assert _effects(["speckle=false", "speckle_contrast=0.2"]) == {"speckle": False, "speckle_contrast": 0.2}
    with pytest.raises(ConfigError, match="NAME=VALUE"):
        _effects(["speckle"])


def test_the_repeatability_beads_do_not_depend_on_the_number_of_sections() -> None:
    one = run_accuracy(1, 7, glues=("white",), methods=("ours",), repeats=2, repeat_sections=1)
    three = run_accuracy(3, 7, glues=("white",), methods=("ours",), repeats=2, repeat_sections=1)
    assert [b["render_seed"] for b in one["repeat_beads"]] == [
        b["render_seed"] for b in three["repeat_beads"]
    ]
    assert one["repeat_beads"][0]["methods"] == three["repeat_beads"][0]["methods"]
    with pytest.raises(ConfigError, match="--n"):
        run_accuracy(-1, 7)


def test_a_render_with_a_nan_truth_is_skipped_not_averaged(monkeypatch: pytest.MonkeyPatch) -> None:
    """A renderer bug once gave a bead with NaN toe, box and width (fixed since); the bench must not average
    it into a table, and counts it with the renders that hold no complete section."""
    import simulators.optics as optics

    real = optics.render_random_section
    calls = {"n": 0}

    def first_nan(*args: object, **kwargs: object) -> object:
        pair = real(*args, **kwargs)  # type: ignore[arg-type]
        calls["n"] += 1
        if calls["n"] == 1:
            pair.truth.update(width_mm=float("nan"), height_mm=float("nan"))
        return pair

    monkeypatch.setattr(optics, "render_random_section", first_nan)
    doc = run_accuracy(2, 5, glues=("white",), methods=("ours",), repeats=0)
    assert doc["n_skipped_no_complete_section"] >= 1 and doc["n_measured_sections"] <= 1
    assert all(r["mae_mm"] is None or np.isfinite(r["mae_mm"]) for r in doc["rows"])
