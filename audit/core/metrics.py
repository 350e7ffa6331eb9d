"""The catalogue of metrics results.json can hold: label, unit, direction.

One table, read by the gate (a rule's metric is checked against it before any
value is read), by ``audit compare`` (which way is better; timings apart) and
by the terminal and report tables (values in their unit).

Patterns are dotted paths whose segments may hold placeholders: ``<class>``
(any class name), ``<corruption>`` (a corruption name), ``<s>`` (a severity,
1-5), ``<column>`` and ``<group>`` (a metadata column and one of its values).
A rule may write ``*`` where a pattern has a placeholder.

Directions: ``higher`` (higher is better), ``lower`` (lower is better),
``none`` (settings, counts of items, fitted parameters: a change is neither).
Kind ``timing`` marks host facts (seconds of wall time, speed-ups): listed
apart by compare and never called better or worse.
"""

from __future__ import annotations

import difflib
import math
import re
from dataclasses import dataclass

from audit.core.errors import ConfigError


@dataclass(frozen=True)
class Metric:
    pattern: str
    label: str
    unit: str  # fraction (shown as %), count, J, s, m, m/s, ratio, 1, bits, /min
    direction: str = "higher"  # higher | lower | none
    compare: bool = False  # a headline row of `audit compare`
    kind: str = "metric"  # metric | timing


def _m(pattern, label, unit="fraction", direction="higher", compare=False, kind="metric"):
    return Metric(pattern, label, unit, direction, compare, kind)


