"""What a results.json means, in sentences: the key findings under the verdict, the
one-sentence reading that opens each report section, and the regulatory mapping
with a status per requirement.

Pure functions of results.json (and its gate verdict): every number they quote
is a field there, formatted through the metric catalogue
(:func:`audit.core.metrics.format_metric`), so the report says nothing its data
does not hold.
"""

from __future__ import annotations

from audit.core.metrics import format_metric, format_value, label_for


def _pct(x) -> str:
    return format_value(x, "fraction")


def gate_limit(results: dict, prefix: str, op: str = ">=") -> float | None:
    """The limit of the first gate rule on a metric under ``prefix`` with ``op`` (the
    gate's floor for that check), or None when no such rule was evaluated."""
    for rule in (results.get("gate") or {}).get("rules") or []:
        if str(rule.get("metric", "")).startswith(prefix) and rule.get("op") == op \
                and rule.get("kind", "absolute") == "absolute":
            return rule.get("limit")
    return None


def robustness_floor(results: dict) -> float | None:
    """The gate's accuracy floor under corruption: its rule on the mean corruption
    accuracy (a rule on one corruption and severity is not a floor for the others)."""
    return gate_limit(results, "robustness.mean_corruption_accuracy")


def _most_confused(cm: dict, cls: str) -> tuple[str, int, int] | None:
    """(class most often predicted for true ``cls`` other than itself, count, row total)."""
    labels = cm["labels"]
    if cls not in labels:
        return None
    row = cm["counts"][labels.index(cls)]
    others = [(n, labels[j]) for j, n in enumerate(row) if labels[j] != cls]
    if not others or max(others)[0] == 0:
        return None
    n, other = max(others)
    return other, int(n), int(sum(row))


def _falls_below(rob: dict, floor: float) -> list[tuple[str, int, float]]:
    """(corruption, first severity with accuracy under ``floor``, that accuracy)."""
    out = []
    for name in rob.get("corruption_names") or []:
        for s in rob["severities"]:
            acc = rob[name][f"severity_{s}"]["accuracy"]
            if acc is not None and acc < floor:
                out.append((name, s, acc))
                break
    return out


def _labelled_findings(results: dict, add) -> None:
    """The weakest class, robustness against the gate's floor, collapse, calibration."""
    c = results["checks"]
    fair, per_class = c["fairness"], c["per_class"]
    worst = fair.get("worst_class")
    floor = gate_limit(results, "per_class.")
    if worst and per_class.get(worst, {}).get("recall") is not None:
        rec = per_class[worst]["recall"]
        ci = per_class[worst].get("recall_ci") or [None, None]
        conf = _most_confused(c["performance"]["confusion_matrix"], worst)
        tied = [k for k, v in per_class.items() if k != worst and v.get("recall") == rec]
        name = worst if not tied else " and ".join([worst, *tied]) + " (tied)"
        text = (f"Weakest class: {name}, recall {_pct(rec)}"
                + (f" (95 % interval {_pct(ci[0])} – {_pct(ci[1])})" if ci[0] is not None
                   else "")
                + (f"; {worst} is most often mistaken for {conf[0]} ({conf[1]} of "
                   f"{conf[2]} items)" if conf else "") + ".")
        if floor is not None:
            text += f" The gate's floor is {_pct(floor)}."
        add(text, "fairness", "bad" if floor is not None and rec < floor else "warn"
            if rec < 0.9 else "good")
    rob = c["robustness"]
    if rob.get("corruption_names"):
        rfloor = robustness_floor(results)
        if rfloor is not None:
            drops = _falls_below(rob, rfloor)
            if drops:
                add("Accuracy falls below the gate's corruption floor of " + _pct(rfloor)
                    + " under " + "; ".join(
                    f"{n.replace('_', ' ')} from severity {s} ({_pct(a)})" for n, s, a in drops)
                    + ".", "robustness", "warn")
            else:
                add(f"Accuracy stays at or above the gate's corruption floor of {_pct(rfloor)} "
                    "under every audited corruption and severity.", "robustness", "good")
    collapse = [f for f in results.get("flags") or [] if f.get("code") == "prediction_collapse"]
    if collapse:
        more = f" (and {len(collapse) - 2} more)" if len(collapse) > 2 else ""
        add("Prediction collapse: " + "; ".join(f["message"].split(": ", 1)[-1]
                                                 for f in collapse[:2]) + more + ".",
            "robustness", "warn")
    cal = c["calibration"]
    if cal.get("ece") is not None and cal.get("ece_after") is not None:
        add(f"Confidence: on the evaluation split, expected calibration error "
            f"{format_metric('calibration.ece', cal['ece'])} before and "
            f"{format_metric('calibration.ece_after', cal['ece_after'])} after temperature "
            f"scaling (T = {format_metric('calibration.temperature', cal['temperature'])}, "
            "fitted on the calibration split).", "calibration",
            "good" if cal["ece_after"] <= 0.05 else "warn")
    if cal.get("coverage_at_threshold") is not None:
        kind = "calibrated" if cal.get("review_confidence", "calibrated") == "calibrated" \
            else "raw"
        threshold = format_metric("calibration.reject_threshold", cal["reject_threshold"])
        add(f"At the review threshold {threshold} ({kind} confidence), "
            f"{_pct(cal['coverage_at_threshold'])} of items are sorted automatically at "
            f"{_pct(cal['accuracy_at_threshold'])} accuracy (target "
            f"{_pct(cal['reject_target_accuracy'])}); {cal['n_review_at_threshold']} items go to "
            "manual review.", "calibration",
            "good" if (cal["accuracy_at_threshold"] or 0) >= cal["reject_target_accuracy"]
            else "warn")


