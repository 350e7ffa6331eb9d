"""Label quality: identical files under different labels, and labels that confident
learning says are likely wrong.

A label error changes every number downstream, so two kinds are looked for:

- **label conflicts**: byte-identical files (same sha256) that carry different labels. One
  of the labels is certainly wrong; which one is not known, so by default every copy is
  left out of every metric (``[data] label_conflicts = "exclude"``; ``"flag"`` keeps them)
  and the verdict says so.
- **likely label issues**, by confident learning (Northcutt, Jiang and Chuang, 2021,
  "Confident Learning: Estimating Uncertainty in Dataset Labels", JAIR 70): from the
  out-of-sample predicted probabilities of the labelled evaluation items, the per-class
  thresholds ``t_j`` (the mean probability of class j over items labelled j), the
  confident joint ``C[i, j]`` (items labelled i whose probability of j reaches ``t_j``,
  the largest overall when several do; each diagonal at least 1), calibrated to the
  label counts, and *prune by noise rate*: for each pair i != j, the ``n * Q[i, j]``
  items labelled i with the largest margin ``p_j - p_i`` (rounded so that each row keeps
  its label count). Items the model predicts as their given label are never listed. It
  is cleanlab's rule, tolerances and rounding included (``cleanlab.filter.
  find_label_issues`` with its defaults; tests/test_labels.py compares the lists). The
  per-class noise rate is the calibrated joint's off-diagonal share of the row. These are
  *likely* issues, to review: they are listed, ranked by the probability the model gives
  the given label (lowest first), and never excluded.

The thresholds are sums and counts (:class:`ThresholdCounts`), so they merge over any
partition of the stream; the joint and the ranking read the item table's ``proba``.
"""

from __future__ import annotations

import numpy as np

from audit.checks._validation import check_predictions, shares_params
from audit.core.check import Check, fragment, register
from audit.core.text import flag, share
from audit.core.units import Formats
from audit.core.units import metric as _m

#: Listed in results.json per kind (all are counted).
MAX_LISTED = 50
#: The method, as results.json and the report name it.
METHOD = ("confident learning (Northcutt et al. 2021): per-class thresholds, calibrated "
          "confident joint, prune by noise rate")


def label_conflicts(sha256: list[str], labels: np.ndarray, paths: list[str],
                    classes: list[str], max_listed: int = MAX_LISTED) -> dict:
    """Groups of byte-identical files that carry different labels.

    Parameters
    ----------
    sha256, paths : list of str, length n
        Content hash and id of each item ("" where no hash is known: never grouped).
    labels : ndarray of shape (n,)
        Class index of each item; negative for unlabelled items (never in a conflict).
    classes : list of str
    max_listed : int
        Groups listed (all are counted).

    Returns
    -------
    dict with ``n_groups``, ``n_items`` (items in a conflicting group), ``groups``
    (listed: ``sha256`` and ``items`` of ``path`` and ``label``), ``truncated`` and
    ``exclude`` (indices of every item of a conflicting group, ascending).
    """
    labels = np.asarray(labels, np.int64)
    if not (len(sha256) == len(paths) == len(labels)):
        raise ValueError("sha256, labels and paths must have the same length")
    import pandas as pd

    # Items grouped by content in arrays (no Python object per item: a manifest of a
    # million rows is grouped in about a second, in tens of MB); only the groups whose
    # labels differ become lists.
    code = pd.factorize(pd.Series(sha256, dtype=object))[0]
    hashed = np.array([bool(h) for h in sha256], bool)
    candidates = np.flatnonzero((labels >= 0) & hashed)
    groups = []
    if len(candidates):
        order = candidates[np.lexsort((candidates, code[candidates]))]
        starts = np.flatnonzero(np.r_[True, np.diff(code[order]) != 0])
        ends = np.r_[starts[1:], len(order)]
        differ = np.minimum.reduceat(labels[order], starts) != \
            np.maximum.reduceat(labels[order], starts)
        groups = sorted((sorted(order[a:b].tolist(), key=lambda k: paths[k])
                         for a, b in zip(starts[differ], ends[differ])),
                        key=lambda ix: paths[ix[0]])
    exclude = sorted(k for ix in groups for k in ix)
    return {"n_groups": len(groups), "n_items": len(exclude),
            "groups": [{"sha256": sha256[ix[0]],
                        "items": [{"path": paths[k], "label": classes[int(labels[k])]}
                                  for k in ix]} for ix in groups[:max_listed]],
            "truncated": len(groups) > max_listed, "exclude": exclude}