CATALOGUE: tuple[Metric, ...] = (
    # performance
    _m("performance.accuracy", "accuracy", compare=True),
    _m("performance.balanced_accuracy", "balanced accuracy", compare=True),
    _m("performance.macro_f1", "macro-F1", compare=True),
    _m("performance.top2_accuracy", "top-2 accuracy", compare=True),
    _m("performance.train_val_gap", "train - validation accuracy gap", direction="lower",
       compare=True),
    _m("performance.train_accuracy_history", "last-epoch train accuracy (members: mean)",
       direction="none"),
    _m("performance.val_accuracy_history", "last-epoch validation accuracy (members: mean)",
       direction="none"),
    _m("performance.n_items", "items evaluated", "count", "none"),
    _m("performance.n_resamples", "bootstrap resamples", "count", "none"),
    _m("performance.ci_level", "interval level", "fraction", "none"),
    *(_m(f"{root}.<class>.{k}", f"{k.replace('_', ' ')} of <class>", u, d, root == "per_class"
         and k in ("recall", "precision", "f1"))
      for root in ("per_class", "performance.per_class")
      for k, u, d in (("recall", "fraction", "higher"), ("precision", "fraction", "higher"),
                      ("f1", "fraction", "higher"), ("false_negative_rate", "fraction", "lower"),
                      ("false_positive_rate", "fraction", "lower"),
                      ("support", "count", "none"))),
    # fairness
    *(_m(f"fairness.{k}_difference", f"{k} difference (max - min)", direction="lower",
         compare=True) for k in ("recall", "precision", "f1")),
    *(_m(f"fairness.{k}_ratio", f"{k} ratio (min / max)", "ratio", compare=True)
      for k in ("recall", "precision", "f1")),
    *(_m(f"fairness.worst_{k}", f"worst-class {k}", compare=k == "recall")
      for k in ("recall", "precision", "f1")),
    _m("fairness.false_negative_rate.<class>", "false negative rate of <class>",
       direction="lower"),
    _m("fairness.false_positive_rate.<class>", "false positive rate of <class>",
       direction="lower"),
    _m("fairness.eval_class_counts.<class>", "evaluation items of <class>", "count", "none"),
    _m("fairness.train_class_counts.<class>", "training items of <class>", "count", "none"),
    _m("fairness.eval_imbalance_ratio", "evaluation class imbalance (max / min)", "ratio",
       "none"),
    _m("fairness.train_imbalance_ratio", "training class imbalance (max / min)", "ratio",
       "none"),
    # slices
    _m("slices.overall_accuracy", "accuracy (slices)"),
    _m("slices.n_bins", "bins per property", "count", "none"),
    _m("slices.alpha", "significance level", "fraction", "none"),
    _m("slices.n_weak", "weak slices", "count", "lower", True),
    # robustness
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
    # calibration
    _m("calibration.ece", "ECE before scaling", direction="lower", compare=True),
    _m("calibration.ece_after", "ECE after temperature scaling", direction="lower",
       compare=True),
    *(_m(f"calibration.{when}.{k}", f"{k.replace('_', ' ')} ({when} scaling)", u, "lower")
      for when in ("before", "after")
      for k, u in (("ece", "fraction"), ("mce", "fraction"), ("classwise_ece", "fraction"),
                   ("brier", "1"), ("nll", "1"))),
    _m("calibration.calibration_split_ece.raw", "ECE on the calibration split, raw",
       direction="lower"),
    _m("calibration.calibration_split_ece.calibrated",
       "ECE on the calibration split, scaled", direction="lower"),
    _m("calibration.temperature", "temperature", "1", "none", True),
    _m("calibration.review_temperature", "temperature of the review confidence", "1", "none"),
    _m("calibration.reject_threshold", "review threshold (confidence)", "fraction", "none",
       True),
    _m("calibration.reject_target_accuracy", "target accuracy of accepted items",
       direction="none"),
    _m("calibration.coverage_at_threshold", "share sorted automatically", compare=True),
    _m("calibration.accuracy_at_threshold", "accuracy of automatically sorted items",
       compare=True),
    _m("calibration.n_review_at_threshold", "items sent to manual review", "count", "none"),
    _m("calibration.risk_coverage.aurc", "area under the risk-coverage curve",
       direction="lower", compare=True),
    _m("calibration.n_bins", "calibration bins", "count", "none"),
    _m("calibration.n_calibration", "calibration items", "count", "none"),
    _m("calibration.min_calibration_items", "minimum calibration items", "count", "none"),
    # out-of-distribution
    _m("ood.auroc", "OOD AUROC (max-softmax)", "ratio", compare=True),
    *(_m(f"ood.{s}.auroc", f"OOD AUROC ({s})", "ratio", compare=s in ("mahalanobis", "knn"))
      for s in ("msp", "energy", "mahalanobis", "knn")),
    *(_m(f"ood.{s}.fpr_at_95_tpr", f"OOD FPR at 95 % TPR ({s})", direction="lower")
      for s in ("msp", "energy", "mahalanobis", "knn")),
    _m("ood.caught_by_reject_threshold", "OOD items sent to review", compare=True),
    _m("ood.review.ood_sent_to_review", "OOD items sent to review by the OOD rule",
       compare=True),
    _m("ood.review.id_sent_to_review", "in-distribution items sent to review by the OOD rule",
       direction="lower"),
    _m("ood.review.threshold", "OOD rule threshold (its score's units)", "1", "none"),
    _m("ood.review.coverage", "OOD rule's target calibration coverage", "fraction", "none"),
    _m("ood.reject_threshold", "review threshold (OOD)", "fraction", "none"),
    _m("ood.n_ood", "OOD items", "count", "none"),
    # saliency (Grad-CAM)
    _m("saliency.background_share", "Grad-CAM mass on the background (items shown)",
       direction="lower", compare=True),
    _m("saliency.per_class.<class>.background_share",
       "Grad-CAM mass on the background, <class>", direction="lower"),
    _m("saliency.per_class.<class>.n", "items with Grad-CAM, <class>", "count", "none"),
    _m("saliency.n_items", "items with Grad-CAM", "count", "none"),
    # drift against a reference audit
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
    _m("ood.n_id", "in-distribution items (OOD check)", "count", "none"),
    # leakage
    _m("leakage.max_distance", "near-duplicate threshold", "bits", "none"),
    *(_m(f"leakage.counts.{k}", label, "count", d, k in ("exact_train", "near_items"))
      for k, label, d in (
          ("audited", "items checked for leakage", "none"),
          ("eval", "evaluation items checked", "none"),
          ("exact_train", "items identical to a training image", "lower"),
          ("exact_train_eval", "evaluation items identical to a training image", "lower"),
          ("exact_val", "evaluation items identical to a validation image", "lower"),
          ("path_matches", "items with a training image's path", "lower"),
          ("near_train", "near-duplicate pairs with training images", "lower"),
          ("near_val", "near-duplicate pairs with validation images", "lower"),
          ("near_items", "items near-duplicating a training or validation image", "lower"),
          ("within_eval_pairs", "near-duplicate pairs within the evaluation set", "lower"),
          ("within_eval_exact", "identical pairs within the evaluation set", "lower"),
          ("excluded", "items excluded as leaked", "none"))),
    *(_m(f"leakage.reference_sizes.{k}", f"{k} images in the model's record", "count", "none")
      for k in ("train", "val")),
    # deployed artifact vs its source (audit run --deployed)
    _m("deployment.agreement", "deployed model agrees with the source", compare=True),
    _m("deployment.n_flips", "items whose class flips when deployed", "count", "lower"),
    _m("deployment.n_items", "items scored by both models", "count", "none"),
    _m("deployment.accuracy_source", "accuracy of the source model"),
    _m("deployment.accuracy_deployed", "accuracy of the deployed model", compare=True),
    _m("deployment.accuracy_drop", "accuracy lost when deployed", direction="lower",
       compare=True),
    _m("deployment.ece_source", "ECE of the source model", direction="lower"),
    _m("deployment.ece_deployed", "ECE of the deployed model", direction="lower"),
    _m("deployment.ece_delta", "ECE added when deployed", direction="lower"),
    _m("deployment.per_class.<class>.recall_source", "recall of <class>, source model"),
    _m("deployment.per_class.<class>.recall_deployed", "recall of <class>, deployed model"),
    _m("deployment.per_class.<class>.recall_drop", "recall of <class> lost when deployed",
       direction="lower", compare=True),
    _m("deployment.per_class.<class>.support", "items of <class>", "count", "none"),
    # fairness across metadata groups (sites, cameras, ...)
    _m("groups.<column>.<group>.accuracy", "accuracy of <column> <group>", compare=True),
    _m("groups.<column>.<group>.macro_recall", "macro recall of <column> <group>"),
    _m("groups.<column>.<group>.n", "items of <column> <group>", "count", "none"),
    _m("groups.<column>.<group>.per_class.<class>.recall",
       "recall of <class> at <column> <group>"),
    _m("groups.<column>.<group>.per_class.<class>.n", "items of <class> at <column> <group>",
       "count", "none"),
    _m("groups.<column>.accuracy_difference", "<column> accuracy difference (max - min)",
       direction="lower", compare=True),
    _m("groups.<column>.accuracy_ratio", "<column> accuracy ratio (min / max)", "ratio",
       compare=True),
    _m("groups.<column>.worst_accuracy", "worst <column> accuracy", compare=True),
    _m("groups.<column>.recall_ratio", "<column> worst recall ratio (min / max)", "ratio",
       compare=True),
    _m("groups.<column>.recall_difference", "<column> largest recall difference",
       direction="lower"),
    _m("groups.<column>.n_groups", "<column> groups", "count", "none"),
    # arm simulation (its summary)
    _m("sim.items", "items replayed", "count", "none"),
    _m("sim.energy_total_j", "energy, all picks", "J", "lower"),
    _m("sim.energy_per_pick_j", "energy per pick", "J", "lower", True),
    _m("sim.seed_proxy_per_pick", "seed proxy per pick (0.8 x distance)", "1", "lower"),
    _m("sim.seed_<class>_proxy", "seed proxy of the paper's <class> bin", "1", "none"),
    _m("sim.cycle_time_s", "cycle time", "s", "lower", True),
    _m("sim.picks_per_minute", "picks per minute", "/min", "higher", True),
    _m("sim.tcp_path_per_pick_m", "TCP path per pick", "m", "lower"),
    _m("sim.peak_tcp_speed", "peak TCP speed", "m/s", "lower"),
    _m("sim.peak_joint_speed_ratio", "peak joint speed / limit", "ratio", "lower", True),
    _m("sim.peak_joint_torque_ratio", "peak joint torque / limit", "ratio", "lower", True),
    _m("sim.max_reach_error_m", "largest reach error", "m", "lower"),
    _m("sim.violations", "safety-limit violations", "count", "lower", True),
    _m("sim.violations_at_extremes", "violations with the heaviest item at the farthest "
       "pick point", "count", "lower", True),
    _m("sim.energy_per_pick_j_p95", "energy per pick, 95th percentile of items", "J", "lower"),
    _m("sim.collisions", "collisions", "count", "lower", True),
    _m("sim.failed_moves", "failed moves", "count", "lower", True),
    _m("sim.misrouted", "misrouted items", "count", "lower"),  # compare: misroute_rate
    _m("sim.misroute_rate", "misroute rate", "fraction", "lower", True),
    _m("sim.landed_in_bin_rate", "items that landed in their bin", compare=True),
    _m("sim.sim_time_s", "simulated time", "s", "none"),
    _m("sim.wall_s", "simulation wall time", "s", "none", True, "timing"),
    _m("sim.real_time_factor", "simulation speed (x real time)", "ratio", "none", True,
       "timing"),
)

