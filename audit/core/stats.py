"""Small statistics every layer reads the same way: confidence bins and the class
imbalance ratio."""

from __future__ import annotations

import numpy as np


def bin_edges(n_bins: int) -> np.ndarray:
    """Edges of ``n_bins`` equal-width confidence bins over [0, 1], shape (n_bins + 1,)."""
    return np.linspace(0.0, 1.0, n_bins + 1)


def confidence_bin(conf: np.ndarray, n_bins: int) -> np.ndarray:
    """The equal-width bin of each confidence, shape (n,): right-closed, 0 in the first."""
    return np.clip(np.ceil(conf * n_bins).astype(int) - 1, 0, n_bins - 1)


def imbalance_ratio(counts: dict[str, int]) -> float | None:
    """Largest / smallest class count among classes present (None if none)."""
    present = [n for n in counts.values() if n > 0]
    return max(present) / min(present) if present else None


def keep_count(n: int, share: float) -> int:
    """How many of ``n`` items a threshold must keep to keep ``share`` of them: the
    smallest k with k / n >= share, compared in floating point as scikit-learn's
    ``roc_curve`` (tps / tps[-1]) and the ``ood-metrics`` package compare TPR."""
    if n <= 0:
        return 0
    k = min(n, max(0, int(np.ceil(share * n))))
    while k > 0 and (k - 1) / n >= share:
        k -= 1
    while k < n and k / n < share:
        k += 1
    return k


def threshold_keeping(sorted_values: np.ndarray, counts: np.ndarray, share: float) -> float:
    """The largest threshold t with at least ``share`` of the items scoring >= t: the
    value of the k-th highest item, k = :func:`keep_count`. This is the first point of
    scikit-learn's ``roc_curve`` (items as positives) whose TPR reaches ``share``.

    Parameters
    ----------
    sorted_values : ndarray of shape (m,)
        Distinct scores, ascending.
    counts : ndarray of shape (m,)
        How many items have each score (all items: ``np.ones``).
    share : float in (0, 1]
    """
    counts = np.asarray(counts, np.int64)
    n = int(counts.sum())
    k = keep_count(n, share)
    rank = n - max(k, 1)  # ascending 0-based rank of the k-th highest item
    return float(np.asarray(sorted_values)[int(np.searchsorted(np.cumsum(counts), rank,
                                                               side="right"))])
