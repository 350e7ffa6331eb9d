"""The gate: threshold rules over results.json, for CI and scheduled re-audits.

A rules file (TOML) holds ``[[rule]]`` tables of two kinds:

- absolute: ``metric``, ``op`` (one of ``>= <= > < == !=``), ``value``;
- change against a baseline audit: ``metric``, ``max_drop`` (the metric may
  not fall by more, for higher-is-better metrics) or ``max_rise`` (for
  lower-is-better ones), and ``mode = "absolute" | "relative"``.

Each rule has ``severity = "fail" | "warn"`` (default ``fail``) and an optional
``name``. An absolute rule on a metric that has a bootstrap interval beside it
(``<metric>_ci``: declared by the owning check's catalogue entry, ``interval=True``; the
fairness and group differences and ratios) may say ``on =
"interval"``: it then fails only when the whole 95 % interval is past the limit (for
``>=`` / ``>`` its upper end, for ``<=`` / ``<`` its lower end), so a gap chance alone
could make does not fail a build; ``on = "point"`` (the default) judges the point value.

Metric paths are dotted paths into ``results["checks"]`` (and ``sim.*`` into the arm
simulation's summary); ``*`` matches every key at its level, so ``per_class.*.recall``
is one rule per class.

The gate fails closed:

- every rule's metric is checked against the catalogue of metrics results.json
  can hold (:mod:`audit.core.metrics`) when the rules are loaded, before any value
  is read: an unknown path, a text field or a whole section is a
  :class:`ConfigError` (exit 2) naming the rule and close metric names;
- a rule whose metric is not available (a check that did not run, no
  baseline, an undefined value) is ``skipped`` with the reason, never passed;
- the gate fails when no rule could be evaluated, and ``strict`` fails on any
  skipped rule of severity ``fail`` (as well as on warnings).
"""

from __future__ import annotations

import math
import operator
from pathlib import Path

from audit.core.errors import ConfigError
from audit.core.gate_text import summary_line
from audit.core.metrics import (
    LABEL_FREE,
    catalogue,
    check_metric_path,
    finite_number,
    format_change,
    format_value,
    lookup,
    section_absent,
)
from audit.core.paths import metric_names, metric_namespace, resolve, sections

DEFAULT_RULES = Path(__file__).parent / "rules" / "default.toml"
_NOT_IN_RESULTS = "rule {0!r}: metric {1!r} is not in this results.json"

OPERATORS = {
    ">=": operator.ge, "<=": operator.le, ">": operator.gt, "<": operator.lt,
    "==": lambda a, b: math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12),
    "!=": lambda a, b: not math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12),
}
SEVERITIES = ("fail", "warn")
def load_rules(path: str | Path | None) -> tuple[list[dict], str]:
    """Parse and check a rules file (the shipped defaults when ``path`` is None)."""
    from audit.config import read_toml

    path = Path(path) if path else DEFAULT_RULES
    rules = read_toml(path, "rules file", "--rules").get("rule")
    if not isinstance(rules, list) or not rules:
        raise ConfigError(f"{path}: no [[rule]] tables", "see audit/rules/default.toml")
    checked = []
    for i, rule in enumerate(rules):
        if not isinstance(rule, dict):
            raise ConfigError(f"{path} rule {i + 1}: each rule must be a [[rule]] table. "
                              f"Received `{str(rule)[:60]}`")
        checked.append(_check_rule(rule, f"{path} rule {i + 1}"))
    return checked, str(path)


