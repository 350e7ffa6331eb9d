"""The report's context: plain data built from results.json, rendered in one call.

Nothing here reads files except through the ``asset`` callable the caller
passes (paths relative to the results folder -> data URI or None), so the
context is a pure function of results.json and its assets.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable

from audit.core.gate_text import verdict_line
from audit.core.metrics import format_value, lookup
from audit.core.text import num, pct
from reports import charts, findings

#: Seed paper numbers the report checks.
SEED_VAL_ACCURACY = 0.805
SEED_TRAIN_ACCURACY = 0.998
SEED_PLASTIC_PROXY = 8.62
SEED_SAVING = (0.25, 0.30)

_SECRET = re.compile(r"(token|secret|password|passwd|api[_-]?key)", re.I)

def _redact(obj):
    if isinstance(obj, dict):
        return {k: ("***" if _SECRET.search(str(k)) else _redact(v)) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_redact(v) for v in obj]
    return obj


def _claims(results: dict) -> list[dict]:
    """The seed paper's claims, each reproduced, refuted or not checked, with the number."""
    checks = results["checks"]
    perf, fair = checks["performance"] or {}, checks["fairness"] or {}
    recipe = (results["model"].get("recipe") or {}).get("name")
    out = []
    hist_val = perf.get("val_accuracy_history")
    if not perf:
        out.append({"claim": "80.5 % validation accuracy", "status": "not checked",
                    "evidence": "a label-free audit measures no accuracy"})
    elif recipe == "paper" and hist_val is not None:
        ok = abs(hist_val - SEED_VAL_ACCURACY) <= 0.05
        out.append({"claim": "80.5 % validation accuracy (99.8 % train)",
                    "status": "reproduced" if ok else "refuted",
                    "evidence": f"paper recipe here: {pct(perf.get('train_accuracy_history'))} "
                                f"train / {pct(hist_val)} validation (last epoch); held-out "
                                f"accuracy in this audit {pct(perf['accuracy'])}"})
    else:
        out.append({"claim": "80.5 % validation accuracy", "status": "not checked",
                    "evidence": f"this model is not the paper recipe; its accuracy here is "
                                f"{pct(perf['accuracy'])}"})
    ratio = fair.get("train_imbalance_ratio") or fair.get("eval_imbalance_ratio")
    which = "training" if fair.get("train_imbalance_ratio") else "evaluation"
    if ratio is not None:
        out.append({"claim": "the dataset is balanced",
                    "status": "refuted" if ratio > 1.5 else "reproduced",
                    "evidence": f"largest / smallest class in the {which} data: {ratio:.2f}"})
    sim = results.get("sim") or {}
    summary = sim.get("summary") or {}
    if "seed_plastic_proxy" in summary:
        v = summary["seed_plastic_proxy"]
        out.append({"claim": "plastic bin at (10, 4) costs 8.62 energy units",
                    "status": "reproduced" if abs(v - SEED_PLASTIC_PROXY) < 0.005 else "refuted",
                    "evidence": f"0.8 x |(10, 4)| = {v:.2f}"})
    else:
        out.append({"claim": "plastic bin at (10, 4) costs 8.62 energy units",
                    "status": "not checked", "evidence": "the arm simulation was not run"})
    layout = sim.get("layout_optimisation") or {}
    if layout and not layout.get("recommended", layout.get("optimised_violations") == 0):
        out.append({"claim": "25-30 % energy saving over naive movement", "status": "not checked",
                    "evidence": f"no violation-free optimised layout was found (its replay broke "
                                f"{layout['optimised_violations']} limits); a saving bought by "
                                "breaking safety limits is no saving"})
    elif layout.get("measured_saving") is not None:
        s = layout["measured_saving"]
        ok = SEED_SAVING[0] <= s <= SEED_SAVING[1]
        out.append({"claim": "25-30 % energy saving over naive movement",
                    "status": "reproduced" if ok else "refuted",
                    "evidence": f"measured saving of the energy-optimal layout in the physics "
                                f"simulation: {pct(s)}"})
    else:
        out.append({"claim": "25-30 % energy saving", "status": "not checked",
                    "evidence": "the arm simulation was not run"})
    if "violations" in summary:
        n = summary["violations"]
        out.append({"claim": "safe motion", "status": "reproduced" if n == 0 else "refuted",
                    "evidence": f"{n} safety-limit violations in the replay"})
    else:
        out.append({"claim": "safe motion", "status": "not checked",
                    "evidence": "the arm simulation was not run"})
    return out


def _layout_rows(opt: dict | None, n_picks: int | None = None) -> dict | None:
    """The layout optimisation as table rows (class, given slot, optimised slot); the
    measured totals also per pick (``n_picks`` replayed), to set beside the model's."""
    if not opt:
        return None
    per_pick = {k: format_value(v / n_picks, "J") if n_picks else "n/a"
                for k, v in opt["measured_energy_total_j"].items()}
    return {
        "measured_per_pick": per_pick,
        "rows": [{"cls": c, "slot": slot, "freq": pct(opt["frequencies"].get(c))}
                 for c, slot in opt["assignment"].items()],
        "expected": {k: num(v) for k, v in opt["expected_energy_per_pick_j"].items()},
        "measured": {k: format_value(v / 1000, "kJ")
                     for k, v in opt["measured_energy_total_j"].items()},
        "saving": pct(opt["measured_saving"]),
        "method": opt["method"],
        "violations": opt["optimised_violations"],
        "recommended": opt.get("recommended", opt["optimised_violations"] == 0),
        "rejected": len(opt.get("rejected_layouts") or []),
    }


