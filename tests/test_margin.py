"""The margin check (added through the registry): its numbers recompute from the item
table, merge over any partition, and its interval is SciPy's Wilson interval."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from audit.checks.margin import THRESHOLD, MarginCounts, margin_report, top_margin, wilson_interval
from audit.cli import main
from audit.core.registry import get
from tests.conftest import make_folder


def test_top_margin_and_the_reference_wilson_interval():
    from scipy.stats import binomtest

    assert np.allclose(top_margin(np.array([[0.5, 0.45, 0.05], [0.2, 0.2, 0.6]])), [0.05, 0.4])
    for k, n in ((0, 10), (3, 17), (17, 17), (250, 1000)):
        ref = binomtest(k, n).proportion_ci(0.95, method="wilson")
        assert np.allclose(wilson_interval(k, n), [ref.low, ref.high], atol=1e-12)
    assert wilson_interval(0, 0) == [None, None]


def test_counts_merge_over_any_partition():
    rng = np.random.default_rng(0)
    proba = rng.dirichlet(np.ones(3), 200)
    y = rng.integers(0, 3, 200)
    whole = margin_report(MarginCounts(3).add(y, proba), ["a", "b", "c"])
    parts = MarginCounts(3)
    for idx in np.array_split(rng.permutation(200), 7):
        parts.merge(MarginCounts(3).add(y[idx], proba[idx]))
    assert margin_report(parts, ["a", "b", "c"]) == whole
    assert whole["n_low"] == int(np.sum(top_margin(proba) < THRESHOLD))


def test_the_audit_reports_it_from_the_item_table(tmp_path, tiny_model_file):
    data = make_folder(tmp_path / "data", per_class=6, seed=7)
    out = tmp_path / "o"
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(out), "--quiet", "--no-sim"]) == 0
    res = json.loads((out / "results.json").read_text())
    m = res["checks"]["margin"]
    table = pd.read_parquet(out / "items.parquet")
    ev = table[table.split == "eval"]
    low = top_margin(np.stack(ev["proba"].to_numpy())) < THRESHOLD
    assert m["n"] == len(ev) and m["n_low"] == int(low.sum())
    for c, v in m["per_class"].items():
        assert v["n_low"] == int(low[(ev["true"] == c).to_numpy()].sum())
    assert 'id="margin"' in (out / "report.html").read_text()
    assert get("margin").section == "margin"


@pytest.mark.parametrize("rule, code", [("<= 1.0", 0), ("< 0.0", 1)])
def test_the_gate_reads_it_from_the_catalogue(tmp_path, tiny_model_file, rule, code):
    data = make_folder(tmp_path / "data", per_class=6, seed=7)
    rules = tmp_path / "r.toml"
    op, value = rule.split()
    rules.write_text(f'[[rule]]\nmetric = "margin.share"\nop = "{op}"\nvalue = {value}\n')
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(tmp_path / "o"), "--quiet", "--no-sim", "--no-report", "--gate",
                 "--rules", str(rules)]) == code
