"""Can the classifier's confidence be trusted?

``*_error`` and ``*_loss`` values are better when lower. Confidence is the top
class probability. Temperature scaling divides the logits by one scalar ``T``
fitted (by minimising NLL) on a calibration split that is never the evaluation
split; every metric is reported before and after.
"""

from __future__ import annotations

import numpy as np

from audit.checks._validation import check_predictions


def softmax(logits: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """Row-wise softmax of ``logits / temperature`` in float64."""
    z = np.asarray(logits, dtype=np.float64) / temperature
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def _bin_edges(n_bins: int) -> np.ndarray:
    return np.linspace(0.0, 1.0, n_bins + 1)


def confidence_bin(conf: np.ndarray, n_bins: int) -> np.ndarray:
    """The equal-width bin of each confidence, shape (n,): right-closed, 0 in the first."""
    return np.clip(np.ceil(conf * n_bins).astype(int) - 1, 0, n_bins - 1)


def reliability_bins(y_true, y_prob, n_bins: int = 15) -> list[dict]:
    """Equal-width bins of top-label confidence.

    Returns
    -------
    list of n_bins dicts: ``lo``, ``hi``, ``count``, ``mean_confidence`` and
    ``accuracy`` (None for empty bins).
    """
    y_true, y_prob, y_pred = check_predictions(y_true, y_prob)
    conf = y_prob.max(axis=1)
    correct = (y_pred == y_true).astype(float)
    which = confidence_bin(conf, n_bins)
    count = np.bincount(which, minlength=n_bins)
    sum_conf = np.bincount(which, conf, minlength=n_bins)
    sum_acc = np.bincount(which, correct, minlength=n_bins)
    edges = _bin_edges(n_bins)
    return [
        {
            "lo": float(edges[b]),
            "hi": float(edges[b + 1]),
            "count": int(count[b]),
            "mean_confidence": float(sum_conf[b] / count[b]) if count[b] else None,
            "accuracy": float(sum_acc[b] / count[b]) if count[b] else None,
        }
        for b in range(n_bins)
    ]


def expected_calibration_error(y_true, y_prob, n_bins: int = 15) -> float:
    """ECE: sum over bins of (bin share) * |accuracy - mean confidence|. 0 is perfect."""
    bins = reliability_bins(y_true, y_prob, n_bins)
    n = sum(b["count"] for b in bins)
    return float(sum(b["count"] / n * abs(b["accuracy"] - b["mean_confidence"])
                     for b in bins if b["count"]))


def maximum_calibration_error(y_true, y_prob, n_bins: int = 15) -> float:
    """MCE: the largest |accuracy - mean confidence| over non-empty bins."""
    bins = reliability_bins(y_true, y_prob, n_bins)
    return float(max(abs(b["accuracy"] - b["mean_confidence"]) for b in bins if b["count"]))


def classwise_calibration_error(y_true, y_prob, n_bins: int = 15) -> float:
    """Classwise-ECE: mean over classes of the binned |frequency - probability| of that class."""
    y_true, y_prob, _ = check_predictions(y_true, y_prob)
    n, k = y_prob.shape
    total = 0.0
    for j in range(k):
        p = y_prob[:, j]
        hit = (y_true == j).astype(float)
        which = confidence_bin(p, n_bins)
        gap = np.abs(np.bincount(which, hit, minlength=n_bins)
                     - np.bincount(which, p, minlength=n_bins))
        total += gap.sum() / n
    return float(total / k)


def brier_score_loss(y_true, y_prob) -> float:
    """Multiclass Brier score: mean over items of sum_j (p_j - 1[y = j])^2, in [0, 2]."""
    y_true, y_prob, _ = check_predictions(y_true, y_prob)
    onehot = np.eye(y_prob.shape[1])[y_true]
    return float(np.mean(np.sum((y_prob - onehot) ** 2, axis=1)))


def negative_log_likelihood(y_true, y_prob, eps: float = 1e-12) -> float:
    """Mean -log p(true class), with p clipped at ``eps``; in nats."""
    y_true, y_prob, _ = check_predictions(y_true, y_prob)
    return float(-np.mean(np.log(np.clip(y_prob[np.arange(len(y_true)), y_true], eps, 1.0))))


def calibration_metrics(y_true, y_prob, n_bins: int = 15) -> dict:
    """ECE, MCE, classwise-ECE, Brier, NLL and the reliability bins."""
    return {
        "ece": expected_calibration_error(y_true, y_prob, n_bins),
        "mce": maximum_calibration_error(y_true, y_prob, n_bins),
        "classwise_ece": classwise_calibration_error(y_true, y_prob, n_bins),
        "brier": brier_score_loss(y_true, y_prob),
        "nll": negative_log_likelihood(y_true, y_prob),
        "reliability": reliability_bins(y_true, y_prob, n_bins),
    }


def fit_temperature(logits: np.ndarray, y_true: np.ndarray) -> float:
    """The temperature T > 0 minimising the NLL of softmax(logits / T).

    Searched over log T in [-3, 3] (T in about [0.05, 20]) with a bounded
    scalar minimiser; NLL is convex in 1/T, so this finds the optimum.
    """
    from scipy.optimize import minimize_scalar

    logits = np.asarray(logits, dtype=np.float64)
    y_true = np.asarray(y_true, dtype=np.int64)
    rows = np.arange(len(y_true))

    def nll(log_t: float) -> float:
        z = logits / np.exp(log_t)
        z = z - z.max(axis=1, keepdims=True)
        return float(np.mean(np.log(np.exp(z).sum(axis=1)) - z[rows, y_true]))

    res = minimize_scalar(nll, bounds=(-3.0, 3.0), method="bounded",
                          options={"xatol": 1e-6})
    return float(np.exp(res.x))


def risk_coverage(y_true, y_prob) -> dict:
    """Selective accuracy as items below a confidence threshold are rejected.

    Returns
    -------
    dict with arrays (as lists), sorted by decreasing confidence:
    ``threshold`` (confidence of the last accepted item), ``coverage`` (share
    accepted) and ``risk`` (error rate among the accepted), plus ``aurc``, the
    area under the risk-coverage curve (lower is better).
    """
    y_true, y_prob, y_pred = check_predictions(y_true, y_prob)
    conf = y_prob.max(axis=1)
    order = np.argsort(-conf, kind="stable")
    wrong = (y_pred[order] != y_true[order]).astype(float)
    n = len(order)
    accepted = np.arange(1, n + 1)
    risk = np.cumsum(wrong) / accepted
    # Ties: only thresholds at the last item of a run of equal confidence are reachable.
    c = conf[order]
    last = np.r_[c[1:] != c[:-1], True]
    return {
        "threshold": c[last].tolist(),
        "coverage": (accepted[last] / n).tolist(),
        "risk": risk[last].tolist(),
        "aurc": float(np.mean(risk)),
    }


def recommend_threshold(y_true, y_prob, target_accuracy: float) -> dict:
    """Lowest confidence threshold whose accepted items reach ``target_accuracy``.

    Items with confidence below the threshold go to manual review. Chosen on the
    calibration split; apply :func:`apply_threshold` to report it elsewhere.
    If no threshold reaches the target, the one with the best accuracy is
    returned with ``reached=False``.
    """
    curve = risk_coverage(y_true, y_prob)
    acc = 1 - np.array(curve["risk"])
    ok = np.flatnonzero(acc >= target_accuracy)
    if ok.size:
        i, reached = int(ok[-1]), True  # largest coverage that still meets the target
    else:
        i, reached = int(np.argmax(acc)), False
    return {"threshold": float(curve["threshold"][i]), "target_accuracy": target_accuracy,
            "reached": reached}


def apply_threshold(y_true, y_prob, threshold: float) -> dict:
    """Coverage and accuracy of the items whose confidence is >= ``threshold``."""
    y_true, y_prob, y_pred = check_predictions(y_true, y_prob)
    keep = y_prob.max(axis=1) >= threshold
    return {
        "coverage": float(keep.mean()),
        "accuracy": float(np.mean(y_pred[keep] == y_true[keep])) if keep.any() else None,
        "n_review": int((~keep).sum()),
    }


def calibration_report(
    cal_logits: np.ndarray, cal_true: np.ndarray, eval_logits: np.ndarray,
    eval_true: np.ndarray, *, n_bins: int = 15, target_accuracy: float = 0.95,
    min_calibration_items: int = 50,
) -> dict:
    """The calibration check.

    Parameters
    ----------
    cal_logits, eval_logits : ndarray of shape (n, n_classes)
        Logits of the calibration and evaluation items.
    cal_true, eval_true : ndarray of shape (n,)
    n_bins : int, default=15
    target_accuracy : float, default=0.95
        Accuracy the accepted (not manually reviewed) items should reach.
    min_calibration_items : int, default=50
        Fewer calibration items than this gives a warning in the report.

    Returns
    -------
    dict with ``before`` and ``after`` (temperature scaling) metrics on the
    evaluation items, ``temperature``, ``review_confidence`` ("calibrated", or
    "raw" when scaling worsened ECE on the calibration split) and its
    ``review_temperature``, the risk-coverage curve on evaluation items (of the
    review confidence), the recommended ``reject_threshold`` and what it gives
    on the evaluation items, and ``warnings``.
    """
    warnings = []
    if len(cal_true) < min_calibration_items:
        warnings.append(
            f"calibration split has only {len(cal_true)} items (< {min_calibration_items}); "
            "the temperature and reject threshold are uncertain")
    t = fit_temperature(cal_logits, cal_true)
    before = calibration_metrics(eval_true, softmax(eval_logits), n_bins)
    after_prob = softmax(eval_logits, t)
    after = calibration_metrics(eval_true, after_prob, n_bins)
    # The review threshold applies to whichever confidence is better calibrated on the
    # calibration split: scaling fitted by NLL can still worsen the binned error there.
    cal_ece = {"raw": expected_calibration_error(cal_true, softmax(cal_logits), n_bins),
               "calibrated": expected_calibration_error(cal_true, softmax(cal_logits, t),
                                                        n_bins)}
    review = "calibrated" if cal_ece["calibrated"] <= cal_ece["raw"] else "raw"
    review_t = t if review == "calibrated" else 1.0
    rec = recommend_threshold(cal_true, softmax(cal_logits, review_t), target_accuracy)
    review_prob = softmax(eval_logits, review_t)
    applied = apply_threshold(eval_true, review_prob, rec["threshold"])
    return {
        "n_bins": n_bins,
        "n_calibration": int(len(cal_true)),
        "min_calibration_items": int(min_calibration_items),
        "temperature": t,
        "before": before,
        "after": after,
        "ece": before["ece"],
        "ece_after": after["ece"],
        "calibration_split_ece": cal_ece,
        "review_confidence": review,
        "review_temperature": review_t,
        "risk_coverage": risk_coverage(eval_true, review_prob),
        "reject_threshold": rec["threshold"],
        "reject_target_accuracy": target_accuracy,
        "reject_target_reached_on_calibration": rec["reached"],
        "coverage_at_threshold": applied["coverage"],
        "accuracy_at_threshold": applied["accuracy"],
        "n_review_at_threshold": applied["n_review"],
        "warnings": warnings,
    }
