"""The accuracy bench: its arithmetic on known samples, a tiny real run, and the CLI verb."""

from __future__ import annotations

import json

import numpy as np
import pytest

from station.bench.accuracy import PAPER, _Sample, format_table, run_accuracy, tabulate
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


def test_tiny_bench_run_renders_measures_and_formats() -> None:
    doc = run_accuracy(2, 5, glues=("white",), methods=("ours", "cascade"), repeats=2, repeat_sections=1)
    assert doc["n_measured_sections"] + doc["n_skipped_no_complete_section"] == 2
    assert doc["machine"]["logical_cpus"] >= 1
    assert doc["paper"]["mae_mm"] == list(PAPER["mae_mm"])
    methods = {r["method"] for r in doc["rows"]}
    assert methods == {"ours", "cascade"}
    json.dumps(doc)
    text = format_table(doc)
    assert "| paper |" in text and "| white | ours | width |" in text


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