def _sim_row(key: str, value) -> dict:
    """A sim summary value with the catalogue's label and unit."""
    from audit.core.metrics import label_for

    metric = lookup(f"sim.{key}")
    if metric is None:
        return {"name": key.replace("_", " "),
                "value": f"{value:.4g}" if isinstance(value, float) else value}
    return {"name": label_for(f"sim.{key}"), "value": format_value(value, metric.unit)}


def _sim_interval_rows(sim: dict) -> list[dict]:
    """Energy per pick, cycle time and picks per minute with their 95 % intervals."""
    iv = sim.get("intervals") or {}
    if not iv:
        return []
    summ, per_class = sim["summary"], sim.get("per_class") or {}

    def row(name, point, ci):
        return {"name": name, "energy": f"{point['energy_per_pick_j']:.4g}",
                "energy_ci": _span(ci.get("energy_per_pick_j_ci")),
                "cycle": f"{point['cycle_time_s']:.3g}",
                "cycle_ci": _span(ci.get("cycle_time_s_ci")),
                "ppm": f"{60 / point['cycle_time_s']:.3g}" if point.get("cycle_time_s")
                else "n/a", "ppm_ci": _span(ci.get("picks_per_minute_ci"))}

    rows = [row("all items", summ, iv.get("overall") or {})]
    rows += [row(c, per_class[c], iv.get("per_class", {}).get(c) or {})
             for c in per_class if per_class[c].get("cycle_time_s")]
    return rows


#: The unit of each kind of safety violation's value and limit.
_VIOLATION_UNITS = {"joint velocity": "rad/s", "joint torque": "N·m",
                    "joint position limit": "rad", "TCP speed": "m/s",
                    "unreachable / failed move": "m"}


def _violation_row(v: dict, items: dict) -> dict:
    """A safety violation with its item named and its numbers in their unit."""
    unit = _VIOLATION_UNITS.get(v["kind"], "")
    item = items.get(v.get("item_id")) if v.get("item_id") is not None else None
    name = f"{item['path']} (true {item['true']}, routed as {item['pred']})" if item else (
        "the cell layout" if v.get("item_id") is None else str(v["item_id"]))
    joint = v.get("joint")
    if unit:
        value, limit = (f"{v['value']:.4g} {unit}", f"{v['limit']:.4g} {unit}")
    else:  # a collision: contact or none
        value, limit = "contact", "no contact"
    return {"item": name, "kind": v["kind"], "joint": "" if joint is None else f"joint {joint}",
            "value": value, "limit": limit}


def _span(ci) -> str:
    return f"{ci[0]:.4g} – {ci[1]:.4g}" if ci else "n/a (fewer than 2 items)"