def _check_rule(rule: dict, where: str) -> dict:
    allowed = {"name", "metric", "op", "value", "severity", "max_drop", "max_rise", "mode",
               "on"}
    extra = set(rule) - allowed
    if extra:
        raise ConfigError(f"{where}: unknown keys {sorted(extra)}; allowed: {sorted(allowed)}")
    if not isinstance(rule.get("metric"), str):
        raise ConfigError(f"{where}: needs metric = \"section.name\"")
    check_metric_path(rule["metric"], where)
    severity = rule.get("severity", "fail")
    if severity not in SEVERITIES:
        raise ConfigError(f"{where}: severity must be one of {SEVERITIES}. "
                          f"Received `severity={severity!r}`")
    change = "max_drop" in rule or "max_rise" in rule
    if change:
        if "max_drop" in rule and "max_rise" in rule:
            raise ConfigError(f"{where}: give max_drop or max_rise, not both")
        mode = rule.get("mode", "absolute")
        if mode not in ("absolute", "relative"):
            raise ConfigError(f"{where}: mode must be absolute or relative. "
                              f"Received `mode={mode!r}`")
        limit = rule.get("max_drop", rule.get("max_rise"))
        if not finite_number(limit) or limit < 0:
            raise ConfigError(f"{where}: max_drop/max_rise must be a finite number >= 0. "
                              f"Received `{limit!r}`")
        kind = "drop" if "max_drop" in rule else "rise"
        name = rule.get("name") or f"{rule['metric']} {kind} <= {limit} ({mode}) vs baseline"
        return {"kind": "change", "name": name, "metric": rule["metric"], "direction": kind,
                "limit": float(limit), "mode": mode, "severity": severity}
    op = rule.get("op")
    if op not in OPERATORS:
        raise ConfigError(f"{where}: op must be one of {list(OPERATORS)}. Received `op={op!r}`")
    if not finite_number(rule.get("value")):
        raise ConfigError(f"{where}: value must be a number, and finite (nan and inf make a "
                          "rule that always or never holds). "
                          f"Received `value={rule.get('value')!r}`")
    on = rule.get("on", "point")
    if on not in ("point", "interval"):
        raise ConfigError(f"{where}: on must be \"point\" or \"interval\". "
                          f"Received `on={on!r}`")
    if on == "interval" and op not in (">=", ">", "<=", "<"):
        raise ConfigError(f"{where}: on = \"interval\" needs op >=, >, <= or <. "
                          f"Received `op={op!r}`")
    if on == "interval" and not has_interval(rule["metric"]):
        raise ConfigError(f"{where}: metric {rule['metric']!r} has no bootstrap interval; "
                          "on = \"interval\" works on the fairness and group differences "
                          "and ratios (e.g. fairness.recall_ratio, groups.site.accuracy_ratio)")
    name = rule.get("name") or (f"{rule['metric']} {op} {rule['value']}"
                                + (" (whole 95 % interval)" if on == "interval" else ""))
    return {"kind": "absolute", "name": name, "metric": rule["metric"], "op": op,
            "limit": rule["value"], "severity": severity, "on": on}


def has_interval(metric: str) -> bool:
    """Whether results.json stores a ``<metric>_ci`` interval beside ``metric``: as the
    check that owns it declares in its catalogue entry (``interval=True``)."""
    if "*" not in metric:
        entry = lookup(metric)
        return bool(entry and entry.interval)
    # A wildcard: every catalogue entry it reaches must have one.
    from fnmatch import fnmatchcase

    entries = [m for m in catalogue() if fnmatchcase(m.pattern, metric)]
    return bool(entries) and all(m.interval for m in entries)


def _expand(space: dict, rule: dict) -> list[tuple[str, object]]:
    try:
        return resolve(space, rule["metric"])
    except KeyError:
        section = rule["metric"].split(".")[0]
        if section in sections() and space.get(section) is None:
            return [(rule["metric"], None)]
        if section == "leakage" and space["leakage"].get("status") == "not_run":
            return [(rule["metric"], None)]
        from audit.checks.robustness import unaudited

        if section == "robustness" and unaudited(space["robustness"], rule["metric"]):
            return [(rule["metric"], None)]
        import difflib

        names = [p for name in metric_names(space) for p, _ in resolve(space, name)]
        close = difflib.get_close_matches(rule["metric"], names, n=5, cutoff=0.5)
        raise ConfigError(_NOT_IN_RESULTS.format(rule["name"], rule["metric"]),
                          ("close: " + ", ".join(close)) if close else
                          "see `audit gate RESULTS --list-metrics`") from None


def missing_reason(results: dict, path: str) -> str:
    """Why the metric at ``path`` has no value in ``results`` (for a skipped rule): the
    section did not run, or what the section's check says (``Check.missing``)."""
    section = path.split(".")[0]
    space = metric_namespace(results)
    if space.get(section) is None:
        if (results.get("data") or {}).get("eval", {}).get("label_free"):
            return section_absent(section) or LABEL_FREE
        return section_absent(section) or f"the {section} check did not run"
    from audit.core.registry import get

    check = get(section)
    reason = check.missing(space, path) if check is not None and check.missing else None
    return reason or "undefined in this audit"


