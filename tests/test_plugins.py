"""Issue 44: a check of each kind is added in its own module only. The two below are
written as a plug-in author would write them (one file, registering itself), imported, and
run in a real audit; nothing else in the tree knows them."""

from __future__ import annotations

import importlib.util
import json

import pandas as pd
import pytest

from audit.cli import main
from tests.conftest import FAST, make_folder

PLUGIN = '''
"""Two checks, one derived from another section, one read from the whole item table."""
from audit.core.check import Check, register
from audit.core.units import metric


def _error_rate(part, ctx):
    perf = ctx.done["performance"]
    return {"value": 1 - perf["accuracy"]}


def _confidence_gap(frame, ctx):
    rows = frame[(frame["split"] == "eval") & frame["true"].notna()]
    right = rows[rows["true"] == rows["pred"]]["confidence"]
    wrong = rows[rows["true"] != rows["pred"]]["confidence"]
    if not len(right) or not len(wrong):
        return None
    gap = float(right.mean() - wrong.mean())
    return {"value": gap, "value_ci": [gap - 1.0, gap + 1.0], "n": int(len(rows))}


register(Check(section="error_rate", title="", order=15, needs=("performance",),
               compute=_error_rate,
               metrics=(metric("error_rate.value", "error rate", direction="lower"),)))
register(Check(section="confidence_gap", title="", order=95, table=_confidence_gap,
               table_columns=("confidence",),
               metrics=(metric("confidence_gap.value", "confidence gap, right - wrong",
                               "ratio", interval=True),)))
'''


@pytest.fixture
def plugin(tmp_path):
    """The plug-in module imported (it registers its checks), and the registry as it was
    afterwards."""
    from audit.core import registry

    registry.checks()  # the shipped checks first, as in any run
    before = dict(registry._REGISTRY)
    path = tmp_path / "my_checks.py"
    path.write_text(PLUGIN)
    spec = importlib.util.spec_from_file_location("my_checks", path)
    spec.loader.exec_module(importlib.util.module_from_spec(spec))
    yield
    registry._REGISTRY.clear()
    registry._REGISTRY.update(before)
    registry._GENERATION[0] += 1


def test_a_derived_and_a_whole_table_check_plug_in(plugin, tmp_path, tiny_model_file):
    data = make_folder(tmp_path / "data", per_class=6, seed=21)
    out = tmp_path / "out"
    rules = tmp_path / "rules.toml"
    rules.write_text('[[rule]]\nmetric = "error_rate.value"\nop = "<="\nvalue = 1.0\n'
                     '[[rule]]\nmetric = "confidence_gap.value"\nop = ">="\nvalue = -5.0\n'
                     'on = "interval"\n')
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(out), "--gate", "--rules", str(rules), *FAST]) == 0
    res = json.loads((out / "results.json").read_text())
    checks = res["checks"]
    assert checks["error_rate"]["value"] == pytest.approx(
        1 - checks["performance"]["accuracy"], abs=1e-15)
    frame = pd.read_parquet(out / "items.parquet")
    ev = frame[frame["split"] == "eval"]
    right = ev["true"] == ev["pred"]
    if checks["confidence_gap"] is not None:
        assert checks["confidence_gap"]["value"] == pytest.approx(
            ev[right]["confidence"].mean() - ev[~right]["confidence"].mean(), abs=1e-12)
    passed = {r["metric"] for r in res["gate"]["rules"] if r["status"] == "pass"}
    assert "error_rate.value" in passed
    if checks["confidence_gap"] is not None:  # gated on its interval, declared in its entry
        assert "confidence_gap.value" in passed
    # Display order is the declared order, whatever was computed first.
    names = list(checks)
    assert names.index("error_rate") < names.index("confidence_gap")


def test_the_requirements_table_is_read_from_the_checks():
    """Issue 44: each check names the requirements it is evidence for; the table the report
    reads is what the hand-written one said (order included), and a plug-in joins it."""
    from audit.core.check import Check
    from audit.core.registry import _REGISTRY, checks
    from reports.findings import requirement_table

    checks()
    assert requirement_table() == [
        ("EU AI Act Art. 13 (transparency, instructions for use)",
         ("performance.", "per_class."), ("model-card", "performance", "leakage")),
        ("EU AI Act Art. 15 (accuracy, robustness, cybersecurity)",
         ("performance.", "robustness.", "calibration.", "ood."),
         ("performance", "robustness", "calibration", "ood")),
        ("ISO/IEC TR 24027 (bias in AI systems)", ("per_class.", "fairness.", "groups."),
         ("fairness", "groups")),
        ("ISO/IEC TR 24029-1 (robustness of neural networks)", ("robustness.", "ood."),
         ("robustness", "ood")),
        ("ISO 10218 / ISO/TS 15066 (robot safety limits, as simulated)", ("sim.",),
         ("simulation",)),
    ]
    from audit.core import check as api

    _REGISTRY["my_bias"] = Check(section="my_bias", title="", order=99,
                                 requirements={"iso-24027": "both"})
    api._GENERATION[0] += 1
    try:
        assert requirement_table()[2][1][-1] == "my_bias."
        assert requirement_table()[2][2][-1] == "my_bias"
    finally:
        del _REGISTRY["my_bias"]
        api._GENERATION[0] += 1
