"""Fairness across material classes, read from the per-class breakdown.

The breakdown is computed once by :func:`audit.checks.performance.performance_report`;
this module only reads it: differences (max - min, lower is better) and ratios
(min / max, 1 is parity) of recall, precision and F1, the worst class, and
class imbalance of the evaluation and training data.
"""

from __future__ import annotations

from audit.core.charts import chart
from audit.core.check import Check, fragment, register
from audit.core.stats import imbalance_ratio
from audit.core.text import gate_limit, pct, share
from audit.core.units import Formats, format_value
from audit.core.units import metric as _m

_METRICS = ("recall", "precision", "f1")


def fairness_report(
    per_class: dict[str, dict],
    eval_counts: dict[str, int],
    train_counts: dict[str, int] | None = None,
    disparity_ci: dict[str, list] | None = None,
) -> dict:
    """The fairness check.

    Parameters
    ----------
    per_class : dict
        ``performance_report(...)["per_class"]``.
    eval_counts : dict of class -> int
        Items per class in the evaluation data.
    train_counts : dict of class -> int, optional
        Items per class the model was trained on (from its metadata).
    disparity_ci : dict of str -> [lo, hi], optional
        Bootstrap intervals of the differences and ratios
        (``performance_report(...)["disparity_ci"]``), stored as ``<name>_ci``.

    Returns
    -------
    dict with ``<metric>_difference``, ``<metric>_ratio``, ``worst_class_<metric>``
    and ``worst_<metric>`` for recall, precision and F1; per-class false-negative
    and false-positive rates; ``eval_imbalance_ratio`` and ``train_imbalance_ratio``.
    Classes whose metric is undefined (no support) are left out of the
    differences and listed in ``undefined``.
    """
    report: dict = {"undefined": {}}
    for metric in _METRICS:
        values = {c: r[metric] for c, r in per_class.items() if r[metric] is not None}
        report["undefined"][metric] = sorted(set(per_class) - set(values))
        if not values:
            report.update({f"{metric}_difference": None, f"{metric}_ratio": None,
                           f"worst_class_{metric}": None, f"worst_{metric}": None})
            continue
        lo, hi = min(values.values()), max(values.values())
        worst = min(values, key=lambda c: (values[c], c))
        report[f"{metric}_difference"] = hi - lo
        report[f"{metric}_ratio"] = (lo / hi) if hi > 0 else None
        report[f"worst_class_{metric}"] = worst
        report[f"worst_{metric}"] = lo
    for metric in _METRICS:
        for kind in ("difference", "ratio"):
            name = f"{metric}_{kind}"
            report[f"{name}_ci"] = list((disparity_ci or {}).get(name) or [None, None])
    report["worst_class"] = report["worst_class_recall"]
    report["false_negative_rate"] = {c: r["false_negative_rate"] for c, r in per_class.items()}
    report["false_positive_rate"] = {c: r["false_positive_rate"] for c, r in per_class.items()}
    report["eval_class_counts"] = dict(eval_counts)
    report["eval_imbalance_ratio"] = imbalance_ratio(eval_counts)
    report["train_class_counts"] = dict(train_counts) if train_counts else None
    report["train_imbalance_ratio"] = imbalance_ratio(train_counts) if train_counts else None
    return report


# -- the verdict, the terminal and the report ---------------------------------------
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


def _findings(results: dict, add) -> None:
    """The weakest class, what it is mistaken for, and the gate's floor."""
    c = results["checks"]
    fair, per_class = c["fairness"], c["per_class"]
    if fair is None:
        return
    worst = fair.get("worst_class")
    floor = gate_limit(results, "per_class.")
    if not worst or per_class.get(worst, {}).get("recall") is None:
        return
    rec = per_class[worst]["recall"]
    ci = per_class[worst].get("recall_ci") or [None, None]
    conf = _most_confused(c["performance"]["confusion_matrix"], worst)
    tied = [k for k, v in per_class.items() if k != worst and v.get("recall") == rec]
    name = worst if not tied else " and ".join([worst, *tied]) + " (tied)"
    text = (f"Weakest class: {name}, recall {share(rec)}"
            + (f" (95 % interval {share(ci[0])} – {share(ci[1])})" if ci[0] is not None
               else "")
            + (f"; {worst} is most often mistaken for {conf[0]} ({conf[1]} of "
               f"{conf[2]} items)" if conf else "") + ".")
    if floor is not None:
        text += f" The gate's floor is {share(floor)}."
    add(text, "fairness", "bad" if floor is not None and rec < floor else "warn"
        if rec < 0.9 else "good")