#: Paths that hold text, not numbers (a rule on them is refused with this reason).
TEXT_METRICS = {
    "fairness.worst_class": "a class name",
    "fairness.worst_class_recall": "a class name",
    "fairness.worst_class_precision": "a class name",
    "fairness.worst_class_f1": "a class name",
    "robustness.<corruption>.worst_class": "a class name",
    "robustness.<corruption>.severity_<s>.top_predicted_class": "a class name",
    "leakage.status": "a status word",
    "groups.<column>.worst_group": "a group name",
    "groups.<column>.worst_recall_class": "a class name",
    "leakage.mode": "a setting",
}

#: Why a section can be absent (null) in a results.json.
#: Why the checks that need labels are not run in a label-free audit.
LABEL_FREE = ("label-free audit: the evaluation items have no labels (a manifest without a "
              "label column), so only drift and out-of-distribution checks run")

SECTION_ABSENT = {
    "ood": "no --ood folder was given",
    "sim": "the arm simulation did not run (--no-sim, or it was skipped: see warnings)",
    "leakage": "the leakage check did not run",
    "deployment": "no --deployed model was given",
    "drift": "no --reference audit was given",
    "saliency": "Grad-CAM did not run (a .tflite model, or no convolutional layer)",
    "groups": "no [fairness] groups were set (or the data has no metadata columns)",
}

