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

from audit.core.charts import chart
from audit.core.check import Check, fragment, register
from audit.core.text import flag, interval, num, pct, share
from audit.core.units import GROUP_SUMMARY_KEYS, Formats
from audit.core.units import metric as _m

MISSING = "(missing)"


#: Longest group key and label kept in results.json (longer values are cut, with a hash,
#: so two long values stay apart); the full value stays in the item table.
MAX_KEY_CHARS = 64
MAX_LABEL_CHARS = 200
#: Groups listed per column in results.json: every scored group up to this many (largest
#: first), then at most this many too-small ones; the rest are counted.
MAX_SCORED_LISTED = 100
MAX_SMALL_LISTED = 20


def _cut(text: str, limit: int) -> str:
    from audit.core.text import cut_text

    return cut_text(text, limit)


def group_key(value) -> str:
    """The key of a metadata value in results.json (dots would split a gate path).

    Parameters
    ----------
    value : object
        A metadata cell (None, NaN and "" are the missing group).
    """
    if value is None or (isinstance(value, float) and np.isnan(value)) or str(value) == "":
        return MISSING
    key = _cut(str(value), MAX_KEY_CHARS).replace(".", "_")
    return f"group_{key}" if key in GROUP_SUMMARY_KEYS else key


class GroupCounts:
    """Mergeable counts: one :class:`~audit.core.accumulators.Confusion` per column and group.

    A group's items are buffered (true class, prediction, key) until it has
    ``promote_at`` of them, and only then get a Confusion with its bootstrap
    (``n_resamples`` x k x k counts): a column with thousands of groups too small to
    score costs a few numbers per item, not a bootstrap per group. The weights are a
    function of each item's key, so when a group is promoted does not change its counts.
    """

    def __init__(self, columns: list[str], n_classes: int, n_resamples: int, seed: int,
                 promote_at: int = 0):
        self.columns = list(columns)
        self.n_classes, self.n_resamples, self.seed = n_classes, n_resamples, seed
        self.promote_at = int(promote_at)
        self.by: dict[str, dict] = {c: {} for c in self.columns}
        self.small: dict[str, dict[str, tuple[list, list, list]]] = {c: {} for c in self.columns}
        self.labels: dict[str, dict[str, str]] = {c: {} for c in self.columns}

    def _add_group(self, col: str, g: str, y: np.ndarray, p: np.ndarray, k: np.ndarray) -> None:
        from audit.core.accumulators import Confusion

        if g in self.by[col]:
            self.by[col][g].add(y, p, k)
            return
        buf = self.small[col].setdefault(g, ([], [], []))
        buf[0].extend(np.asarray(y).tolist())
        buf[1].extend(np.asarray(p).tolist())
        buf[2].extend(np.asarray(k, np.uint64).tolist())
        if len(buf[0]) >= self.promote_at:
            del self.small[col][g]
            self.by[col][g] = Confusion(self.n_classes, self.n_resamples, self.seed).add(
                np.array(buf[0], np.int64), np.array(buf[1], np.int64),
                np.array(buf[2], np.uint64))

    def add(self, meta: dict[str, list], y_true: np.ndarray, y_pred: np.ndarray,
            keys: np.ndarray) -> GroupCounts:
        """``meta[column]`` holds each item's value (n,)."""
        for col in self.columns:
            values = [group_key(v) for v in meta[col]]
            for v, raw in zip(values, meta[col]):
                if v not in self.labels[col]:
                    self.labels[col][v] = _cut(str(raw), MAX_LABEL_CHARS) \
                        if v != MISSING else MISSING
            values_arr = np.array(values, dtype=object)
            for g in sorted(set(values)):
                m = values_arr == g
                self._add_group(col, g, y_true[m], y_pred[m], keys[m])
        return self

    def merge(self, other: GroupCounts) -> GroupCounts:
        for col in self.columns:
            for g, acc in other.by[col].items():
                if g in self.by[col]:
                    self.by[col][g].merge(acc)
                    continue
                mine = self.small[col].pop(g, None)
                self.by[col][g] = acc
                if mine is not None:
                    acc.add(np.array(mine[0], np.int64), np.array(mine[1], np.int64),
                            np.array(mine[2], np.uint64))
            for g, (y, p, k) in other.small[col].items():
                self._add_group(col, g, np.array(y, np.int64), np.array(p, np.int64),
                                np.array(k, np.uint64))
            for g, raw in other.labels[col].items():
                self.labels[col].setdefault(g, raw)
        return self

    def counts_of(self, col: str) -> dict[str, np.ndarray]:
        """Every group's (k, k) confusion counts, promoted or buffered."""
        k = self.n_classes
        out = {g: acc.counts for g, acc in self.by[col].items()}
        for g, (y, p, _) in self.small[col].items():
            codes = np.array(y, np.int64) * k + np.array(p, np.int64)
            out[g] = np.bincount(codes, minlength=k * k).reshape(k, k)
        return out


