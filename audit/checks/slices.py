"""Weak slices: groups of images, by simple image properties, where the model is worse.

Each property is binned into quantiles over the evaluation images (at the
resolution of fixed fine bins, so the counts merge across batches); a slice is
flagged when its accuracy is below the overall accuracy and a one-sided
binomial test rejects "same accuracy as overall" at level ``alpha`` after a
Holm correction over all slices tested.
"""

from __future__ import annotations

import numpy as np

from audit.core.check import Check, fragment, register
from audit.core.units import metric as _m

PROPERTIES = {
    "brightness": "mean grey level, 0-255",
    "contrast": "standard deviation of the grey level, 0-255",
    "sharpness": "variance of the Laplacian of the grey image",
    "object_area": "share of pixels differing from the border colour by > 40 grey levels",
}


#: Grey levels from the border colour at which a pixel counts as the object.
OBJECT_CONTRAST = 40


def object_mask(grey: np.ndarray) -> np.ndarray:
    """Where the object is, (n, h, w) bool, from grey images (n, h, w): pixels differing
    from the median border colour by more than :data:`OBJECT_CONTRAST` levels.

    Limits: it assumes a plain background that reaches the border (TrashNet's white
    board); an object touching the border, a textured background or an object of the
    background's colour give a wrong mask.

    Parameters
    ----------
    grey : ndarray of shape (n, h, w)
        Grey levels in [0, 255].
    """
    border = np.concatenate([grey[:, 0, :], grey[:, -1, :], grey[:, :, 0], grey[:, :, -1]],
                            axis=1)
    return np.abs(grey - np.median(border, axis=1)[:, None, None]) > OBJECT_CONTRAST


def grey_levels(images: np.ndarray) -> np.ndarray:
    """Luma (ITU-R 601) of RGB images (n, h, w, 3) -> (n, h, w) float32.

    Parameters
    ----------
    images : ndarray of shape (n, h, w, 3)
        RGB pixels in [0, 255].
    """
    return np.asarray(images, np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)


def image_properties(images: np.ndarray, chunk: int = 128) -> dict[str, np.ndarray]:
    """Per-image properties (see :data:`PROPERTIES`).

    Parameters
    ----------
    images : ndarray of shape (n, s, s, 3), uint8 or float in [0, 255]
    chunk : int
        Images computed at a time (bounded memory).

    Returns
    -------
    dict of property -> ndarray of shape (n,), float64.
    """
    from scipy.ndimage import laplace

    out = {k: [] for k in PROPERTIES}
    for start in range(0, len(images), chunk):
        grey = grey_levels(images[start : start + chunk])
        out["brightness"].append(grey.mean(axis=(1, 2)))
        out["contrast"].append(grey.std(axis=(1, 2)))
        lap = np.stack([laplace(g) for g in grey])
        out["sharpness"].append(lap.var(axis=(1, 2)))
        out["object_area"].append(np.mean(object_mask(grey), axis=(1, 2)))
    return {k: np.concatenate(v).astype(np.float64) for k, v in out.items()}


def _holm(p: np.ndarray) -> np.ndarray:
    """Holm-adjusted p-values."""
    order = np.argsort(p)
    m = len(p)
    adj = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        adj[i] = running
    return adj


#: Fixed fine bins of each property: the streaming audit counts items and hits per
#: fine bin, and the quantile slices are unions of consecutive fine bins.
FINE_EDGES = {
    "brightness": np.linspace(0.0, 255.0, 257),
    "contrast": np.linspace(0.0, 128.0, 257),
    "sharpness": np.r_[0.0, np.logspace(-2, 6, 321)],
    "object_area": np.linspace(0.0, 1.0, 201),
}


class SliceCounts:
    """Mergeable counts of the weak-slice check: items and correct items per fine bin."""

    def __init__(self, names: list[str] | None = None):
        from audit.core.accumulators import Histogram

        self.hist = {name: Histogram(FINE_EDGES[name]) for name in names or FINE_EDGES}

    def add(self, properties: dict[str, np.ndarray], correct: np.ndarray) -> SliceCounts:
        for name, h in self.hist.items():
            h.add(properties[name], correct)
        return self

    def merge(self, other: SliceCounts) -> SliceCounts:
        for name, h in self.hist.items():
            h.merge(other.hist[name])
        return self


def _quantile_groups(count: np.ndarray, n_bins: int) -> list[tuple[int, int]]:
    """Consecutive runs of fine bins holding about 1 / n_bins of the items each."""
    cum = np.cumsum(count)
    n = cum[-1]
    cuts = sorted({int(np.searchsorted(cum, n * q / n_bins)) for q in range(1, n_bins)})
    groups, start = [], 0
    for cut in [*cuts, len(count) - 1]:
        if cut >= start and count[start : cut + 1].sum():
            groups.append((start, cut))
        start = max(start, cut + 1)
    return groups


