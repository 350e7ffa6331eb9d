"""Fairness across item groups: sites, cameras, robots, lighting (metadata columns).

Fairness across material classes asks whether the model fails one class; an
operator's first question is whether it fails at one site or with one camera.
For each metadata column named in ``[fairness] groups`` this check gives, per
group, accuracy, macro recall and per-class recall with Poisson-bootstrap
intervals; across groups the difference (max - min, lower is better) and ratio
(min / max, 1 is parity) of accuracy and of each class's recall, and the worst
group. A group or a class x group cell with fewer items than the minimum is
reported as too small (its metrics are null), never as 0 or 1.
"""

from __future__ import annotations

import numpy as np

#: Keys of a column's entry; a group may not be called one of these.
SUMMARY_KEYS = ("n_groups", "min_items", "min_cell_items", "accuracy_difference",
                "accuracy_ratio", "worst_group", "worst_accuracy", "recall_ratio",
                "recall_difference", "worst_recall_class", "too_small", "labels")
MISSING = "(missing)"


def group_key(value) -> str:
    """The key of a metadata value in results.json (dots would split a gate path)."""
    if value is None or (isinstance(value, float) and np.isnan(value)) or str(value) == "":
        return MISSING
    key = str(value).replace(".", "_")
    return f"group_{key}" if key in SUMMARY_KEYS else key


class GroupCounts:
    """Mergeable counts: one :class:`~audit.accumulators.Confusion` per column and group."""

    def __init__(self, columns: list[str], n_classes: int, n_resamples: int, seed: int):
        self.columns = list(columns)
        self.n_classes, self.n_resamples, self.seed = n_classes, n_resamples, seed
        self.by: dict[str, dict] = {c: {} for c in self.columns}
        self.labels: dict[str, dict[str, str]] = {c: {} for c in self.columns}

    def add(self, meta: dict[str, list], y_true: np.ndarray, y_pred: np.ndarray,
            keys: np.ndarray) -> GroupCounts:
        """``meta[column]`` holds each item's value (n,)."""
        from audit.accumulators import Confusion

        for col in self.columns:
            values = [group_key(v) for v in meta[col]]
            for v, raw in zip(values, meta[col]):
                self.labels[col].setdefault(v, str(raw) if v != MISSING else MISSING)
            values_arr = np.array(values, dtype=object)
            for g in sorted(set(values)):
                m = values_arr == g
                acc = self.by[col].setdefault(
                    g, Confusion(self.n_classes, self.n_resamples, self.seed))
                acc.add(y_true[m], y_pred[m], keys[m])
        return self

    def merge(self, other: GroupCounts) -> GroupCounts:
        for col in self.columns:
            for g, acc in other.by[col].items():
                if g in self.by[col]:
                    self.by[col][g].merge(acc)
                else:
                    self.by[col][g] = acc
            for g, raw in other.labels[col].items():
                self.labels[col].setdefault(g, raw)
        return self


def _ratio(lo: float, hi: float) -> float | None:
    return lo / hi if hi > 0 else None


def groups_report(counts: GroupCounts, classes: list[str], *, min_items: int = 30,
                  min_cell_items: int = 10, level: float = 0.95) -> dict:
    """The group-fairness check.

    Parameters
    ----------
    counts : GroupCounts
    classes : list of str
    min_items : int
        Groups with fewer evaluation items are too small to score.
    min_cell_items : int
        Class x group cells with fewer items of that class are too small.
    level : float
        Interval level.

    Returns
    -------
    dict of column -> {group -> {n, accuracy, accuracy_ci, macro_recall,
    per_class: {class -> {n, recall, recall_ci, too_small}}, too_small}, plus
    ``accuracy_difference``, ``accuracy_ratio``, ``worst_group``,
    ``worst_accuracy``, ``recall_ratio`` and ``recall_difference`` (of the class
    whose recall varies most across groups, named in ``worst_recall_class``),
    ``n_groups``, ``too_small`` (groups not scored) and ``labels`` (group key ->
    value as written in the manifest)}.
    """
    from audit.checks.performance import percentile_interval, rates_from_confusion

    out: dict = {}
    for col in counts.columns:
        entry: dict = {}
        acc_by_group: dict[str, float] = {}
        recall_by_class: dict[str, dict[str, float]] = {c: {} for c in classes}
        for g in sorted(counts.by[col]):
            acc = counts.by[col][g]
            n = acc.n
            support = acc.counts.sum(axis=1)
            small = n < min_items
            rec = rates_from_confusion(acc.counts)["recall"]
            boot_rec = rates_from_confusion(acc.boot)["recall"] if acc.n_resamples else None
            per_class = {}
            for j, c in enumerate(classes):
                cell_small = small or support[j] < min_cell_items
                per_class[c] = {
                    "n": int(support[j]), "too_small": bool(cell_small),
                    "recall": None if cell_small else float(rec[j]),
                    "recall_ci": (percentile_interval(boot_rec[:, j], level)
                                  if boot_rec is not None and not cell_small else [None, None]),
                }
                if not cell_small:
                    recall_by_class[c][g] = float(rec[j])
            accuracy = None if small else float(np.trace(acc.counts) / n)
            ci = [None, None]
            if not small and acc.n_resamples:
                with np.errstate(invalid="ignore", divide="ignore"):
                    boot_acc = np.trace(acc.boot, axis1=1, axis2=2) / acc.boot.sum(axis=(1, 2))
                ci = percentile_interval(boot_acc, level)
            present = [v for v in per_class.values() if v["n"] > 0]
            # Macro recall only when every class present is large enough to score.
            complete = present and all(v["recall"] is not None for v in present)
            entry[g] = {"n": n, "too_small": small, "accuracy": accuracy, "accuracy_ci": ci,
                        "macro_recall": float(np.mean([v["recall"] for v in present]))
                        if complete else None, "per_class": per_class}
            if accuracy is not None:
                acc_by_group[g] = accuracy
        entry["n_groups"] = len(counts.by[col])
        entry["min_items"], entry["min_cell_items"] = int(min_items), int(min_cell_items)
        entry["too_small"] = sorted(g for g in counts.by[col] if g not in acc_by_group)
        entry["labels"] = dict(sorted(counts.labels[col].items()))
        if len(acc_by_group) >= 2:
            lo, hi = min(acc_by_group.values()), max(acc_by_group.values())
            worst = min(acc_by_group, key=lambda g: (acc_by_group[g], g))
            entry.update(accuracy_difference=hi - lo, accuracy_ratio=_ratio(lo, hi),
                         worst_group=worst, worst_accuracy=lo)
        else:
            entry.update(accuracy_difference=None, accuracy_ratio=None,
                         worst_group=next(iter(acc_by_group), None),
                         worst_accuracy=next(iter(acc_by_group.values()), None))
        spread = {c: (min(v.values()), max(v.values())) for c, v in recall_by_class.items()
                  if len(v) >= 2}
        if spread:
            worst_c = min(spread, key=lambda c: (_ratio(*spread[c]) if spread[c][1] > 0
                                                 else 0.0, c))
            lo, hi = spread[worst_c]
            entry.update(recall_ratio=_ratio(lo, hi), recall_difference=hi - lo,
                         worst_recall_class=worst_c)
        else:
            entry.update(recall_ratio=None, recall_difference=None, worst_recall_class=None)
        out[col] = entry
    return out