_PLACEHOLDER = re.compile(r"<(class|corruption|s|column|group)>")


def _corruptions() -> str:
    from audit.core.corruptions import CORRUPTIONS

    return "|".join(re.escape(c) for c in CORRUPTIONS)


def _group_regex() -> str:
    """A group value: any segment but the column entry's own summary keys."""
    from audit.core.paths import GROUP_SUMMARY_KEYS

    return "(?!(?:" + "|".join(GROUP_SUMMARY_KEYS) + r")\Z)[^.]+"


def _segment_regex(segment: str) -> re.Pattern:
    parts = []
    pos = 0
    for m in _PLACEHOLDER.finditer(segment):
        parts.append(re.escape(segment[pos:m.start()]))
        value = {"class": r"[^.]+?", "corruption": f"(?:{_corruptions()})",
                 "s": "[1-5]", "column": r"[^.]+", "group": _group_regex()}[m.group(1)]
        parts.append(f"(?P<{m.group(1)}>{value})")
        pos = m.end()
    parts.append(re.escape(segment[pos:]))
    return re.compile("".join(parts) + r"\Z")


def _matches(path: str, pattern: str, wildcard: bool = True) -> bool:
    """Whether ``path`` (segments may be ``*``) fits ``pattern`` segment by segment."""
    a, b = path.split("."), pattern.split(".")
    if len(a) != len(b):
        return False
    for seg, pat in zip(a, b):
        if seg == "*" and wildcard:
            if not _PLACEHOLDER.search(pat):
                return False
        elif not _segment_regex(pat).match(seg):
            return False
    return True


def lookup(path: str) -> Metric | None:
    """The catalogue entry a concrete or wildcard path belongs to, or None."""
    return next((m for m in CATALOGUE if _matches(path, m.pattern)), None)


def label_for(path: str) -> str:
    """The catalogue label of a concrete path with its placeholders filled in
    (``sim.seed_plastic_proxy`` -> "seed proxy of the paper's plastic bin"); the path
    itself when the catalogue has no entry."""
    metric = lookup(path)
    if metric is None:
        return path
    label = metric.label
    for seg, pat in zip(path.split("."), metric.pattern.split(".")):
        m = _segment_regex(pat).match(seg)
        for name, value in (m.groupdict() if m else {}).items():
            label = label.replace(f"<{name}>", value.replace("_", " "))
    return label


def display_name(pattern: str) -> str:
    return _PLACEHOLDER.sub("*", pattern)