def _ratio(lo: float, hi: float) -> float | None:
    return lo / hi if hi > 0 else None


def _group_record(confusion: np.ndarray, boot: np.ndarray | None, classes: list[str],
                  min_items: int, min_cell_items: int, level: float) -> dict:
    """One group's entry from its (k, k) counts and (B, k, k) bootstrap counts."""
    from audit.checks.performance import percentile_interval, rates_from_confusion

    n = int(confusion.sum())
    support = confusion.sum(axis=1)
    small = n < min_items
    rec = rates_from_confusion(confusion)["recall"]
    boot_rec = rates_from_confusion(boot)["recall"] if boot is not None else None
    per_class = {}
    for j, c in enumerate(classes):
        cell_small = small or support[j] < min_cell_items
        per_class[c] = {
            "n": int(support[j]), "too_small": bool(cell_small),
            "recall": None if cell_small else float(rec[j]),
            "recall_ci": (percentile_interval(boot_rec[:, j], level)
                          if boot_rec is not None and not cell_small else [None, None]),
        }
    accuracy = None if small else float(np.trace(confusion) / n)
    ci = [None, None]
    if not small and boot is not None:
        with np.errstate(invalid="ignore", divide="ignore"):
            boot_acc = np.trace(boot, axis1=1, axis2=2) / boot.sum(axis=(1, 2))
        ci = percentile_interval(boot_acc, level)
    present = [v for v in per_class.values() if v["n"] > 0]
    # Macro recall only when every class present is large enough to score.
    complete = present and all(v["recall"] is not None for v in present)
    return {"n": n, "too_small": small, "accuracy": accuracy, "accuracy_ci": ci,
            "macro_recall": float(np.mean([v["recall"] for v in present]))
            if complete else None, "per_class": per_class}


def _disparity_intervals(counts: GroupCounts, col: str, acc_by_group: dict,
                         recall_by_class: dict, worst_class: str | None, classes: list[str],
                         level: float) -> dict:
    """Bootstrap intervals of the accuracy difference / ratio across the scored groups
    and of the worst class's recall difference / ratio: every group's resample b uses
    the same Poisson weights of the same items, so the resamples are joint."""
    from audit.checks.performance import rates_from_confusion, spread_intervals

    none = {k: [None, None] for k in ("accuracy_difference_ci", "accuracy_ratio_ci",
                                      "recall_difference_ci", "recall_ratio_ci")}
    boots = {g: counts.by[col][g].boot for g in acc_by_group if g in counts.by[col]}
    if not counts.n_resamples or len(boots) < 2 or len(boots) != len(acc_by_group):
        return none
    groups = sorted(boots)
    with np.errstate(invalid="ignore", divide="ignore"):
        acc = np.stack([np.trace(boots[g], axis1=1, axis2=2) / boots[g].sum(axis=(1, 2))
                        for g in groups], axis=1)
    out = dict(zip(("accuracy_difference_ci", "accuracy_ratio_ci"),
                   spread_intervals(acc, level)))
    cells = sorted(recall_by_class.get(worst_class) or {}) if worst_class else []
    if len(cells) >= 2 and all(g in boots for g in cells):
        j = classes.index(worst_class)
        rec = np.stack([rates_from_confusion(boots[g])["recall"][:, j] for g in cells], axis=1)
        out.update(zip(("recall_difference_ci", "recall_ratio_ci"),
                       spread_intervals(rec, level)))
    else:
        out.update(recall_difference_ci=[None, None], recall_ratio_ci=[None, None])
    return out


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
    value as written in the manifest)}. At most :data:`MAX_SCORED_LISTED` scored and
    :data:`MAX_SMALL_LISTED` too-small groups are listed (largest first); the
    differences and the worst group are over every scored group, and ``n_too_small``
    and ``n_unlisted`` count the rest.
    """
    out: dict = {}
    for col in counts.columns:
        entry: dict = {}
        acc_by_group: dict[str, float] = {}
        recall_by_class: dict[str, dict[str, float]] = {c: {} for c in classes}
        cells = counts.counts_of(col)
        scored = sorted((g for g in cells if cells[g].sum() >= min_items),
                        key=lambda g: (-int(cells[g].sum()), g))
        small = sorted((g for g in cells if cells[g].sum() < min_items),
                       key=lambda g: (-int(cells[g].sum()), g))
        records = {}
        for g in sorted(scored + small[:MAX_SMALL_LISTED]):
            boot = counts.by[col][g].boot if g in counts.by[col] and counts.n_resamples \
                else None
            records[g] = record = _group_record(cells[g], boot, classes, min_items,
                                                min_cell_items, level)
            if record["accuracy"] is not None:
                acc_by_group[g] = record["accuracy"]
                for c, v in record["per_class"].items():
                    if v["recall"] is not None:
                        recall_by_class[c][g] = v["recall"]
        listed = set(scored[:MAX_SCORED_LISTED]) | set(small[:MAX_SMALL_LISTED])
        if acc_by_group:  # the worst group is always listed
            listed.add(min(acc_by_group, key=lambda g: (acc_by_group[g], g)))
        entry.update({g: records[g] for g in sorted(listed)})
        entry["n_groups"] = len(cells)
        entry["min_items"], entry["min_cell_items"] = int(min_items), int(min_cell_items)
        entry["too_small"] = sorted(small[:MAX_SMALL_LISTED])
        entry["n_too_small"] = len(small)
        entry["n_unlisted"] = len(cells) - len(listed)
        entry["labels"] = {g: v for g, v in sorted(counts.labels[col].items()) if g in listed}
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
        entry.update(_disparity_intervals(counts, col, acc_by_group, recall_by_class,
                                          entry["worst_recall_class"], classes, level))
        out[col] = entry
    return out


# -- the verdict, the terminal and the report ---------------------------------------
def _flags(results: dict) -> list[dict]:
    """Groups (sites, cameras) too small to score, and a worst group whose 95 % interval
    lies wholly below the best group's (chance alone rarely separates them)."""
    groups = results["checks"].get("groups")
    out = []
    for column, entry in (groups or {}).items():
        if entry["too_small"]:
            out.append(flag("groups_too_small", "groups",
                             f"{len(entry['too_small'])} {column} group(s) have fewer than "
                             f"{entry['min_items']} evaluation items and are not scored: "
                             f"{', '.join(entry['too_small'][:5])}", "info"))
        worst = entry.get("worst_group")
        scored = {g: v for g, v in entry.items() if isinstance(v, dict) and "accuracy" in v
                  and v["accuracy"] is not None}
        if worst and len(scored) >= 2:
            best = max(scored, key=lambda g: (scored[g]["accuracy"], g))
            lo_best, hi_worst = scored[best]["accuracy_ci"][0], scored[worst]["accuracy_ci"][1]
            if lo_best is not None and hi_worst is not None and hi_worst < lo_best:
                out.append(flag("group_gap", "groups",
                                 f"{column} {worst} is clearly worse: accuracy "
                                 f"{share(scored[worst]['accuracy'])} (95 % interval up to "
                                 f"{share(hi_worst)}) against {share(scored[best]['accuracy'])} "
                                 f"at {best} (interval from {share(lo_best)})"))
    return out


