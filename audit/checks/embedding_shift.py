"""Two-sample tests on penultimate features (the drift check's embedding tests): the
squared maximum mean discrepancy with its permutation p-value, and a domain classifier's
cross-validated AUROC. Pure functions over arrays, seeded and bounded."""

from __future__ import annotations

import numpy as np


def _subsample(x: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return x if len(x) <= n else x[np.sort(rng.choice(len(x), n, replace=False))]


def mmd_test(reference: np.ndarray, current: np.ndarray, *, permutations: int = 500,
             max_items: int = 1000, seed: int = 0) -> dict:
    """Squared MMD (Gaussian kernel, median-distance bandwidth) and its permutation
    p-value ((1 + exceed) / (1 + permutations)); features (n, d) of each side.

    Parameters
    ----------
    reference, current : ndarray of shape (n, d)
        Penultimate features of each side.
    permutations : int, default=500
    max_items : int, default=1000
        Seeded subsample per side.
    seed : int, default=0
    """
    from scipy.spatial.distance import cdist

    rng = np.random.default_rng(seed)
    a = _subsample(np.asarray(reference, np.float64), max_items, rng)
    b = _subsample(np.asarray(current, np.float64), max_items, rng)
    z = np.concatenate([a, b])
    d2 = cdist(z, z, "sqeuclidean")
    bandwidth = float(np.median(d2[np.triu_indices(len(z), 1)])) or 1.0
    k = np.exp(-d2 / bandwidth)
    n, m = len(a), len(b)

    def stat(idx: np.ndarray) -> float:
        x, y = idx[:n], idx[n:]
        kxx = k[np.ix_(x, x)]
        kyy = k[np.ix_(y, y)]
        kxy = k[np.ix_(x, y)]
        # Unbiased: the diagonal (an item with itself) left out.
        return float((kxx.sum() - np.trace(kxx)) / (n * (n - 1))
                     + (kyy.sum() - np.trace(kyy)) / (m * (m - 1)) - 2 * kxy.mean())

    observed = stat(np.arange(n + m))
    exceed = sum(stat(rng.permutation(n + m)) >= observed for _ in range(permutations))
    return {"mmd2": observed, "p_value": (1 + exceed) / (1 + permutations),
            "permutations": permutations, "n_reference": n, "n_current": m,
            "bandwidth": bandwidth}


def domain_auroc(reference: np.ndarray, current: np.ndarray, *, max_items: int = 1000,
                 seed: int = 0, folds: int = 5) -> float | None:
    """Cross-validated AUROC of a logistic regression telling the two sides apart.

    Parameters
    ----------
    reference, current : ndarray of shape (n, d)
        Penultimate features of each side.
    max_items : int, default=1000
    seed : int, default=0
    folds : int, default=5
        Stratified cross-validation folds.
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import roc_auc_score
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    rng = np.random.default_rng(seed)
    a = _subsample(np.asarray(reference, np.float64), max_items, rng)
    b = _subsample(np.asarray(current, np.float64), max_items, rng)
    folds = min(folds, len(a), len(b))
    if folds < 2:
        return None
    x = np.concatenate([a, b])
    y = np.r_[np.zeros(len(a)), np.ones(len(b))]
    model = make_pipeline(StandardScaler(), LogisticRegression(C=0.1, max_iter=2000))
    cv = StratifiedKFold(folds, shuffle=True, random_state=seed)
    p = cross_val_predict(model, x, y, cv=cv, method="predict_proba")[:, 1]
    return float(roc_auc_score(y, p))
