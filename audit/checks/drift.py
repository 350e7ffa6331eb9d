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

from audit.core.metrics import format_metric, label_for
from audit.core.metrics import metric as _m
from audit.core.registry import Check, register
from audit.core.text import flag, num, pct, share


def _finite(x) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return x[np.isfinite(x)]


def psi(reference: np.ndarray, current: np.ndarray, bins: int = 10) -> float | None:
    """Population stability index of ``current`` against ``reference`` quantile bins.

    Parameters
    ----------
    reference, current : array-like of shape (n,)
        One property's values on each side; NaN ignored.
    bins : int, default=10
        Quantile bins of the reference.
    """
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
    """Per property: ``ks``, ``p_value`` and ``psi`` (None where a side has no values).

    Parameters
    ----------
    reference, current : dict of str -> ndarray of shape (n,)
        Image properties (brightness, contrast, sharpness, object area) per side.
    """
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


def class_mix(reference: dict[str, int], current: dict[str, int]) -> dict:
    """Chi-square test of two predicted-class count tables (classes with no item on
    either side left out); ``p_value`` None with fewer than two classes.

    Parameters
    ----------
    reference, current : dict of str -> int
        Predicted items per class on each side.
    """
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


# -- the verdict, the terminal and the report ---------------------------------------
def _flags(results: dict) -> list[dict]:
    """Drift against the reference: the tests that reject "same data" at alpha."""
    drift = results["checks"].get("drift")
    if not drift:
        return []
    out = []
    d, alpha = drift["drifted"], drift["alpha"]
    if d["embedding"]:
        emb = drift["embedding"]
        auroc = drift.get("domain_auroc")
        out.append(flag("embedding_drift", "drift",
                         f"the audited items' features differ from the reference audit's "
                         f"(MMD permutation p = {emb['p_value']:.3g} < {alpha:g}"
                         + (f"; a classifier tells them apart at AUROC {auroc:.2f}"
                            if auroc is not None else "") + ")"))
    if d["properties"]:
        out.append(flag("property_drift", "drift",
                         f"image properties shifted against the reference audit: "
                         f"{', '.join(d['properties'])} (KS test, p < {alpha:g})"))
    if d["class_mix"]:
        out.append(flag("class_mix_drift", "drift",
                         f"the predicted class mix changed against the reference audit "
                         f"(chi-square p = {drift['class_mix']['p_value']:.3g} < {alpha:g})"))
    if d.get("unfamiliar"):
        u = drift["unfamiliar"]
        out.append(flag("unfamiliar_items", "drift",
                         f"the OOD review rule ({u['score']}) sends {share(u['share'])} of the "
                         f"audited items to review, against {share(u['expected'])} on "
                         f"{u['fitted_on']} (binomial p = {u['p_value']:.3g} < {alpha:g})"))
    return out


def _findings(results: dict, add) -> None:
    drift = results["checks"].get("drift")
    if not drift:
        return
    d = drift["drifted"]
    what = (["features (embeddings)"] if d["embedding"] else []) + [
        p.replace("_", " ") for p in d["properties"]] + (
        ["predicted class mix"] if d["class_mix"] else []) + (
        [f"unfamiliar items ({share(drift['unfamiliar']['share'])} sent to review)"]
        if d.get("unfamiliar") else [])
    ref = "reference audit" if drift.get("reference_kind") == "audit" else "reference folder"
    add((f"Drift against the {ref} in " + ", ".join(what) + ".") if what else
        f"No drift against the {ref} at the tests' level (α = {drift['alpha']:g}).",
        "drift", "warn" if what else "good")


def _summary(results: dict) -> list[tuple[str, str]]:
    drift = results["checks"].get("drift")
    if not drift:
        return []
    paths = ["drift.embedding.p_value", "drift.domain_auroc"]
    if (drift.get("unfamiliar") or {}).get("share") is not None:
        paths.append("drift.unfamiliar.share")
    out = []
    for path in paths:
        node = drift
        for part in path.split(".")[1:]:
            node = node.get(part) if isinstance(node, dict) else None
        out.append((label_for(path), format_metric(path, node)))
    return out


