"""How accuracy degrades under corruptions.

Inputs are predicted classes, so every number here can be recomputed from the
per-item records of results.json. Corruption error follows ImageNet-C
(Hendrycks & Dietterich, 2019): ``CE_c = sum_s E_{s,c} / sum_s E^base_{s,c}``
and ``relative CE_c = sum_s (E_{s,c} - E_clean) / sum_s (E^base_{s,c} - E^base_clean)``,
with a baseline audit's errors in the denominators.
"""

from __future__ import annotations

import numpy as np

from audit.core.charts import chart
from audit.core.check import Check, fragment, register
from audit.core.text import flag, gate_limit, num, pct, share
from audit.core.units import Formats
from audit.core.units import metric as _m


class CorruptionCounts:
    """Mergeable counts of the robustness check: the clean confusion matrix and, per
    corruption and severity, the confusion matrix and the flips against clean."""

    def __init__(self, n_classes: int, names: list[str], severities: list[int]):
        k = self.n_classes = int(n_classes)
        self.names, self.severities = list(names), list(severities)
        self.clean = np.zeros((k, k), np.int64)
        self.confusion = {n: np.zeros((len(self.severities), k, k), np.int64) for n in names}
        self.flips = {n: np.zeros(len(self.severities), np.int64) for n in names}

    def add(self, y_true: np.ndarray, clean_pred: np.ndarray,
            corrupted_pred: dict[str, np.ndarray]) -> CorruptionCounts:
        """``corrupted_pred[name]`` has shape (n_severities, n_items)."""
        k = self.n_classes
        y = np.asarray(y_true, np.int64)
        clean_pred = np.asarray(clean_pred, np.int64)
        self.clean += np.bincount(y * k + clean_pred, minlength=k * k).reshape(k, k)
        for name in self.names:
            preds = np.asarray(corrupted_pred[name], np.int64)
            for s, pred in enumerate(preds):
                self.confusion[name][s] += np.bincount(y * k + pred, minlength=k * k
                                                       ).reshape(k, k)
                self.flips[name][s] += int(np.sum(pred != clean_pred))
        return self

    def merge(self, other: CorruptionCounts) -> CorruptionCounts:
        self.clean += other.clean
        for name in self.names:
            self.confusion[name] += other.confusion[name]
            self.flips[name] += other.flips[name]
        return self


def robustness_report(
    y_true: np.ndarray,
    clean_pred: np.ndarray,
    corrupted_pred: dict[str, np.ndarray],
    classes: list[str],
    baseline: dict | None = None,
    severities: list[int] | None = None,
) -> dict:
    """The robustness check on in-memory predictions.

    Parameters
    ----------
    y_true : ndarray of shape (n_items,)
    clean_pred : ndarray of shape (n_items,)
        Predicted class on clean images.
    corrupted_pred : dict of name -> ndarray of shape (n_severities, n_items)
        Predicted class under each corruption and severity (1 first).
    classes : list of str
    severities : list of int, optional
        The severity of each row of ``corrupted_pred`` (default 1, 2, ...).
    baseline : dict, optional
        The ``robustness`` check of a baseline results.json, for CE.

    Returns
    -------
    See :func:`robustness_from_counts`.
    """
    first = next(iter(corrupted_pred.values()), np.zeros((0, 0)))
    levels = list(severities or range(1, len(first) + 1))
    counts = CorruptionCounts(len(classes), list(corrupted_pred), levels)
    return robustness_from_counts(counts.add(y_true, clean_pred, corrupted_pred), classes,
                                  baseline)


def _accuracy(cm: np.ndarray) -> float:
    return float(np.trace(cm) / cm.sum())


def _per_class_accuracy(cm: np.ndarray, classes: list[str]) -> dict:
    support = cm.sum(axis=1)
    return {c: (float(cm[j, j] / support[j]) if support[j] else None)
            for j, c in enumerate(classes)}