#: Fixed-point scale of the summed probabilities: each is rounded to 2**-48 and the sums
#: are exact integers, so any partition of the stream, merged in any order, gives the
#: same thresholds to the last bit (a float sum depends on its order).
_FIXED = 2 ** 48
_CHUNK = 2 ** 14  # rows summed in int64 at once: 2**14 * 2**48 < 2**63


class ThresholdCounts:
    """Mergeable sums for confident learning's per-class thresholds: for each given class
    i, the number of items labelled i and the sum of their probability vectors (exact,
    in fixed point)."""

    def __init__(self, n_classes: int):
        self.counts = np.zeros(n_classes, np.int64)
        self.sums = np.zeros((n_classes, n_classes), dtype=object)  # Python ints
        self.sums[...] = 0

    def add(self, y_true: np.ndarray, y_prob: np.ndarray) -> ThresholdCounts:
        """Labelled items of one batch: classes (n,) and probabilities (n, k)."""
        y = np.asarray(y_true, np.int64)
        self.counts += np.bincount(y, minlength=len(self.counts))
        fixed = np.rint(np.asarray(y_prob, np.float64) * _FIXED).astype(np.int64)
        for start in range(0, len(y), _CHUNK):  # an int64 sum of a chunk cannot overflow
            batch = np.zeros(self.sums.shape, np.int64)
            np.add.at(batch, y[start:start + _CHUNK], fixed[start:start + _CHUNK])
            self.sums += batch.astype(object)
        return self

    def merge(self, other: ThresholdCounts) -> ThresholdCounts:
        self.counts += other.counts
        self.sums += other.sums
        return self

    def thresholds(self) -> np.ndarray:
        """``t_j`` = mean probability of class j over items labelled j, shape (k,);
        NaN for a class with no labelled item."""
        return np.array([int(self.sums[j, j]) / _FIXED / int(n) if n else np.nan
                         for j, n in enumerate(self.counts)], np.float64)


#: cleanlab's float tolerance (``FLOATING_POINT_COMPARISON``): a probability within it of
#: a threshold reaches it, and the given label wins a tie for the prediction.
_TOLERANCE = 1e-6
#: Thresholds below this are raised to it (cleanlab's ``CONFIDENT_THRESHOLDS_LOWER_BOUND``).
_THRESHOLD_FLOOR = 2 * _TOLERANCE
#: The threshold of a class no item is labelled with: never reached.
_NEVER = 2.0


