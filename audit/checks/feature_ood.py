"""Out-of-distribution scores on the penultimate features (the input of the last Dense
layer), from the same forward pass as the logits.

- **Mahalanobis** (Lee et al., 2018): class means and one shared covariance fitted on
  the calibration items' features (Ledoit-Wolf shrinkage: the features have more
  dimensions than a calibration split has items); score = minus the smallest
  Mahalanobis distance to a class mean.
- **kNN** (Sun et al., 2022): features scaled to unit length; score = minus the
  distance to the k-th nearest calibration item. The bank is at most ``max_bank``
  calibration items (a seeded sample of a larger split, as Sun et al. sample the
  training set): every scored item costs one pass over the bank, so an unbounded bank
  would make an audit quadratic in its size.

Both are "higher = more in-distribution", like max-softmax and energy, so the same
mergeable counts (:class:`audit.checks.ood.ScorePair`) give their AUROC and FPR at
95 % TPR. The OOD review rule sends an item to review when its chosen score is
below the threshold that keeps ``coverage`` of the calibration items, scored out of
sample: leave-one-out for kNN (an item is not its own neighbour), five-fold
cross-fitting for Mahalanobis.
"""

from __future__ import annotations

import numpy as np

from audit.core.errors import ConfigError

#: Resolution of the mergeable counts: kNN distances lie in [0, 2], Mahalanobis ones
#: are tens to hundreds of units.
SCALES = {"mahalanobis": 1e3, "knn": 1e6}


def _check(features: np.ndarray, what: str) -> np.ndarray:
    f = np.asarray(features, np.float64)
    if f.ndim != 2 or not np.all(np.isfinite(f)):
        raise ValueError(f"{what}: expected finite features of shape (n, d), got {f.shape}")
    return f


def _shrunk_inverse(centred: np.ndarray) -> dict:
    """The inverse of the Ledoit-Wolf covariance ``(1 - a) S + a mu I`` of centred rows,
    in the cheaper of two exact forms: the (d, d) matrix when there are more rows than
    dimensions, else the Woodbury form over the (n, n) Gram matrix (300 items of 1280
    features: 0.05 s instead of 1.5 s)."""
    from sklearn.covariance import ledoit_wolf_shrinkage

    x = np.asarray(centred, np.float64)
    n, d = x.shape
    a = float(ledoit_wolf_shrinkage(x, assume_centered=True))
    a = a if np.isfinite(a) else 1.0
    mu = float(np.sum(x * x) / (n * d)) or 1.0
    # A ridge of zero (no shrinkage on duplicated or constant rows) makes the covariance
    # singular; a floor keeps it invertible without moving a well-posed fit.
    scale, ridge = (1 - a) / n, max(a * mu, 1e-6 * mu)  # covariance = scale * x'x + ridge * I
    if n >= d or scale == 0:
        cov = scale * (x.T @ x) + ridge * np.eye(d)
        return {"shrinkage": a, "precision": _inverse(cov).astype(np.float32)}
    gram = x @ x.T + (ridge / scale) * np.eye(n)
    return {"shrinkage": a, "rows": x.astype(np.float32), "ridge": ridge,
            "gram_inv": _inverse(gram).astype(np.float32)}


def _inverse(m: np.ndarray) -> np.ndarray:
    """The inverse, or the pseudo-inverse of a matrix that is singular to working precision."""
    try:
        return np.linalg.inv(m)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(m, hermitian=True)


def _quadratic(inv: dict, v: np.ndarray) -> np.ndarray:
    """``v_i' inverse v_i`` for each row of ``v`` (m, d)."""
    if "precision" in inv:
        return np.einsum("nd,nd->n", v @ inv["precision"].astype(np.float64), v)
    xv = v @ inv["rows"].astype(np.float64).T  # (m, n)
    inner = np.einsum("mn,mn->m", xv @ inv["gram_inv"].astype(np.float64), xv)
    return (np.einsum("md,md->m", v, v) - inner) / inv["ridge"]


def fit(features: np.ndarray, labels: np.ndarray, n_classes: int, k: int,
        max_bank: int | None = None, seed: int = 0) -> dict:
    """Fit both scores on labelled in-distribution features.

    Parameters
    ----------
    features : ndarray of shape (n, d)
        Penultimate features of the calibration items.
    labels : ndarray of shape (n,), int
        Their classes; -1 (unlabelled) items join the kNN bank only.
    n_classes : int
    k : int
        Neighbour rank of the kNN score (clipped to the bank's size minus one).
    max_bank : int, optional
        At most this many items in the kNN bank: a sample of ``n`` (seeded by ``seed``)
        when there are more; every item when None.
    seed : int, default=0

    Returns
    -------
    dict with ``means`` (C, d), ``present`` (classes with items), the shrunk
    covariance's inverse (``inverse``), ``bank`` (m, d) unit vectors, ``bank_rows``
    (the m rows of ``features`` in the bank, ascending; None when all are), ``k``,
    ``n_fit``, ``n_bank``, ``dim`` and ``shrinkage``.
    """
    if k < 1:
        raise ConfigError(f"[ood] k must be at least 1. Received `k={k}`")
    f = _check(features, "calibration features")
    y = np.asarray(labels)
    labelled = y >= 0
    present = [c for c in range(n_classes) if np.any(y == c)]
    distinct = len(np.unique(f, axis=0)) if len(f) else 0
    if distinct < 3 or not present:
        raise ValueError(f"too few distinct calibration items with features to fit "
                         f"({distinct} distinct of {len(f)}; need 3)")
    if not np.any(np.ptp(f, axis=0) > 0):
        raise ValueError(f"the {len(f)} calibration items' features are all equal (constant "
                         "features): nothing to fit")
    means = np.zeros((n_classes, f.shape[1]))
    for c in present:
        means[c] = f[y == c].mean(axis=0)
    inverse = _shrunk_inverse(f[labelled] - means[y[labelled]])
    rows = None
    if max_bank is not None and len(f) > max_bank:
        rows = np.sort(np.random.default_rng(seed).permutation(len(f))[:max_bank])
    bank = f if rows is None else f[rows]
    bank = bank / np.maximum(np.linalg.norm(bank, axis=1, keepdims=True), 1e-12)
    return {"means": means.astype(np.float32), "present": present, "inverse": inverse,
            "shrinkage": inverse["shrinkage"], "bank": bank.astype(np.float32),
            "bank_rows": rows, "k": int(min(k, max(1, len(bank) - 1))),
            "n_fit": int(len(f)), "n_bank": int(len(bank)), "dim": int(f.shape[1])}


