"""Does the deployed artifact behave like the model it was made from?

Both models score the same evaluation items. Agreement is the share of items
with the same predicted class; per class, the recall of each and the drop
(source - deployed, positive = the deployed model is worse) with a paired
bootstrap interval (the same resampled items for both models); ECE of each.
Items whose predicted class flips are listed.
"""

from __future__ import annotations

import numpy as np

from audit.checks._validation import check_predictions
from audit.checks.confidence import expected_calibration_error
from audit.core.check import Check, fragment, register
from audit.core.text import interval, num, pct, share
from audit.core.units import Formats
from audit.core.units import metric as _m


def deployment_report(y_true, source_prob, deployed_prob, classes: list[str], paths: list[str],
                      *, n_resamples: int = 1000, seed: int = 0, max_listed: int = 200) -> dict:
    """The deployment check.

    Parameters
    ----------
    y_true : ndarray of shape (n,)
    source_prob, deployed_prob : ndarray of shape (n, n_classes)
        Probabilities of the source model and of the deployed artifact.
    classes, paths : lists of the class names and the items' paths.
    n_resamples, seed : the paired bootstrap (one Poisson weight per item and resample).
    max_listed : int
        Flips listed in results.json (all are counted).

    Returns
    -------
    dict: ``agreement``, ``n_flips``, ``accuracy_source`` / ``accuracy_deployed`` /
    ``accuracy_drop`` (with ``accuracy_drop_ci``), ``ece_source`` / ``ece_deployed`` /
    ``ece_delta``, ``per_class`` (recall_source, recall_deployed, recall_drop,
    recall_drop_ci, support), ``flips`` (path, true, source, deployed).
    """
    y, ps, pred_s = check_predictions(y_true, source_prob, len(classes))
    _, pd, pred_d = check_predictions(y_true, deployed_prob, len(classes))
    ok_s, ok_d = (pred_s == y).astype(float), (pred_d == y).astype(float)
    w = np.random.default_rng(seed).poisson(1.0, (n_resamples, len(y))).astype(float)

    def interval(mask: np.ndarray) -> list[float | None]:
        ws = w[:, mask]
        with np.errstate(invalid="ignore", divide="ignore"):
            d = (ws @ ok_s[mask] - ws @ ok_d[mask]) / ws.sum(1)
        d = d[np.isfinite(d)]
        return [float(v) for v in np.percentile(d, [2.5, 97.5])] if len(d) else [None, None]

    per_class = {}
    for j, c in enumerate(classes):
        mask = y == j
        n = int(mask.sum())
        rs = float(ok_s[mask].mean()) if n else None
        rd = float(ok_d[mask].mean()) if n else None
        per_class[c] = {"support": n, "recall_source": rs, "recall_deployed": rd,
                        "recall_drop": None if rs is None else rs - rd,
                        "recall_drop_ci": interval(mask) if n else [None, None]}
    flipped = np.flatnonzero(pred_s != pred_d)
    ece_s = expected_calibration_error(y, ps)
    ece_d = expected_calibration_error(y, pd)
    everything = np.ones(len(y), bool)
    return {
        "n_items": int(len(y)), "agreement": float(np.mean(pred_s == pred_d)),
        "n_flips": int(len(flipped)),
        "accuracy_source": float(ok_s.mean()), "accuracy_deployed": float(ok_d.mean()),
        "accuracy_drop": float(ok_s.mean() - ok_d.mean()),
        "accuracy_drop_ci": interval(everything),
        "ece_source": ece_s, "ece_deployed": ece_d, "ece_delta": ece_d - ece_s,
        "per_class": per_class,
        "flips": [{"path": paths[k], "true": classes[y[k]], "source": classes[pred_s[k]],
                   "deployed": classes[pred_d[k]]} for k in flipped[:max_listed]],
    }


# -- the verdict, the terminal and the report ---------------------------------------
def _findings(results: dict, add) -> None:
    dep = results["checks"].get("deployment")
    if dep:
        add(f"Deployed artifact agrees with the source model on {share(dep.get('agreement'))} "
            f"of items ({dep.get('n_flips', 0)} flips).", "deployment",
            "good" if (dep.get("agreement") or 0) >= 0.99 else "warn")


def _summary(results: dict) -> list[tuple[str, str]]:
    dep = results["checks"].get("deployment")
    if not dep:
        return []
    acc_d = _FORMATS.value("deployment.accuracy_deployed", dep["accuracy_deployed"])
    acc_s = _FORMATS.value("deployment.accuracy_source", dep["accuracy_source"])
    return [("deployed model", f"{(dep.get('deployed_model') or {}).get('file')}: agrees on "
             f"{_FORMATS.value('deployment.agreement', dep['agreement'])}, {dep['n_flips']} of "
             f"{dep['n_items']} items flip class, accuracy {acc_d} (source {acc_s})")]


def _context(results: dict, asset) -> dict | None:
    """The deployed artifact beside its source: agreement, per-class recall drops, flips."""
    dep = results["checks"].get("deployment")
    if not dep:
        return None
    model = dep.get("deployed_model") or {}
    return {
        "file": model.get("file"), "quantization": model.get("quantization") or "float32",
        "format": model.get("format"), "agreement": pct(dep["agreement"]),
        "n_flips": dep["n_flips"], "n_items": dep.get("n_items"),
        "accuracy": (pct(dep.get("accuracy_source")), pct(dep.get("accuracy_deployed")),
                     pct(dep["accuracy_drop"]), interval(dep.get("accuracy_drop_ci"))),
        "ece": (num(dep.get("ece_source")), num(dep.get("ece_deployed"))),
        "rows": [{"cls": c, "support": r.get("support"), "source": pct(r.get("recall_source")),
                  "deployed": pct(r.get("recall_deployed")), "drop": pct(r.get("recall_drop")),
                  "ci": interval(r.get("recall_drop_ci"))}
                 for c, r in dep["per_class"].items()],
        "flips": dep["flips"][:30],
    }



# -- declaration (audit.core.registry) --------------------------------------------------
_DEPLOYMENT_METRICS = (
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
)
_FORMATS = Formats(_DEPLOYMENT_METRICS)  # labels and units of this check's own numbers

register(Check(
    section="deployment", title="Deployed artifact", order=70, labelled=False,
    schema=fragment(__file__, "deployment"),
    absent="no --deployed model was given",
    metrics=_DEPLOYMENT_METRICS,
    findings=_findings, summary=_summary, hidden_when_absent=True,
    partial="deployment.html.jinja2", context=_context,
    lead="The robot runs the exported artifact, not the training file: this is what changes "
         "between the two.",
))
