"""Can the classifier's confidence be trusted?

``*_error`` and ``*_loss`` values are better when lower. Confidence is the top
class probability. Temperature scaling divides the logits by one scalar ``T``
fitted (by minimising NLL) on a calibration split that is never the evaluation
split; every metric is reported before and after.
"""

from __future__ import annotations

import numpy as np

from audit.checks.confidence import (
    expected_calibration_error,
    fit_temperature,
    metrics_from_reliability,
    recommend_threshold,
    risk_coverage_from_histogram,
    softmax,
)
from audit.core.charts import chart
from audit.core.check import Check, fragment, register
from audit.core.text import flag, num, pct, share
from audit.core.units import Formats
from audit.core.units import metric as _m


def fit_calibration(cal_logits: np.ndarray, cal_true: np.ndarray, *, n_bins: int = 15,
                    target_accuracy: float = 0.95, min_calibration_items: int = 50) -> dict:
    """What the calibration split decides before any evaluation item is seen.

    Returns
    -------
    dict: ``temperature``, ``calibration_split_ece`` (raw and calibrated),
    ``review_confidence`` ("calibrated", or "raw" when scaling worsened ECE on
    the calibration split), ``review_temperature``, ``reject_threshold`` (the
    lowest review confidence whose accepted calibration items reach
    ``target_accuracy``) and ``warnings``.

    Parameters
    ----------
    cal_logits : ndarray of shape (n_items, n_classes)
        Calibration split's logits.
    cal_true : ndarray of shape (n_items,)
        Its true class indices.
    n_bins : int, default=15
        Equal-width confidence bins over [0, 1].
    target_accuracy : float, default=0.95
        Accuracy wanted on items not sent to review.
    min_calibration_items : int, default=50
        A smaller split is warned about.
    """
    warnings = []
    if len(cal_true) < min_calibration_items:
        warnings.append(
            f"calibration split has only {len(cal_true)} items (< {min_calibration_items}); "
            "the temperature and review threshold are uncertain")
    t = fit_temperature(cal_logits, cal_true)
    # The review threshold applies to whichever confidence is better calibrated on the
    # calibration split: scaling fitted by NLL can still worsen the binned error there.
    cal_ece = {"raw": expected_calibration_error(cal_true, softmax(cal_logits), n_bins),
               "calibrated": expected_calibration_error(cal_true, softmax(cal_logits, t),
                                                        n_bins)}
    review = "calibrated" if cal_ece["calibrated"] <= cal_ece["raw"] else "raw"
    review_t = t if review == "calibrated" else 1.0
    rec = recommend_threshold(cal_true, softmax(cal_logits, review_t), target_accuracy)
    return {"n_bins": n_bins, "n_calibration": int(len(cal_true)),
            "min_calibration_items": int(min_calibration_items), "temperature": t,
            "calibration_split_ece": cal_ece, "review_confidence": review,
            "review_temperature": review_t, "reject_threshold": rec["threshold"],
            "reject_target_accuracy": target_accuracy,
            "reject_target_reached_on_calibration": rec["reached"], "warnings": warnings}


def calibration_not_fitted(reason: str, *, n_bins: int = 15, target_accuracy: float = 0.95,
                           min_calibration_items: int = 50) -> dict:
    """:func:`fit_calibration`'s record when there is no labelled calibration item: no
    temperature (1.0), no review threshold, and ``not_fitted`` giving the reason.

    Parameters
    ----------
    reason : str
        Why nothing could be fitted (shown where the numbers would be).
    n_bins : int, default=15
        Equal-width confidence bins over [0, 1].
    target_accuracy : float, default=0.95
    min_calibration_items : int, default=50
    """
    return {"n_bins": n_bins, "n_calibration": 0,
            "min_calibration_items": int(min_calibration_items), "temperature": 1.0,
            "calibration_split_ece": None, "review_confidence": "raw",
            "review_temperature": 1.0, "reject_threshold": None,
            "reject_target_accuracy": target_accuracy,
            "reject_target_reached_on_calibration": None, "warnings": [],
            "not_fitted": reason}