def drawn(value):
    """``value`` with every :class:`audit.core.charts.ChartRequest` in it drawn by
    :mod:`reports.charts` (dicts and lists walked; anything else as it is)."""
    from audit.core.charts import ChartRequest

    if isinstance(value, ChartRequest):
        from reports import charts

        return getattr(charts, value.name)(*value.args, **value.kwargs)
    if isinstance(value, dict):
        return {k: drawn(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(drawn(v) for v in value)
    return value


def _check_sections(results: dict, asset: Callable[[str], str | None]) -> list[dict]:
    """Each registered check with a report partial: its anchor, title, template and data
    (:mod:`audit.core.registry`); the navigation and the body are built from this list."""
    from audit.core.registry import checks

    out = []
    for check in checks():
        if not check.partial:
            continue
        data = drawn(check.context(results, asset)) if check.context else None
        out.append({"id": check.section, "title": check.title,
                    "template": f"checks/{check.partial}", "data": data,
                    "shown": data is not None or not check.hidden_when_absent})
    return out


def _worst(results: dict, asset: Callable[[str], str | None]) -> list[dict]:
    """Thumbnails of the worst misclassified items, with their classes and confidence."""
    items = {i["id"]: i for i in results["items"] if i["split"] == "eval"}
    return [{"src": asset(w["file"]), "true": items[w["id"]]["true"],
             "pred": items[w["id"]]["pred"], "confidence": pct(items[w["id"]]["confidence"]),
             "path": items[w["id"]]["path"]}
            for w in (results.get("assets") or {}).get("worst_misclassified", [])
            if w["id"] in items]


def _sim_context(results: dict) -> dict | None:
    """The arm section: summary, intervals, violations, contamination, the layout."""
    sim = results.get("sim")
    if not sim:
        return None
    items = {i["id"]: i for i in results["items"] if i["split"] == "eval"}
    summ = sim.get("summary", {})
    per_class_e = sim.get("per_class", {})
    n_moves = sim.get("n_moves", len(sim.get("moves", [])))
    return {
        "summary": [_sim_row(k, v) for k, v in summ.items()],
        "violations": [_violation_row(v, items) for v in sim.get("violations", [])[:50]],
        "n_violations": summ.get("violations", len(sim.get("violations", []))),
        "intervals": _sim_interval_rows(sim),
        "mode": sim.get("mode", "full"), "distinct_cycles": sim.get("distinct_cycles"),
        "n_moves": n_moves,
        "variation": (sim.get("variation") or {}).get("enabled", False),
        "extremes": sim.get("extremes"),
        "contamination": [{"bin": b, "value": pct(v)}
                          for b, v in (sim.get("contamination") or {}).items()],
        "layout": _layout_rows(sim.get("layout_optimisation"), n_moves or None),
        "top_view": charts.top_view(sim["bins"], sim.get("paths", []), sim["pick"])
        if sim.get("bins") else None,
        "energy_chart": charts.per_class_sim(per_class_e, results["model"]["classes"])
        if per_class_e else None,
    }


def _model_card(results: dict) -> dict:
    model, data = results["model"], results["data"]
    label_free = results["checks"]["performance"] is None
    return {
        "details": f"{model['file']} (sha256 {model['sha256'][:16]}…), "
                   f"{model['image_size']} px input, preprocessing "
                   f"'{model['preprocessing']}', recipe "
                   f"'{(model.get('recipe') or {}).get('name', 'unknown')}'",
        "classes": ", ".join(model["classes"]),
        "intended_use": "Classifying single waste items photographed at a sorting cell "
                        "into the classes above, with low-confidence items routed to "
                        "manual review.",
        "out_of_scope": "Materials outside these classes (they should be flagged as "
                        "unsure, see out-of-distribution), cluttered scenes with several "
                        "items, safety decisions without human review.",
        "training_data": (model.get("training_data") or {}).get("class_counts"),
        "training_fingerprint": (model.get("training_data") or {}).get("fingerprint"),
        "eval_data": (f"{data['eval']['n_unlabelled_eval']} unlabelled items (a label-free "
                      "audit)" if label_free else
                      f"{data['eval']['n_eval']} evaluation items ({data['eval']['source']})")
                     + f" from {data['eval']['root']}; fingerprint "
                     f"{data['eval']['fingerprint'][:16]}…",
        "ethical": "Errors shift work and risk onto sorting staff (contaminated bales, "
                   "hazardous items in the wrong stream). The worst class, not the "
                   "average, sets the risk.",
        # The flags first: what inflates or qualifies the numbers belongs on the card too.
        "caveats": list(dict.fromkeys(
            [f["message"] for f in results.get("flags") or []]
            + list(results.get("warnings") or []) + list(model.get("assumptions") or [])
            + ([f"item table unavailable, per-item views left out: {results['items_problem']}"]
               if results.get("items_problem") else []))),
        "recipe_notes": list((model.get("recipe") or {}).get("notes") or []),
    }


def _verdict(gate: dict | None) -> dict | None:
    if not gate:
        return None
    return {"status": gate["status"], "enforced": gate.get("enforced", True),
            "line": verdict_line(gate), "counts": gate["counts"],
            "rules": [{**r, "value_text": format_value(r["value"], r.get("unit", "1")),
                       "limit_text": f"{r.get('op') or r.get('direction')} "
                                     f"{format_value(r['limit'], r.get('unit', '1'))}"}
                      for r in gate["rules"]],
            "warnings": gate["warnings"], "rules_file": gate.get("rules_file")}


def build_context(results: dict, asset: Callable[[str], str | None]) -> dict:
    """Everything the template shows, as plain strings, numbers and data URIs."""
    from audit.core.metrics import LABEL_FREE

    c = results["checks"]
    model = results["model"]
    label_free = c["performance"] is None
    return {
        "sections": _check_sections(results, asset),
        "worst": [] if label_free else _worst(results, asset),
        "saliency": bool(c.get("saliency")),
        "label_free": LABEL_FREE if label_free else None,
        "title": f"Trust report: {model['file']}",
        "created_at": results["created_at"],
        "tool_version": results["tool"]["version"],
        "schema_version": results["schema_version"],
        "verdict": _verdict(results.get("gate")),
        "flags": results.get("flags") or [],
        "model_card": _model_card(results),
        "sim": _sim_context(results),
        "claims": _claims(results),
        "reproducibility": {
            "model_sha256": model["sha256"],
            "eval_fingerprint": results["data"]["eval"]["fingerprint"],
            "seed": results["seed"],
            "libraries": results["libraries"],
            "created_at": results["created_at"], "finished_at": results["finished_at"],
            "config": json.dumps(_redact(results["config"]), indent=1, ensure_ascii=False),
        },
        "regulatory": findings.regulatory_status(results),
        "findings": findings.key_findings(results),
        "leads": findings.section_leads(results),
    }
