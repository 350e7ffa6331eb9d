"""Mergeable accumulators: every aggregate of an audit as ``add`` / ``merge`` / ``result``.

An audit streams items in bounded batches; each accumulator keeps only counts
(integers, so merging is exact and order does not matter) and turns them into
floating-point metrics in ``result()``. Two accumulators fed disjoint parts of a
stream and merged equal one fed the whole stream, whatever the batch size or
the order of the parts: that is what lets the same checks run on one machine
or on Apache Beam (a ``CombineFn`` calls ``add``/``merge``/``result``).

Two devices make that possible:

- **Poisson bootstrap** (Hanley & MacGibbon, 2006; used by TFMA): instead of
  resampling indices, each item gets an integer weight per resample drawn from
  Poisson(1), a pure function of (seed, item key, resample). The weight of an
  item never depends on which other items are in its batch.
- **Fixed point**: sums of probabilities (mean confidence, Brier, NLL) are kept
  as integers in units of 2**-32, so float rounding cannot depend on the order.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np

#: Fixed-point scale of probability sums (2**-32 units; exact to ~2e-10 per item).
FIXED = 2**32
_MASK = np.uint64(0xFFFFFFFFFFFFFFFF)


def item_keys(ids: Sequence[str]) -> np.ndarray:
    """Stable 64-bit key of each item id (blake2b), shape (n,), uint64."""
    return np.array([int.from_bytes(hashlib.blake2b(str(i).encode("utf-8"),
                                                    digest_size=8).digest(), "little")
                     for i in ids], dtype=np.uint64)


def content_keys(sha256: Sequence[str], ids: Sequence[str]) -> np.ndarray:
    """Item keys from what an item *is*, not how it was listed: the sha256 of its file's
    bytes (the id only where no hash is known). A folder and a manifest of the same files,
    with relative or absolute paths, so draw the same corruption noise, bootstrap weights
    and calibration split."""
    return item_keys([h or i for h, i in zip(sha256, ids)])


def splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser, element-wise on uint64 (a good 64-bit mixer)."""
    with np.errstate(over="ignore"):
        z = (np.asarray(x, np.uint64) + np.uint64(0x9E3779B97F4A7C15)) & _MASK
        z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK
        z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK
        return z ^ (z >> np.uint64(31))


def mix(keys: np.ndarray, *salt: int) -> np.ndarray:
    """keys mixed with integer salts (seed, stream, ...), uint64 of the same shape."""
    out = np.asarray(keys, np.uint64)
    for s in salt:
        out = splitmix64(out ^ splitmix64(np.uint64(s & 0xFFFFFFFFFFFFFFFF)))
    return out


def _poisson1_cdf(max_k: int = 24) -> np.ndarray:
    from math import exp, factorial

    return np.cumsum([exp(-1) / factorial(k) for k in range(max_k)])


_POISSON1_CDF = _poisson1_cdf()


def poisson_weights(keys: np.ndarray, seed: int, n_resamples: int) -> np.ndarray:
    """Bootstrap weights of each item in each resample, shape (n, n_resamples), int64.

    Poisson(1) draws by inverse CDF of a uniform that is a hash of
    (seed, item key, resample index): the same item gets the same weights in
    any batch, part or order.
    """
    keys = np.asarray(keys, np.uint64)
    if not n_resamples or not len(keys):
        return np.zeros((len(keys), int(n_resamples)), np.int64)
    per_resample = mix(np.arange(n_resamples, dtype=np.uint64), seed, 0x5EED)
    h = splitmix64(keys[:, None] ^ per_resample[None, :])
    u = (h >> np.uint64(11)).astype(np.float64) * 2.0**-53
    return np.searchsorted(_POISSON1_CDF, u, side="right").astype(np.int64)


def to_fixed(x: np.ndarray) -> np.ndarray:
    """Probabilities (or other small non-negative floats) to int64 fixed point."""
    return np.rint(np.asarray(x, np.float64) * FIXED).astype(np.int64)