def _summary(results: dict) -> list[tuple[str, str]]:
    out = []
    for column, entry in (results["checks"].get("groups") or {}).items():
        worst = entry.get("worst_group")
        label = (entry.get("labels") or {}).get(worst, worst)
        acc, diff = (_FORMATS.value(f"groups.{column}.{k}", entry.get(k))
                     for k in ("worst_accuracy", "accuracy_difference"))
        out.append((f"groups by {column}",
                    f"{entry['n_groups']} groups ({entry.get('n_too_small', 0)} too small); "
                    f"worst {label} {acc}, accuracy difference {diff}"
                    if worst else f"{entry['n_groups']} groups, fewer than two large enough "
                                  "to score"))
    return out


def _ci_text(ci, fmt) -> str:
    """" (95 % interval a to b)", or "" when there is none."""
    if not ci or ci[0] is None:
        return ""
    return f" (95 % interval {fmt(ci[0])} to {fmt(ci[1])})"


def _context(results: dict, asset) -> list[dict] | None:
    """One block per metadata column of the group-fairness check."""
    groups = results["checks"].get("groups")
    if not groups:
        return None
    out = []
    for column, entry in (groups or {}).items():
        per_group = {g: v for g, v in entry.items() if g not in GROUP_SUMMARY_KEYS}
        labels = entry.get("labels") or {}
        rows = [{"group": labels.get(g, g), "n": v["n"], "accuracy": pct(v["accuracy"]),
                 "ci": interval(v["accuracy_ci"]), "macro_recall": pct(v["macro_recall"]),
                 "too_small": v["too_small"],
                 "small_cells": sum(c["too_small"] and c["n"] > 0
                                    for c in v["per_class"].values())}
                for g, v in per_group.items()]
        out.append({
            "column": column, "rows": rows, "min_items": entry["min_items"],
            "min_cell_items": entry["min_cell_items"],
            "summary": [("accuracy difference (max - min)",
                         pct(entry["accuracy_difference"]) + _ci_text(
                             entry.get("accuracy_difference_ci"), pct)),
                        ("accuracy ratio (min / max)",
                         num(entry["accuracy_ratio"]) + _ci_text(
                             entry.get("accuracy_ratio_ci"), num)),
                        ("worst group", f"{labels.get(entry['worst_group'], entry['worst_group'])}"
                                        f" ({pct(entry['worst_accuracy'])})"
                         if entry["worst_group"] else "n/a"),
                        ("largest per-class recall spread",
                         f"{entry['worst_recall_class']}: ratio {num(entry['recall_ratio'])}"
                         f"{_ci_text(entry.get('recall_ratio_ci'), num)}, difference "
                         f"{pct(entry['recall_difference'])}"
                         f"{_ci_text(entry.get('recall_difference_ci'), pct)}"
                         if entry["worst_recall_class"] else
                         "n/a (no class has two groups large enough)")],
            "chart": chart("metric_bars", per_group, "accuracy", f"Accuracy by {column}",
                                        ylabel="accuracy (%)", xlabel=column),
        })
    return out



