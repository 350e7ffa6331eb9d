"""Out-of-distribution detection: are unseen materials flagged as unsure?

Scores are "higher = more in-distribution": the maximum softmax probability
(MSP) and the negative energy ``logsumexp(logits)`` (Liu et al., 2020).
AUROC is better when higher (0.5 is chance); FPR at 95 % TPR, the share of
OOD items still accepted when 95 % of in-distribution items are, is better
when lower.
"""

from __future__ import annotations

import numpy as np

from audit.core.check import Check, fragment, register
from audit.core.stats import threshold_keeping
from audit.core.text import num, pct, share
from audit.core.units import Formats
from audit.core.units import metric as _m


def msp_score(proba: np.ndarray) -> np.ndarray:
    """Maximum softmax probability, shape (n,).

    Parameters
    ----------
    proba : ndarray of shape (n_items, n_classes)
        Probabilities (temperature-scaled where the review rule reads them).
    """
    return np.asarray(proba, dtype=np.float64).max(axis=1)


def neg_energy_score(logits: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """``T * logsumexp(logits / T)``, shape (n,); higher means more in-distribution.

    Parameters
    ----------
    logits : ndarray of shape (n_items, n_classes)
    temperature : float, default=1.0
    """
    from scipy.special import logsumexp

    return temperature * logsumexp(np.asarray(logits, dtype=np.float64) / temperature, axis=1)


#: Score resolution of the mergeable OOD counts (MSP to 1e-6, energy to 1e-4): fine
#: enough that rounding ties almost no two items, and the item table stores the
#: scores rounded the same way (:func:`as_counted`), so roc_curve on its columns gives
#: the audit's AUROC and FPR to the last digit.
MSP_SCALE, ENERGY_SCALE = 1e6, 1e4
#: Every OOD score the audit computes, in the item table's column order (``score.<name>``).
SCORE_NAMES = ("msp", "energy", "mahalanobis", "knn")


def score_scale(name: str) -> float:
    """The counts' scale of score ``name``: scores are counted to 1 / scale.

    Parameters
    ----------
    name : {"msp", "energy", "mahalanobis", "knn"}
    """
    from audit.checks.feature_ood import SCALES

    return {"msp": MSP_SCALE, "energy": ENERGY_SCALE, **SCALES}[name]


def as_counted(name: str, scores: np.ndarray) -> np.ndarray:
    """Scores rounded as :class:`audit.core.accumulators.ScoreCounts` counts them, shape
    (n,): what the item table's ``score.<name>`` columns hold.

    Parameters
    ----------
    name : {"msp", "energy", "mahalanobis", "knn"}
    scores : ndarray of shape (n,)
    """
    scale = score_scale(name)
    return np.rint(np.asarray(scores, np.float64) * scale) / scale


class ScorePair:
    """Counts of one score over in-distribution and OOD items."""

    def __init__(self, scale: float):
        from audit.core.accumulators import ScoreCounts

        self.id, self.ood = ScoreCounts(scale), ScoreCounts(scale)

    def merge(self, other: ScorePair) -> ScorePair:
        self.id.merge(other.id)
        self.ood.merge(other.ood)
        return self


def detection_from_counts(pair: ScorePair) -> dict:
    """AUROC (ID as positives, ties count half) and FPR at 95 % TPR from score counts.

    Parameters
    ----------
    pair : ScorePair
        Quantised score counts of in-distribution and OOD items.
    """
    id_v, id_c = pair.id.arrays()
    ood_v, ood_c = pair.ood.arrays()
    n_id, n_ood = int(id_c.sum()), int(ood_c.sum())
    cum = np.r_[0, np.cumsum(id_c)]
    below = cum[np.searchsorted(id_v, ood_v, side="left")]  # ID items scoring < v
    equal = cum[np.searchsorted(id_v, ood_v, side="right")] - below
    auroc = float(((n_id - below - equal) + 0.5 * equal) @ ood_c / (n_id * n_ood))
    # The usual definition (scikit-learn roc_curve's first point with TPR >= 0.95): the
    # threshold keeps the ceil(0.95 n) highest-scoring ID items.
    threshold = threshold_keeping(id_v, id_c, 0.95)
    fpr = float(ood_c[ood_v >= threshold].sum() / n_ood)
    return {"auroc": auroc, "fpr_at_95_tpr": fpr}


def item_scores(proba: np.ndarray, logits: np.ndarray, features: np.ndarray | None,
                params: dict | None) -> dict[str, np.ndarray]:
    """Every OOD score of a batch (higher = more in-distribution), name -> (n,):
    ``msp`` of ``proba`` (after the review temperature), ``energy`` of ``logits``, and
    with fitted feature ``params`` and features (n, d), ``mahalanobis`` and ``knn``.

    Parameters
    ----------
    proba : ndarray of shape (n_items, n_classes)
    logits : ndarray of shape (n_items, n_classes)
    features : ndarray of shape (n_items, d) or None
    params : dict or None
        Fitted feature scores (:func:`audit.checks.feature_ood.fit`).
    """
    from audit.checks import feature_ood

    out = {"msp": msp_score(proba), "energy": neg_energy_score(logits)}
    if params is not None and features is not None and len(features):
        out.update(feature_ood.scores(params, features))
    return out


class OODCounts:
    """Mergeable counts of the OOD check: MSP and energy (and, with fitted feature
    scores, Mahalanobis and kNN) of ID and OOD items, OOD items under the
    confidence threshold, and what the OOD review rule sends to review."""

    def __init__(self, reject_threshold: float | None, features: dict | None = None,
                 rule: dict | None = None):
        from audit.checks.feature_ood import SCALES

        self.reject_threshold = reject_threshold
        self.msp, self.energy = ScorePair(MSP_SCALE), ScorePair(ENERGY_SCALE)
        self.caught = 0
        self.feature_params = features
        self.feature_pairs = {n: ScorePair(sc) for n, sc in SCALES.items()} if features else {}
        self.rule = rule
        self.review = {"id": 0, "id_n": 0, "ood": 0, "ood_n": 0}

    def add(self, scores: dict[str, np.ndarray], *, ood: bool) -> OODCounts:
        """Items of one batch, all in-distribution or all OOD: their
        :func:`item_scores` (name -> (n,))."""
        side = "ood" if ood else "id"
        getattr(self.msp, side).add(scores["msp"])
        getattr(self.energy, side).add(scores["energy"])
        if ood and self.reject_threshold is not None:
            self.caught += int(np.sum(scores["msp"] < self.reject_threshold))
        for name, pair in self.feature_pairs.items():
            if name in scores:
                getattr(pair, side).add(scores[name])
        if self.rule is not None and self.rule["score"] in scores:
            self.review[side] += int(np.sum(scores[self.rule["score"]] < self.rule["threshold"]))
            self.review[f"{side}_n"] += len(scores["msp"])
        return self

    def merge(self, other: OODCounts) -> OODCounts:
        self.msp.merge(other.msp)
        self.energy.merge(other.energy)
        self.caught += other.caught
        for name, pair in self.feature_pairs.items():
            pair.merge(other.feature_pairs[name])
        for k in self.review:
            self.review[k] += other.review[k]
        return self

    def result(self) -> dict:
        """The OOD check: ``msp`` and ``energy`` (auroc, fpr_at_95_tpr each; and
        ``mahalanobis`` and ``knn`` when the model gives features, else None), ``n_ood``,
        ``caught_by_reject_threshold`` (share of OOD items whose confidence is below
        the threshold, higher is better), ``review`` (the OOD review rule: its score and
        threshold, the shares of ID and OOD items it sends to review) and ``auroc``
        (MSP's, for gate rules)."""
        msp = detection_from_counts(self.msp)
        n_ood = self.msp.ood.n
        out = {
            "n_ood": n_ood,
            "n_id": self.msp.id.n,
            "msp": msp,
            "energy": detection_from_counts(self.energy),
            "auroc": msp["auroc"],
            "caught_by_reject_threshold": (self.caught / n_ood
                                           if self.reject_threshold is not None else None),
            "reject_threshold": self.reject_threshold,
            "score_resolution": {"msp": 1 / MSP_SCALE, "energy": 1 / ENERGY_SCALE},
        }
        for name in ("mahalanobis", "knn"):  # null when not run: gate rules skip them
            pair = self.feature_pairs.get(name)
            out[name] = detection_from_counts(pair) if pair and pair.ood.n and pair.id.n \
                else {"auroc": None, "fpr_at_95_tpr": None}
            if pair:
                out["score_resolution"][name] = 1 / pair.id.scale
        if self.rule is not None:
            r = self.review
            out["review"] = {**{k: self.rule[k] for k in ("score", "threshold", "coverage")},
                             "id_sent_to_review": r["id"] / r["id_n"] if r["id_n"] else None,
                             "ood_sent_to_review": r["ood"] / r["ood_n"] if r["ood_n"]
                             else None}
        return out


def fpr_at_tpr(id_scores: np.ndarray, ood_scores: np.ndarray, tpr: float = 0.95) -> float:
    """Share of OOD items scoring at or above the threshold that keeps ``tpr`` of ID items
    (:func:`audit.core.stats.threshold_keeping`: scikit-learn ``roc_curve``'s FPR at its
    first point with TPR >= ``tpr``).

    Parameters
    ----------
    id_scores, ood_scores : array-like of shape (n,)
        Higher = more in-distribution.
    tpr : float, default=0.95
    """
    values, counts = np.unique(np.asarray(id_scores, np.float64), return_counts=True)
    threshold = threshold_keeping(values, counts, tpr)
    return float(np.mean(np.asarray(ood_scores, np.float64) >= threshold))


def ood_report(
    id_proba: np.ndarray, id_logits: np.ndarray, ood_proba: np.ndarray, ood_logits: np.ndarray,
    reject_threshold: float | None,
) -> dict:
    """The OOD check on in-memory predictions (see :meth:`OODCounts.result`).

    Parameters
    ----------
    id_proba, id_logits : ndarray of shape (n_id, n_classes)
        In-distribution (evaluation) items; probabilities after temperature scaling.
    ood_proba, ood_logits : ndarray of shape (n_ood, n_classes)
    reject_threshold : float or None
        The calibration check's confidence threshold for manual review.
    """
    counts = OODCounts(reject_threshold).add(item_scores(id_proba, id_logits, None, None),
                                             ood=False)
    return counts.add(item_scores(ood_proba, ood_logits, None, None), ood=True).result()


# -- the verdict, the terminal and the report ---------------------------------------
def _findings(results: dict, add) -> None:
    ood = results["checks"].get("ood")
    if not ood:
        return
    aurocs = {name: (ood.get(key) or {}).get("auroc") for key, name in (
        ("msp", "max-softmax"), ("energy", "energy"), ("knn", "kNN"),
        ("mahalanobis", "Mahalanobis"))}
    best = max((v for v in aurocs.values() if v is not None), default=None)
    review = ood.get("review") or {}
    add(f"Unknown materials ({ood['n_ood']} items): AUROC " + ", ".join(
        f"{name} {v:.3g}" for name, v in aurocs.items() if v is not None)
        + (f"; the OOD review rule ({review['score']}) sends "
           f"{share(review.get('ood_sent_to_review'))} of them to review"
           if review else "")
        + f"; the confidence threshold alone {share(ood['caught_by_reject_threshold'])}.",
        "ood", "good" if best is not None and best >= 0.9 else "warn")


#: How much better another score must separate the OOD set before the rule's score is
#: flagged (AUROC points): below it, the difference is within what one OOD set shows.
RULE_MARGIN = 0.05


def _flags(results: dict) -> list[dict]:
    """The OOD review rule's score against the others on this OOD set: a rule worse than
    chance, or clearly worse than a simpler score, is said where the verdict is."""
    from audit.core.text import flag

    ood = results["checks"].get("ood")
    review = (ood or {}).get("review")
    if not review:
        return []
    aurocs = {key: (ood.get(key) or {}).get("auroc") for key, _ in _OOD_SCORES}
    mine = aurocs.get(review["score"])
    if mine is None:
        return []
    others = {k: v for k, v in aurocs.items() if v is not None and k != review["score"]}
    best = max(others, key=others.get, default=None)
    name = dict(_OOD_SCORES)
    if mine < 0.5:
        return [flag("ood_rule_worse_than_chance", "ood",
                     f"the OOD review rule's score ({review['score']}) separates this OOD set "
                     f"worse than chance (AUROC {mine:.3f})"
                     + (f"; {best} scores {others[best]:.3f}: set [ood] score = \"{best}\""
                        if best else ""))]
    if best is not None and others[best] - mine >= RULE_MARGIN:
        return [flag("ood_rule_outscored", "ood",
                     f"the OOD review rule's score ({review['score']}, AUROC {mine:.3f}) "
                     f"separates this OOD set less well than {name[best].split(' (')[0]} "
                     f"(AUROC {others[best]:.3f}): consider [ood] score = \"{best}\"")]
    return []


def _summary(results: dict) -> list[tuple[str, str]]:
    ood = results["checks"].get("ood")
    return [(_FORMATS.label("ood.auroc"), _FORMATS.value("ood.auroc", ood.get("auroc")))] if ood \
        else []


#: The OOD scores, as the report names them.
_OOD_SCORES = (("msp", "max softmax probability"), ("energy", "energy (logsumexp of the logits)"),
               ("mahalanobis", "Mahalanobis distance on the penultimate features"),
               ("knn", "k-th nearest neighbour on the penultimate features"))


def _context(results: dict, asset) -> dict | None:
    """The OOD table (every score the audit computed, or why one was not run) and the
    OOD review rule."""
    ood = results["checks"].get("ood")
    if not ood:
        return None
    features = ood.get("features") or {}
    rows = []
    rule = (ood.get("review") or {}).get("score")
    for key, name in _OOD_SCORES:
        entry = ood.get(key)
        if entry and entry.get("auroc") is not None:
            rows.append({"name": name, "auroc": num(entry["auroc"]),
                         "fpr": pct(entry["fpr_at_95_tpr"]),
                         "note": "the OOD review rule's score" if key == rule else ""})
        elif key in ("mahalanobis", "knn"):
            rows.append({"name": name, "auroc": "not run", "fpr": "",
                         "note": features.get("reason") or "not computed by this audit"})
    review = ood.get("review")
    return {"n": ood["n_ood"], "rows": rows, "caught": pct(ood["caught_by_reject_threshold"]),
            "features": features,
            "review": None if not review else {
                "score": dict(_OOD_SCORES).get(review["score"], review["score"]),
                "threshold": num(review["threshold"]), "coverage": pct(review["coverage"]),
                "id": pct(review["id_sent_to_review"]),
                "ood": pct(review["ood_sent_to_review"])}}



# -- declaration (audit.core.registry) --------------------------------------------------
_OOD_METRICS = (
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
    _m("ood.n_id", "in-distribution items (OOD check)", "count", "none"),
)


class _OODStream:
    """Score histograms of every audited item (the in-distribution side) and of the OOD
    folder's items."""

    def __init__(self, plan) -> None:
        self.counts = OODCounts(plan.calibration["reject_threshold"], plan.features,
                                plan.ood_rule)

    def add(self, b) -> None:
        self.counts.add(b.scores, ood=False)

    def add_ood(self, b) -> None:
        self.counts.add(b.scores, ood=True)

    def merge(self, other: _OODStream) -> None:
        self.counts.merge(other.counts)


_FORMATS = Formats(_OOD_METRICS)  # labels and units of this check's own numbers

register(Check(
    section="ood", title="Out-of-distribution", order=40, labelled=False,
    requirements={"eu-ai-act-15": "both", "iso-24029-1": "both"},
    schema=fragment(__file__, "ood"), required=True,
    absent="no --ood folder was given",
    metrics=_OOD_METRICS,
    flags=_flags, flag_rank=45, findings=_findings, summary=_summary,
    partial="ood.html.jinja2", context=_context,
    lead="Items of materials the model never saw should go to review, not into a bale.",
    stream=_OODStream,
    compute=lambda part, ctx: part.counts.result() if part.counts.msp.ood.n else None,
))
