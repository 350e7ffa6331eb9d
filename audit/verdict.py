"""Sanity flags shown where the verdict is: numbers that may mislead, said plainly.

A pure function over results.json: each flag is a dict ``code``, ``severity``
("warn" or "info"), ``section`` (the report section it belongs to) and
``message``, and every number in a message is read from results.json.
"""

from __future__ import annotations

#: An accuracy interval wider than this (hi - lo) marks the evaluation split as small.
WIDE_INTERVAL = 0.10
#: A corruption severity collapses when one class takes at least this share of
#: predictions while being at most half as common among the true labels.
COLLAPSE_SHARE = 0.5


def _flag(code: str, section: str, message: str, severity: str = "warn") -> dict:
    return {"code": code, "severity": severity, "section": section, "message": message}


def _pct(x: float) -> str:
    from audit.core.metrics import format_value

    return format_value(x, "fraction")


def format_metric(path: str, value) -> str:
    from audit.core.metrics import format_metric as fmt

    return fmt(path, value)


def group_flags(groups: dict | None) -> list[dict]:
    """Groups (sites, cameras) too small to score, and a worst group whose 95 % interval
    lies wholly below the best group's (chance alone rarely separates them)."""
    out = []
    for column, entry in (groups or {}).items():
        if entry["too_small"]:
            out.append(_flag("groups_too_small", "groups",
                             f"{len(entry['too_small'])} {column} group(s) have fewer than "
                             f"{entry['min_items']} evaluation items and are not scored: "
                             f"{', '.join(entry['too_small'][:5])}", "info"))
        worst = entry.get("worst_group")
        scored = {g: v for g, v in entry.items() if isinstance(v, dict) and "accuracy" in v
                  and v["accuracy"] is not None}
        if worst and len(scored) >= 2:
            best = max(scored, key=lambda g: (scored[g]["accuracy"], g))
            lo_best, hi_worst = scored[best]["accuracy_ci"][0], scored[worst]["accuracy_ci"][1]
            if lo_best is not None and hi_worst is not None and hi_worst < lo_best:
                out.append(_flag("group_gap", "groups",
                                 f"{column} {worst} is clearly worse: accuracy "
                                 f"{_pct(scored[worst]['accuracy'])} (95 % interval up to "
                                 f"{_pct(hi_worst)}) against {_pct(scored[best]['accuracy'])} "
                                 f"at {best} (interval from {_pct(lo_best)})"))
    return out


def leakage_flags(leak: dict | None) -> list[dict]:
    if not leak:
        return []
    if leak["status"] == "not_run":
        return [_flag("leakage_not_checked", "leakage",
                      f"leakage not checked: {leak.get('reason')}; the numbers may include "
                      "training images")]
    out = []
    c = leak["counts"]
    if leak["status"] == "partial":
        out.append(_flag("leakage_partial", "leakage", leak.get("reason", "partial check")))
    if c["exact_train"] and leak["mode"] == "exclude":
        out.append(_flag("leakage_excluded", "leakage",
                         f"{c['exact_train']} audited items are byte-identical to training "
                         f"images of this model and were excluded from every metric"))
    elif c["exact_train"]:
        out.append(_flag("leakage_inflated", "leakage",
                         f"{c['exact_train']} audited items are training images of this model "
                         f"(leakage = \"{leak['mode']}\"): the numbers are inflated"))
    if c["path_matches"]:
        out.append(_flag("leakage_path_matches", "leakage",
                         f"{c['path_matches']} audited items have the relative path of a "
                         "training image (matched by name only): numbers may be inflated"))
    if c["exact_val"]:
        out.append(_flag("leakage_validation", "leakage",
                         f"{c['exact_val']} evaluation items are identical to validation images "
                         "used for early stopping: their numbers are slightly optimistic"))
    if c["near_items"]:
        out.append(_flag("near_duplicates", "leakage",
                         f"{c['near_items']} evaluation or calibration items look like "
                         f"near-duplicates of training or validation images (pHash distance "
                         f"<= {leak['max_distance']} bits; flagged, not excluded)"))
    if c["within_eval_pairs"]:
        out.append(_flag("duplicates_within_eval", "leakage",
                         f"{c['within_eval_pairs']} pairs of evaluation items are duplicates or "
                         f"near-duplicates of each other ({c['within_eval_exact']} identical): "
                         "intervals are narrower than the data warrant", "info"))
    return out


def collapse_flags(rob: dict, classes: list[str], eval_counts: dict[str, int]) -> list[dict]:
    """One flag per corruption at its lowest collapsing severity."""
    total = sum(eval_counts.values()) or 1
    out = []
    for name in rob.get("corruption_names", []):
        entry = rob.get(name) or {}
        levels = sorted((k for k in entry if k.startswith("severity_")),
                        key=lambda k: int(k.split("_")[1]))
        for key in levels:
            sev = entry[key]
            top, share = sev.get("top_predicted_class"), sev.get("top_predicted_share")
            if top is None or share is None:
                continue
            truth = eval_counts.get(top, 0) / total
            if share >= COLLAPSE_SHARE and truth <= share / 2:
                out.append(_flag("prediction_collapse", "robustness",
                                 f"prediction collapse under {name} severity "
                                 f"{key.split('_')[1]}: {_pct(share)} of items are predicted "
                                 f"{top} (true share {_pct(truth)})"))
                break
    return out


