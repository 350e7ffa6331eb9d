"""Out-of-distribution detection: are unseen materials flagged as unsure?

Scores are "higher = more in-distribution": the maximum softmax probability
(MSP) and the negative energy ``logsumexp(logits)`` (Liu et al., 2020).
AUROC is better when higher (0.5 is chance); FPR at 95 % TPR, the share of
OOD items still accepted when 95 % of in-distribution items are, is better
when lower.
"""

from __future__ import annotations

import numpy as np


def msp_score(proba: np.ndarray) -> np.ndarray:
    """Maximum softmax probability, shape (n,)."""
    return np.asarray(proba, dtype=np.float64).max(axis=1)


def neg_energy_score(logits: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """``T * logsumexp(logits / T)``, shape (n,); higher means more in-distribution."""
    from scipy.special import logsumexp

    return temperature * logsumexp(np.asarray(logits, dtype=np.float64) / temperature, axis=1)


def fpr_at_tpr(id_scores: np.ndarray, ood_scores: np.ndarray, tpr: float = 0.95) -> float:
    """Share of OOD items scoring at or above the threshold that keeps ``tpr`` of ID items."""
    threshold = np.quantile(np.asarray(id_scores), 1 - tpr, method="lower")
    return float(np.mean(np.asarray(ood_scores) >= threshold))


def detection_metrics(id_scores: np.ndarray, ood_scores: np.ndarray) -> dict:
    """AUROC (ID as positives) and FPR at 95 % TPR of one score."""
    from sklearn.metrics import roc_auc_score

    y = np.r_[np.ones(len(id_scores)), np.zeros(len(ood_scores))]
    s = np.r_[id_scores, ood_scores]
    return {"auroc": float(roc_auc_score(y, s)), "fpr_at_95_tpr": fpr_at_tpr(id_scores, ood_scores)}


def ood_report(
    id_proba: np.ndarray, id_logits: np.ndarray, ood_proba: np.ndarray, ood_logits: np.ndarray,
    reject_threshold: float | None,
) -> dict:
    """The OOD check.

    Parameters
    ----------
    id_proba, id_logits : ndarray of shape (n_id, n_classes)
        In-distribution (evaluation) items; probabilities after temperature scaling.
    ood_proba, ood_logits : ndarray of shape (n_ood, n_classes)
    reject_threshold : float or None
        The calibration check's confidence threshold for manual review.

    Returns
    -------
    dict: ``msp`` and ``energy`` (auroc, fpr_at_95_tpr each), ``n_ood``,
    ``caught_by_reject_threshold`` (share of OOD items whose confidence is below
    the threshold, higher is better) and ``auroc`` (MSP's, for gate rules).
    """
    msp = detection_metrics(msp_score(id_proba), msp_score(ood_proba))
    energy = detection_metrics(neg_energy_score(id_logits), neg_energy_score(ood_logits))
    caught = None
    if reject_threshold is not None:
        caught = float(np.mean(msp_score(ood_proba) < reject_threshold))
    return {
        "n_ood": int(len(ood_proba)),
        "n_id": int(len(id_proba)),
        "msp": msp,
        "energy": energy,
        "auroc": msp["auroc"],
        "caught_by_reject_threshold": caught,
        "reject_threshold": reject_threshold,
    }
