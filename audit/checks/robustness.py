"""How accuracy degrades under corruptions.

Inputs are predicted classes, so every number here can be recomputed from the
per-item records of results.json. Corruption error follows ImageNet-C
(Hendrycks & Dietterich, 2019): ``CE_c = sum_s E_{s,c} / sum_s E^base_{s,c}``
and ``relative CE_c = sum_s (E_{s,c} - E_clean) / sum_s (E^base_{s,c} - E^base_clean)``,
with a baseline audit's errors in the denominators.
"""

from __future__ import annotations

import numpy as np


def _per_class_accuracy(y_true: np.ndarray, y_pred: np.ndarray, classes: list[str]) -> dict:
    return {c: (float(np.mean(y_pred[y_true == j] == j)) if np.any(y_true == j) else None)
            for j, c in enumerate(classes)}


def robustness_report(
    y_true: np.ndarray,
    clean_pred: np.ndarray,
    corrupted_pred: dict[str, np.ndarray],
    classes: list[str],
    baseline: dict | None = None,
    severities: list[int] | None = None,
) -> dict:
    """The robustness check.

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
    dict: ``clean_accuracy``, ``corruption_names``; under each name,
    ``severity_<s>`` entries (accuracy, per-class accuracy, flip rate vs
    clean, share of items predicted as each class and the most predicted
    class: a prediction collapse shows there), ``mean_accuracy``,
    ``worst_class`` and its mean accuracy, and ``ce``/``relative_ce`` when a
    baseline has that corruption; ``mean_corruption_accuracy`` and ``mce``,
    ``relative_mce`` over corruptions.
    """
    y_true = np.asarray(y_true)
    clean_pred = np.asarray(clean_pred)
    clean_acc = float(np.mean(clean_pred == y_true))
    report: dict = {"clean_accuracy": clean_acc, "corruption_names": list(corrupted_pred)}
    ces, rces, means = [], [], []
    for name, preds in corrupted_pred.items():
        preds = np.asarray(preds)
        entry: dict = {}
        errors = []
        class_means = {c: [] for c in classes}
        levels = severities or list(range(1, len(preds) + 1))
        for s, pred in zip(levels, preds):
            acc = float(np.mean(pred == y_true))
            per_class = _per_class_accuracy(y_true, pred, classes)
            for c, a in per_class.items():
                if a is not None:
                    class_means[c].append(a)
            shares = np.bincount(pred, minlength=len(classes)) / max(len(pred), 1)
            top = int(shares.argmax())
            entry[f"severity_{s}"] = {
                "accuracy": acc,
                "error": 1 - acc,
                "flip_rate": float(np.mean(pred != clean_pred)),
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
