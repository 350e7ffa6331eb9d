"""Is today's data still the data the reference audit saw? Drift tests that need no labels.

Each compares the audited items with a reference audit's items (its item table):

- **image properties** (brightness, contrast, sharpness, object area): the two-sample
  Kolmogorov-Smirnov statistic and p-value, and the population stability index (PSI)
  over ten quantile bins of the reference (PSI > 0.25 is the usual "significant shift");
- **embeddings** (the penultimate features): the squared maximum mean discrepancy with a
  Gaussian kernel (bandwidth: the median pairwise distance) and its permutation p-value;
  and a **domain classifier**: logistic regression telling reference from audited items,
  its cross-validated AUROC (0.5: indistinguishable);
- **predicted class mix**: a chi-square test of the two predicted-class counts.

Pure functions over arrays; the permutation test and the classifier are seeded and
bounded (``max_items`` per side, ``permutations``).
"""

from __future__ import annotations

import numpy as np


def _finite(x) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return x[np.isfinite(x)]


def psi(reference: np.ndarray, current: np.ndarray, bins: int = 10) -> float | None:
    """Population stability index of ``current`` against ``reference`` quantile bins."""
    ref, cur = _finite(reference), _finite(current)
    if len(ref) < bins or not len(cur):
        return None
    edges = np.unique(np.quantile(ref, np.linspace(0, 1, bins + 1)))
    if len(edges) < 3:
        return None
    edges[0], edges[-1] = -np.inf, np.inf
    p = np.histogram(ref, edges)[0] / len(ref)
    q = np.histogram(cur, edges)[0] / len(cur)
    p, q = np.clip(p, 1e-4, None), np.clip(q, 1e-4, None)
    return float(np.sum((q - p) * np.log(q / p)))


def property_drift(reference: dict[str, np.ndarray], current: dict[str, np.ndarray]) -> dict:
    """Per property: ``ks``, ``p_value`` and ``psi`` (None where a side has no values)."""
    from scipy.stats import ks_2samp

    out = {}
    for name in reference:
        ref, cur = _finite(reference[name]), _finite(current.get(name, []))
        if len(ref) < 2 or len(cur) < 2:
            out[name] = {"ks": None, "p_value": None, "psi": None}
            continue
        test = ks_2samp(ref, cur)
        out[name] = {"ks": float(test.statistic), "p_value": float(test.pvalue),
                     "psi": psi(ref, cur)}
    return out


def _subsample(x: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return x if len(x) <= n else x[np.sort(rng.choice(len(x), n, replace=False))]


def mmd_test(reference: np.ndarray, current: np.ndarray, *, permutations: int = 500,
             max_items: int = 1000, seed: int = 0) -> dict:
    """Squared MMD (Gaussian kernel, median-distance bandwidth) and its permutation
    p-value ((1 + exceed) / (1 + permutations)); features (n, d) of each side."""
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
    """Cross-validated AUROC of a logistic regression telling the two sides apart."""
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


def class_mix(reference: dict[str, int], current: dict[str, int]) -> dict:
    """Chi-square test of two predicted-class count tables (classes with no item on
    either side left out); ``p_value`` None with fewer than two classes."""
    from scipy.stats import chi2_contingency

    classes = [c for c in reference if reference[c] + current.get(c, 0) > 0]
    if len(classes) < 2:
        return {"chi2": None, "p_value": None, "classes": classes}
    table = np.array([[reference[c] for c in classes], [current.get(c, 0) for c in classes]])
    if table.sum(axis=1).min() == 0:
        return {"chi2": None, "p_value": None, "classes": classes}
    chi2, p, _, _ = chi2_contingency(table)
    total = table.sum(axis=1, keepdims=True)
    return {"chi2": float(chi2), "p_value": float(p), "classes": classes,
            "reference_share": dict(zip(classes, (table[0] / total[0]).tolist())),
            "current_share": dict(zip(classes, (table[1] / total[1]).tolist()))}


def unfamiliar_share(scores: np.ndarray, threshold: float, expected: float,
                     n_fit: int | None = None, rank: int | None = None) -> dict:
    """How many audited items the OOD review rule sends to review, against what it sends
    on in-distribution data.

    Parameters
    ----------
    scores : ndarray of shape (n,)
        The rule's score of each audited item (higher = more familiar); NaN ignored.
    threshold : float
        The rule's threshold: an item scoring below it goes to review.
    expected : float
        The share it sends on the data it was fitted on (1 - coverage).
    n_fit, rank : int, optional
        The threshold is the ``rank``-th smallest of ``n_fit`` scores of
        in-distribution items. With them the test accounts for the threshold's own
        sampling noise: for exchangeable scores the count below the ``rank``-th order
        statistic of ``n_fit`` is beta-binomial(n, rank, n_fit - rank + 1), with mean
        share rank / (n_fit + 1). A plain binomial at ``expected`` treats the threshold
        as exact and flags drift far too often when it rests on a few dozen items.

    Returns
    -------
    dict: ``n``, ``share`` (items below the threshold / n), ``expected``, the one-sided
    ``p_value`` of seeing at least that many (None when n = 0), and ``test``.
    """
    from scipy.stats import betabinom, binomtest

    s = _finite(scores)
    if not len(s):
        return {"n": 0, "share": None, "expected": expected, "p_value": None, "test": None}
    k = int(np.sum(s < threshold))
    if n_fit and rank and 1 <= rank <= n_fit:
        p = float(betabinom.sf(k - 1, len(s), rank, n_fit - rank + 1))
        test = (f"beta-binomial: the threshold is order statistic {rank} of {n_fit} "
                "in-distribution scores")
        expected = rank / (n_fit + 1)
    else:
        p = binomtest(k, len(s), min(max(expected, 1e-12), 1.0), alternative="greater").pvalue
        test = "binomial at 1 - coverage (the threshold's own noise not known)"
    return {"n": int(len(s)), "share": k / len(s), "expected": expected,
            "p_value": float(min(max(p, 0.0), 1.0)), "test": test}