def drift_flags(drift: dict | None) -> list[dict]:
    """Drift against the reference audit: the tests that reject "same data" at alpha."""
    if not drift:
        return []
    out = []
    d, alpha = drift["drifted"], drift["alpha"]
    if d["embedding"]:
        emb = drift["embedding"]
        auroc = drift.get("domain_auroc")
        out.append(_flag("embedding_drift", "drift",
                         f"the audited items' features differ from the reference audit's "
                         f"(MMD permutation p = {emb['p_value']:.3g} < {alpha:g}"
                         + (f"; a classifier tells them apart at AUROC {auroc:.2f}"
                            if auroc is not None else "") + ")"))
    if d["properties"]:
        out.append(_flag("property_drift", "drift",
                         f"image properties shifted against the reference audit: "
                         f"{', '.join(d['properties'])} (KS test, p < {alpha:g})"))
    if d["class_mix"]:
        out.append(_flag("class_mix_drift", "drift",
                         f"the predicted class mix changed against the reference audit "
                         f"(chi-square p = {drift['class_mix']['p_value']:.3g} < {alpha:g})"))
    if d.get("unfamiliar"):
        u = drift["unfamiliar"]
        out.append(_flag("unfamiliar_items", "drift",
                         f"the OOD review rule ({u['score']}) sends {_pct(u['share'])} of the "
                         f"audited items to review, against {_pct(u['expected'])} on "
                         f"{u['fitted_on']} (binomial p = {u['p_value']:.3g} < {alpha:g})"))
    return out


def _performance_flags(perf: dict, cal: dict) -> list[dict]:
    """A small evaluation split, and calibration that may mislead."""
    out = []
    ci = (perf.get("ci") or {}).get("accuracy")
    if ci and None not in ci and ci[1] - ci[0] > WIDE_INTERVAL:
        out.append(_flag("small_split", "performance",
                         f"small evaluation split: accuracy {_pct(perf['accuracy'])} has a 95 % "
                         f"interval of {_pct(ci[0])} to {_pct(ci[1])} (n = {perf['n_items']})"))
    if cal["ece_after"] > cal["ece"]:
        out.append(_flag("calibration_worse", "calibration",
                         f"temperature scaling worsened ECE on the evaluation split "
                         f"({format_metric('calibration.ece', cal['ece'])} -> "
                         f"{format_metric('calibration.ece', cal['ece_after'])})"))
    if cal.get("review_confidence") == "raw":
        split = cal.get("calibration_split_ece") or {}
        out.append(_flag("review_uses_raw_confidence", "calibration",
                         f"the review threshold applies to the raw confidence: scaling worsened "
                         f"ECE on the calibration split ("
                         f"{format_metric('calibration.ece', split.get('raw'))} -> "
                         f"{format_metric('calibration.ece', split.get('calibrated'))})",
                         "info"))
    if cal["n_calibration"] < cal.get("min_calibration_items", 0):
        out.append(_flag("calibration_small", "calibration",
                         f"calibration split has {cal['n_calibration']} items (< "
                         f"{cal['min_calibration_items']}): temperature and review threshold "
                         "are uncertain"))
    return out


def verdict_flags(results: dict) -> list[dict]:
    """Every sanity flag of an audit, in report order."""
    checks = results["checks"]
    out = leakage_flags(checks.get("leakage"))
    if checks["performance"] is None:
        ev = results["data"]["eval"]
        out.append(_flag("label_free", "performance",
                         f"label-free audit of {ev['n_unlabelled_eval']} items without labels: "
                         "accuracy, fairness, robustness and calibration were not checked "
                         "(their gate rules are skipped); only drift and OOD checks ran"))
    else:
        out += _performance_flags(checks["performance"], checks["calibration"])
    out += group_flags(checks.get("groups"))
    out += drift_flags(checks.get("drift"))
    fair = checks.get("fairness") or {}
    out += collapse_flags(checks.get("robustness") or {}, results["model"]["classes"],
                          fair.get("eval_class_counts") or {})
    sim = results.get("sim") or {}
    if (sim.get("summary") or {}).get("violations"):
        out.append(_flag("arm_violations", "simulation",
                         f"the arm replay broke {sim['summary']['violations']} safety limits"))
    if (sim.get("summary") or {}).get("violations_at_extremes"):
        out.append(_flag("arm_violations_at_extremes", "simulation",
                         f"with the heaviest plausible item at the farthest pick point the arm "
                         f"breaks {sim['summary']['violations_at_extremes']} safety limits"))
    layout = sim.get("layout_optimisation") or {}
    if layout and not layout.get("recommended", layout.get("optimised_violations") == 0):
        out.append(_flag("layout_not_recommended", "simulation",
                         f"no energy-optimised layout is recommended: the best one's replay "
                         f"broke {layout['optimised_violations']} safety limits"))
    return out