class EvalCalibration:
    """The evaluation items' side of the calibration check, as mergeable counts."""

    def __init__(self, fit: dict, n_classes: int):
        from audit.core.accumulators import ConfidenceHistogram, Reliability

        self.fit = fit
        self.raw = Reliability(n_classes, fit["n_bins"])
        self.calibrated = Reliability(n_classes, fit["n_bins"])
        self.review = ConfidenceHistogram(threshold=fit["reject_threshold"])

    def add(self, y_true: np.ndarray, logits: np.ndarray) -> EvalCalibration:
        self.raw.add(y_true, softmax(logits))
        self.calibrated.add(y_true, softmax(logits, self.fit["temperature"]))
        review = softmax(logits, self.fit["review_temperature"])
        self.review.add(review.max(axis=1), review.argmax(axis=1) == y_true)
        return self

    def merge(self, other: EvalCalibration) -> EvalCalibration:
        self.raw.merge(other.raw)
        self.calibrated.merge(other.calibrated)
        self.review.merge(other.review)
        return self

    def result(self) -> dict:
        """The calibration check: ``before`` and ``after`` temperature scaling on the
        evaluation items, the risk-coverage curve of the review confidence, and what
        the review threshold gives there; plus everything :func:`fit_calibration` set."""
        before = metrics_from_reliability(self.raw)
        after = metrics_from_reliability(self.calibrated)
        h = self.review
        n = int(h.count.sum())
        return {
            **{k: v for k, v in self.fit.items() if k != "warnings"},
            "before": before, "after": after,
            "ece": before["ece"], "ece_after": after["ece"],
            "risk_coverage": risk_coverage_from_histogram(h),
            "coverage_at_threshold": h.kept / n,
            "accuracy_at_threshold": h.kept_correct / h.kept if h.kept else None,
            "n_review_at_threshold": n - h.kept,
            "warnings": list(self.fit["warnings"]),
        }


def calibration_report(
    cal_logits: np.ndarray, cal_true: np.ndarray, eval_logits: np.ndarray,
    eval_true: np.ndarray, *, n_bins: int = 15, target_accuracy: float = 0.95,
    min_calibration_items: int = 50,
) -> dict:
    """The calibration check on in-memory logits (:func:`fit_calibration`, then
    :class:`EvalCalibration` over the evaluation items).

    Parameters
    ----------
    cal_logits, eval_logits : ndarray of shape (n, n_classes)
        Logits of the calibration and evaluation items.
    cal_true, eval_true : ndarray of shape (n,)
    n_bins : int, default=15
    target_accuracy : float, default=0.95
        Accuracy the accepted (not manually reviewed) items should reach.
    min_calibration_items : int, default=50
        Fewer calibration items than this gives a warning in the report.
    """
    fit = fit_calibration(cal_logits, cal_true, n_bins=n_bins, target_accuracy=target_accuracy,
                          min_calibration_items=min_calibration_items)
    eval_logits = np.asarray(eval_logits, np.float64)
    return EvalCalibration(fit, eval_logits.shape[1]).add(eval_true, eval_logits).result()


# -- the verdict, the terminal and the report ---------------------------------------
def _flags(results: dict) -> list[dict]:
    """Calibration that may mislead: scaling that worsened ECE, a review threshold on the
    raw confidence, a small calibration split."""
    cal = results["checks"]["calibration"]
    if cal is None:
        return []
    out = []
    ece = "calibration.ece"
    if cal["ece_after"] > cal["ece"]:
        out.append(flag("calibration_worse", "calibration",
                        f"temperature scaling worsened ECE on the evaluation split "
                        f"({_FORMATS.value(ece, cal['ece'])} -> "
                        f"{_FORMATS.value(ece, cal['ece_after'])})"))
    if cal.get("review_confidence") == "raw":
        split = cal.get("calibration_split_ece") or {}
        out.append(flag("review_uses_raw_confidence", "calibration",
                        f"the review threshold applies to the raw confidence: scaling worsened "
                        f"ECE on the calibration split ({_FORMATS.value(ece, split.get('raw'))} "
                        f"-> {_FORMATS.value(ece, split.get('calibrated'))})", "info"))
    if cal["n_calibration"] < cal.get("min_calibration_items", 0):
        out.append(flag("calibration_small", "calibration",
                        f"calibration split has {cal['n_calibration']} items (< "
                        f"{cal['min_calibration_items']}): temperature and review threshold "
                        "are uncertain"))
    return out