def slice_report(properties: dict[str, np.ndarray], correct: np.ndarray, *, n_bins: int = 4,
                 alpha: float = 0.05, min_items: int = 5) -> dict:
    """The weak-slice check on in-memory properties (see :func:`slices_from_counts`).

    Parameters
    ----------
    properties : dict of name -> ndarray of shape (n_items,)
    correct : ndarray of bool, shape (n_items,)
        Whether each evaluation item was classified correctly.
    n_bins : int, default=4
        Quantile bins per property.
    alpha : float, default=0.05
        Family-wise level of the Holm-corrected binomial tests.
    min_items : int, default=5
        Smaller slices are not tested.
    """
    counts = SliceCounts(list(properties)).add(properties, np.asarray(correct, dtype=bool))
    return slices_from_counts(counts, n_bins=n_bins, alpha=alpha, min_items=min_items)


def slices_from_counts(counts: SliceCounts, *, n_bins: int = 4, alpha: float = 0.05,
                       min_items: int = 5) -> dict:
    """The weak-slice check.

    Parameters
    ----------
    counts : SliceCounts
    n_bins : int, default=4
        Quantile slices per property (at the resolution of :data:`FINE_EDGES`).
    alpha : float, default=0.05
    min_items : int, default=5
        Slices with fewer items are reported but not tested.

    Returns
    -------
    dict: ``overall_accuracy``, ``slices`` (property, bin, range, n, accuracy,
    p_value, p_adjusted, weak) and ``weak_slices`` (the flagged ones).
    """
    from scipy.stats import binomtest

    first = next(iter(counts.hist.values()))
    overall = float(first.hit.sum() / first.count.sum())
    slices = []
    for name, h in counts.hist.items():
        for b, (lo, hi) in enumerate(_quantile_groups(h.count, n_bins)):
            filled = np.flatnonzero(h.count[lo : hi + 1]) + lo
            n = int(h.count[lo : hi + 1].sum())
            k = int(h.hit[lo : hi + 1].sum())
            p = None
            if n >= min_items:
                p = float(binomtest(k, n, overall, alternative="less").pvalue)
            slices.append({"property": name, "bin": b, "lo": float(h.edges[filled[0]]),
                           "hi": float(h.edges[filled[-1] + 1]), "n": n,
                           "accuracy": (k / n) if n else None, "p_value": p})
    tested = [s for s in slices if s["p_value"] is not None]
    if tested:
        adj = _holm(np.array([s["p_value"] for s in tested]))
        for s, a in zip(tested, adj):
            s["p_adjusted"] = float(a)
    for s in slices:
        s.setdefault("p_adjusted", None)
        s["weak"] = bool(s["p_adjusted"] is not None and s["p_adjusted"] < alpha
                         and s["accuracy"] < overall)
    return {
        "overall_accuracy": overall,
        "properties": PROPERTIES,
        "n_bins": n_bins,
        "alpha": alpha,
        "slices": slices,
        "weak_slices": [s for s in slices if s["weak"]],
        "n_weak": sum(s["weak"] for s in slices),
    }


# -- declaration (audit.core.registry) --------------------------------------------------
_SLICES_METRICS = (
    _m("slices.overall_accuracy", "accuracy (slices)"),
    _m("slices.n_bins", "bins per property", "count", "none"),
    _m("slices.alpha", "significance level", "fraction", "none"),
    _m("slices.n_weak", "weak slices", "count", "lower", True),
)


class _SliceStream:
    """Image properties of the labelled items and whether each was right."""

    def __init__(self, plan) -> None:
        self.counts = SliceCounts()

    def add(self, b) -> None:
        self.counts.add(b.properties, b.pred == b.y)

    def merge(self, other: _SliceStream) -> None:
        self.counts.merge(other.counts)


register(Check(
    section="slices", title="", order=13,
    schema=fragment(__file__, "slices"), required=True,
    metrics=_SLICES_METRICS,
    stream=_SliceStream,
    compute=lambda part, ctx: slices_from_counts(part.counts,
                                                 n_bins=int(ctx.config.fairness.slice_bins),
                                                 alpha=float(ctx.config.fairness.alpha)),
))


def item_properties(frame) -> dict[str, np.ndarray]:
    """The image properties of an item table's rows.

    Parameters
    ----------
    frame : pandas.DataFrame
        Item-table rows with their ``prop.*`` columns.

    Returns
    -------
    dict: property -> ndarray of shape (n_rows,) (empty when the table does not store it).
    """
    return {p: frame[f"prop.{p}"].to_numpy(float) if f"prop.{p}" in frame.columns
            else np.zeros(0) for p in PROPERTIES}