class Confusion:
    """Confusion counts, top-2 hits and Poisson-bootstrap confusion counts.

    ``counts[i, j]`` counts items of true class ``i`` predicted as ``j``;
    ``boot[b]`` the same with resample ``b``'s weights.
    """

    def __init__(self, n_classes: int, n_resamples: int = 0, seed: int = 0):
        k = self.n_classes = int(n_classes)
        self.n_resamples, self.seed = int(n_resamples), int(seed)
        self.counts = np.zeros((k, k), np.int64)
        self.boot = np.zeros((self.n_resamples, k, k), np.int64)
        self.top2 = 0

    def add(self, y_true: np.ndarray, y_pred: np.ndarray, keys: np.ndarray,
            top2_hit: np.ndarray | None = None) -> Confusion:
        """Count a batch: true and predicted class indices (n,), item keys (n,)."""
        k = self.n_classes
        codes = np.asarray(y_true, np.int64) * k + np.asarray(y_pred, np.int64)
        self.counts += np.bincount(codes, minlength=k * k).reshape(k, k)
        if top2_hit is not None:
            self.top2 += int(np.sum(top2_hit))
        if self.n_resamples and len(codes):
            w = poisson_weights(keys, self.seed, self.n_resamples)
            flat = (np.arange(self.n_resamples)[None, :] * k * k + codes[:, None]).ravel()
            self.boot += np.bincount(flat, weights=w.ravel(), minlength=self.n_resamples * k * k
                                     ).astype(np.int64).reshape(self.n_resamples, k, k)
        return self

    def merge(self, other: Confusion) -> Confusion:
        self.counts += other.counts
        self.boot += other.boot
        self.top2 += other.top2
        return self

    @property
    def n(self) -> int:
        return int(self.counts.sum())


class Reliability:
    """Binned top-label confidence, classwise probability bins, Brier and NLL sums.

    Equal-width confidence bins as :func:`audit.core.stats.confidence_bin`.
    """

    def __init__(self, n_classes: int, n_bins: int):
        k, b = int(n_classes), int(n_bins)
        self.n_classes, self.n_bins = k, b
        self.count = np.zeros(b, np.int64)
        self.conf = np.zeros(b, np.int64)  # fixed point
        self.hit = np.zeros(b, np.int64)
        self.class_count = np.zeros((k, b), np.int64)
        self.class_p = np.zeros((k, b), np.int64)  # fixed point
        self.class_hit = np.zeros((k, b), np.int64)
        self.brier = 0  # fixed point
        self.nll = 0  # fixed point
        self.n = 0

    def add(self, y_true: np.ndarray, y_prob: np.ndarray) -> Reliability:
        from audit.core.stats import confidence_bin

        y_true = np.asarray(y_true, np.int64)
        y_prob = np.asarray(y_prob, np.float64)
        if not len(y_true):
            return self
        b, k = self.n_bins, self.n_classes
        conf = y_prob.max(axis=1)
        correct = y_prob.argmax(axis=1) == y_true
        which = confidence_bin(conf, b)
        self.count += np.bincount(which, minlength=b)
        self.conf += _fixed_bincount(which, conf, b)
        self.hit += np.bincount(which, correct, minlength=b).astype(np.int64)
        onehot = np.eye(k)[y_true]
        for j in range(k):
            w = confidence_bin(y_prob[:, j], b)
            self.class_count[j] += np.bincount(w, minlength=b)
            self.class_p[j] += _fixed_bincount(w, y_prob[:, j], b)
            self.class_hit[j] += np.bincount(w, onehot[:, j], minlength=b).astype(np.int64)
        self.brier += int(to_fixed(np.sum((y_prob - onehot) ** 2, axis=1)).sum())
        p_true = np.clip(y_prob[np.arange(len(y_true)), y_true], 1e-12, 1.0)
        self.nll += int(to_fixed(-np.log(p_true)).sum())
        self.n += len(y_true)
        return self

    def merge(self, other: Reliability) -> Reliability:
        for name in ("count", "conf", "hit", "class_count", "class_p", "class_hit"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.brier += other.brier
        self.nll += other.nll
        self.n += other.n
        return self


def _fixed_bincount(which: np.ndarray, values: np.ndarray, n_bins: int) -> np.ndarray:
    """Per-bin sums of ``values`` in fixed point, summed as integers."""
    out = np.zeros(n_bins, np.int64)
    np.add.at(out, which, to_fixed(values))
    return out


class ConfidenceHistogram:
    """Items and errors per fine confidence bin (risk-coverage), and at a threshold."""

    def __init__(self, n_bins: int = 1000, threshold: float | None = None):
        self.n_bins = int(n_bins)
        self.threshold = threshold
        self.count = np.zeros(self.n_bins, np.int64)
        self.wrong = np.zeros(self.n_bins, np.int64)
        self.kept = 0
        self.kept_correct = 0

    def add(self, confidence: np.ndarray, correct: np.ndarray) -> ConfidenceHistogram:
        from audit.core.stats import confidence_bin

        confidence = np.asarray(confidence, np.float64)
        correct = np.asarray(correct, bool)
        which = confidence_bin(confidence, self.n_bins)
        self.count += np.bincount(which, minlength=self.n_bins)
        self.wrong += np.bincount(which, ~correct, minlength=self.n_bins).astype(np.int64)
        if self.threshold is not None:
            keep = confidence >= self.threshold
            self.kept += int(keep.sum())
            self.kept_correct += int((keep & correct).sum())
        return self

    def merge(self, other: ConfidenceHistogram) -> ConfidenceHistogram:
        self.count += other.count
        self.wrong += other.wrong
        self.kept += other.kept
        self.kept_correct += other.kept_correct
        return self


class Histogram:
    """Counts (and hits) per bin of fixed edges: values outside go to the end bins."""

    def __init__(self, edges: np.ndarray):
        self.edges = np.asarray(edges, np.float64)
        n = len(self.edges) - 1
        self.count = np.zeros(n, np.int64)
        self.hit = np.zeros(n, np.int64)

    def bins(self, values: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self.edges, values, side="right") - 1, 0,
                       len(self.edges) - 2)

    def add(self, values: np.ndarray, hit: np.ndarray) -> Histogram:
        which = self.bins(np.asarray(values, np.float64))
        n = len(self.count)
        self.count += np.bincount(which, minlength=n)
        self.hit += np.bincount(which, np.asarray(hit, bool), minlength=n).astype(np.int64)
        return self

    def merge(self, other: Histogram) -> Histogram:
        self.count += other.count
        self.hit += other.hit
        return self