def _context(results: dict, asset) -> dict | None:
    """The drift tests as table rows, each with whether it rejects "same data"."""
    drift = results["checks"].get("drift")
    if not drift:
        return None
    alpha = drift["alpha"]
    rows = []
    kind = "audit" if drift.get("reference_kind") == "audit" else "folder"
    for prop, v in drift["properties"].items():
        rows.append({"test": f"{prop.replace('_', ' ')}: KS statistic / PSI",
                     "value": f"{num(v['ks'])} / {num(v['psi'])}", "p": num(v["p_value"]),
                     "drift": v["p_value"] is not None and v["p_value"] < alpha})
    emb = drift["embedding"]
    if emb.get("status") == "complete":
        rows.append({"test": f"embeddings: MMD² ({emb['permutations']} permutations)",
                     "value": num(emb["mmd2"]), "p": num(emb["p_value"]),
                     "drift": emb["p_value"] < alpha})
        rows.append({"test": "embeddings: domain classifier AUROC (0.5 = same)",
                     "value": num(drift["domain_auroc"]), "p": "", "drift": None})
    else:
        rows.append({"test": "embeddings", "value": "not run", "p": emb.get("reason", ""),
                     "drift": None})
    unfamiliar = drift.get("unfamiliar") or {}
    if unfamiliar.get("share") is not None:
        rows.append({"test": f"unfamiliar items: share the OOD review rule ({unfamiliar['score']}) "
                             f"sends to review (expected {pct(unfamiliar['expected'])} on "
                             f"{unfamiliar['fitted_on']})",
                     "value": pct(unfamiliar["share"]), "p": num(unfamiliar["p_value"]),
                     "drift": unfamiliar["p_value"] < alpha})
    mix = drift["class_mix"]
    rows.append({"test": "predicted class mix: chi-square", "value": num(mix["chi2"]),
                 "p": num(mix["p_value"]),
                 "drift": mix["p_value"] is not None and mix["p_value"] < alpha})
    return {"reference": drift["reference"], "n_reference": drift["n_reference"],
            "n_current": drift["n_current"], "alpha": num(alpha), "rows": rows,
            "kind": f"reference {kind}"}



# -- declaration (audit.core.registry) --------------------------------------------------
_DRIFT_METRICS = (
    _m("drift.embedding.p_value", "embedding drift p-value (MMD permutation test)", "1",
       "higher", True),
    _m("drift.embedding.mmd2", "embedding MMD squared", "1", "lower"),
    _m("drift.domain_auroc", "domain classifier AUROC (reference vs audited)", "ratio",
       "lower", True),
    _m("drift.class_mix.p_value", "predicted class mix p-value (chi-square)", "1", "higher"),
    _m("drift.unfamiliar.share", "audited items the OOD review rule sends to review",
       "fraction", "lower"),
    _m("drift.unfamiliar.expected", "share the OOD review rule sends on its fitting data",
       "fraction", "none"),
    _m("drift.unfamiliar.p_value", "p-value of the unfamiliar share (one-sided binomial)", "1",
       "higher"),
    _m("drift.unfamiliar.n", "audited items with an OOD review score", "count", "none"),
    _m("drift.unfamiliar.threshold", "OOD review rule threshold", "1", "none"),
    _m("drift.class_mix.chi2", "predicted class mix chi-square", "1", "lower"),
    *(_m(f"drift.properties.{prop}.{k}", f"{prop.replace('_', ' ')} drift {label}", u, d)
      for prop in ("brightness", "contrast", "sharpness", "object_area")
      for k, label, u, d in (("ks", "KS statistic", "ratio", "lower"),
                             ("p_value", "KS p-value", "1", "higher"),
                             ("psi", "PSI", "1", "lower"))),
    _m("drift.n_reference", "reference items (drift)", "count", "none"),
    _m("drift.n_current", "audited items (drift)", "count", "none"),
    _m("drift.alpha", "drift test level", "1", "none"),
)
register(Check(
    section="drift", title="Drift", order=80, labelled=False,
    absent="no --reference audit was given",
    metrics=_DRIFT_METRICS,
    flags=_flags, flag_rank=40, findings=_findings, summary=_summary,
    hidden_when_absent=True, partial="drift.html.jinja2", context=_context,
    lead="A new camera, light or background changes the input before any label shows it: "
         "these tests compare today's items with the reference ones.",
))