def evaluate(results: dict, rules: list[dict], baseline: dict | None = None, *,
             strict: bool = False) -> dict:
    """Apply ``rules`` to ``results`` (and ``baseline`` for change rules).

    Returns
    -------
    dict: ``status`` ("pass", "warn" or "fail"), ``rules`` (one record per
    concrete metric: name, metric, severity, value, limit, status in
    {"pass", "fail", "warn", "skipped"}, message), ``warnings``, ``strict``,
    ``baseline`` (its model sha and time, or None).
    """
    space = metric_namespace(results)
    base_space = metric_namespace(baseline) if baseline else None
    warnings = []
    if baseline is not None:
        a = results["data"]["eval"]["fingerprint"]
        b = baseline["data"]["eval"]["fingerprint"]
        if a != b:
            warnings.append(f"baseline was audited on other data (fingerprint {b[:12]} vs "
                            f"{a[:12]}); change rules compare different test sets")
    records = []
    for rule in rules:
        for path, value in _expand(space, rule):
            name = rule["name"] if path == rule["metric"] else f"{rule['name']} [{path}]"
            metric = lookup(path)
            rec = {"name": name, "metric": path, "kind": rule["kind"],
                   "severity": rule["severity"], "value": value, "limit": rule["limit"],
                   "unit": metric.unit if metric else "1"}
            if rule["kind"] == "absolute" and rule.get("on") == "interval":
                rec["op"], rec["on"] = rule["op"], "interval"
                _judge_interval(rec, value, _interval(space, path))
            elif rule["kind"] == "absolute":
                rec["op"] = rule["op"]
                _judge_absolute(rec, value)
            else:
                _judge_change(rec, rule, value, base_space, path)
            if rec["status"] == "skipped" and value is None and rule["kind"] == "absolute":
                rec["message"] = missing_reason(results, path)
            records.append(rec)
    failed = [r for r in records if r["status"] == "fail"]
    warned = [r for r in records if r["status"] == "warn"]
    skipped_fail = [r for r in records if r["status"] == "skipped" and r["severity"] == "fail"]
    evaluated = [r for r in records if r["status"] != "skipped"]
    reasons = []
    if not evaluated:
        reasons.append("no rule could be evaluated")
    if failed:
        reasons.append(f"{len(failed)} fail rule(s) broken")
    if strict and warned:
        reasons.append(f"{len(warned)} warning(s) under --strict")
    if strict and skipped_fail:
        reasons.append(f"{len(skipped_fail)} fail rule(s) skipped under --strict")
    if reasons:
        status = "fail"
    elif warned:
        status = "warn"
    else:
        status = "pass"
    skip_reasons: dict[str, int] = {}
    for r in records:
        if r["status"] == "skipped":
            skip_reasons[r["message"]] = skip_reasons.get(r["message"], 0) + 1
    return {"status": status, "strict": strict, "rules": records, "warnings": warnings,
            "fail_reasons": reasons, "skip_reasons": skip_reasons,
            "counts": {s: sum(r["status"] == s for r in records)
                       for s in ("pass", "fail", "warn", "skipped")},
            "baseline": None if baseline is None else {
                "model_sha256": baseline["model"]["sha256"],
                "created_at": baseline["created_at"]}}


def _broken(rec: dict) -> str:
    return "fail" if rec["severity"] == "fail" else "warn"


def _judge_absolute(rec: dict, value) -> None:
    if value is None:
        rec.update(status="skipped", message="metric not available (check not run or undefined)")
        return
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        rec.update(status="skipped", message=f"metric is not a number: {value!r}")
        return
    ok = OPERATORS[rec["op"]](value, rec["limit"])
    unit = rec["unit"]
    shown = f"{format_value(value, unit)} {rec['op']} {format_value(rec['limit'], unit)}"
    rec.update(status="pass" if ok else _broken(rec), message=shown + ("" if ok else " is false"))


def _interval(space: dict, path: str):
    """The [lo, hi] interval stored beside metric ``path`` (None when there is none)."""
    try:
        return dict(resolve(space, path + "_ci"))[path + "_ci"]
    except KeyError:
        return None


def _judge_interval(rec: dict, value, ci) -> None:
    """Fail only when the whole interval is past the limit: the end nearest to passing
    (the upper end for >= and >, the lower end for <= and <) breaks the rule."""
    lo, hi = (ci or [None, None])[:2] if isinstance(ci, list) else (None, None)
    rec["interval"] = [lo, hi]
    if value is None or lo is None or hi is None:
        rec.update(status="skipped", message="no bootstrap interval for this metric (check "
                                             "not run, undefined, or [fairness] bootstrap = 0)")
        return
    end = hi if rec["op"] in (">=", ">") else lo
    ok = OPERATORS[rec["op"]](end, rec["limit"])
    unit = rec["unit"]
    which = "upper" if rec["op"] in (">=", ">") else "lower"
    shown = (f"{format_value(value, unit)} (95 % interval {format_value(lo, unit)} to "
             f"{format_value(hi, unit)}); {which} end {format_value(end, unit)} {rec['op']} "
             f"{format_value(rec['limit'], unit)}")
    # Passing with the point past the limit: say so, it is what the rule allows.
    note = "" if ok is False or OPERATORS[rec["op"]](value, rec["limit"]) else \
        " (the point value is past the limit, but chance alone could make that gap)"
    rec.update(status="pass" if ok else _broken(rec),
               message=shown + ("" if ok else " is false: the whole interval is past the limit")
               + note)


