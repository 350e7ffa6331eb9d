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


RELEASE_22 = Path(__file__).parent / "data" / "release-2.2"


def test_schema_2_2_audit_reads_and_says_what_it_cannot_recompute(tmp_path, capsys):
    """The embedded default audit written before schema 2.3 (results.json and its item
    table, no assets): gated, reported, used as a drift reference; the report names
    what its table lacks."""
    import shutil

    folder = tmp_path / "old"
    shutil.copytree(RELEASE_22, folder)
    res = load_results(folder / "results.json")
    assert res["schema_version"] == "2.2"
    assert evaluate(res, load_rules(None)[0])["counts"]["pass"] > 0
    assert main(["report", str(folder), "--out", str(tmp_path / "r.html")]) == 0
    err = capsys.readouterr().err
    assert "this schema 2.2 item table lacks the per-item OOD scores" in err
    assert err.count("\n") == 1
    rows, _ = compare(res, res)
    assert not any(r["regression"] for r in rows)


def test_an_item_table_missing_a_column_names_it_and_the_writer(tmp_path, capsys):
    import pandas as pd

    folder = tmp_path / "cut"
    folder.mkdir()
    frame = pd.read_parquet(RELEASE_22 / "items.parquet").drop(columns=["pred"])
    frame.to_parquet(folder / "items.parquet")
    import hashlib
    import json

    res = json.loads((RELEASE_22 / "results.json").read_text())
    res["items_table"]["sha256"] = hashlib.sha256(
        (folder / "items.parquet").read_bytes()).hexdigest()
    (folder / "results.json").write_text(json.dumps(res))
    assert main(["sim", "--results", str(folder / "results.json"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "column 'pred' is missing" in err and "written by waste-audit" in err
    assert len(err.strip().splitlines()) <= 2
