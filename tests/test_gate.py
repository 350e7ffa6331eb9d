"""The gate: operators, wildcards, change rules, exit codes and JUnit XML."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import pytest

from audit import status_codes
from audit.cli import main
from audit.core.errors import ConfigError
from audit.gate import evaluate, load_rules


def _results(accuracy=0.93, recalls=(0.95, 0.9, 0.8), ece_after=0.03, fp="a" * 64):
    classes = ["glass", "metal", "trash"]
    return {
        "schema_version": "1.0", "created_at": "2026-01-01T00:00:00Z",
        "model": {"sha256": "b" * 64},
        "data": {"eval": {"fingerprint": fp}},
        "checks": {
            "performance": {"accuracy": accuracy, "n_items": 100},
            "per_class": {c: {"recall": r, "support": 10} for c, r in zip(classes, recalls)},
            "fairness": {"recall_ratio": min(recalls) / max(recalls), "worst_recall": min(recalls),
                         "worst_class": "trash"},
            "calibration": {"ece_after": ece_after},
            "robustness": {"gaussian_noise": {"severity_3": {"accuracy": 0.71}}},
            "slices": {}, "ood": None,
        },
        "sim": None,
    }


def _rules(tmp_path, text):
    path = tmp_path / "rules.toml"
    path.write_text(text)
    return load_rules(path)[0]


@pytest.mark.parametrize("op, value, ok", [
    (">=", 0.93, True), (">=", 0.94, False), ("<=", 0.93, True), ("<=", 0.92, False),
    (">", 0.92, True), (">", 0.93, False), ("<", 0.94, True), ("<", 0.93, False),
    ("==", 0.93, True), ("==", 0.9, False), ("!=", 0.9, True), ("!=", 0.93, False),
])
def test_every_operator(tmp_path, op, value, ok):
    rules = _rules(tmp_path, f'[[rule]]\nmetric = "performance.accuracy"\nop = "{op}"\n'
                             f"value = {value}\n")
    out = evaluate(_results(), rules)
    assert out["rules"][0]["status"] == ("pass" if ok else "fail")
    assert out["status"] == ("pass" if ok else "fail")


def test_wildcard_gives_one_record_per_class(tmp_path):
    rules = _rules(tmp_path, '[[rule]]\nmetric = "per_class.*.recall"\nop = ">="\nvalue = 0.85\n')
    out = evaluate(_results(), rules)
    assert [(r["metric"], r["status"]) for r in out["rules"]] == [
        ("per_class.glass.recall", "pass"), ("per_class.metal.recall", "pass"),
        ("per_class.trash.recall", "fail")]


def test_warn_fails_only_when_strict(tmp_path):
    rules = _rules(tmp_path, '[[rule]]\nmetric = "calibration.ece_after"\nop = "<="\n'
                             'value = 0.01\nseverity = "warn"\n')
    assert evaluate(_results(), rules)["status"] == "warn"
    assert evaluate(_results(), rules, strict=True)["status"] == "fail"


def test_unknown_metric_is_refused_when_the_rules_load(tmp_path):
    # No results are read: a typo in a CI rules file fails before any audit.
    with pytest.raises(ConfigError, match="unknown metric 'fairness.recal_ratio'") as info:
        _rules(tmp_path, '[[rule]]\nmetric = "fairness.recal_ratio"\nop = ">="\nvalue = 1\n')
    message = str(info.value)
    assert "fairness.recall_ratio" in message and len(message) < 400 and "\n" not in message


@pytest.mark.parametrize("metric, why", [
    ("ood.aurocc_typo", "unknown metric"),
    ("fairness.worst_class", "is a class name, not a number"),
    ("performance", "names a whole section"),
    ("robustness.gaussian_noise", "names a whole section"),
    ("robustness.gaussian_noise.severity_9.accuracy", "unknown metric"),
])
def test_metrics_that_cannot_be_gated_are_exit_2(tmp_path, capsys, metric, why):
    (tmp_path / "r.json").write_text("{}")
    rules = tmp_path / "rules.toml"
    rules.write_text(f'[[rule]]\nmetric = "{metric}"\nop = ">="\nvalue = 0.8\n')
    with pytest.raises(ConfigError, match=why):
        load_rules(rules)
    assert main(["gate", str(tmp_path / "r.json"), "--rules", str(rules)]) == \
        status_codes.INPUT_ERROR
    err = capsys.readouterr().err.strip()
    assert why in err and len(err) < 400 and "\n" not in err


def test_check_not_run_is_skipped_and_nothing_evaluated_fails(tmp_path):
    rules = _rules(tmp_path, '[[rule]]\nmetric = "ood.auroc"\nop = ">="\nvalue = 0.8\n'
                             '[[rule]]\nmetric = "sim.violations"\nop = "=="\nvalue = 0\n')
    out = evaluate(_results(), rules)
    assert [r["status"] for r in out["rules"]] == ["skipped", "skipped"]
    assert out["status"] == "fail" and out["counts"]["skipped"] == 2
    assert "no rule could be evaluated" in out["fail_reasons"]
    assert out["skip_reasons"]["no --ood folder was given"] == 1
    assert "did not run" in out["rules"][1]["message"]


def test_strict_fails_on_a_skipped_fail_rule(tmp_path):
    rules = _rules(tmp_path, '[[rule]]\nmetric = "performance.accuracy"\nop = ">="\nvalue = 0.5\n'
                             '[[rule]]\nmetric = "ood.auroc"\nop = ">="\nvalue = 0.8\n')
    assert evaluate(_results(), rules)["status"] == "pass"
    strict = evaluate(_results(), rules, strict=True)
    assert strict["status"] == "fail"
    assert strict["fail_reasons"] == ["1 fail rule(s) skipped under --strict"]


def test_typo_in_a_class_name_is_exit_2_with_close_names(tmp_path):
    rules = _rules(tmp_path, '[[rule]]\nmetric = "per_class.glas.recall"\nop = ">="\n'
                             'value = 0.5\n')
    with pytest.raises(ConfigError, match="not in this results.json") as info:
        evaluate(_results(), rules)
    assert "per_class.glass.recall" in str(info.value)


def test_gate_table_shows_rates_in_percent(tmp_path):
    from audit.gate import format_table

    rules = _rules(tmp_path, '[[rule]]\nmetric = "performance.accuracy"\nop = ">="\nvalue = 0.9\n')
    table = format_table(evaluate(_results(accuracy=0.9312345678), rules))
    assert "93.1 %" in table and ">= 90.0 %" in table and "0.9312345678" not in table


CHANGE = ('[[rule]]\nmetric = "performance.accuracy"\nmax_drop = 0.01\n'
          '[[rule]]\nmetric = "calibration.ece_after"\nmax_rise = 0.5\nmode = "relative"\n')


def test_change_rules_against_baseline(tmp_path):
    rules = _rules(tmp_path, CHANGE)
    base = _results(accuracy=0.935, ece_after=0.02)
    out = evaluate(_results(accuracy=0.93, ece_after=0.029), rules, base)
    assert [r["status"] for r in out["rules"]] == ["pass", "pass"]
    out = evaluate(_results(accuracy=0.92, ece_after=0.031), rules, base)
    assert [r["status"] for r in out["rules"]] == ["fail", "fail"]
    assert out["rules"][0]["change"] == pytest.approx(-0.015)
    assert out["rules"][1]["change"] == pytest.approx(0.55)


def test_change_rules_without_baseline_are_skipped(tmp_path):
    out = evaluate(_results(), _rules(tmp_path, CHANGE))
    assert {r["status"] for r in out["rules"]} == {"skipped"}
    assert "no baseline" in out["rules"][0]["message"]


def test_baseline_on_other_data_warns(tmp_path):
    out = evaluate(_results(), _rules(tmp_path, CHANGE), _results(fp="c" * 64))
    assert "audited on other data" in out["warnings"][0]


@pytest.mark.parametrize("text, message", [
    ('[[rule]]\nmetric = "performance.accuracy"\nop = "=>"\nvalue = 1\n', "Received `op='=>'`"),
    ('[[rule]]\nmetric = "slices.alpha"\nop = ">="\nvalue = 1\nseverity = "info"\n', "severity="),
    ('[[rule]]\nmetric = "slices.alpha"\nop = ">="\nvalue = 1\nlimit = 2\n',
     "unknown keys ['limit']"),
    ("x = 1\n", "no [[rule]] tables"),
])
def test_bad_rule_files(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("(", r"\(")):
        _rules(tmp_path, text)


def test_shipped_default_rules_parse():
    rules, _ = load_rules(None)
    assert any(r["metric"] == "per_class.*.recall" for r in rules)
    assert any(r["kind"] == "change" for r in rules)


def test_cli_exit_codes_and_junit(tmp_path, audited_results):
    good = tmp_path / "good.toml"
    good.write_text('[[rule]]\nmetric = "performance.accuracy"\nop = ">="\nvalue = 0\n')
    bad = tmp_path / "bad.toml"
    bad.write_text('[[rule]]\nname = "accuracy floor"\nmetric = "performance.accuracy"\n'
                   'op = ">="\nvalue = 1.01\n[[rule]]\nmetric = "per_class.*.recall"\n'
                   'op = ">="\nvalue = 0\n')
    junit = tmp_path / "gate.xml"
    assert main(["gate", str(audited_results), "--rules", str(good)]) == status_codes.SUCCESS
    rc = main(["gate", str(audited_results), "--rules", str(bad), "--junit", str(junit)])
    assert rc == status_codes.GATE_FAILED
    suite = ET.parse(junit).getroot().find("testsuite")
    cases = suite.findall("testcase")
    n_classes = len(json.loads(audited_results.read_text())["model"]["classes"])
    assert int(suite.get("tests")) == len(cases) == 1 + n_classes
    assert int(suite.get("failures")) == 1
    failed = [c.get("name") for c in cases if c.find("failure") is not None]
    assert failed == ["accuracy floor"]
    assert main(["gate", str(tmp_path / "missing.json")]) == status_codes.INPUT_ERROR


@pytest.fixture(scope="module")
def audited_results(shared_audit):
    """The shared small audit's results.json (read-only)."""
    return shared_audit() / "results.json"


