"""Classification performance, overall and per class, with bootstrap intervals.

Names follow scikit-learn: ``*_score`` and accuracies are better when higher.
Every headline number is read from confusion matrices, so the point estimate
and each bootstrap resample are computed by the same few lines.
"""

from __future__ import annotations

import numpy as np

from audit.checks._validation import check_predictions, shares_params
from audit.core.charts import chart
from audit.core.check import Check, fragment, register
from audit.core.text import flag, interval, pct, share
from audit.core.units import Formats
from audit.core.units import metric as _m


def confusion_matrices(y_true: np.ndarray, y_pred: np.ndarray, n_classes: int,
                       index: np.ndarray | None = None) -> np.ndarray:
    """Counts of (true, predicted) pairs.

    Parameters
    ----------
    y_true, y_pred : ndarray of shape (n_items,)
    n_classes : int
    index : ndarray of shape (n_resamples, n_items), optional
        Bootstrap resample indices; one matrix per row.

    Returns
    -------
    ndarray of shape (n_classes, n_classes), or (n_resamples, n_classes, n_classes)
        ``C[i, j]`` counts items of true class ``i`` predicted as ``j``.
    """
    k = n_classes
    if index is None:
        return np.bincount(y_true * k + y_pred, minlength=k * k).reshape(k, k)
    b = index.shape[0]
    codes = (np.arange(b)[:, None] * k * k + y_true[index] * k + y_pred[index]).ravel()
    return np.bincount(codes, minlength=b * k * k).reshape(b, k, k)


def _divide(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den, NaN where den is 0 (an undefined metric, not a zero)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1), np.nan)


def rates_from_confusion(cm: np.ndarray) -> dict[str, np.ndarray]:
    """Per-class precision, recall, F1, FNR, FPR and support from confusion counts.

    Works on one matrix (k, k) or a stack (b, k, k); class is the last axis of
    each output. Undefined values (no support, nothing predicted) are NaN.

    Parameters
    ----------
    cm : ndarray of shape (k, k) or (b, k, k)
        Counts, true class rows, predicted class columns (or a stack of them).
    """
    tp = np.diagonal(cm, axis1=-2, axis2=-1).astype(float)
    support = cm.sum(axis=-1).astype(float)
    predicted = cm.sum(axis=-2).astype(float)
    total = cm.sum(axis=(-2, -1))[..., None].astype(float)
    fp = predicted - tp
    fn = support - tp
    tn = total - tp - fp - fn
    precision = _divide(tp, predicted)
    recall = _divide(tp, support)
    f1 = _divide(2 * tp, 2 * tp + fp + fn)
    return {
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "false_negative_rate": _divide(fn, support),
        "false_positive_rate": _divide(fp, fp + tn),
        "support": support,
    }


def summary_from_confusion(cm: np.ndarray) -> dict[str, np.ndarray]:
    """Accuracy, balanced accuracy and macro-F1 from one or a stack of matrices.

    Balanced accuracy and macro-F1 average over classes present in ``y_true``
    (support > 0), as scikit-learn does for balanced accuracy.

    Parameters
    ----------
    cm : ndarray of shape (k, k) or (b, k, k)
        Counts (or a stack of bootstrap resamples).
    """
    rates = rates_from_confusion(cm)
    present = rates["support"] > 0
    tp = np.diagonal(cm, axis1=-2, axis2=-1).sum(axis=-1)
    total = cm.sum(axis=(-2, -1))
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = np.where(present, rates["recall"], 0.0).sum(-1) / present.sum(-1)
        f1 = np.where(present, np.nan_to_num(rates["f1"]), 0.0).sum(-1) / present.sum(-1)
        accuracy = tp / total  # NaN for an empty resample (dropped by the interval)
    return {"accuracy": accuracy, "balanced_accuracy": recall, "macro_f1": f1}


def bootstrap_index(n_items: int, n_resamples: int, seed: int) -> np.ndarray:
    """Resample indices of shape (n_resamples, n_items), drawn with replacement.

    Parameters
    ----------
    n_items : int
    n_resamples : int
    seed : int
    """
    return np.random.default_rng(seed).integers(0, n_items, size=(n_resamples, n_items))


def percentile_interval(samples: np.ndarray, level: float = 0.95) -> list[float | None]:
    """The [lo, hi] percentile interval over axis 0, ignoring NaN resamples.

    Parameters
    ----------
    samples : ndarray of shape (n_resamples, ...)
        Bootstrap values; NaN resamples are ignored.
    level : float, default=0.95
    """
    lo, hi = (1 - level) / 2 * 100, (1 + level) / 2 * 100
    with np.errstate(all="ignore"):
        if np.all(np.isnan(samples)):
            return [None, None]
        return [float(np.nanpercentile(samples, lo)), float(np.nanpercentile(samples, hi))]


