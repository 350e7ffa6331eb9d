"""How accuracy degrades under corruptions.

Inputs are predicted classes, so every number here can be recomputed from the
per-item records of results.json. Corruption error follows ImageNet-C
(Hendrycks & Dietterich, 2019): ``CE_c = sum_s E_{s,c} / sum_s E^base_{s,c}``
and ``relative CE_c = sum_s (E_{s,c} - E_clean) / sum_s (E^base_{s,c} - E^base_clean)``,
with a baseline audit's errors in the denominators.
"""

from __future__ import annotations

import numpy as np


class CorruptionCounts:
    """Mergeable counts of the robustness check: the clean confusion matrix and, per
    corruption and severity, the confusion matrix and the flips against clean."""

    def __init__(self, n_classes: int, names: list[str], severities: list[int]):
        k = self.n_classes = int(n_classes)
        self.names, self.severities = list(names), list(severities)
        self.clean = np.zeros((k, k), np.int64)
        self.confusion = {n: np.zeros((len(self.severities), k, k), np.int64) for n in names}
        self.flips = {n: np.zeros(len(self.severities), np.int64) for n in names}

    def add(self, y_true: np.ndarray, clean_pred: np.ndarray,
            corrupted_pred: dict[str, np.ndarray]) -> CorruptionCounts:
        """``corrupted_pred[name]`` has shape (n_severities, n_items)."""
        k = self.n_classes
        y = np.asarray(y_true, np.int64)
        clean_pred = np.asarray(clean_pred, np.int64)
        self.clean += np.bincount(y * k + clean_pred, minlength=k * k).reshape(k, k)
        for name in self.names:
            preds = np.asarray(corrupted_pred[name], np.int64)
            for s, pred in enumerate(preds):
                self.confusion[name][s] += np.bincount(y * k + pred, minlength=k * k
                                                       ).reshape(k, k)
                self.flips[name][s] += int(np.sum(pred != clean_pred))
        return self

    def merge(self, other: CorruptionCounts) -> CorruptionCounts:
        self.clean += other.clean
        for name in self.names:
            self.confusion[name] += other.confusion[name]
            self.flips[name] += other.flips[name]
        return self


def robustness_report(
    y_true: np.ndarray,
    clean_pred: np.ndarray,
    corrupted_pred: dict[str, np.ndarray],
    classes: list[str],
    baseline: dict | None = None,
    severities: list[int] | None = None,
) -> dict:
    """The robustness check on in-memory predictions.

    Parameters
    ----------
    y_true : ndarray of shape (n_items,)
    clean_pred : ndarray of shape (n_items,)
        Predicted class on clean images.
    corrupted_pred : dict of name -> ndarray of shape (n_severities, n_items)
        Predicted class under each corruption and severity (1 first).
    classes : list of str
    severities : list of int, optional
        The severity of each row of ``corrupted_pred`` (default 1, 2, ...).
    baseline : dict, optional
        The ``robustness`` check of a baseline results.json, for CE.

    Returns
    -------
    See :func:`robustness_from_counts`.
    """
    first = next(iter(corrupted_pred.values()), np.zeros((0, 0)))
    levels = list(severities or range(1, len(first) + 1))
    counts = CorruptionCounts(len(classes), list(corrupted_pred), levels)
    return robustness_from_counts(counts.add(y_true, clean_pred, corrupted_pred), classes,
                                  baseline)


def _accuracy(cm: np.ndarray) -> float:
    return float(np.trace(cm) / cm.sum())


def _per_class_accuracy(cm: np.ndarray, classes: list[str]) -> dict:
    support = cm.sum(axis=1)
    return {c: (float(cm[j, j] / support[j]) if support[j] else None)
            for j, c in enumerate(classes)}


def robustness_from_counts(counts: CorruptionCounts, classes: list[str],
                           baseline: dict | None = None) -> dict:
    """The robustness check from :class:`CorruptionCounts`.

    Returns
    -------
    dict: ``clean_accuracy``, ``corruption_names``; under each name,
    ``severity_<s>`` entries (accuracy, per-class accuracy, flip rate vs
    clean, share of items predicted as each class and the most predicted
    class: a prediction collapse shows there), ``mean_accuracy``,
    ``worst_class`` and its mean accuracy, and ``ce``/``relative_ce`` when a
    baseline has that corruption; ``mean_corruption_accuracy`` and ``mce``,
    ``relative_mce`` over corruptions.
    """
    clean_acc = _accuracy(counts.clean)
    n = int(counts.clean.sum())
    report: dict = {"clean_accuracy": clean_acc, "corruption_names": list(counts.names)}
    ces, rces, means = [], [], []
    levels = counts.severities
    for name in counts.names:
        entry: dict = {}
        errors = []
        class_means = {c: [] for c in classes}
        for s, cm in zip(levels, counts.confusion[name]):
            acc = _accuracy(cm)
            per_class = _per_class_accuracy(cm, classes)
            for c, a in per_class.items():
                if a is not None:
                    class_means[c].append(a)
            shares = cm.sum(axis=0) / max(n, 1)
            top = int(shares.argmax())
            entry[f"severity_{s}"] = {
                "accuracy": acc,
                "error": 1 - acc,
                "flip_rate": float(counts.flips[name][levels.index(s)] / n),
                "per_class_accuracy": per_class,
                "predicted_share": {c: float(v) for c, v in zip(classes, shares)},
                "top_predicted_class": classes[top],
                "top_predicted_share": float(shares[top]),
            }
            errors.append(1 - acc)
        entry["mean_accuracy"] = float(1 - np.mean(errors))
        means.append(entry["mean_accuracy"])
        avg = {c: float(np.mean(v)) for c, v in class_means.items() if v}
        worst = min(avg, key=lambda c: (avg[c], c))
        entry["worst_class"] = worst
        entry["worst_class_mean_accuracy"] = avg[worst]
        entry["per_class_mean_accuracy"] = avg
        base = (baseline or {}).get(name)
        entry["ce"] = entry["relative_ce"] = None
        if base:
            base_err = [base[f"severity_{s}"]["error"] for s in levels
                        if f"severity_{s}" in base]
            if len(base_err) == len(errors) and sum(base_err) > 0:
                entry["ce"] = float(sum(errors) / sum(base_err))
                ces.append(entry["ce"])
                base_clean_err = 1 - baseline["clean_accuracy"]
                den = sum(e - base_clean_err for e in base_err)
                if den > 0:
                    entry["relative_ce"] = float(
                        sum(e - (1 - clean_acc) for e in errors) / den)
                    rces.append(entry["relative_ce"])
        report[name] = entry  # gate rules read robustness.<name>.severity_<s>.accuracy
    report["mean_corruption_accuracy"] = float(np.mean(means)) if means else None
    report["mce"] = float(np.mean(ces)) if ces else None
    report["relative_mce"] = float(np.mean(rces)) if rces else None
    report["baseline_used"] = baseline is not None
    return report