def test_run_with_gate_stores_outcome(tmp_path, tiny_model_file, audited_results):
    from audit.core.results import load_results
    from tests.conftest import make_folder

    data = make_folder(tmp_path / "eval", per_class=6, seed=3)
    rules = tmp_path / "r.toml"
    rules.write_text('[[rule]]\nmetric = "performance.accuracy"\nop = ">="\nvalue = 1.01\n')
    rc = main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
               str(tmp_path / "o"), "--quiet", "--no-sim", "--gate", "--rules", str(rules)])
    assert rc == status_codes.GATE_FAILED
    res = load_results(tmp_path / "o")
    assert res["gate"]["status"] == "fail"
    assert res["gate"]["rules"][0]["status"] == "fail"


def test_a_metric_too_large_for_a_float_is_named_as_not_a_number():
    from audit.core.metrics import finite_number, type_problems

    res = _results()
    res["checks"]["per_class"]["metal"]["support"] = 10 ** 400  # valid JSON, no float holds it
    assert not finite_number(10 ** 400) and finite_number(10 ** 300) and not finite_number(True)
    assert type_problems({"per_class": res["checks"]["per_class"]}) == [
        "per_class.metal.support must be a number or null, not '1000000000000000000000000000000"
        "000000000'"]


def test_an_interval_rule_fails_only_when_the_whole_interval_is_past_the_limit(tmp_path):
    res = _results(recalls=(0.95, 0.9, 0.7))  # recall ratio 0.737
    rule = ('[[rule]]\nmetric = "fairness.recall_ratio"\nop = ">="\nvalue = 0.8\n'
            'on = "interval"\n')
    for ci, status in (([0.6, 0.85], "pass"), ([0.55, 0.79], "fail"), ([None, None],
                                                                       "skipped")):
        res["checks"]["fairness"]["recall_ratio_ci"] = ci
        rec = evaluate(res, _rules(tmp_path, rule))["rules"][0]
        assert rec["status"] == status, (ci, rec)
        if status == "pass":
            assert "chance alone could make that gap" in rec["message"]
    point = evaluate(res, _rules(tmp_path, rule.replace('on = "interval"\n', "")))
    assert point["rules"][0]["status"] == "fail"  # the point value 0.737 < 0.8
    lower = ('[[rule]]\nmetric = "fairness.recall_difference"\nop = "<="\nvalue = 0.1\n'
             'on = "interval"\n')
    res["checks"]["fairness"]["recall_difference"] = 0.25
    res["checks"]["fairness"]["recall_difference_ci"] = [0.12, 0.4]  # lower end past 0.1
    assert evaluate(res, _rules(tmp_path, lower))["rules"][0]["status"] == "fail"


@pytest.mark.parametrize("rule, message", [
    ('metric = "performance.accuracy"\nop = ">="\nvalue = 0.9\non = "interval"',
     "has no bootstrap interval"),
    ('metric = "fairness.recall_ratio"\nop = "=="\nvalue = 0.9\non = "interval"',
     "needs op >=, >, <= or <"),
    ('metric = "fairness.recall_ratio"\nop = ">="\nvalue = 0.9\non = "both"',
     "Received `on='both'`"),
])
def test_bad_interval_rules_are_refused_when_the_rules_load(tmp_path, rule, message):
    with pytest.raises(ConfigError, match=message):
        _rules(tmp_path, f"[[rule]]\n{rule}\n")
