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
from audit.core.metrics import format_metric, format_value, lookup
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


def pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def num(x) -> str:
    """A plain number at 4 significant digits at most (the report's rule)."""
    return "n/a" if x is None else f"{x:.4g}"


def _interval(ci) -> str:
    if not ci or ci[0] is None:
        return ""
    return f"{pct(ci[0])} – {pct(ci[1])}"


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


def _leakage_context(leak: dict | None, assets: dict, asset: Callable[[str], str | None]
                     ) -> dict | None:
    """The leakage section: status, counts, listed matches and near-duplicate thumbnails."""
    if not leak:
        return None
    pairs = [{**p, "src": asset(p["file"]),
              "match_src": asset(p["match_file"]) if p.get("match_file") else None}
             for p in assets.get("near_duplicates") or []]
    return {"status": leak["status"], "mode": leak["mode"], "reason": leak.get("reason"),
            "counts": leak.get("counts") or {}, "max_distance": leak.get("max_distance"),
            "exact": (leak.get("exact_train") or []) + (leak.get("path_matches") or []),
            "exact_val": leak.get("exact_val") or [],
            "near": (leak.get("near_train") or []) + (leak.get("near_val") or []),
            "within": leak.get("within_eval") or [], "pairs": pairs,
            "truncated": leak.get("truncated", False)}


