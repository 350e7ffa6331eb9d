"""Classification performance, overall and per class, with bootstrap intervals.

Names follow scikit-learn: ``*_score`` and accuracies are better when higher.
Every headline number is read from confusion matrices, so the point estimate
and each bootstrap resample are computed by the same few lines.
"""

from __future__ import annotations

import numpy as np

from audit.checks._validation import check_predictions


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
    """Resample indices of shape (n_resamples, n_items), drawn with replacement."""
    return np.random.default_rng(seed).integers(0, n_items, size=(n_resamples, n_items))


def percentile_interval(samples: np.ndarray, level: float = 0.95) -> list[float | None]:
    """The [lo, hi] percentile interval over axis 0, ignoring NaN resamples."""
    lo, hi = (1 - level) / 2 * 100, (1 + level) / 2 * 100
    with np.errstate(all="ignore"):
        if np.all(np.isnan(samples)):
            return [None, None]
        return [float(np.nanpercentile(samples, lo)), float(np.nanpercentile(samples, hi))]


def _num(x) -> float | None:
    x = float(x)
    return None if np.isnan(x) else x


def top_k_hits(y_true: np.ndarray, y_prob: np.ndarray, k: int = 2) -> np.ndarray:
    """Whether each item's true class is among its ``k`` most probable, shape (n,)."""
    top = np.argsort(-np.asarray(y_prob), axis=1, kind="stable")[:, :k]
    return np.any(top == np.asarray(y_true)[:, None], axis=1)


def top_k_accuracy(y_true: np.ndarray, y_prob: np.ndarray, k: int = 2) -> float:
    """Share of items whose true class is among the ``k`` most probable."""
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
    recall_ci = [[None, None]] * k
    if acc.n_resamples:
        boot = summary_from_confusion(acc.boot)
        ci = {name: percentile_interval(v, level) for name, v in boot.items()}
        boot_recall = rates_from_confusion(acc.boot)["recall"]
        recall_ci = [percentile_interval(boot_recall[:, j], level) for j in range(k)]
    report["ci"] = ci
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