def check_metric_path(path: str, where: str) -> Metric:
    """The catalogue entry of a rule's metric, or ConfigError saying why there is none.

    The message repeats the value and names at most five close metric paths, so a
    typo in a CI rules file fails the build instead of turning a rule off.
    """
    metric = lookup(path)
    if metric is not None:
        return metric
    text = next((why for p, why in TEXT_METRICS.items() if _matches(path, p)), None)
    if text:
        raise ConfigError(f"{where}: metric {path!r} is {text}, not a number",
                          "gate a numeric metric (see `audit gate RESULTS --list-metrics`)")
    inside = [display_name(m.pattern) for m in CATALOGUE
              if any(_matches(path, ".".join(m.pattern.split(".")[:k]))
                     for k in range(1, m.pattern.count(".") + 1))]
    if inside:
        examples = ", ".join(sorted(set(inside))[:5])
        raise ConfigError(f"{where}: metric {path!r} names a whole section, not a number",
                          f"name one of its metrics, e.g. {examples}")
    names = sorted({display_name(m.pattern) for m in CATALOGUE})
    close = difflib.get_close_matches(path, names, n=5, cutoff=0.5)
    hint = ("did you mean " + ", ".join(close)) if close else \
        "see `audit gate RESULTS --list-metrics`"
    raise ConfigError(f"{where}: unknown metric {path!r}", hint)


def format_value(value, unit: str) -> str:
    """A value in its unit, at most 4 significant digits (percent for fractions)."""
    if value is None:
        return "n/a"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    if unit == "fraction":
        return f"{100 * value:.1f} %"
    if unit in ("count", "bits") and float(value).is_integer():
        return f"{int(value)}"
    if unit == "ratio" and abs(value) < 1000:
        return f"{value:.3f}"  # one width for every ratio: "0.500" beside "0.615"
    suffix = "" if unit in ("1", "ratio", "count", "bits") else f" {unit}"
    return f"{_sig4(value)}{suffix}"


def format_change(value, unit: str) -> str:
    """A difference of two values of ``unit``: fractions in percentage points ("pp")."""
    if value is None:
        return "n/a"
    if unit == "fraction":
        return f"{100 * value:.1f} pp"
    return format_value(value, unit)


def _sig4(value: float) -> str:
    """4 significant digits without an exponent in the range a reader meets
    (41028.7 -> "41030", 0.0123 -> "0.0123"); an exponent only beyond it."""
    if value == 0 or not math.isfinite(value) or not 1e-4 <= abs(value) < 1e9:
        return f"{value:.4g}"
    digits = 3 - math.floor(math.log10(abs(value)))
    rounded = round(value, digits)
    return f"{rounded:.{max(digits, 0)}f}".rstrip("0").rstrip(".") if digits > 0 \
        else f"{rounded:.0f}"


def format_metric(path: str, value) -> str:
    metric = lookup(path)
    return format_value(value, metric.unit if metric else "1")


def finite_number(value) -> bool:
    """Whether ``value`` is an int or float (not a bool) that a float can hold, finitely."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond a float's range (JSON allows 10**400)
        return False


def type_problems(space: dict, limit: int = 1) -> list[str]:
    """Paths of the catalogue whose value in ``space`` is not a number (or null).

    ``space`` is :func:`audit.gate.metric_namespace` of a results.json. Every reader
    (gate, report, compare) may then do arithmetic on any catalogue metric present.
    """
    problems: list[str] = []

    def walk(node, segments: list[str], where: str) -> None:
        if len(problems) >= limit:
            return
        if not segments:
            ok = node is None or finite_number(node)
            if not ok:
                problems.append(f"{where} must be a number or null, not {str(node)[:40]!r}")
            return
        if node is None:
            return
        if not isinstance(node, dict):
            problems.append(f"{where} must be an object, not {type(node).__name__}")
            return
        seg, rest = segments[0], segments[1:]
        regex = _segment_regex(seg)
        keys = [k for k in node if regex.match(str(k))] if _PLACEHOLDER.search(seg) else (
            [seg] if seg in node else [])
        for k in keys:
            walk(node[k], rest, f"{where}.{k}" if where else str(k))

    for metric in CATALOGUE:
        walk(space, metric.pattern.split("."), "")
    return problems