def key_findings(results: dict) -> list[dict]:
    """The few facts a reviewer needs first, each ``{"text", "section", "level"}`` with
    level ``bad`` / ``warn`` / ``good`` and ``section`` the report anchor it links to."""
    c = results["checks"]
    out: list[dict] = []

    def add(text: str, section: str, level: str) -> None:
        out.append({"text": text, "section": section, "level": level})

    if c["performance"] is None:
        add("Label-free audit: no item has a label, so accuracy, fairness, robustness and "
            "calibration were not measured; only drift and out-of-distribution checks ran.",
            "performance", "warn")
    else:
        _labelled_findings(results, add)
    for f in results.get("flags") or []:
        if f.get("section") == "leakage" or f.get("code", "").startswith("leakage"):
            add(f["message"][0].upper() + f["message"][1:] + ".", "leakage",
                "bad" if f.get("severity") == "fail" else "warn")
    ood = c.get("ood")
    if ood:
        aurocs = {name: (ood.get(key) or {}).get("auroc") for key, name in (
            ("msp", "max-softmax"), ("knn", "kNN"), ("mahalanobis", "Mahalanobis"))}
        best = max((v for v in aurocs.values() if v is not None), default=None)
        review = ood.get("review") or {}
        add(f"Unknown materials ({ood['n_ood']} items): AUROC " + ", ".join(
            f"{name} {v:.3g}" for name, v in aurocs.items() if v is not None)
            + (f"; the OOD review rule ({review['score']}) sends "
               f"{_pct(review.get('ood_sent_to_review'))} of them to review"
               if review else "")
            + f"; the confidence threshold alone {_pct(ood['caught_by_reject_threshold'])}.",
            "ood", "good" if best is not None and best >= 0.9 else "warn")
    drift = c.get("drift")
    if drift:
        d = drift["drifted"]
        what = (["features (embeddings)"] if d["embedding"] else []) + [
            p.replace("_", " ") for p in d["properties"]] + (
            ["predicted class mix"] if d["class_mix"] else []) + (
            [f"unfamiliar items ({_pct(drift['unfamiliar']['share'])} sent to review)"]
            if d.get("unfamiliar") else [])
        ref = "reference audit" if drift.get("reference_kind") == "audit" else \
            "reference folder"
        add((f"Drift against the {ref} in " + ", ".join(what) + ".") if what else
            f"No drift against the {ref} at the tests' level "
            f"(α = {drift['alpha']:g}).", "drift", "warn" if what else "good")
    dep = c.get("deployment")
    if dep:
        add(f"Deployed artifact agrees with the source model on {_pct(dep.get('agreement'))} "
            f"of items ({dep.get('n_flips', 0)} flips).", "deployment",
            "good" if (dep.get("agreement") or 0) >= 0.99 else "warn")
    sal = c.get("saliency")
    if sal and sal.get("background_share") is not None:
        worst_cls = max(((k, v["background_share"]) for k, v in sal["per_class"].items()
                         if v["background_share"] is not None), key=lambda kv: kv[1],
                        default=None)
        add(f"Grad-CAM: {_pct(sal['background_share'])} of the model's attention falls on the "
            f"background over the {sal['n_items']} items shown"
            + (f" ({worst_cls[0]}: {_pct(worst_cls[1])})" if worst_cls else "") + ".",
            "saliency", "warn" if sal["background_share"] > 0.5 else "good")
    sim = (results.get("sim") or {}).get("summary") or {}
    if "violations" in sim:
        n = sim["violations"]
        add(f"Arm: {n} safety-limit violations in {sim.get('items', '?')} picks; "
            f"{format_metric('sim.energy_per_pick_j', sim.get('energy_per_pick_j'))} and "
            f"{format_metric('sim.cycle_time_s', sim.get('cycle_time_s'))} per pick.",
            "simulation", "bad" if n else "good")
    return out