def _summary(results: dict) -> list[tuple[str, str]]:
    fair = results["checks"]["fairness"]
    if fair is None:
        return []
    return [("worst-class recall", f"{fair['worst_class']} "
             + format_value(fair["worst_recall"], "fraction")),
            (_FORMATS.label("fairness.recall_ratio"),
             _FORMATS.value("fairness.recall_ratio", fair["recall_ratio"]))]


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


def _rows(results: dict) -> list[dict]:
    """Each fairness number with its catalogue label, unit, the gate's limit on it and
    its reading."""
    fair = results["checks"]["fairness"]
    limits = {r["metric"]: r for r in (results.get("gate") or {}).get("rules") or []
              if r.get("kind", "absolute") == "absolute"}
    rows = []
    for key, reading in _FAIRNESS:
        if key not in fair:
            continue
        path = f"fairness.{key}"
        metric = _FORMATS.lookup(path)
        unit = metric.unit if metric else "1"
        rule = limits.get(path)
        ci = fair.get(f"{key}_ci") or [None, None]
        shown = format_value(fair[key], unit) + (
            f" (95 % interval {format_value(ci[0], unit)} to {format_value(ci[1], unit)})"
            if ci[0] is not None else "")
        rows.append({"name": metric.label if metric else key.replace("_", " "),
                     "value": shown,
                     "limit": f"{rule['op']} {format_value(rule['limit'], unit)} "
                              f"({rule['status']})" if rule else "no rule",
                     "reading": reading})
    worst = fair.get("worst_class")
    rows.insert(0, {"name": "worst class (recall)",
                    "value": f"{worst} ({pct(fair.get('worst_recall'))})" if worst else "n/a",
                    "limit": "", "reading": "the class that sets the line's contamination"})
    return rows


def _context(results: dict, asset) -> dict | None:
    c = results["checks"]
    if c["fairness"] is None:
        return None
    return {"rows": _rows(results),
            "chart_recall": chart("per_class_bars", c["per_class"], "recall",
                                                  floor=gate_limit(results, "per_class.")),
            "weak_slices": c["slices"]["weak_slices"],
            "slice_properties": c["slices"]["properties"]}


# -- declaration (audit.core.registry) --------------------------------------------------
_FAIRNESS_METRICS = (
    *(_m(f"fairness.{k}_difference", f"{k} difference (max - min)", direction="lower",
         compare=True, interval=True) for k in ("recall", "precision", "f1")),
    *(_m(f"fairness.{k}_ratio", f"{k} ratio (min / max)", "ratio", compare=True,
         interval=True) for k in ("recall", "precision", "f1")),
    *(_m(f"fairness.worst_{k}", f"worst-class {k}", compare=k == "recall")
      for k in ("recall", "precision", "f1")),
    _m("fairness.false_negative_rate.<class>", "false negative rate of <class>",
       direction="lower"),
    _m("fairness.false_positive_rate.<class>", "false positive rate of <class>",
       direction="lower"),
    _m("fairness.eval_class_counts.<class>", "evaluation items of <class>", "count", "none"),
    _m("fairness.train_class_counts.<class>", "training items of <class>", "count", "none"),
    _m("fairness.eval_imbalance_ratio", "evaluation class imbalance (max / min)", "ratio",
       "none"),
    _m("fairness.train_imbalance_ratio", "training class imbalance (max / min)", "ratio",
       "none"),
)
def _missing(space: dict, path: str) -> str | None:
    """Why a fairness metric has no value (for a skipped gate rule)."""
    if path.startswith("fairness.train_"):
        return "the model's metadata has no training split"
    return None

_FORMATS = Formats(_FAIRNESS_METRICS)  # labels and units of this check's own numbers

register(Check(
    section="fairness", title="Fairness", order=12, needs=("performance", "per_class"),
    requirements={"iso-24027": "both"},
    missing=_missing,
    schema=fragment(__file__, "fairness"), required=True,
    metrics=_FAIRNESS_METRICS,
    findings=_findings, summary=_summary, partial="fairness.html.jinja2", context=_context,
    lead="A line is only as clean as its worst material: the ratios compare the worst class "
         "with the best, and bars under the gate's floor are hatched.",
    compute=lambda part, ctx: fairness_report(
        ctx.done["per_class"], {c: r["support"] for c, r in ctx.done["per_class"].items()},
        ctx.train_counts, ctx.done["performance"].get("disparity_ci")),
    extra={"text": {f"fairness.worst_class{k}": "a class name"
                    for k in ("", "_recall", "_precision", "_f1")}},
))