def spread_intervals(samples: np.ndarray, level: float = 0.95
                     ) -> tuple[list[float | None], list[float | None]]:
    """Intervals of a disparity: the percentile intervals over resamples of the
    difference (max - min) and of the ratio (min / max) across the columns.

    As Fairlearn's ``MetricFrame(..., n_boot=B).difference_ci`` / ``ratio_ci``, the
    whole disparity is recomputed in each resample (the worst group may change), not
    put together from the groups' own intervals.

    Parameters
    ----------
    samples : ndarray of shape (n_resamples, n_groups)
        One metric per group (or class) in each bootstrap resample; NaN where it is
        undefined in that resample (left out of that resample's max and min).
    level : float, default=0.95
    """
    samples = np.asarray(samples, np.float64)
    with np.errstate(all="ignore"):
        defined = np.sum(~np.isnan(samples), axis=1) >= 2
        hi, lo = np.nanmax(samples, axis=1), np.nanmin(samples, axis=1)
        diff = np.where(defined, hi - lo, np.nan)
        ratio = np.where(defined & (hi > 0), lo / hi, np.nan)
    return percentile_interval(diff, level), percentile_interval(ratio, level)


def _num(x) -> float | None:
    x = float(x)
    return None if np.isnan(x) else x


@shares_params("y_true", "y_prob")
def top_k_hits(y_true: np.ndarray, y_prob: np.ndarray, k: int = 2) -> np.ndarray:
    """Whether each item's true class is among its ``k`` most probable, shape (n,).

    Parameters
    ----------
    k : int, default=2

    Inputs are validated by the caller (the stream's batches come from the checked
    engine; :func:`top_k_accuracy` validates).
    """
    top = np.argsort(-np.asarray(y_prob), axis=1, kind="stable")[:, :k]
    return np.any(top == np.asarray(y_true)[:, None], axis=1)


@shares_params("y_true", "y_prob")
def top_k_accuracy(y_true: np.ndarray, y_prob: np.ndarray, k: int = 2) -> float:
    """Share of items whose true class is among the ``k`` most probable.

    Parameters
    ----------
    k : int, default=2

    Validated by :func:`audit.checks._validation.check_predictions`.
    """
    y_true, y_prob, _ = check_predictions(y_true, y_prob)
    return float(np.mean(top_k_hits(y_true, y_prob, k)))


def performance_report(
    y_true, y_prob, classes: list[str], *, n_resamples: int = 1000, seed: int = 0,
    level: float = 0.95, ids: list[str] | None = None,
) -> dict:
    """The performance check on in-memory predictions.

    Parameters
    ----------
    y_true : array-like of shape (n_items,)
    y_prob : array-like of shape (n_items, n_classes)
    classes : list of str, length n_classes
    n_resamples : int, default=1000
        Poisson-bootstrap resamples for the confidence intervals (0 disables them).
    seed : int
    level : float, default=0.95
    ids : list of str, optional
        Item ids the bootstrap weights are drawn from (default: the positions).

    Returns
    -------
    See :func:`performance_from_confusion`; the streaming audit feeds the same
    :class:`~audit.core.accumulators.Confusion` batch by batch.
    """
    from audit.core.accumulators import Confusion, item_keys

    y_true, y_prob, y_pred = check_predictions(y_true, y_prob, len(classes))
    keys = item_keys(ids if ids is not None else [str(i) for i in range(len(y_true))])
    hits = top_k_hits(y_true, y_prob, min(2, len(classes)))
    acc = Confusion(len(classes), n_resamples, seed).add(y_true, y_pred, keys, hits)
    return performance_from_confusion(acc, classes, level)