@shares_params("y_true", "y_prob")
def confident_joint(y_true, y_prob, thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The confident joint and each item's confident class, by cleanlab's rule
    (``cleanlab.count.compute_confident_joint``, which the tests compare with).

    Parameters
    ----------
    thresholds : ndarray of shape (n_classes,)
        Per-class thresholds (:meth:`ThresholdCounts.thresholds`); NaN never reached.

    Returns
    -------
    joint : ndarray of int64, shape (n_classes, n_classes)
        ``joint[i, j]``: items labelled i counted as truly j; each diagonal entry at
        least 1 (every class keeps one correctly labelled item).
    y_star : ndarray of int64, shape (n_items,)
        The confident class: the one reaching ``t_j - 1e-6`` when one does, the class of
        largest probability when several do; -1 when none does (not counted).

    Validated by :func:`audit.checks._validation.check_predictions`.
    """
    y_true, y_prob, _ = check_predictions(y_true, y_prob)
    t = np.where(np.isnan(thresholds), _NEVER, np.asarray(thresholds, np.float64))
    above = y_prob >= np.maximum(t, _THRESHOLD_FLOOR)[None, :] - _TOLERANCE
    n_above = above.sum(axis=1)
    y_star = np.where(n_above > 1, y_prob.argmax(axis=1), above.argmax(axis=1))
    y_star = np.where(n_above > 0, y_star, -1)
    k = y_prob.shape[1]
    joint = np.zeros((k, k), np.int64)
    counted = y_star >= 0
    np.add.at(joint, (y_true[counted], y_star[counted]), 1)
    np.fill_diagonal(joint, np.maximum(joint.diagonal(), 1))
    return joint, y_star


def calibrate_joint(joint: np.ndarray, label_counts: np.ndarray) -> np.ndarray:
    """The confident joint with each row rescaled to the number of items with that
    label, then the whole to the number of items, shape (k, k), float (the paper's Eq. 3,
    before normalising to Q).

    Parameters
    ----------
    joint : ndarray of shape (n_classes, n_classes)
    label_counts : ndarray of shape (n_classes,)
        Items per given label.
    """
    # In cleanlab's order of operations and memory layout (its joint is a transposed
    # confusion matrix, Fortran-ordered): np.sum adds in memory order, and the last bit
    # of the total decides ties in the rounding that follows.
    joint = np.asfortranarray(joint)
    counts = np.asarray(label_counts)
    out = (joint.T / np.clip(joint.sum(axis=1), 1e-16, None) * counts).T
    return out / np.clip(np.sum(out), 1e-16, None) * counts.sum()


def round_rows(matrix: np.ndarray) -> np.ndarray:
    """Each row rounded to integers that keep the row's (rounded) total, as cleanlab's
    ``round_preserving_sum`` does: round half to even, then move the entries whose
    rounding was furthest from their value one step towards the total.

    Parameters
    ----------
    matrix : ndarray of shape (k, k)
        Non-negative.
    """
    matrix = np.asarray(matrix, np.float64)
    out = np.empty(matrix.shape, np.int64)
    for r, row in enumerate(matrix):
        ints = row.round()
        total = np.round(row.sum())
        while abs(ints.sum().round() - total) > _TOLERANCE:
            diff = np.round(total - ints.sum().round())
            step = -1 if diff < 0 else 1
            changes = min(int(abs(diff)), len(row))
            # argsort's own order among equal fractional parts: the reference's.
            ints[np.argsort(row - ints)[::-step][:changes]] += step
        out[r] = ints.astype(np.int64)
    return out


def keep_one_per_class(prune: np.ndarray) -> np.ndarray:
    """Prune counts that leave each class at least one item it is truly of, as cleanlab's
    ``_keep_at_least_n_per_class`` (n = 1) makes them: a class whose own count rounded to 0
    gets 1, taken evenly from the other non-zero counts of items truly of it, which are
    then cut to integers.

    Parameters
    ----------
    prune : ndarray of int, shape (k, k)
        ``prune[i, j]``: items labelled i to flag as truly j (the rounded calibrated joint).
    """
    cols = np.asarray(prune, np.float64).T  # cleanlab's prune_count_matrix: [true, given]
    diag = cols.diagonal().copy()
    raised = np.maximum(diag, 1)
    spread = np.maximum(np.count_nonzero(cols, axis=0) - 1.0, 1.0)
    out = cols - (raised - diag) / spread
    out[out < 0] = 0
    np.fill_diagonal(out, raised)
    return out.astype(np.int64).T


@shares_params("y_true", "y_prob")
def find_label_issues(y_true, y_prob, thresholds: np.ndarray | None = None,
                      keys: np.ndarray | None = None) -> dict:
    """Likely label issues by confident learning, prune by noise rate: the list
    ``cleanlab.filter.find_label_issues`` (defaults) returns for the same probabilities,
    items in the same order.

    Parameters
    ----------
    thresholds : ndarray of shape (n_classes,), optional
        Per-class thresholds from the stream's :class:`ThresholdCounts`; computed from
        ``y_true`` and ``y_prob`` when not given (the same numbers).
    keys : ndarray of shape (n_items,), optional
        A stable order among flagged items of equal probability of their label (item
        keys) in ``ranked``; row order otherwise.

    Returns
    -------
    dict with ``mask`` (bool, (n_items,)), ``ranked`` (indices of the flagged items by
    the probability of their given label, lowest first), ``suggested`` (the confident
    class of each item, -1 when none), ``joint`` (int (k, k)), ``calibrated`` (float
    (k, k)), ``noise_rate`` (float (k,): estimated share of each label's items that are
    truly another class) and ``thresholds``.

    Validated by :func:`audit.checks._validation.check_predictions`.
    """
    y_true, y_prob, _ = check_predictions(y_true, y_prob)
    n, k = y_prob.shape
    if thresholds is None:
        thresholds = ThresholdCounts(k).add(y_true, y_prob).thresholds()
    joint, y_star = confident_joint(y_true, y_prob, thresholds)
    label_counts = np.bincount(y_true, minlength=k)
    calibrated = calibrate_joint(joint, label_counts)
    # n * Q[i, j] items to prune per off-diagonal cell, rounded so that each row keeps
    # its label count.
    prune = keep_one_per_class(round_rows(calibrated))
    mask = np.zeros(n, bool)
    for i in range(k):
        members = np.flatnonzero(y_true == i)
        if len(members) <= 1:  # a class of one item is left as it is
            continue
        for j in range(k):
            m = int(prune[i, j]) if i != j else 0
            if m > 0:  # the m items labelled i that look most like j
                margin = y_prob[members, j] - y_prob[members, i]
                mask[members[np.argsort(-margin)[:m]]] = True
    # The model agrees with the label (a tie counts for the label): not an issue.
    leaning = y_prob.copy()
    leaning[np.arange(n), y_true] += _TOLERANCE
    mask &= leaning.argmax(axis=1) != y_true
    order_key = np.arange(n) if keys is None else np.argsort(np.argsort(
        np.asarray(keys), kind="stable"), kind="stable")
    flagged = np.flatnonzero(mask)
    self_conf = y_prob[flagged, y_true[flagged]]
    ranked = flagged[np.lexsort((order_key[flagged], self_conf))]
    with np.errstate(invalid="ignore", divide="ignore"):
        noise = np.where(label_counts > 0,
                         1 - np.diag(calibrated) / np.maximum(label_counts, 1), np.nan)
    return {"mask": mask, "ranked": ranked, "suggested": y_star, "joint": joint,
            "calibrated": calibrated, "noise_rate": noise, "thresholds": np.asarray(
                thresholds, np.float64)}


def label_issues_report(found: dict, y_true: np.ndarray, y_prob: np.ndarray,
                        paths: list[str], classes: list[str],
                        max_listed: int = MAX_LISTED) -> dict:
    """The ``likely_issues`` record of :func:`find_label_issues`'s result.

    Parameters
    ----------
    found : dict
        :func:`find_label_issues` of these items.
    y_true : ndarray of shape (n_items,)
    y_prob : ndarray of shape (n_items, n_classes)
    paths : list of str, length n_items
    classes : list of str
    max_listed : int
        Items listed (all are counted).

    Validated by :func:`audit.checks._validation.check_predictions` (through
    :func:`find_label_issues`, which made ``found`` from the same arrays).
    """
    y_true = np.asarray(y_true, np.int64)
    n = len(y_true)
    ranked = found["ranked"]
    per_class = {c: {"n": int(np.sum(y_true == i)), "flagged": int(np.sum(found["mask"]
                                                                          & (y_true == i))),
                     "threshold": _num(found["thresholds"][i]),
                     "noise_rate": _num(found["noise_rate"][i])}
                 for i, c in enumerate(classes)}
    items = []
    for rank, k in enumerate(ranked[:max_listed], 1):
        s = int(found["suggested"][k])
        items.append({"rank": rank, "path": paths[k], "given": classes[int(y_true[k])],
                      "suggested": classes[s] if s >= 0 else classes[int(np.argmax(y_prob[k]))],
                      "p_given": float(y_prob[k, y_true[k]]),
                      "p_suggested": float(y_prob[k, s if s >= 0 else int(np.argmax(
                          y_prob[k]))])})
    return {"status": "complete", "method": METHOD, "n": n, "n_issues": int(len(ranked)),
            "share": len(ranked) / n if n else None, "per_class": per_class,
            "confident_joint": found["joint"].tolist(),
            "noise_rate": _num(1 - np.trace(found["calibrated"]) / n) if n else None,
            "items": items, "truncated": len(ranked) > max_listed}


def _num(x) -> float | None:
    x = float(x)
    return None if np.isnan(x) else x


# -- the stream, the verdict, the terminal and the report ---------------------------
class _LabelStream:
    def __init__(self, plan) -> None:
        self.counts = ThresholdCounts(len(plan.classes))

    def add(self, b) -> None:
        self.counts.add(b.y, b.proba)

    def merge(self, other: _LabelStream) -> None:
        self.counts.merge(other.counts)


def _compute(part: _LabelStream, ctx) -> dict:
    # The joint and the ranking need every item's probabilities: the pipeline fills in
    # "likely_issues" from the item table after the stream, with these thresholds.
    return {"thresholds": {c: _num(t) for c, t in zip(ctx.classes,
                                                      part.counts.thresholds())},
            "label_counts": {c: int(n) for c, n in zip(ctx.classes, part.counts.counts)}}


def _flags(results: dict) -> list[dict]:
    lab = results["checks"].get("labels") or {}
    out = []
    conflicts = lab.get("conflicts") or {}
    if conflicts.get("n_groups"):
        first = conflicts["groups"][0]["items"]
        example = " = ".join(f"{i['path']} ({i['label']})" for i in first[:2])
        fate = ("left out of every metric" if conflicts.get("mode") == "exclude"
                else "kept in the metrics: the numbers count a wrong label")
        out.append(flag("label_conflicts", "labels",
                        f"{conflicts['n_groups']} identical images carry different labels "
                        f"({conflicts['n_items']} items, e.g. {example}): {fate}"))
    leak = results["checks"].get("leakage") or {}
    relabelled = (leak.get("counts") or {}).get("exact_train_relabelled") or 0
    if relabelled:
        shown = [r for r in leak.get("exact_train") or [] if r.get("train_label")][:1]
        example = (f" (e.g. {shown[0]['path']} ({shown[0]['label']}) = training image "
                   f"{shown[0]['matches']} ({shown[0]['train_label']}))") if shown else ""
        fate = "excluded as leaked" if leak.get("mode") == "exclude" else \
            "kept: leakage mode is " + str(leak.get("mode"))
        out.append(flag("training_label_conflicts", "labels",
                        f"{relabelled} audited items are copies of training images filed "
                        f"under another class{example}: a label error in the training data "
                        f"or in these items ({fate})"))
    issues = lab.get("likely_issues") or {}
    if issues.get("n_issues"):
        out.append(flag("likely_label_issues", "labels",
                        f"{issues['n_issues']} evaluation items ({share(issues['share'])}) "
                        "have labels confident learning finds likely wrong: review them "
                        "(listed; not excluded)", "info"))
    return out


def _findings(results: dict, add) -> None:
    lab = results["checks"].get("labels") or {}
    issues = lab.get("likely_issues") or {}
    if issues.get("status") != "complete":
        return
    worst = max(issues["per_class"].items(), key=lambda kv: (kv[1]["noise_rate"] or 0,
                                                              kv[0]))
    add(f"Likely label issues: {issues['n_issues']} of {issues['n']} evaluation items "
        f"({share(issues['share'])}); the estimated label noise is highest in {worst[0]} "
        f"({share(worst[1]['noise_rate'])}).", "labels",
        "warn" if issues["n_issues"] else "good")


def _summary(results: dict) -> list[tuple[str, str]]:
    lab = results["checks"].get("labels") or {}
    rows = []
    if (lab.get("conflicts") or {}).get("n_groups"):
        rows.append(("label conflicts", f"{lab['conflicts']['n_groups']} identical images "
                                        "under different labels"))
    issues = lab.get("likely_issues") or {}
    if issues.get("status") == "complete":
        rows.append((_FORMATS.label("labels.likely_issues.share"),
                     _FORMATS.value("labels.likely_issues.share", issues["share"])))
    return rows


def _context(results: dict, asset) -> dict | None:
    lab = results["checks"].get("labels")
    if not lab:
        return None
    thumbs = {t["path"]: asset(t["file"]) for t in
              (results.get("assets") or {}).get("label_issues") or []}
    issues = lab.get("likely_issues") or {}
    leak = results["checks"].get("leakage") or {}
    return {"conflicts": lab.get("conflicts") or {}, "issues": issues,
            "training": [r for r in leak.get("exact_train") or [] if r.get("train_label")],
            "n_training": (leak.get("counts") or {}).get("exact_train_relabelled") or 0,
            "leakage_mode": leak.get("mode"),
            "listed": [{**i, "src": thumbs.get(i["path"]), "p_given": f"{i['p_given']:.3f}",
                       "p_suggested": f"{i['p_suggested']:.3f}"}
                      for i in issues.get("items") or []],
            "rows": [{"cls": c, **v, "noise": share(v["noise_rate"]),
                      "threshold": "n/a" if v["threshold"] is None else f"{v['threshold']:.3f}"}
                     for c, v in (issues.get("per_class") or {}).items()]}


_LABELS_METRICS = (
    _m("labels.likely_issues.share", "items with a likely label issue", direction="lower",
       compare=True),
    _m("labels.likely_issues.n_issues", "items with a likely label issue", "count",
       "lower"),
    _m("labels.likely_issues.n", "items checked for label issues", "count", "none"),
    _m("labels.likely_issues.noise_rate", "estimated label noise", direction="lower"),
    _m("labels.likely_issues.per_class.<class>.noise_rate",
       "estimated label noise of <class>", direction="lower"),
    _m("labels.likely_issues.per_class.<class>.flagged",
       "items of <class> with a likely label issue", "count", "lower"),
    _m("labels.likely_issues.per_class.<class>.n", "items labelled <class>", "count",
       "none"),
    _m("labels.likely_issues.per_class.<class>.threshold",
       "confident-learning threshold of <class>", "fraction", "none"),
    _m("labels.conflicts.n_groups", "identical images under different labels", "count",
       "lower", True),
    _m("labels.conflicts.n_items", "items in a label conflict", "count", "lower"),
    _m("labels.thresholds.<class>", "confident-learning threshold of <class>",
       "fraction", "none"),
    _m("labels.label_counts.<class>", "evaluation items labelled <class>", "count",
       "none"),
)


_FORMATS = Formats(_LABELS_METRICS)  # labels and units of this check's own numbers

register(Check(
    section="labels", title="Label quality", order=62, labelled=True,
    schema=fragment(__file__, "labels"),
    absent="no labelled evaluation items",
    metrics=_LABELS_METRICS,
    extra={"text": {"labels.likely_issues.method": "a method name",
                    "labels.likely_issues.status": "a status word",
                    "labels.conflicts.mode": "a setting"}},
    stream=_LabelStream, compute=_compute,
    flags=_flags, flag_rank=12, findings=_findings, summary=_summary,
    partial="labels.html.jinja2", context=_context,
    lead="A wrong label moves every number: identical images filed under two classes are "
         "left out, and the labels the model's out-of-sample probabilities most doubt are "
         "listed for review.",
))