def _deployment_context(dep: dict | None) -> dict | None:
    """The deployed artifact beside its source: agreement, per-class recall drops, flips."""
    if not dep:
        return None
    model = dep.get("deployed_model") or {}
    return {
        "file": model.get("file"), "quantization": model.get("quantization") or "float32",
        "format": model.get("format"), "agreement": pct(dep["agreement"]),
        "n_flips": dep["n_flips"], "n_items": dep.get("n_items"),
        "accuracy": (pct(dep.get("accuracy_source")), pct(dep.get("accuracy_deployed")),
                     pct(dep["accuracy_drop"]), _interval(dep.get("accuracy_drop_ci"))),
        "ece": (num(dep.get("ece_source")), num(dep.get("ece_deployed"))),
        "rows": [{"cls": c, "support": r.get("support"), "source": pct(r.get("recall_source")),
                  "deployed": pct(r.get("recall_deployed")), "drop": pct(r.get("recall_drop")),
                  "ci": _interval(r.get("recall_drop_ci"))}
                 for c, r in dep["per_class"].items()],
        "flips": dep["flips"][:30],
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


def _group_sections(groups: dict | None) -> list[dict]:
    """One block per metadata column of the group-fairness check."""
    from audit.core.paths import GROUP_SUMMARY_KEYS

    out = []
    for column, entry in (groups or {}).items():
        per_group = {g: v for g, v in entry.items() if g not in GROUP_SUMMARY_KEYS}
        labels = entry.get("labels") or {}
        rows = [{"group": labels.get(g, g), "n": v["n"], "accuracy": pct(v["accuracy"]),
                 "ci": _interval(v["accuracy_ci"]), "macro_recall": pct(v["macro_recall"]),
                 "too_small": v["too_small"],
                 "small_cells": sum(c["too_small"] and c["n"] > 0
                                    for c in v["per_class"].values())}
                for g, v in per_group.items()]
        out.append({
            "column": column, "rows": rows, "min_items": entry["min_items"],
            "min_cell_items": entry["min_cell_items"],
            "summary": [("accuracy difference (max - min)", pct(entry["accuracy_difference"])),
                        ("accuracy ratio (min / max)", num(entry["accuracy_ratio"])),
                        ("worst group", f"{labels.get(entry['worst_group'], entry['worst_group'])}"
                                        f" ({pct(entry['worst_accuracy'])})"
                         if entry["worst_group"] else "n/a"),
                        ("largest per-class recall spread",
                         f"{entry['worst_recall_class']}: ratio {num(entry['recall_ratio'])}, "
                         f"difference {pct(entry['recall_difference'])}"
                         if entry["worst_recall_class"] else
                         "n/a (no class has two groups large enough)")],
            "chart": charts.metric_bars(per_group, "accuracy", f"Accuracy by {column}",
                                        ylabel="accuracy (share)", xlabel=column),
        })
    return out


def _labelled_context(results: dict, asset: Callable[[str], str | None]) -> dict:
    """The sections that need labels: performance, fairness, slices, robustness,
    calibration and the worst errors (a label-free audit has none of them)."""
    c = results["checks"]
    perf, rob, cal = c["performance"], c["robustness"], c["calibration"]
    classes = results["model"]["classes"]
    per_class_rows = [
        {"name": name, "support": r["support"], "precision": pct(r["precision"]),
         "recall": pct(r["recall"]), "recall_ci": _interval(r.get("recall_ci")),
         "f1": pct(r["f1"]), "fnr": pct(r["false_negative_rate"]),
         "fpr": pct(r["false_positive_rate"])}
        for name, r in c["per_class"].items()
    ]
    headline = [
        {"name": lookup(f"performance.{k}").label, "value": pct(perf[k]),
         "ci": _interval(perf["ci"].get(k))}
        for k in ("accuracy", "balanced_accuracy", "macro_f1", "top2_accuracy")
    ]
    if perf.get("train_val_gap") is not None:
        headline.append({"name": "train - validation gap (training history)",
                         "value": pct(perf["train_val_gap"]), "ci": ""})
    rob_rows = []
    for name in rob["corruption_names"]:
        e = rob[name]
        rob_rows.append({
            "name": name.replace("_", " "), "parameter": rob["parameters"][name]["parameter"],
            "param_values": ", ".join(str(v) for v in rob["parameters"][name]["values"]),
            "accuracies": [pct(e[f"severity_{s}"]["accuracy"]) for s in rob["severities"]],
            "flip": pct(sum(e[f"severity_{s}"]["flip_rate"] for s in rob["severities"])
                        / len(rob["severities"])),
            "mean": pct(e["mean_accuracy"]), "worst": f"{e['worst_class']} "
                                                     f"({pct(e['worst_class_mean_accuracy'])})",
            "ce": num(e.get("ce")), "rce": num(e.get("relative_ce")),
        })
    grid = (results.get("assets") or {}).get("corruption_grid") or {}
    grid_rows = []
    if grid:
        for name, files in grid["corruptions"].items():
            grid_rows.append({"name": name, "images": [asset(f) for f in files]})
    items = {i["id"]: i for i in results["items"] if i["split"] == "eval"}
    worst = [
        {"src": asset(w["file"]), "true": items[w["id"]]["true"],
         "pred": items[w["id"]]["pred"], "confidence": pct(items[w["id"]]["confidence"]),
         "path": items[w["id"]]["path"]}
        for w in (results.get("assets") or {}).get("worst_misclassified", [])
        if w["id"] in items
    ]
    cal_rows = [
        {"name": name, "before": format_metric(f"calibration.before.{k}", cal["before"][k]),
         "after": format_metric(f"calibration.after.{k}", cal["after"][k])}
        for k, name in (("ece", "expected calibration error (ECE)"),
                        ("mce", "maximum calibration error (MCE)"),
                        ("classwise_ece", "class-wise ECE"), ("brier", "Brier score"),
                        ("nll", "negative log-likelihood (nats per item)"))
    ]
    return {
        "headline": headline,
        "per_class": per_class_rows,
        "charts": {
            "cm_counts": charts.confusion(perf["confusion_matrix"], normalised=False),
            "cm_norm": charts.confusion(perf["confusion_matrix"], normalised=True),
            "recall": charts.per_class_bars(c["per_class"], "recall",
                                            floor=findings.gate_limit(results, "per_class.")),
            "severity": charts.severity_curves(rob, findings.robustness_floor(results))
            if rob["corruption_names"] else None,
            "shares": charts.prediction_shares(rob, classes, _true_share(c["per_class"]))
            if rob["corruption_names"] else None,
            "class_corruption": charts.class_corruption_heatmap(rob, classes)
            if rob["corruption_names"] else None,
            "reliability": charts.reliability(cal["before"]["reliability"],
                                              cal["after"]["reliability"]),
            "risk_coverage": charts.risk_coverage(cal["risk_coverage"],
                                                  cal.get("coverage_at_threshold")),
        },
        "fairness": _fairness_rows(results),
        "weak_slices": c["slices"]["weak_slices"],
        "slice_properties": c["slices"]["properties"],
        "robustness": rob_rows,
        "severities": rob["severities"],
        "clean_accuracy": pct(rob["clean_accuracy"]),
        "grid": {"clean": asset(grid["clean"]) if grid else None, "rows": grid_rows},
        "calibration": {
            "rows": cal_rows, "temperature": num(cal["temperature"]),
            "n_calibration": cal["n_calibration"],
            "threshold": format_metric("calibration.reject_threshold", cal["reject_threshold"]),
            "confidence_kind": "calibrated confidence" if cal.get("review_confidence",
                                                                   "calibrated") == "calibrated"
            else "raw confidence: temperature scaling worsened ECE on the calibration split",
            "target": pct(cal["reject_target_accuracy"]),
            "reached": cal["reject_target_reached_on_calibration"],
            "coverage": pct(cal["coverage_at_threshold"]),
            "accuracy": pct(cal["accuracy_at_threshold"]),
            "n_review": cal["n_review_at_threshold"],
        },
        "worst": worst,
    }


def build_context(results: dict, asset: Callable[[str], str | None]) -> dict:
    """Everything the template shows, as plain strings, numbers and data URIs."""
    from audit.core.metrics import LABEL_FREE

    c = results["checks"]
    classes = results["model"]["classes"]
    model = results["model"]
    gate = results.get("gate")
    items = {i["id"]: i for i in results["items"] if i["split"] == "eval"}
    ood = c.get("ood")
    sim = results.get("sim")

    sim_ctx = None
    if sim:
        summ = sim.get("summary", {})
        per_class_e = sim.get("per_class", {})
        sim_ctx = {
            "summary": [_sim_row(k, v) for k, v in summ.items()],
            "violations": [_violation_row(v, items) for v in sim.get("violations", [])[:50]],
            "n_violations": summ.get("violations", len(sim.get("violations", []))),
            "intervals": _sim_interval_rows(sim),
            "mode": sim.get("mode", "full"), "distinct_cycles": sim.get("distinct_cycles"),
            "n_moves": sim.get("n_moves", len(sim.get("moves", []))),
            "variation": (sim.get("variation") or {}).get("enabled", False),
            "extremes": sim.get("extremes"),
            "contamination": [{"bin": b, "value": pct(v)}
                              for b, v in (sim.get("contamination") or {}).items()],
            "layout": _layout_rows(sim.get("layout_optimisation"),
                                   sim.get("n_moves", len(sim.get("moves", []))) or None),
            "top_view": charts.top_view(sim["bins"], sim.get("paths", []), sim["pick"])
            if sim.get("bins") else None,
            "energy_chart": charts.per_class_sim(per_class_e, classes) if per_class_e
            else None,
        }
    data = results["data"]
    config_text = json.dumps(_redact(results["config"]), indent=1, ensure_ascii=False)
    label_free = c["performance"] is None
    return ({} if label_free else _labelled_context(results, asset)) | {
        "label_free": LABEL_FREE if label_free else None,
        "title": f"Trust report: {model['file']}",
        "created_at": results["created_at"],
        "tool_version": results["tool"]["version"],
        "schema_version": results["schema_version"],
        "verdict": None if not gate else {
            "status": gate["status"], "enforced": gate.get("enforced", True),
            "line": verdict_line(gate), "counts": gate["counts"],
            "rules": [{**r, "value_text": format_value(r["value"], r.get("unit", "1")),
                       "limit_text": f"{r.get('op') or r.get('direction')} "
                                     f"{format_value(r['limit'], r.get('unit', '1'))}"}
                      for r in gate["rules"]],
            "warnings": gate["warnings"], "rules_file": gate.get("rules_file")},
        "flags": results.get("flags") or [],
        "deployment": _deployment_context(c.get("deployment")),
        "leakage": _leakage_context(c.get("leakage"), results.get("assets") or {}, asset),
        "model_card": {
            "details": f"{model['file']} (sha256 {model['sha256'][:16]}…), "
                       f"{model['image_size']} px input, preprocessing "
                       f"'{model['preprocessing']}', recipe "
                       f"'{(model.get('recipe') or {}).get('name', 'unknown')}'",
            "classes": ", ".join(classes),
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
            "caveats": list(results.get("warnings") or []) + list(model.get("assumptions")
                                                                  or [])
            + ([f"item table unavailable, per-item views left out: {results['items_problem']}"]
               if results.get("items_problem") else []),
            "recipe_notes": list((model.get("recipe") or {}).get("notes") or []),
        },
        "groups": _group_sections(c.get("groups")),
        "ood": None if not ood else _ood_context(ood),
        "drift": _drift_context(c.get("drift")),
        "saliency": _saliency_context(c.get("saliency"), asset),
        "sim": sim_ctx,
        "claims": _claims(results),
        "reproducibility": {
            "model_sha256": model["sha256"],
            "eval_fingerprint": data["eval"]["fingerprint"],
            "seed": results["seed"],
            "libraries": results["libraries"],
            "created_at": results["created_at"], "finished_at": results["finished_at"],
            "config": config_text,
        },
        "regulatory": findings.regulatory_status(results),
        "findings": findings.key_findings(results),
        "leads": findings.section_leads(results),
    }


#: The OOD scores, as the report names them.
_OOD_SCORES = (("msp", "max softmax probability"), ("energy", "energy (logsumexp of the logits)"),
               ("mahalanobis", "Mahalanobis distance on the penultimate features"),
               ("knn", "k-th nearest neighbour on the penultimate features"))


def _ood_context(ood: dict) -> dict:
    """The OOD table (every score the audit computed, or why one was not run) and the
    OOD review rule."""
    features = ood.get("features") or {}
    rows = []
    for key, name in _OOD_SCORES:
        entry = ood.get(key)
        if entry and entry.get("auroc") is not None:
            rows.append({"name": name, "auroc": num(entry["auroc"]),
                         "fpr": pct(entry["fpr_at_95_tpr"]), "note": ""})
        elif key in ("mahalanobis", "knn"):
            rows.append({"name": name, "auroc": "not run", "fpr": "",
                         "note": features.get("reason") or "not computed by this audit"})
    review = ood.get("review")
    return {"n": ood["n_ood"], "rows": rows, "caught": pct(ood["caught_by_reject_threshold"]),
            "features": features,
            "review": None if not review else {
                "score": dict(_OOD_SCORES).get(review["score"], review["score"]),
                "threshold": num(review["threshold"]), "coverage": pct(review["coverage"]),
                "id": pct(review["id_sent_to_review"]),
                "ood": pct(review["ood_sent_to_review"])}}


def _drift_context(drift: dict | None) -> dict | None:
    """The drift tests as table rows, each with whether it rejects "same data"."""
    if not drift:
        return None
    alpha = drift["alpha"]
    rows = []
    kind = "audit" if drift.get("reference_kind") == "audit" else "folder"
    for prop, v in drift["properties"].items():
        rows.append({"test": f"{prop.replace('_', ' ')}: KS statistic / PSI",
                     "value": f"{num(v['ks'])} / {num(v['psi'])}", "p": num(v["p_value"]),
                     "drift": v["p_value"] is not None and v["p_value"] < alpha})
    emb = drift["embedding"]
    if emb.get("status") == "complete":
        rows.append({"test": f"embeddings: MMD² ({emb['permutations']} permutations)",
                     "value": num(emb["mmd2"]), "p": num(emb["p_value"]),
                     "drift": emb["p_value"] < alpha})
        rows.append({"test": "embeddings: domain classifier AUROC (0.5 = same)",
                     "value": num(drift["domain_auroc"]), "p": "", "drift": None})
    else:
        rows.append({"test": "embeddings", "value": "not run", "p": emb.get("reason", ""),
                     "drift": None})
    unfamiliar = drift.get("unfamiliar") or {}
    if unfamiliar.get("share") is not None:
        rows.append({"test": f"unfamiliar items: share the OOD review rule ({unfamiliar['score']}) "
                             f"sends to review (expected {pct(unfamiliar['expected'])} on "
                             f"{unfamiliar['fitted_on']})",
                     "value": pct(unfamiliar["share"]), "p": num(unfamiliar["p_value"]),
                     "drift": unfamiliar["p_value"] < alpha})
    mix = drift["class_mix"]
    rows.append({"test": "predicted class mix: chi-square", "value": num(mix["chi2"]),
                 "p": num(mix["p_value"]),
                 "drift": mix["p_value"] is not None and mix["p_value"] < alpha})
    return {"reference": drift["reference"], "n_reference": drift["n_reference"],
            "n_current": drift["n_current"], "alpha": num(alpha), "rows": rows,
            "kind": f"reference {kind}"}


def _saliency_context(sal: dict | None, asset: Callable[[str], str | None]) -> dict | None:
    """Grad-CAM overlays and the background share per class."""
    if not sal:
        return None
    return {"layer": sal["layer"], "mask": sal["object_mask"], "overall": pct(
        sal["background_share"]),
        "rows": [{"cls": c, "n": v["n"], "share": pct(v["background_share"])}
                 for c, v in sal["per_class"].items()],
        "items": [{"src": asset(i["file"]), "path": i["item_id"], "true": i["true"],
                   "pred": i["pred"], "kind": i["kind"], "share": pct(i["background_share"])}
                  for i in sal["items"]]}


def _true_share(per_class: dict) -> dict[str, float]:
    total = sum(r["support"] for r in per_class.values()) or 1
    return {c: r["support"] / total for c, r in per_class.items()}


#: Fairness metrics shown, with how to read them.
_FAIRNESS = (
    ("recall_ratio", "worst class recall / best class recall: 1 is equal treatment"),
    ("recall_difference", "best minus worst class recall"),
    ("precision_ratio", "worst / best precision: low means one stream is polluted by others"),
    ("precision_difference", "best minus worst class precision"),
    ("f1_ratio", "worst / best F1"),
    ("f1_difference", "best minus worst F1"),
    ("eval_imbalance_ratio", "largest / smallest class in the audited items"),
    ("train_imbalance_ratio", "largest / smallest class in the training data"),
)


def _fairness_rows(results: dict) -> list[dict]:
    """Each fairness number with its catalogue label, unit, the gate's limit on it and
    its reading."""
    from audit.core.metrics import lookup

    fair = results["checks"]["fairness"]
    limits = {r["metric"]: r for r in (results.get("gate") or {}).get("rules") or []
              if r.get("kind", "absolute") == "absolute"}
    rows = []
    for key, reading in _FAIRNESS:
        if key not in fair:
            continue
        path = f"fairness.{key}"
        metric = lookup(path)
        unit = metric.unit if metric else "1"
        rule = limits.get(path)
        rows.append({"name": metric.label if metric else key.replace("_", " "),
                     "value": format_value(fair[key], unit),
                     "limit": f"{rule['op']} {format_value(rule['limit'], unit)} "
                              f"({rule['status']})" if rule else "no rule",
                     "reading": reading})
    worst = fair.get("worst_class")
    rows.insert(0, {"name": "worst class (recall)",
                    "value": f"{worst} ({pct(fair.get('worst_recall'))})" if worst else "n/a",
                    "limit": "", "reading": "the class that sets the line's contamination"})
    return rows
