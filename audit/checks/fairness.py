"""Fairness across material classes, read from the per-class breakdown.

The breakdown is computed once by :func:`audit.checks.performance.performance_report`;
this module only reads it: differences (max - min, lower is better) and ratios
(min / max, 1 is parity) of recall, precision and F1, the worst class, and
class imbalance of the evaluation and training data.
"""

from __future__ import annotations

from audit.core.stats import imbalance_ratio

_METRICS = ("recall", "precision", "f1")


def fairness_report(
    per_class: dict[str, dict],
    eval_counts: dict[str, int],
    train_counts: dict[str, int] | None = None,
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
    report["worst_class"] = report["worst_class_recall"]
    report["false_negative_rate"] = {c: r["false_negative_rate"] for c, r in per_class.items()}
    report["false_positive_rate"] = {c: r["false_positive_rate"] for c, r in per_class.items()}
    report["eval_class_counts"] = dict(eval_counts)
    report["eval_imbalance_ratio"] = imbalance_ratio(eval_counts)
    report["train_class_counts"] = dict(train_counts) if train_counts else None
    report["train_imbalance_ratio"] = imbalance_ratio(train_counts) if train_counts else None
    return report