def robustness_from_counts(counts: CorruptionCounts, classes: list[str],
                           baseline: dict | None = None) -> dict:
    """The robustness check from :class:`CorruptionCounts`.

    Returns
    -------
    dict: ``clean_accuracy``, ``corruption_names``; under each name,
    ``severity_<s>`` entries (accuracy, per-class accuracy, flip rate vs
    clean, share of items predicted as each class and the most predicted
    class: a prediction collapse shows there), ``mean_accuracy``,
    ``worst_class`` and its mean accuracy, and ``ce``/``relative_ce`` when a
    baseline has that corruption; ``mean_corruption_accuracy`` and ``mce``,
    ``relative_mce`` over corruptions.

    Parameters
    ----------
    counts : CorruptionCounts
        Merged counts of the stream.
    classes : list of str
    baseline : dict, optional
        A baseline audit's robustness section, for CE and relative CE.
    """
    clean_acc = _accuracy(counts.clean)
    n = int(counts.clean.sum())
    report: dict = {"clean_accuracy": clean_acc, "corruption_names": list(counts.names)}
    ces, rces, means = [], [], []
    levels = counts.severities
    for name in counts.names:
        entry: dict = {}
        errors = []
        class_means = {c: [] for c in classes}
        for s, cm in zip(levels, counts.confusion[name]):
            acc = _accuracy(cm)
            per_class = _per_class_accuracy(cm, classes)
            for c, a in per_class.items():
                if a is not None:
                    class_means[c].append(a)
            shares = cm.sum(axis=0) / max(n, 1)
            top = int(shares.argmax())
            entry[f"severity_{s}"] = {
                "accuracy": acc,
                "error": 1 - acc,
                "flip_rate": float(counts.flips[name][levels.index(s)] / n),
                "per_class_accuracy": per_class,
                "predicted_share": {c: float(v) for c, v in zip(classes, shares)},
                "top_predicted_class": classes[top],
                "top_predicted_share": float(shares[top]),
            }
            errors.append(1 - acc)
        entry["mean_accuracy"] = float(1 - np.mean(errors))
        means.append(entry["mean_accuracy"])
        avg = {c: float(np.mean(v)) for c, v in class_means.items() if v}
        worst = min(avg, key=lambda c: (avg[c], c))
        entry["worst_class"] = worst
        entry["worst_class_mean_accuracy"] = avg[worst]
        entry["per_class_mean_accuracy"] = avg
        base = (baseline or {}).get(name)
        entry["ce"] = entry["relative_ce"] = None
        if base:
            base_err = [base[f"severity_{s}"]["error"] for s in levels
                        if f"severity_{s}" in base]
            if len(base_err) == len(errors) and sum(base_err) > 0:
                entry["ce"] = float(sum(errors) / sum(base_err))
                ces.append(entry["ce"])
                base_clean_err = 1 - baseline["clean_accuracy"]
                den = sum(e - base_clean_err for e in base_err)
                if den > 0:
                    entry["relative_ce"] = float(
                        sum(e - (1 - clean_acc) for e in errors) / den)
                    rces.append(entry["relative_ce"])
        report[name] = entry  # gate rules read robustness.<name>.severity_<s>.accuracy
    report["mean_corruption_accuracy"] = float(np.mean(means)) if means else None
    report["mce"] = float(np.mean(ces)) if ces else None
    report["relative_mce"] = float(np.mean(rces)) if rces else None
    report["baseline_used"] = baseline is not None
    return report


# -- the verdict, the terminal and the report ---------------------------------------
#: A corruption severity collapses when one class takes at least this share of
#: predictions while being at most half as common among the true labels.
COLLAPSE_SHARE = 0.5


def _flags(results: dict) -> list[dict]:
    """One flag per corruption at its lowest collapsing severity."""
    rob = results["checks"].get("robustness") or {}
    eval_counts = (results["checks"].get("fairness") or {}).get("eval_class_counts") or {}
    total = sum(eval_counts.values()) or 1
    out = []
    for name in rob.get("corruption_names", []):
        entry = rob.get(name) or {}
        levels = sorted((k for k in entry if k.startswith("severity_")),
                        key=lambda k: int(k.split("_")[1]))
        for key in levels:
            sev = entry[key]
            top, top_share = sev.get("top_predicted_class"), sev.get("top_predicted_share")
            if top is None or top_share is None:
                continue
            truth = eval_counts.get(top, 0) / total
            if top_share >= COLLAPSE_SHARE and truth <= top_share / 2:
                out.append(flag("prediction_collapse", "robustness",
                                 f"prediction collapse under {name} severity "
                                 f"{key.split('_')[1]}: {share(top_share)} of items are predicted "
                                 f"{top} (true share {share(truth)})"))
                break
    return out


