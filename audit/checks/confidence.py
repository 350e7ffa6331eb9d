"""How far confidence is from accuracy: reliability bins, ECE, MCE, classwise-ECE, Brier,
NLL, temperature fitting, risk-coverage and the review threshold.

``*_error`` and ``*_loss`` values are better when lower; confidence is the top class
probability. Pure functions over labels and probabilities (or the mergeable
:class:`~audit.core.accumulators.Reliability` counts); the calibration check
(:mod:`audit.checks.calibration`) reads them.
"""

from __future__ import annotations

import numpy as np

from audit.checks._validation import check_predictions, shares_params
from audit.core.stats import bin_edges


def softmax(logits: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """Row-wise softmax of ``logits / temperature`` in float64.

    Parameters
    ----------
    logits : array-like of shape (n_items, n_classes)
        Raw scores (log-probabilities work too).
    temperature : float, default=1.0
        Divides the logits; > 1 softens, < 1 sharpens.
    """
    z = np.asarray(logits, dtype=np.float64) / temperature
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


@shares_params("y_true", "y_prob", "n_bins")
def reliability(y_true, y_prob, n_bins: int = 15):
    """The :class:`~audit.core.accumulators.Reliability` counts of in-memory predictions.

    Parameters
    ----------

    Validated by :func:`audit.checks._validation.check_predictions`.
    """
    from audit.core.accumulators import Reliability

    y_true, y_prob, _ = check_predictions(y_true, y_prob)
    return Reliability(y_prob.shape[1], n_bins).add(y_true, y_prob)


def _bins_of(acc) -> list[dict]:
    from audit.core.accumulators import FIXED

    edges = bin_edges(acc.n_bins)
    return [
        {
            "lo": float(edges[b]),
            "hi": float(edges[b + 1]),
            "count": int(acc.count[b]),
            "mean_confidence": float(acc.conf[b] / FIXED / acc.count[b]) if acc.count[b]
            else None,
            "accuracy": float(acc.hit[b] / acc.count[b]) if acc.count[b] else None,
        }
        for b in range(acc.n_bins)
    ]


def metrics_from_reliability(acc) -> dict:
    """ECE, MCE, classwise-ECE, Brier, NLL and the reliability bins from the counts.

    ECE is the bin-share-weighted mean of |accuracy - mean confidence| (0 is
    perfect); MCE the largest such gap; classwise-ECE the mean over classes of
    the binned |frequency - probability| of that class; Brier the mean of
    sum_j (p_j - 1[y = j])^2 in [0, 2]; NLL the mean -log p(true class) in
    nats, p clipped at 1e-12. Lower is better for all.

    Parameters
    ----------
    acc : audit.core.accumulators.Reliability
        Merged reliability counts (validated when they were added).
    """
    from audit.core.accumulators import FIXED

    bins = _bins_of(acc)
    n = acc.n
    gaps = [abs(b["accuracy"] - b["mean_confidence"]) for b in bins if b["count"]]
    classwise = np.abs(acc.class_hit - acc.class_p / FIXED).sum() / n / acc.n_classes
    return {
        "ece": float(sum(b["count"] / n * abs(b["accuracy"] - b["mean_confidence"])
                         for b in bins if b["count"])),
        "mce": float(max(gaps)),
        "classwise_ece": float(classwise),
        "brier": acc.brier / FIXED / n,
        "nll": acc.nll / FIXED / n,
        "reliability": bins,
    }


@shares_params("y_true", "y_prob", "n_bins")
def reliability_bins(y_true, y_prob, n_bins: int = 15) -> list[dict]:
    """Equal-width bins of top-label confidence.

    Returns
    -------
    list of n_bins dicts: ``lo``, ``hi``, ``count``, ``mean_confidence`` and
    ``accuracy`` (None for empty bins).

    Parameters
    ----------

    Validated by :func:`audit.checks._validation.check_predictions`
    (through :func:`reliability`).
    """
    return _bins_of(reliability(y_true, y_prob, n_bins))


@shares_params("y_true", "y_prob", "n_bins")
def expected_calibration_error(y_true, y_prob, n_bins: int = 15) -> float:
    """ECE: sum over bins of (bin share) * |accuracy - mean confidence|. 0 is perfect.

    Parameters
    ----------

    Validated by :func:`audit.checks._validation.check_predictions`
    (through :func:`reliability`).
    """
    return calibration_metrics(y_true, y_prob, n_bins)["ece"]


@shares_params("y_true", "y_prob", "n_bins")
def maximum_calibration_error(y_true, y_prob, n_bins: int = 15) -> float:
    """MCE: the largest |accuracy - mean confidence| over non-empty bins.

    Parameters
    ----------

    Validated by :func:`audit.checks._validation.check_predictions`
    (through :func:`reliability`).
    """
    return calibration_metrics(y_true, y_prob, n_bins)["mce"]


@shares_params("y_true", "y_prob", "n_bins")
def classwise_calibration_error(y_true, y_prob, n_bins: int = 15) -> float:
    """Classwise-ECE: mean over classes of the binned |frequency - probability| of that class.

    Parameters
    ----------

    Validated by :func:`audit.checks._validation.check_predictions`
    (through :func:`reliability`).
    """
    return calibration_metrics(y_true, y_prob, n_bins)["classwise_ece"]


@shares_params("y_true", "y_prob")
def brier_score_loss(y_true, y_prob) -> float:
    """Multiclass Brier score: mean over items of sum_j (p_j - 1[y = j])^2, in [0, 2].

    Parameters
    ----------

    Validated by :func:`audit.checks._validation.check_predictions`
    (through :func:`reliability`).
    """
    return calibration_metrics(y_true, y_prob)["brier"]


@shares_params("y_true", "y_prob")
def negative_log_likelihood(y_true, y_prob) -> float:
    """Mean -log p(true class), with p clipped at 1e-12; in nats.

    Parameters
    ----------

    Validated by :func:`audit.checks._validation.check_predictions`
    (through :func:`reliability`).
    """
    return calibration_metrics(y_true, y_prob)["nll"]


@shares_params("y_true", "y_prob", "n_bins")
def calibration_metrics(y_true, y_prob, n_bins: int = 15) -> dict:
    """ECE, MCE, classwise-ECE, Brier, NLL and the reliability bins (see
    :func:`metrics_from_reliability`).

    Parameters
    ----------

    Validated by :func:`audit.checks._validation.check_predictions`
    (through :func:`reliability`).
    """
    return metrics_from_reliability(reliability(y_true, y_prob, n_bins))


def fit_temperature(logits: np.ndarray, y_true: np.ndarray) -> float:
    """The temperature T > 0 minimising the NLL of softmax(logits / T).

    Searched over log T in [-3, 3] (T in about [0.05, 20]) with a bounded
    scalar minimiser; NLL is convex in 1/T, so this finds the optimum.

    Parameters
    ----------
    logits : ndarray of shape (n_items, n_classes)
        Calibration items' logits.
    y_true : ndarray of shape (n_items,)
        Their true class indices.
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


@shares_params("y_true", "y_prob")
def risk_coverage(y_true, y_prob) -> dict:
    """Selective accuracy as items below a confidence threshold are rejected.

    Returns
    -------
    dict with arrays (as lists), sorted by decreasing confidence:
    ``threshold`` (confidence of the last accepted item), ``coverage`` (share
    accepted) and ``risk`` (error rate among the accepted), plus ``aurc``, the
    area under the risk-coverage curve (lower is better).

    Parameters
    ----------

    Validated by :func:`audit.checks._validation.check_predictions`.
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


@shares_params("y_true", "y_prob")
def recommend_threshold(y_true, y_prob, target_accuracy: float) -> dict:
    """Lowest confidence threshold whose accepted items reach ``target_accuracy``.

    Items with confidence below the threshold go to manual review. Chosen on the
    calibration split; apply :func:`apply_threshold` to report it elsewhere.
    If no threshold reaches the target, the one with the best accuracy is
    returned with ``reached=False``.

    Parameters
    ----------
    target_accuracy : float in (0, 1]
        Accuracy wanted on the accepted items.

    Validated by :func:`audit.checks._validation.check_predictions`
    (through :func:`risk_coverage`).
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


@shares_params("y_true", "y_prob")
def apply_threshold(y_true, y_prob, threshold: float) -> dict:
    """Coverage and accuracy of the items whose confidence is >= ``threshold``.

    Parameters
    ----------
    threshold : float in [0, 1]
        Items with confidence >= threshold are accepted.

    Validated by :func:`audit.checks._validation.check_predictions`.
    """
    y_true, y_prob, y_pred = check_predictions(y_true, y_prob)
    keep = y_prob.max(axis=1) >= threshold
    return {
        "coverage": float(keep.mean()),
        "accuracy": float(np.mean(y_pred[keep] == y_true[keep])) if keep.any() else None,
        "n_review": int((~keep).sum()),
    }


def risk_coverage_from_histogram(hist) -> dict:
    """The risk-coverage curve of a :class:`~audit.core.accumulators.ConfidenceHistogram`.

    Items are accepted from the most confident bin down; ``threshold`` is the
    lower edge of the last accepted bin (confidence resolution ``1 / n_bins``),
    and ``aurc`` weights each bin's cumulative risk by its items.

    Parameters
    ----------
    hist : audit.core.accumulators.ConfidenceHistogram
        Merged counts of (confidence, correct).
    """
    count, wrong = hist.count[::-1], hist.wrong[::-1]
    n = int(count.sum())
    accepted, errors = np.cumsum(count), np.cumsum(wrong)
    nonempty = count > 0
    risk = np.where(accepted > 0, errors / np.maximum(accepted, 1), 0.0)
    lo = (hist.n_bins - 1 - np.arange(hist.n_bins)) / hist.n_bins
    return {
        "threshold": lo[nonempty].tolist(),
        "coverage": (accepted[nonempty] / n).tolist(),
        "risk": risk[nonempty].tolist(),
        "aurc": float((count * risk).sum() / n),
        "resolution": 1 / hist.n_bins,
    }