def performance_from_confusion(acc, classes: list[str], level: float = 0.95) -> dict:
    """Performance metrics from a :class:`~audit.core.accumulators.Confusion`.

    Returns
    -------
    dict with ``accuracy``, ``balanced_accuracy``, ``macro_f1``, ``top2_accuracy``
    (all in [0, 1], higher is better), ``ci`` (their Poisson-bootstrap
    intervals), ``per_class`` (precision, recall, f1, support, false-negative
    and false-positive rate, and recall's interval, per class name) and
    ``confusion_matrix`` (counts and row-normalised).

    Parameters
    ----------
    acc : audit.core.accumulators.Confusion
        Merged counts (validated when they were added).
    classes : list of str
        Class names in label order.
    level : float, default=0.95
        Interval level.
    """
    from audit.core.errors import AuditError

    k = len(classes)
    cm = acc.counts
    if cm.sum() == 0:
        raise AuditError("no items to evaluate")
    point = summary_from_confusion(cm)
    rates = rates_from_confusion(cm)
    report = {name: float(v) for name, v in point.items()}
    report["top2_accuracy"] = acc.top2 / int(cm.sum())
    report["n_items"] = int(cm.sum())
    ci: dict[str, list] = {}
    disparity_ci: dict[str, list] = {}
    recall_ci = [[None, None]] * k
    if acc.n_resamples:
        boot = summary_from_confusion(acc.boot)
        ci = {name: percentile_interval(v, level) for name, v in boot.items()}
        boot_rates = rates_from_confusion(acc.boot)
        boot_recall = boot_rates["recall"]
        recall_ci = [percentile_interval(boot_recall[:, j], level) for j in range(k)]
        # The class disparities' intervals, which the fairness check reads: an undefined
        # rate (NaN) is left out of its resample, as it is of the point values.
        for metric in ("recall", "precision", "f1"):
            diff_ci, ratio_ci = spread_intervals(boot_rates[metric], level)
            disparity_ci[f"{metric}_difference"] = diff_ci
            disparity_ci[f"{metric}_ratio"] = ratio_ci
    report["ci"] = ci
    report["disparity_ci"] = disparity_ci
    report["ci_level"] = level
    report["n_resamples"] = acc.n_resamples
    report["bootstrap"] = "poisson"
    report["per_class"] = {
        c: {
            "precision": _num(rates["precision"][j]),
            "recall": _num(rates["recall"][j]),
            "f1": _num(rates["f1"][j]),
            "support": int(rates["support"][j]),
            "false_negative_rate": _num(rates["false_negative_rate"][j]),
            "false_positive_rate": _num(rates["false_positive_rate"][j]),
            "recall_ci": recall_ci[j],
        }
        for j, c in enumerate(classes)
    }
    with np.errstate(invalid="ignore", divide="ignore"):
        normalised = cm / cm.sum(axis=1, keepdims=True)
    report["confusion_matrix"] = {
        "labels": list(classes),
        "counts": cm.tolist(),
        "row_normalised": [[_num(v) for v in row] for row in normalised],
    }
    return report


# -- the verdict, the terminal and the report ---------------------------------------
#: An accuracy interval wider than this (hi - lo) marks the evaluation split as small.
WIDE_INTERVAL = 0.10


def _flags(results: dict) -> list[dict]:
    """A label-free audit said plainly, and a small evaluation split."""
    perf = results["checks"]["performance"]
    if perf is None:
        ev = results["data"]["eval"]
        return [flag("label_free", "performance",
                     f"label-free audit of {ev['n_unlabelled_eval']} items without labels: "
                     "accuracy, fairness, robustness and calibration were not checked "
                     "(their gate rules are skipped); only drift and OOD checks ran")]
    ci = (perf.get("ci") or {}).get("accuracy")
    if ci and None not in ci and ci[1] - ci[0] > WIDE_INTERVAL:
        return [flag("small_split", "performance",
                     f"small evaluation split: accuracy {share(perf['accuracy'])} has a 95 % "
                     f"interval of {share(ci[0])} to {share(ci[1])} (n = {perf['n_items']})")]
    return []


def _findings(results: dict, add) -> None:
    if results["checks"]["performance"] is None:
        add("Label-free audit: no item has a label, so accuracy, fairness, robustness and "
            "calibration were not measured; only drift and out-of-distribution checks ran.",
            "performance", "warn")


def _summary(results: dict) -> list[tuple[str, str]]:
    perf = results["checks"]["performance"]
    if perf is None:
        return [("label-free audit", f"{results['data']['eval']['n_unlabelled_eval']} items "
                                     "without labels: drift and OOD checks only")]
    ci = perf["ci"].get("accuracy") or [None, None]
    fmt = _FORMATS.value
    return [(_FORMATS.label("performance.n_items"), fmt("performance.n_items", perf["n_items"])),
            (_FORMATS.label("performance.accuracy"),
             f"{fmt('performance.accuracy', perf['accuracy'])} (95 % CI "
             f"{fmt('performance.accuracy', ci[0])} - {fmt('performance.accuracy', ci[1])})"),
            *((_FORMATS.label(f"performance.{k}"), fmt(f"performance.{k}", perf[k]))
              for k in ("balanced_accuracy", "macro_f1"))]


def _lead(results: dict) -> str:
    c = results["checks"]
    perf, fair = c["performance"] or {}, c["fairness"] or {}
    acc = perf.get("accuracy")
    worst = fair.get("worst_class")
    wrec = (c["per_class"].get(worst) or {}).get("recall") if worst else None
    return ((f"Of every 100 items on the belt, about {round(100 * acc)} go to the right "
             "stream" if acc is not None else "No accuracy could be computed"
             + (" without labels" if c["performance"] is None else ""))
            + (f"; for {worst}, the weakest class, about {round(100 * (1 - wrec))} in 100 end "
               "up in another stream and contaminate its bale." if wrec is not None else "."))