def robustness_floor(results: dict) -> float | None:
    """The gate's accuracy floor under corruption: its rule on the mean corruption
    accuracy (a rule on one corruption and severity is not a floor for the others).

    Parameters
    ----------
    results : dict
        A results.json (its gate outcome is read).
    """
    return gate_limit(results, "robustness.mean_corruption_accuracy")


def _falls_below(rob: dict, floor: float) -> list[tuple[str, int, float]]:
    """(corruption, first severity with accuracy under ``floor``, that accuracy)."""
    out = []
    for name in rob.get("corruption_names") or []:
        for s in rob["severities"]:
            acc = rob[name][f"severity_{s}"]["accuracy"]
            if acc is not None and acc < floor:
                out.append((name, s, acc))
                break
    return out


def _findings(results: dict, add) -> None:
    """Where accuracy falls below the gate's corruption floor, and prediction collapse."""
    rob = results["checks"]["robustness"]
    if rob is None:
        return
    if rob.get("corruption_names"):
        rfloor = robustness_floor(results)
        if rfloor is not None:
            drops = _falls_below(rob, rfloor)
            if drops:
                add("Accuracy falls below the gate's corruption floor of " + share(rfloor)
                    + " under " + "; ".join(
                    f"{n.replace('_', ' ')} from severity {s} ({share(a)})"
                    for n, s, a in drops) + ".", "robustness", "warn")
            else:
                add(f"Accuracy stays at or above the gate's corruption floor of "
                    f"{share(rfloor)} under every audited corruption and severity.",
                    "robustness", "good")
    collapse = [f for f in results.get("flags") or [] if f.get("code") == "prediction_collapse"]
    if collapse:
        more = f" (and {len(collapse) - 2} more)" if len(collapse) > 2 else ""
        add("Prediction collapse: " + "; ".join(f["message"].split(": ", 1)[-1]
                                                 for f in collapse[:2]) + more + ".",
            "robustness", "warn")


def _summary(results: dict) -> list[tuple[str, str]]:
    rob = results["checks"]["robustness"]
    if rob is None:
        return []
    return [(_FORMATS.label("robustness.mean_corruption_accuracy"),
             _FORMATS.value("robustness.mean_corruption_accuracy",
                           rob.get("mean_corruption_accuracy")))]


def _context(results: dict, asset) -> dict | None:
    c = results["checks"]
    rob = c["robustness"]
    if rob is None:
        return None
    classes = results["model"]["classes"]
    rows = []
    for name in rob["corruption_names"]:
        e = rob[name]
        rows.append({
            "name": name.replace("_", " "), "parameter": rob["parameters"][name]["parameter"],
            "param_values": ", ".join(str(v) for v in rob["parameters"][name]["values"]),
            "accuracies": [pct(e[f"severity_{s}"]["accuracy"]) for s in rob["severities"]],
            "flip": pct(sum(e[f"severity_{s}"]["flip_rate"] for s in rob["severities"])
                        / len(rob["severities"])),
            "mean": pct(e["mean_accuracy"]), "worst": f"{e['worst_class']} "
                                                     f"({pct(e['worst_class_mean_accuracy'])})",
            "ce": num(e.get("ce")), "rce": num(e.get("relative_ce")),
        })
    grid = (results.get("assets") or {}).get("corruption_grid") or {}
    grid_rows = [{"name": name, "images": [asset(f) for f in files]}
                 for name, files in (grid.get("corruptions") or {}).items()]
    total = sum(r["support"] for r in c["per_class"].values()) or 1
    true_share = {k: r["support"] / total for k, r in c["per_class"].items()}
    some = bool(rob["corruption_names"])
    return {"rows": rows, "severities": rob["severities"],
            "clean_accuracy": pct(rob["clean_accuracy"]),
            "grid": {"clean": asset(grid["clean"]) if grid else None, "rows": grid_rows},
            "charts": {
                "severity": chart("severity_curves", rob, robustness_floor(results))
                if some else None,
                "shares": chart("prediction_shares", rob, classes, true_share) if some else None,
                "class_corruption": chart("class_corruption_heatmap", rob, classes)
                if some else None}}