def section_leads(results: dict) -> dict[str, str]:
    """One sentence per section: what its numbers mean for a sorting line."""
    c = results["checks"]
    perf, fair = c["performance"] or {}, c["fairness"] or {}
    acc = perf.get("accuracy")
    worst = fair.get("worst_class")
    wrec = (c["per_class"].get(worst) or {}).get("recall") if worst else None
    leads = {
        "performance": (f"Of every 100 items on the belt, about {round(100 * acc)} go to the "
                        "right stream" if acc is not None else "No accuracy could be computed"
                        + (" without labels" if c["performance"] is None else ""))
        + (f"; for {worst}, the weakest class, about {round(100 * (1 - wrec))} in 100 end up in "
           "another stream and contaminate its bale." if wrec is not None else "."),
        "fairness": "A line is only as clean as its worst material: the ratios compare the "
                    "worst class with the best, and bars under the gate's floor are hatched.",
        "robustness": "Dust, motion blur, glare and occluding items are daily conditions at a "
                      "sorting cell: these are the accuracies under each, from mild (1) to "
                      "severe (5), and what the model predicts when it is unsure.",
        "calibration": "The review threshold decides which items a person checks: it only "
                       "protects the line if the confidence it reads is honest.",
        "ood": "Items of materials the model never saw should go to review, not into a bale.",
        "simulation": "What the arm does with these decisions: energy and time per pick, and "
                      "whether any move breaks the robot's joint, speed or torque limits.",
        "leakage": "An item the model was trained on inflates every number: such items are "
                   "found by content, not by name.",
        "deployment": "The robot runs the exported artifact, not the training file: this is "
                      "what changes between the two.",
        "saliency": "A model that sorts by the board an item lies on, not by the item, fails "
                    "the day the board changes: this is where it looks.",
        "drift": "A new camera, light or background changes the input before any label "
                 "shows it: these tests compare today's items with the reference ones.",
    }
    return leads


#: (requirement, metric prefixes of its evidence, report sections).
REQUIREMENTS = [
    ("EU AI Act Art. 13 (transparency, instructions for use)",
     ("performance.", "per_class."), ("model-card", "performance", "leakage")),
    ("EU AI Act Art. 15 (accuracy, robustness, cybersecurity)",
     ("performance.", "robustness.", "calibration.", "ood."),
     ("performance", "robustness", "calibration", "ood")),
    ("ISO/IEC TR 24027 (bias in AI systems)", ("fairness.", "per_class.", "groups."),
     ("fairness", "groups")),
    ("ISO/IEC TR 24029-1 (robustness of neural networks)", ("robustness.", "ood."),
     ("robustness", "ood")),
    ("ISO 10218 / ISO/TS 15066 (robot safety limits, as simulated)", ("sim.",),
     ("simulation",)),
]


def regulatory_status(results: dict) -> list[dict]:
    """Each requirement with ``status`` (met / not met / not assessed) and its evidence:
    the gate rules on its metrics and the flags of its sections.

    Not met: a related rule is broken (a warning rule included) or a related flag is a
    failure. Not assessed: no related rule could be evaluated. Met: every related rule
    evaluated passed."""
    rules = (results.get("gate") or {}).get("rules") or []
    flags = results.get("flags") or []
    # Link only to sections this report has (the groups section exists when groups ran).
    absent = set() if results["checks"].get("groups") else {"groups"}
    out = []
    for requirement, prefixes, all_sections in REQUIREMENTS:
        sections = tuple(s for s in all_sections if s not in absent)
        related = [r for r in rules if str(r.get("metric", "")).startswith(prefixes)]
        evaluated = [r for r in related if r.get("status") not in ("skipped", None)]
        broken = [r for r in evaluated if r["status"] in ("fail", "warn")]
        bad_flags = [f for f in flags if f.get("section") in sections
                     and f.get("severity") == "fail"]
        if broken or bad_flags:
            status = "not met"
        elif evaluated:
            status = "met"
        else:
            status = "not assessed"
        evidence = [f"{label_for(str(r.get('metric', '')))}: "
                    f"{format_value(r.get('value'), r.get('unit', '1'))} "
                    f"({r['status']}, limit {r.get('op', '')} "
                    f"{format_value(r.get('limit'), r.get('unit', '1'))})"
                    for r in (broken + [r for r in evaluated if r not in broken])[:4]]
        if len(evaluated) > 4:
            evidence.append(f"and {len(evaluated) - 4} more rules")
        evidence += [f["message"] for f in bad_flags[:2]]
        if not evaluated:
            skipped = [r for r in related if r.get("status") == "skipped"]
            evidence.append("no gate rule on these checks could be evaluated"
                            + (f" ({skipped[0].get('message')})" if skipped else
                               " (none configured)"))
        out.append({"requirement": requirement, "status": status, "evidence": evidence,
                    "sections": list(sections)})
    return out