def _findings(results: dict, add) -> None:
    cal = results["checks"]["calibration"]
    if cal is None:
        return
    if cal.get("ece") is not None and cal.get("ece_after") is not None:
        add(f"Confidence: on the evaluation split, expected calibration error "
            f"{_FORMATS.value('calibration.ece', cal['ece'])} before and "
            f"{_FORMATS.value('calibration.ece_after', cal['ece_after'])} after temperature "
            f"scaling (T = {_FORMATS.value('calibration.temperature', cal['temperature'])}, "
            "fitted on the calibration split).", "calibration",
            "good" if cal["ece_after"] <= 0.05 else "warn")
    if cal.get("coverage_at_threshold") is not None:
        kind = "calibrated" if cal.get("review_confidence", "calibrated") == "calibrated" \
            else "raw"
        threshold = _FORMATS.value("calibration.reject_threshold", cal["reject_threshold"])
        add(f"At the review threshold {threshold} ({kind} confidence), "
            f"{share(cal['coverage_at_threshold'])} of items are sorted automatically at "
            f"{share(cal['accuracy_at_threshold'])} accuracy (target "
            f"{share(cal['reject_target_accuracy'])}); {cal['n_review_at_threshold']} items "
            "go to manual review.", "calibration",
            "good" if (cal["accuracy_at_threshold"] or 0) >= cal["reject_target_accuracy"]
            else "warn")


def _summary(results: dict) -> list[tuple[str, str]]:
    cal = results["checks"]["calibration"]
    if cal is None:
        return []

    def v(key: str) -> str:
        return _FORMATS.value(f"calibration.{key}", cal.get(key))

    return [("ECE before / after scaling",
             f"{v('ece')} / {v('ece_after')} (T = {v('temperature')})"),
            (_FORMATS.label("calibration.reject_threshold"),
             f"{v('reject_threshold')} -> {v('coverage_at_threshold')} sorted automatically "
             f"at {v('accuracy_at_threshold')}")]


def _context(results: dict, asset) -> dict | None:
    cal = results["checks"]["calibration"]
    if cal is None:
        return None
    rows = [{"name": name, "before": _FORMATS.value(f"calibration.before.{k}", cal["before"][k]),
             "after": _FORMATS.value(f"calibration.after.{k}", cal["after"][k])}
            for k, name in (("ece", "expected calibration error (ECE)"),
                            ("mce", "maximum calibration error (MCE)"),
                            ("classwise_ece", "class-wise ECE"), ("brier", "Brier score"),
                            ("nll", "negative log-likelihood (nats per item)"))]
    calibrated = cal.get("review_confidence", "calibrated") == "calibrated"
    return {
        "rows": rows, "temperature": num(cal["temperature"]),
        "n_calibration": cal["n_calibration"],
        "threshold": _FORMATS.value("calibration.reject_threshold", cal["reject_threshold"]),
        "confidence_kind": "calibrated confidence" if calibrated
        else "raw confidence: temperature scaling worsened ECE on the calibration split",
        "target": pct(cal["reject_target_accuracy"]),
        "reached": cal["reject_target_reached_on_calibration"],
        "coverage": pct(cal["coverage_at_threshold"]),
        "accuracy": pct(cal["accuracy_at_threshold"]),
        "n_review": cal["n_review_at_threshold"],
        "charts": {"reliability": chart("reliability", cal["before"]["reliability"],
                                                     cal["after"]["reliability"]),
                   "risk_coverage": chart("risk_coverage", cal["risk_coverage"],
                                                         cal.get("coverage_at_threshold"))}}


# -- declaration (audit.core.registry) --------------------------------------------------
_CALIBRATION_METRICS = (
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
)


class _CalibrationStream:
    """Reliability counts of the labelled items' logits, raw and temperature-scaled."""

    def __init__(self, plan) -> None:
        self.counts = EvalCalibration(plan.calibration, len(plan.classes))

    def add(self, b) -> None:
        self.counts.add(b.y, b.logits)

    def merge(self, other: _CalibrationStream) -> None:
        self.counts.merge(other.counts)


_FORMATS = Formats(_CALIBRATION_METRICS)  # labels and units of this check's own numbers

register(Check(
    section="calibration", title="Calibration", order=30,
    requirements={"eu-ai-act-15": "both"},
    schema=fragment(__file__, "calibration"), required=True,
    metrics=_CALIBRATION_METRICS,
    flags=_flags, flag_rank=21, findings=_findings, summary=_summary,
    partial="calibration.html.jinja2", context=_context,
    lead="The review threshold decides which items a person checks: it only protects the "
         "line if the confidence it reads is honest.",
    stream=_CalibrationStream,
    compute=lambda part, ctx: part.counts.result(),
))
