"""A results.json written by the previous release (commit c39b163, schema 1.0) still reads."""

from __future__ import annotations

from pathlib import Path

from audit.cli import main
from audit.core.results import load_results
from audit.gate import evaluate, load_rules
from reports.compare import compare
from reports.render import render_report

OLD = Path(__file__).parent / "data" / "results-1.0-previous-release.json"


def test_previous_release_results_gate_report_and_compare(tmp_path):
    res = load_results(OLD)
    assert "leakage" not in res["checks"] and "flags" not in res
    outcome = evaluate(res, load_rules(None)[0])
    assert outcome["counts"]["pass"] + outcome["counts"]["fail"] > 0
    html = render_report(res, tmp_path)
    assert "Not recorded in this results.json" in html  # no leakage section then
    rows, _ = compare(res, res)
    assert not any(r["regression"] for r in rows)
    assert main(["report", str(OLD), "--out", str(tmp_path / "r.html")]) == 0