def _judge_change(rec: dict, rule: dict, value, base_space: dict | None, path: str) -> None:
    rec["mode"], rec["direction"] = rule["mode"], rule["direction"]
    if base_space is None:
        rec.update(status="skipped", message="no baseline audit to compare with")
        return
    try:
        base = dict(resolve(base_space, path))[path]
    except KeyError:
        base = None
    rec["baseline_value"] = base
    if value is None or base is None:
        rec.update(status="skipped", message="metric missing in this audit or the baseline")
        return
    delta = value - base
    if rule["mode"] == "relative":
        if base == 0:
            rec.update(status="skipped", message="baseline value is 0; relative change undefined")
            return
        delta = delta / abs(base)
    moved = -delta if rule["direction"] == "drop" else delta
    rec["change"] = delta
    ok = moved <= rule["limit"] + 1e-12
    unit = rec["unit"] if rule["mode"] == "absolute" else "1"
    rel = "" if rule["mode"] == "absolute" else " (relative)"
    rec.update(status="pass" if ok else _broken(rec),
               message=f"{rule['direction']} of {format_change(max(moved, 0), unit)}{rel} from "
                       f"baseline {format_value(base, rec['unit'])} to "
                       f"{format_value(value, rec['unit'])}; allowed "
                       f"{format_change(rule['limit'], unit)}")


def junit_xml(outcome: dict) -> str:
    """JUnit XML with one test case per rule record (failures: broken rules that fail)."""
    from xml.sax.saxutils import escape, quoteattr

    strict = outcome["strict"]
    cases = []
    n_fail = n_skip = 0
    for r in outcome["rules"]:
        attrs = f'classname={quoteattr("audit.gate." + r["severity"])} name={quoteattr(r["name"])}'
        msg = r.get("message", "")
        if r["status"] == "fail" or (strict and r["status"] == "warn"):
            n_fail += 1
            body = (f'<failure message={quoteattr(msg)} type="{r["status"]}">'
                    f"{escape(msg)}</failure>")
        elif r["status"] == "skipped":
            n_skip += 1
            body = f"<skipped message={quoteattr(msg)}/>"
        elif r["status"] == "warn":
            body = f"<system-out>{escape('warning: ' + msg)}</system-out>"
        else:
            body = ""
        cases.append(f"    <testcase {attrs}>{body}</testcase>")
    head = (f'<testsuite name="waste-audit gate" tests="{len(cases)}" failures="{n_fail}" '
            f'errors="0" skipped="{n_skip}">')
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<testsuites>\n  ' + head + "\n"
            + "\n".join(cases) + "\n  </testsuite>\n</testsuites>\n")


def format_table(outcome: dict) -> str:
    """The terminal table: rule, value (in its unit), baseline and change for change rules,
    limit, status; then the summary. Rule names are never cut (the class is at their end):
    a long one takes a line of its own."""
    rows = [("rule", "value", "baseline", "limit", "status")]
    for r in outcome["rules"]:
        unit = r.get("unit", "1")
        relative = r.get("mode", "absolute") != "absolute"
        limit_unit = "1" if relative else unit
        if r["kind"] == "change":
            limit = f"{r['direction']} <= " + (format_value(r["limit"], "1") + " (relative)"
                                                if relative else format_change(r["limit"], unit))
            base = format_value(r.get("baseline_value"), unit)
            if r.get("change") is not None:
                base += f" ({format_change(r['change'], limit_unit)})" if not relative \
                    else f" ({100 * r['change']:+.1f} %)"
        else:
            limit = f"{r.get('op', '')} {format_value(r['limit'], limit_unit)}"
            base = ""
        rows.append((r["name"], format_value(r["value"], unit), base, limit,
                     r["status"].upper()))
    widths = [max(len(row[i]) for row in rows) for i in range(5)]
    widths[0] = min(widths[0], 48)
    lines = []
    for row in rows:
        name, rest = row[0], "  ".join(c.ljust(w) for c, w in zip(row[1:], widths[1:]))
        if len(name) > widths[0]:
            lines += [name, " " * widths[0] + "  " + rest]
        else:
            lines.append(name.ljust(widths[0]) + "  " + rest)
    lines = [ln.rstrip() for ln in lines]
    lines.append(summary_line(outcome))
    lines += [f"  skipped {n}: {why}" for why, n in (outcome.get("skip_reasons") or {}).items()]
    lines += [f"warning: {w}" for w in outcome["warnings"]]
    return "\n".join(lines)