def mahalanobis_score(params: dict, features: np.ndarray) -> np.ndarray:
    """Minus the smallest Mahalanobis distance to a class mean, shape (n,).

    Parameters
    ----------
    params : dict
        From :func:`fit`.
    features : ndarray of shape (n_items, d)
        Penultimate features.
    """
    f = _check(features, "features")
    d2 = np.stack([_quadratic(params["inverse"], f - params["means"][c].astype(np.float64))
                   for c in params["present"]], axis=1)
    return -np.sqrt(np.maximum(d2.min(axis=1), 0.0))


def knn_score(params: dict, features: np.ndarray, *, leave_one_out: bool = False
              ) -> np.ndarray:
    """Minus the distance (unit-length features) to the k-th nearest bank item, (n,).
    ``leave_one_out``: ``features`` are the items :func:`fit` was given, in order; those
    in the bank skip themselves.

    Parameters
    ----------
    params : dict
        From :func:`fit`.
    features : ndarray of shape (n_items, d)
    leave_one_out : bool, default=False
        ``features`` are the fitting items, in order; each bank item skips itself.
    """
    f = _check(features, "features")
    f = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    bank = params["bank"].astype(np.float64)
    # Rank k, or k + 1 for a bank item scored against the bank (its own match first).
    own = np.zeros(len(f), bool)
    if leave_one_out:
        rows = params.get("bank_rows")
        own[slice(None) if rows is None else rows] = True
    ranks = np.minimum(np.array([params["k"], params["k"] + 1]), len(bank)) - 1
    # The r-th largest is the (m - 1 - r)-th smallest: no negated copy of ``sims``.
    at = len(bank) - 1 - ranks
    out = np.empty(len(f))
    for start in range(0, len(f), 1024):  # bounded memory against a large bank
        sims = f[start:start + 1024] @ bank.T
        kth = np.partition(sims, at, axis=1)[:, at]
        kth = np.where(own[start:start + 1024], kth[:, 1], kth[:, 0])
        out[start:start + 1024] = -np.sqrt(np.maximum(2.0 - 2.0 * kth, 0.0))
    return out


def mahalanobis_cross_scores(features: np.ndarray, labels: np.ndarray, n_classes: int,
                             folds: int = 5, seed: int = 0) -> np.ndarray:
    """Mahalanobis scores of the fitting items themselves, each from a fit without its
    fold (n,). In-sample distances are far smaller than a new item's (1280 dimensions,
    a few hundred items), so a threshold on them would send most new items to review.

    Parameters
    ----------
    features : ndarray of shape (n_items, d)
    labels : ndarray of shape (n_items,)
    n_classes : int
    folds : int, default=5
    seed : int, default=0
    """
    f = _check(features, "calibration features")
    y = np.asarray(labels)
    folds = max(2, min(folds, len(f)))
    fold = np.random.default_rng(seed).permutation(len(f)) % folds
    out = np.empty(len(f))
    for k in range(folds):
        test = fold == k
        params = fit(f[~test], y[~test], n_classes, k=1)
        out[test] = mahalanobis_score(params, f[test])
    return out


def scores(params: dict, features: np.ndarray) -> dict[str, np.ndarray]:
    """Both feature scores of a batch, name -> (n,).

    Parameters
    ----------
    params : dict
        From :func:`fit`.
    features : ndarray of shape (n_items, d)
    """
    return {"mahalanobis": mahalanobis_score(params, features),
            "knn": knn_score(params, features)}


def review_threshold(calibration_scores: np.ndarray, coverage: float) -> float:
    """The score under which an item goes to review, keeping ``coverage`` of the
    calibration items: the score of the ceil(coverage n)-th highest item
    (:func:`audit.core.stats.threshold_keeping`, the definition FPR at 95 % TPR uses).

    Parameters
    ----------
    calibration_scores : ndarray of shape (n,)
        Out-of-sample scores of the in-distribution items the rule is fitted on.
    coverage : float in (0, 1]
        Share of them the rule keeps.
    """
    if not 0 < coverage <= 1:
        raise ConfigError(f"[ood] coverage must be in (0, 1]. Received `coverage={coverage}`")
    from audit.core.stats import threshold_keeping

    values, counts = np.unique(np.asarray(calibration_scores, np.float64), return_counts=True)
    return threshold_keeping(values, counts, coverage)