class ScoreCounts:
    """Exact counts of scores quantised to ``1 / scale`` (a sparse histogram)."""

    def __init__(self, scale: float):
        self.scale = float(scale)
        self.counts: dict[int, int] = {}

    def add(self, scores: np.ndarray) -> ScoreCounts:
        q = np.rint(np.asarray(scores, np.float64) * self.scale).astype(np.int64)
        values, counts = np.unique(q, return_counts=True)
        for v, c in zip(values.tolist(), counts.tolist()):
            self.counts[v] = self.counts.get(v, 0) + c
        return self

    def merge(self, other: ScoreCounts) -> ScoreCounts:
        for v, c in other.counts.items():
            self.counts[v] = self.counts.get(v, 0) + c
        return self

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(sorted score values, their counts)."""
        keys = sorted(self.counts)
        return (np.array(keys, np.float64) / self.scale,
                np.array([self.counts[k] for k in keys], np.int64))

    @property
    def n(self) -> int:
        return sum(self.counts.values())


class TopK:
    """The ``k`` items with the largest score (ties: smaller id first), with a payload."""

    def __init__(self, k: int):
        self.k = int(k)
        self.items: list[tuple[float, str, object]] = []

    def add(self, scores: Sequence[float], ids: Sequence[str], payloads: Sequence) -> TopK:
        self.items.extend(zip((float(s) for s in scores), ids, payloads))
        self._trim()
        return self

    def would_keep(self, score: float, item_id: str) -> bool:
        """Whether an item would enter the top k now (so its payload is worth making)."""
        if len(self.items) < self.k:
            return True
        last = self.items[-1]
        return (-float(score), item_id) < (-last[0], last[1])

    def merge(self, other: TopK) -> TopK:
        self.items.extend(other.items)
        self._trim()
        return self

    def _trim(self) -> None:
        self.items = sorted(self.items, key=lambda t: (-t[0], t[1]))[: self.k]