def _context(results: dict, asset) -> dict | None:
    c = results["checks"]
    perf = c["performance"]
    if perf is None:
        return None
    headline = [{"name": _FORMATS.label(f"performance.{k}"), "value": pct(perf[k]),
                 "ci": interval(perf["ci"].get(k))}
                for k in ("accuracy", "balanced_accuracy", "macro_f1", "top2_accuracy")]
    if perf.get("train_val_gap") is not None:
        headline.append({"name": "train - validation gap (training history)",
                         "value": pct(perf["train_val_gap"]), "ci": ""})
    per_class = [
        {"name": name, "support": r["support"], "precision": pct(r["precision"]),
         "recall": pct(r["recall"]), "recall_ci": interval(r.get("recall_ci")),
         "f1": pct(r["f1"]), "fnr": pct(r["false_negative_rate"]),
         "fpr": pct(r["false_positive_rate"])}
        for name, r in c["per_class"].items()]
    return {"headline": headline, "per_class": per_class,
            "charts": {"cm_counts": chart("confusion", perf["confusion_matrix"], normalised=False),
                       "cm_norm": chart("confusion", perf["confusion_matrix"], normalised=True)}}


# -- declaration (audit.core.registry) --------------------------------------------------
_PERFORMANCE_METRICS = (
    _m("performance.accuracy", "accuracy", compare=True),
    _m("performance.balanced_accuracy", "balanced accuracy", compare=True),
    _m("performance.macro_f1", "macro-F1", compare=True),
    _m("performance.top2_accuracy", "top-2 accuracy", compare=True),
    _m("performance.train_val_gap", "train - validation accuracy gap", direction="lower",
       compare=True),
    _m("performance.train_accuracy_history", "last-epoch train accuracy (members: mean)",
       direction="none"),
    _m("performance.val_accuracy_history", "last-epoch validation accuracy (members: mean)",
       direction="none"),
    _m("performance.n_items", "items evaluated", "count", "none"),
    _m("performance.n_resamples", "bootstrap resamples", "count", "none"),
    _m("performance.ci_level", "interval level", "fraction", "none"),
    *(_m(f"{root}.<class>.{k}", f"{k.replace('_', ' ')} of <class>", u, d, root == "per_class"
         and k in ("recall", "precision", "f1"))
      for root in ("per_class", "performance.per_class")
      for k, u, d in (("recall", "fraction", "higher"), ("precision", "fraction", "higher"),
                      ("f1", "fraction", "higher"), ("false_negative_rate", "fraction", "lower"),
                      ("false_positive_rate", "fraction", "lower"),
                      ("support", "count", "none"))),
)


class _PerformanceStream:
    """Confusion counts of the labelled items with their Poisson-bootstrap resamples."""

    def __init__(self, plan) -> None:
        from audit.core.accumulators import Confusion

        self.confusion = Confusion(len(plan.classes), plan.n_resamples, plan.seed)

    def add(self, b) -> None:
        self.confusion.add(b.y, b.pred, b.keys, top_k_hits(b.y, b.proba, min(2, b.proba.shape[1])))

    def merge(self, other: _PerformanceStream) -> None:
        self.confusion.merge(other.confusion)


def _missing(space: dict, path: str) -> str | None:
    """Why a performance metric has no value (for a skipped gate rule)."""
    if path == "performance.train_val_gap":
        return ("the model's metadata has no validation history (trained without a "
                "validation split, or no history recorded)")
    return None


def _per_class_missing(space: dict, path: str) -> str:
    return f"undefined: no evaluation items of (or predictions for) {path.split('.')[1]}"

_FORMATS = Formats(_PERFORMANCE_METRICS)  # labels and units of this check's own numbers

register(Check(
    section="performance", title="Performance", order=10,
    requirements={"eu-ai-act-13": "both", "eu-ai-act-15": "both"},
    missing=_missing,
    schema=fragment(__file__, "performance"), required=True,
    metrics=_PERFORMANCE_METRICS,
    flags=_flags, flag_rank=20, findings=_findings, summary=_summary,
    partial="performance.html.jinja2", context=_context, lead=_lead,
    stream=_PerformanceStream,
    compute=lambda part, ctx: performance_from_confusion(part.confusion, ctx.classes),
))
register(Check(
    section="per_class", title="", order=11, needs=("performance",),
    requirements={"eu-ai-act-13": "rules", "iso-24027": "rules"},
    missing=_per_class_missing,
    schema=fragment(__file__, "per_class"), required=True,
    # The per-class breakdown, computed once with the performance check (Fairlearn's way).
    compute=lambda part, ctx: ctx.done["performance"]["per_class"],
))
