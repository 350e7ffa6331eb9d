"""Decided by a hair: the share of items whose top-1 probability beats the runner-up by
less than :data:`THRESHOLD`, overall and per true class.

Such an item's class flips with the lightest noise: a class where many are this close
is one a camera or light change will hit first, even at the same accuracy. ``*_share``
values are better when lower. Counts are integers, so any partition of the stream merges
to the same answer; intervals are Wilson score intervals of the counts (exact for a
binomial share, and defined at 0 and n).

Added through the registry as the proof that a new check is its module, its report
partial, its schema fragment and its tests (see docs/design.md).
"""

from __future__ import annotations

import math

import numpy as np

from audit.checks._validation import check_predictions
from audit.core.check import Check, fragment, register
from audit.core.text import interval, pct, share
from audit.core.units import Formats
from audit.core.units import metric as _m

#: Top-1 minus top-2 probability under which an item counts as decided by a hair.
THRESHOLD = 0.1
#: Above this share the verdict flags it: one item in four flips with the lightest noise.
FLAG_SHARE = 0.25


def top_margin(y_prob: np.ndarray) -> np.ndarray:
    """Top-1 minus top-2 probability of each item, shape (n,), in [0, 1].

    Parameters
    ----------
    y_prob : ndarray of shape (n_items, n_classes)
        Predicted probabilities (rows sum to 1).
    """
    part = np.partition(np.asarray(y_prob, np.float64), -2, axis=1)
    return part[:, -1] - part[:, -2]


def wilson_interval(k: int, n: int, level: float = 0.95) -> list[float | None]:
    """Wilson score interval of the share ``k / n`` ([None, None] when n = 0).

    Parameters
    ----------
    k : int
        Items counted.
    n : int
        Items in all.
    level : float, default=0.95
    """
    if n == 0:
        return [None, None]
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + level / 2))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [max(0.0, centre - half), min(1.0, centre + half)]


class MarginCounts:
    """Per true class: items, and items with a top-1 margin under :data:`THRESHOLD`."""

    def __init__(self, n_classes: int) -> None:
        self.n = np.zeros(n_classes, np.int64)
        self.low = np.zeros(n_classes, np.int64)

    def add(self, y_true: np.ndarray, y_prob: np.ndarray) -> MarginCounts:
        """Count a batch: true classes (n,), probabilities (n, k)."""
        y_true, y_prob, _ = check_predictions(y_true, y_prob, len(self.n))
        k = len(self.n)
        self.n += np.bincount(y_true, minlength=k)
        self.low += np.bincount(y_true[top_margin(y_prob) < THRESHOLD], minlength=k)
        return self

    def merge(self, other: MarginCounts) -> MarginCounts:
        self.n += other.n
        self.low += other.low
        return self


def margin_report(counts: MarginCounts, classes: list[str]) -> dict:
    """The margin check from its counts.

    Returns
    -------
    dict with ``threshold``, ``n``, ``n_low``, ``share`` and its ``ci``, ``per_class``
    (class -> {n, n_low, share, ci}; share None for a class without items) and
    ``worst_class`` (highest share).

    Parameters
    ----------
    counts : MarginCounts
        Merged counts (validated when they were added).
    classes : list of str
    """
    per_class = {}
    for j, c in enumerate(classes):
        n, low = int(counts.n[j]), int(counts.low[j])
        per_class[c] = {"n": n, "n_low": low, "share": low / n if n else None,
                        "ci": wilson_interval(low, n)}
    n, low = int(counts.n.sum()), int(counts.low.sum())
    scored = {c: v["share"] for c, v in per_class.items() if v["share"] is not None}
    return {"threshold": THRESHOLD, "n": n, "n_low": low, "share": low / n if n else None,
            "ci": wilson_interval(low, n), "per_class": per_class,
            "worst_class": max(scored, key=lambda c: (scored[c], c)) if scored else None}


# -- the stream, the verdict, the terminal and the report ---------------------------
class _MarginStream:
    def __init__(self, plan) -> None:
        self.counts = MarginCounts(len(plan.classes))

    def add(self, b) -> None:
        self.counts.add(b.y, b.proba)

    def merge(self, other: _MarginStream) -> None:
        self.counts.merge(other.counts)


def _flags(results: dict) -> list[dict]:
    m = results["checks"].get("margin")
    if not m or m["share"] is None or m["share"] <= FLAG_SHARE:
        return []
    return [{"code": "thin_margins", "severity": "warn", "section": "margin",
             "message": f"{share(m['share'])} of the evaluation items are decided by a margin "
                        f"under {m['threshold']:g} between the top two classes: they flip with "
                        "the lightest noise"}]


def _findings(results: dict, add) -> None:
    m = results["checks"].get("margin")
    if not m or m["share"] is None:
        return
    worst = m["worst_class"]
    add(f"Decided by a hair: {share(m['share'])} of items have a top-1 margin under "
        f"{m['threshold']:g}" + (f"; most in {worst} ({share(m['per_class'][worst]['share'])})"
                                 if worst else "") + ".", "margin",
        "warn" if m["share"] > FLAG_SHARE else "good")


def _summary(results: dict) -> list[tuple[str, str]]:
    m = results["checks"].get("margin")
    return [(_FORMATS.label("margin.share"), _FORMATS.value("margin.share", m["share"]))] if m \
        else []


def _context(results: dict, asset) -> dict | None:
    m = results["checks"].get("margin")
    if not m:
        return None
    return {"threshold": f"{m['threshold']:g}", "share": pct(m["share"]),
            "ci": interval(m["ci"]), "n": m["n"], "n_low": m["n_low"],
            "rows": [{"cls": c, "n": v["n"], "n_low": v["n_low"], "share": pct(v["share"]),
                      "ci": interval(v["ci"])} for c, v in m["per_class"].items()]}


_MARGIN_METRICS = (
    _m("margin.share", "items decided by a hair (top-1 margin < 0.1)", direction="lower",
       compare=True),
    _m("margin.per_class.<class>.share", "items of <class> decided by a hair",
       direction="lower"),
    _m("margin.n_low", "items decided by a hair", "count", "lower"),
    _m("margin.n", "items (margin check)", "count", "none"),
    _m("margin.threshold", "margin threshold", "fraction", "none"),
    _m("margin.per_class.<class>.n", "items of <class> (margin check)", "count", "none"),
    _m("margin.per_class.<class>.n_low", "items of <class> decided by a hair", "count",
       "lower"),
)


_FORMATS = Formats(_MARGIN_METRICS)  # labels and units of this check's own numbers

register(Check(
    section="margin", title="Margins", order=35,
    schema=fragment(__file__, "margin"),
    metrics=_MARGIN_METRICS,
    extra={"text": {"margin.worst_class": "a class name"}},
    stream=_MarginStream,
    compute=lambda part, ctx: margin_report(part.counts, ctx.classes),
    flags=_flags, flag_rank=65, findings=_findings, summary=_summary,
    partial="margin.html.jinja2", context=_context,
    lead="An item whose two likeliest classes are nearly tied flips with the lightest dust "
         "or glare: these are the classes a changed camera or light hits first.",
))