# -- declaration (audit.core.registry) --------------------------------------------------
_ROBUSTNESS_METRICS = (
    _m("robustness.clean_accuracy", "clean accuracy"),
    _m("robustness.mean_corruption_accuracy", "mean corruption accuracy", compare=True),
    _m("robustness.mce", "mean corruption error (vs baseline)", "ratio", "lower", True),
    _m("robustness.relative_mce", "relative mean corruption error", "ratio", "lower", True),
    _m("robustness.<corruption>.mean_accuracy", "<corruption> mean accuracy", compare=True),
    _m("robustness.<corruption>.worst_class_mean_accuracy",
       "<corruption> worst-class mean accuracy"),
    _m("robustness.<corruption>.per_class_mean_accuracy.<class>",
       "<corruption> mean accuracy of <class>"),
    _m("robustness.<corruption>.ce", "<corruption> corruption error", "ratio", "lower"),
    _m("robustness.<corruption>.relative_ce", "<corruption> relative CE", "ratio", "lower"),
    _m("robustness.<corruption>.severity_<s>.accuracy", "<corruption> sev. <s> accuracy"),
    _m("robustness.<corruption>.severity_<s>.error", "<corruption> sev. <s> error",
       direction="lower"),
    _m("robustness.<corruption>.severity_<s>.flip_rate", "<corruption> sev. <s> flip rate",
       direction="lower"),
    _m("robustness.<corruption>.severity_<s>.per_class_accuracy.<class>",
       "<corruption> sev. <s> accuracy of <class>"),
    _m("robustness.<corruption>.severity_<s>.predicted_share.<class>",
       "<corruption> sev. <s> share predicted <class>", direction="none"),
    _m("robustness.<corruption>.severity_<s>.top_predicted_share",
       "<corruption> sev. <s> share of the most predicted class", direction="lower"),
)


class _RobustnessStream:
    """Predictions of the labelled items under every corruption and severity."""

    def __init__(self, plan) -> None:
        self.counts = CorruptionCounts(len(plan.classes), plan.corruptions, plan.severities)

    def add(self, b) -> None:
        self.counts.add(b.y, b.pred, b.corrupted)

    def merge(self, other: _RobustnessStream) -> None:
        self.counts.merge(other.counts)


def unaudited(rob: dict, path: str) -> str | None:
    """Why a robustness path names a corruption or severity this audit did not run.

    Parameters
    ----------
    rob : dict
        The robustness section of a results.json.
    path : str
        A metric path under ``robustness`` (segments may be ``*``).

    Returns
    -------
    str or None
        The reason, or None when the path names what was audited.
    """
    parts = path.split(".")
    if len(parts) > 1 and parts[1] != "*" and parts[1] not in rob:
        from audit.core.corruptions import CORRUPTIONS

        if parts[1] in CORRUPTIONS:
            return f"{parts[1]} was not among the audited corruptions ([robustness] corruptions)"
    if len(parts) > 2 and parts[2].startswith("severity_") and parts[1] in rob \
            and parts[2] not in rob[parts[1]]:
        return f"severity {parts[2][9:]} was not audited ([robustness] severities)"
    return None


def _missing(space: dict, path: str) -> str | None:
    """Why a robustness metric has no value (for a skipped gate rule)."""
    why = unaudited(space["robustness"], path)
    if why:
        return why
    if path.split(".")[-1] in ("ce", "relative_ce", "mce", "relative_mce"):
        return "no --baseline audit (corruption error is relative to one)"
    return None

_FORMATS = Formats(_ROBUSTNESS_METRICS)  # labels and units of this check's own numbers

register(Check(
    section="robustness", title="Robustness", order=20,
    requirements={"eu-ai-act-15": "both", "iso-24029-1": "both"},
    missing=_missing,
    schema=fragment(__file__, "robustness"), required=True,
    metrics=_ROBUSTNESS_METRICS,
    flags=_flags, flag_rank=60, findings=_findings, summary=_summary,
    partial="robustness.html.jinja2", context=_context,
    lead="Dust, motion blur, glare and occluding items are daily conditions at a sorting "
         "cell: these are the accuracies under each, from mild (1) to severe (5), and what "
         "the model predicts when it is unsure.",
    stream=_RobustnessStream,
    compute=lambda part, ctx: robustness_from_counts(part.counts, ctx.classes,
                                                     ctx.baseline),
    extra={"text": {"robustness.<corruption>.worst_class": "a class name",
                    "robustness.<corruption>.severity_<s>.top_predicted_class":
                        "a class name"}},
))
