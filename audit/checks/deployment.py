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
from audit.checks.calibration import expected_calibration_error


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