# -- declaration (audit.core.registry) --------------------------------------------------
_GROUPS_METRICS = (
    _m("groups.<column>.<group>.accuracy", "accuracy of <column> <group>", compare=True),
    _m("groups.<column>.<group>.macro_recall", "macro recall of <column> <group>"),
    _m("groups.<column>.<group>.n", "items of <column> <group>", "count", "none"),
    _m("groups.<column>.<group>.per_class.<class>.recall",
       "recall of <class> at <column> <group>"),
    _m("groups.<column>.<group>.per_class.<class>.n", "items of <class> at <column> <group>",
       "count", "none"),
    _m("groups.<column>.accuracy_difference", "<column> accuracy difference (max - min)",
       direction="lower", compare=True, interval=True),
    _m("groups.<column>.accuracy_ratio", "<column> accuracy ratio (min / max)", "ratio",
       compare=True, interval=True),
    _m("groups.<column>.worst_accuracy", "worst <column> accuracy", compare=True),
    _m("groups.<column>.recall_ratio", "<column> worst recall ratio (min / max)", "ratio",
       compare=True, interval=True),
    _m("groups.<column>.recall_difference", "<column> largest recall difference",
       direction="lower", interval=True),
    _m("groups.<column>.n_groups", "<column> groups", "count", "none"),
)


class _GroupStream:
    """Per metadata column and group, the labelled items' confusion counts."""

    def __init__(self, plan) -> None:
        self.counts = GroupCounts(plan.group_columns, len(plan.classes), plan.n_resamples,
                                  plan.seed, promote_at=plan.min_group_items)

    def add(self, b) -> None:
        self.counts.add({c: b.meta(c) for c in self.counts.columns}, b.y, b.pred, b.keys)

    def merge(self, other: _GroupStream) -> None:
        self.counts.merge(other.counts)


def _groups(part, ctx) -> dict | None:
    if part is None:
        return None
    fair = ctx.config.fairness
    return groups_report(part.counts, ctx.classes, min_items=int(fair.min_group_items),
                         min_cell_items=int(fair.min_cell_items))


def _missing(space: dict, path: str) -> str:
    """Why a group metric has no value (for a skipped gate rule)."""
    groups = space["groups"]
    parts = path.split(".")
    col = groups.get(parts[1]) if len(parts) > 1 else None
    if col is None:
        return f"{parts[1]} is not among the audited group columns ([fairness] groups)"
    if len(parts) > 3 and parts[2] in col.get("too_small", []):
        return (f"{parts[1]} {parts[2]} has fewer than {col['min_items']} evaluation items "
                "(too small to score)")
    if len(parts) > 4 and parts[3] == "per_class":
        return (f"{parts[4]} at {parts[1]} {parts[2]} has fewer than {col['min_cell_items']} "
                "items (too small to score)")
    if parts[-1] in ("accuracy_difference", "accuracy_ratio", "recall_ratio",
                     "recall_difference"):
        return f"fewer than two {parts[1]} groups large enough to compare"
    return "undefined in this audit"

_FORMATS = Formats(_GROUPS_METRICS)  # labels and units of this check's own numbers

register(Check(
    section="groups", title="Groups", order=50,
    requirements={"iso-24027": "both"},
    missing=_missing,
    schema=fragment(__file__, "groups"),
    absent="no [fairness] groups were set (or the data has no metadata columns)",
    metrics=_GROUPS_METRICS,
    flags=_flags, flag_rank=30, summary=_summary, hidden_when_absent=True,
    partial="groups.html.jinja2",
    context=_context,
    stream=lambda plan: _GroupStream(plan) if plan.group_columns else None,
    compute=_groups,
    extra={"text": {"groups.<column>.worst_group": "a group name",
                    "groups.<column>.worst_recall_class": "a class name"}},
))
