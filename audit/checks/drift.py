"""Is today's data still the data the reference audit saw? Drift tests that need no labels.

Each compares the audited items with a reference audit's items (its item table):

- **image properties** (brightness, contrast, sharpness, object area): the two-sample
  Kolmogorov-Smirnov statistic and p-value, and the population stability index (PSI)
  over ten quantile bins of the reference (PSI > 0.25 is the usual "significant shift");
- **embeddings** (the penultimate features): the squared maximum mean discrepancy with a
  Gaussian kernel (bandwidth: the median pairwise distance) and its permutation p-value;
  and a **domain classifier**: logistic regression telling reference from audited items,
  its cross-validated AUROC (0.5: indistinguishable);
- **predicted class mix**: a chi-square test of the two predicted-class counts.

A test flags drift only when it is significant (p < ``alpha``) *and* its effect size
reaches a threshold (:func:`decide`): the KS statistic for a property (PSI with its
usual 0.1 / 0.25 bands and the normed Wasserstein distance are reported beside it), the
domain classifier's AUROC for the embeddings, the total variation distance of the
predicted class shares, and the unfamiliar share's excess over what it should be. At
production size a KS test on 100 000 items rejects almost any difference; the effect
rule keeps such shifts as "significant but small" (an info flag), not drift. As
Evidently, the share of tests that flag drift is reported for the whole dataset.

Pure functions over arrays; the permutation test and the classifier
(:mod:`audit.checks.embedding_shift`) are seeded and bounded (``max_items`` per side,
``permutations``).
"""

from __future__ import annotations

import numpy as np

from audit.checks.embedding_shift import domain_auroc, mmd_test
from audit.core.check import Check, fragment, register
from audit.core.text import flag, num, pct, share
from audit.core.units import Formats
from audit.core.units import metric as _m


def _finite(x) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return x[np.isfinite(x)]


def psi(reference: np.ndarray, current: np.ndarray, bins: int = 10) -> float | None:
    """Population stability index of ``current`` against ``reference`` quantile bins.

    Parameters
    ----------
    reference, current : array-like of shape (n,)
        One property's values on each side; NaN ignored.
    bins : int, default=10
        Quantile bins of the reference.
    """
    ref, cur = _finite(reference), _finite(current)
    if len(ref) < bins or not len(cur):
        return None
    edges = np.unique(np.quantile(ref, np.linspace(0, 1, bins + 1)))
    if len(edges) < 3:
        return None
    edges[0], edges[-1] = -np.inf, np.inf
    p = np.histogram(ref, edges)[0] / len(ref)
    q = np.histogram(cur, edges)[0] / len(cur)
    p, q = np.clip(p, 1e-4, None), np.clip(q, 1e-4, None)
    return float(np.sum((q - p) * np.log(q / p)))


#: The usual PSI bands: below 0.1 no real change, 0.1-0.25 moderate, above significant.
PSI_BANDS = ((0.1, "none"), (0.25, "moderate"), (float("inf"), "significant"))


def psi_band(value: float | None) -> str | None:
    """The PSI band of ``value`` ("none", "moderate", "significant"; None for None).

    Parameters
    ----------
    value : float or None
    """
    if value is None:
        return None
    return next(name for edge, name in PSI_BANDS if value < edge)


def wasserstein_normed(reference: np.ndarray, current: np.ndarray) -> float | None:
    """Wasserstein-1 distance between the two samples in units of the reference's
    standard deviation (Evidently's normed Wasserstein; None when it is 0 or a side is
    empty).

    Parameters
    ----------
    reference, current : array-like of shape (n,)
    """
    from scipy.stats import wasserstein_distance

    ref, cur = _finite(reference), _finite(current)
    if len(ref) < 2 or not len(cur) or not np.std(ref) > 0:
        return None
    return float(wasserstein_distance(ref, cur) / np.std(ref))


def class_mix_shift(mix: dict) -> float | None:
    """Total variation distance (half the L1 distance) between the two predicted class
    shares of :func:`class_mix`, in [0, 1] (None when the test did not run).

    Parameters
    ----------
    mix : dict
        :func:`class_mix`'s result.
    """
    if mix.get("reference_share") is None:
        return None
    ref, cur = mix["reference_share"], mix["current_share"]
    return float(0.5 * sum(abs(ref[c] - cur.get(c, 0.0)) for c in ref))


def decide(p_value: float | None, effect: float | None, threshold: float, alpha: float,
           effect_name: str) -> dict:
    """Whether one test flags drift: significant (``p_value < alpha``) *and* an effect
    at or over ``threshold``; and the rule that decided, in words.

    Parameters
    ----------
    p_value : float or None
        None: the test did not run (never drift).
    effect : float or None
        None: no effect size could be measured; then significance alone decides, and the
        rule says so.
    threshold : float
    alpha : float
    effect_name : str
        How the rule names the effect ("KS", "domain AUROC", ...).
    """
    if p_value is None:
        return {"significant": None, "effect": effect, "threshold": threshold,
                "drifted": False, "rule": "not run"}
    significant = p_value < alpha
    sig = f"p {p_value:.3g} {'<' if significant else '>='} {alpha:g}"
    if effect is None:
        return {"significant": significant, "effect": None, "threshold": threshold,
                "drifted": significant, "rule": f"{sig} (no effect size measured)"}
    large = effect >= threshold
    return {"significant": significant, "effect": effect, "threshold": threshold,
            "drifted": bool(significant and large),
            "rule": f"{sig} and {effect_name} {effect:.3g} {'>=' if large else '<'} "
                    f"{threshold:g}"}


def drift_verdicts(out: dict, *, alpha: float, min_ks: float, min_domain_auroc: float,
                   min_class_mix_shift: float, min_unfamiliar_excess: float) -> dict:
    """Each test's decision (:func:`decide`, stored as ``decision`` beside its numbers)
    and the summary ``drifted``: which tests flag drift, with ``share_of_tests`` (the
    share of tests that ran and flag drift, Evidently's dataset-level share).

    Parameters
    ----------
    out : dict
        The drift section so far: ``properties``, ``embedding``, ``domain_auroc``,
        ``class_mix`` and ``unfamiliar`` (changed in place: decisions added).
    alpha, min_ks, min_domain_auroc, min_class_mix_shift, min_unfamiliar_excess : float
        ``[drift]`` settings.
    """
    for v in out["properties"].values():
        v["decision"] = decide(v["p_value"], v["ks"], min_ks, alpha, "KS")
    emb = out["embedding"]
    emb["decision"] = decide(emb.get("p_value"), out.get("domain_auroc"), min_domain_auroc,
                             alpha, "domain AUROC")
    mix = out["class_mix"]
    mix["shift"] = class_mix_shift(mix)
    mix["decision"] = decide(mix["p_value"], mix["shift"], min_class_mix_shift, alpha,
                             "class-mix shift")
    u = out["unfamiliar"]
    excess = (u["share"] - u["expected"]) if u.get("share") is not None else None
    u["excess"] = excess
    u["decision"] = decide(u.get("p_value"), excess, min_unfamiliar_excess, alpha,
                           "excess share")
    decisions = [v["decision"] for v in out["properties"].values()] + [
        emb["decision"], mix["decision"], u["decision"]]
    ran = [d for d in decisions if d["rule"] != "not run"]
    return {"unfamiliar": u["decision"]["drifted"], "embedding": emb["decision"]["drifted"],
            "properties": sorted(p for p, v in out["properties"].items()
                                 if v["decision"]["drifted"]),
            "class_mix": mix["decision"]["drifted"],
            "significant_only": sorted(
                [p for p, v in out["properties"].items()
                 if v["decision"]["significant"] and not v["decision"]["drifted"]]
                + [name for name, d in (("embedding", emb["decision"]),
                                        ("class_mix", mix["decision"]),
                                        ("unfamiliar", u["decision"]))
                   if d["significant"] and not d["drifted"]]),
            "share_of_tests": sum(d["drifted"] for d in ran) / len(ran) if ran else None}


def property_drift(reference: dict[str, np.ndarray], current: dict[str, np.ndarray]) -> dict:
    """Per property: ``ks``, ``p_value``, ``psi`` with its ``psi_band``, and
    ``wasserstein_normed`` (None where a side has no values).

    Parameters
    ----------
    reference, current : dict of str -> ndarray of shape (n,)
        Image properties (brightness, contrast, sharpness, object area) per side.
    """
    from scipy.stats import ks_2samp

    out = {}
    for name in reference:
        ref, cur = _finite(reference[name]), _finite(current.get(name, []))
        if len(ref) < 2 or len(cur) < 2:
            out[name] = {"ks": None, "p_value": None, "psi": None, "psi_band": None,
                         "wasserstein_normed": None}
            continue
        test = ks_2samp(ref, cur)
        value = psi(ref, cur)
        out[name] = {"ks": float(test.statistic), "p_value": float(test.pvalue),
                     "psi": value, "psi_band": psi_band(value),
                     "wasserstein_normed": wasserstein_normed(ref, cur)}
    return out


def class_mix(reference: dict[str, int], current: dict[str, int]) -> dict:
    """Chi-square test of two predicted-class count tables (classes with no item on
    either side left out); ``p_value`` None with fewer than two classes.

    Parameters
    ----------
    reference, current : dict of str -> int
        Predicted items per class on each side.
    """
    from scipy.stats import chi2_contingency

    classes = [c for c in reference if reference[c] + current.get(c, 0) > 0]
    if len(classes) < 2:
        return {"chi2": None, "p_value": None, "classes": classes}
    table = np.array([[reference[c] for c in classes], [current.get(c, 0) for c in classes]])
    if table.sum(axis=1).min() == 0:
        return {"chi2": None, "p_value": None, "classes": classes}
    chi2, p, _, _ = chi2_contingency(table)
    total = table.sum(axis=1, keepdims=True)
    return {"chi2": float(chi2), "p_value": float(p), "classes": classes,
            "reference_share": dict(zip(classes, (table[0] / total[0]).tolist())),
            "current_share": dict(zip(classes, (table[1] / total[1]).tolist()))}


def unfamiliar_share(scores: np.ndarray, threshold: float, expected: float,
                     n_fit: int | None = None, rank: int | None = None) -> dict:
    """How many audited items the OOD review rule sends to review, against what it sends
    on in-distribution data.

    Parameters
    ----------
    scores : ndarray of shape (n,)
        The rule's score of each audited item (higher = more familiar); NaN ignored.
    threshold : float
        The rule's threshold: an item scoring below it goes to review.
    expected : float
        The share it sends on the data it was fitted on (1 - coverage).
    n_fit, rank : int, optional
        The threshold is the ``rank``-th smallest of ``n_fit`` scores of
        in-distribution items. With them the test accounts for the threshold's own
        sampling noise: for exchangeable scores the count below the ``rank``-th order
        statistic of ``n_fit`` is beta-binomial(n, rank, n_fit - rank + 1), with mean
        share rank / (n_fit + 1). A plain binomial at ``expected`` treats the threshold
        as exact and flags drift far too often when it rests on a few dozen items.

    Returns
    -------
    dict: ``n``, ``share`` (items below the threshold / n), ``expected``, the one-sided
    ``p_value`` of seeing at least that many (None when n = 0), and ``test``.
    """
    from scipy.stats import betabinom, binomtest

    s = _finite(scores)
    if not len(s):
        return {"n": 0, "share": None, "expected": expected, "p_value": None, "test": None}
    k = int(np.sum(s < threshold))
    if n_fit and rank and 1 <= rank <= n_fit:
        p = float(betabinom.sf(k - 1, len(s), rank, n_fit - rank + 1))
        test = (f"beta-binomial: the threshold is order statistic {rank} of {n_fit} "
                "in-distribution scores")
        expected = rank / (n_fit + 1)
    else:
        p = binomtest(k, len(s), min(max(expected, 1e-12), 1.0), alternative="greater").pvalue
        test = "binomial at 1 - coverage (the threshold's own noise not known)"
    return {"n": int(len(s)), "share": k / len(s), "expected": expected,
            "p_value": float(min(max(p, 0.0), 1.0)), "test": test}


# -- the verdict, the terminal and the report ---------------------------------------
def _rule(node: dict) -> str:
    return (node.get("decision") or {}).get("rule") or ""


def _flags(results: dict) -> list[dict]:
    """Drift against the reference: the tests that are significant at alpha *and* whose
    effect reaches its threshold, each with the rule that fired."""
    drift = results["checks"].get("drift")
    if not drift:
        return []
    out = []
    d = drift["drifted"]
    if d["embedding"]:
        out.append(flag("embedding_drift", "drift",
                         f"the audited items' features differ from the reference's "
                         f"(MMD test and domain classifier: {_rule(drift['embedding'])})"))
    if d["properties"]:
        out.append(flag("property_drift", "drift",
                         "image properties shifted against the reference: " + "; ".join(
                             f"{p} ({_rule(drift['properties'][p])})" for p in d["properties"])))
    if d["class_mix"]:
        out.append(flag("class_mix_drift", "drift",
                         f"the predicted class mix changed against the reference "
                         f"(chi-square: {_rule(drift['class_mix'])})"))
    if d.get("unfamiliar"):
        u = drift["unfamiliar"]
        out.append(flag("unfamiliar_items", "drift",
                         f"the OOD review rule ({u['score']}) sends {share(u['share'])} of the "
                         f"audited items to review, against {share(u['expected'])} on "
                         f"{u['fitted_on']} ({_rule(u)})"))
    if d.get("significant_only"):
        out.append(flag("drift_below_effect_thresholds", "drift",
                         "significant but too small to count as drift: "
                         + ", ".join(x.replace("_", " ") for x in d["significant_only"])
                         + " (see the [drift] min_* settings)", "info"))
    return out


def _findings(results: dict, add) -> None:
    drift = results["checks"].get("drift")
    if not drift:
        return
    d = drift["drifted"]
    what = (["features (embeddings)"] if d["embedding"] else []) + [
        p.replace("_", " ") for p in d["properties"]] + (
        ["predicted class mix"] if d["class_mix"] else []) + (
        [f"unfamiliar items ({share(drift['unfamiliar']['share'])} sent to review)"]
        if d.get("unfamiliar") else [])
    ref = "reference audit" if drift.get("reference_kind") == "audit" else "reference folder"
    add((f"Drift against the {ref} in " + ", ".join(what) + ".") if what else
        f"No drift against the {ref} at the tests' level (α = {drift['alpha']:g}).",
        "drift", "warn" if what else "good")


def _summary(results: dict) -> list[tuple[str, str]]:
    drift = results["checks"].get("drift")
    if not drift:
        return []
    paths = ["drift.embedding.p_value", "drift.domain_auroc"]
    if (drift.get("unfamiliar") or {}).get("share") is not None:
        paths.append("drift.unfamiliar.share")
    out = []
    for path in paths:
        node = drift
        for part in path.split(".")[1:]:
            node = node.get(part) if isinstance(node, dict) else None
        out.append((_FORMATS.label(path), _FORMATS.value(path, node)))
    return out


def _context(results: dict, asset) -> dict | None:
    """The drift tests as table rows, each with whether it rejects "same data"."""
    drift = results["checks"].get("drift")
    if not drift:
        return None
    alpha = drift["alpha"]
    rows = []
    kind = "audit" if drift.get("reference_kind") == "audit" else "folder"
    def decided(node: dict, fallback: bool) -> bool:
        decision = node.get("decision")  # results before schema 2.3: p-value only
        return decision["drifted"] if decision else fallback

    for prop, v in drift["properties"].items():
        band = f"PSI, {v['psi_band']}" if v.get("psi_band") else "PSI"
        rows.append({"test": f"{prop.replace('_', ' ')}: KS statistic ({band}; normed "
                             f"Wasserstein {num(v.get('wasserstein_normed'))})",
                     "value": f"{num(v['ks'])} (PSI {num(v['psi'])})", "p": num(v["p_value"]),
                     "rule": _rule(v),
                     "drift": decided(v, v["p_value"] is not None and v["p_value"] < alpha)})
    emb = drift["embedding"]
    if emb.get("status") == "complete":
        rows.append({"test": f"embeddings: MMD² ({emb['permutations']} permutations), effect: "
                             "domain classifier AUROC (0.5 = same)",
                     "value": f"{num(emb['mmd2'])} (AUROC {num(drift['domain_auroc'])})",
                     "p": num(emb["p_value"]), "rule": _rule(emb),
                     "drift": decided(emb, emb["p_value"] < alpha)})
    else:
        rows.append({"test": "embeddings", "value": "not run", "p": emb.get("reason", ""),
                     "rule": "", "drift": None})
    unfamiliar = drift.get("unfamiliar") or {}
    if unfamiliar.get("share") is not None:
        rows.append({"test": f"unfamiliar items: share the OOD review rule ({unfamiliar['score']}) "
                             f"sends to review (expected {pct(unfamiliar['expected'])} on "
                             f"{unfamiliar['fitted_on']})",
                     "value": pct(unfamiliar["share"]), "p": num(unfamiliar["p_value"]),
                     "rule": _rule(unfamiliar),
                     "drift": decided(unfamiliar, unfamiliar["p_value"] < alpha)})
    mix = drift["class_mix"]
    rows.append({"test": "predicted class mix: chi-square (effect: total variation distance)",
                 "value": f"{num(mix['chi2'])} (shift {num(mix.get('shift'))})",
                 "p": num(mix["p_value"]), "rule": _rule(mix),
                 "drift": decided(mix, mix["p_value"] is not None and mix["p_value"] < alpha)})
    return {"reference": drift["reference"], "n_reference": drift["n_reference"],
            "n_current": drift["n_current"], "alpha": num(alpha), "rows": rows,
            "kind": f"reference {kind}"}



# -- declaration (audit.core.registry) --------------------------------------------------
_DRIFT_METRICS = (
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
    *(_m(f"drift.properties.{prop}.{k}", f"{prop.replace('_', ' ')} drift {label}", u, d)
      for prop in ("brightness", "contrast", "sharpness", "object_area")
      for k, label, u, d in (("wasserstein_normed", "normed Wasserstein distance", "1",
                              "lower"),)),
    _m("drift.class_mix.shift", "predicted class mix shift (total variation)", "fraction",
       "lower"),
    _m("drift.unfamiliar.excess", "unfamiliar share over its expected share", "fraction",
       "lower"),
    _m("drift.drifted.share_of_tests", "share of drift tests flagging drift", "fraction",
       "lower"),
    *(_m(f"drift.thresholds.{k}", label, u, "none") for k, label, u in (
        ("min_ks", "KS statistic that counts as drift", "ratio"),
        ("min_domain_auroc", "domain AUROC that counts as drift", "ratio"),
        ("min_class_mix_shift", "class mix shift that counts as drift", "fraction"),
        ("min_unfamiliar_excess", "unfamiliar excess that counts as drift", "fraction"))),
    _m("drift.n_reference", "reference items (drift)", "count", "none"),
    _m("drift.n_current", "audited items (drift)", "count", "none"),
    _m("drift.alpha", "drift test level", "1", "none"),
)
def drift_table(frame, ctx) -> dict | None:
    """The drift section (a whole-table check): this audit's evaluation items against
    ``[drift] reference``.

    Parameters
    ----------
    frame : pandas.DataFrame
        The item table's rows (``split``, ``pred``, ``ood_score``, ``prop.*`` and
        ``features`` when there is a reference).
    ctx : audit.core.check.Context
        ``ctx.inputs["reference"]``: the reference sample (an earlier audit's evaluation
        items, or a folder of images scored before the stream), or None;
        ``ctx.inputs["ood_rule"]``: the OOD review rule, or None.

    Returns
    -------
    dict, or None without a reference.
    """
    from audit.checks.slices import item_properties
    from audit.core.itemtable import decode_features

    cfg = ctx.config.drift
    ref = ctx.inputs.get("reference")
    if ref is None:
        return None
    cur = frame[frame["split"] == "eval"]
    seed = int(ctx.config.seed)
    out = {"reference": ref.path, "reference_kind": ref.kind,
           "n_reference": int(ref.n), "n_current": int(len(cur)), "alpha": float(cfg.alpha)}
    out["properties"] = property_drift(ref.properties, item_properties(cur))
    fa = ref.features
    fb = decode_features(cur["features"]) if "features" in cur.columns else None
    if fa is None or fb is None or fa.shape[1] != fb.shape[1] or min(len(fa), len(fb)) < 5:
        why = ("the reference or this audit stored no penultimate features (see "
               "model.features)" if fa is None or fb is None else
               "their features differ in length (another model)" if fa.shape[1] != fb.shape[1]
               else "fewer than 5 items on a side")
        # The metrics stay, as null: a gate rule on them is skipped with the reason.
        out["embedding"] = {"status": "not_run", "reason": why, "mmd2": None, "p_value": None}
        out["domain_auroc"] = None
    else:
        out["embedding"] = {"status": "complete", **mmd_test(
            fa, fb, permutations=int(cfg.permutations), max_items=int(cfg.max_items),
            seed=seed)}
        out["domain_auroc"] = domain_auroc(fa, fb, max_items=int(cfg.max_items),
                                                 seed=seed)
    classes = ctx.classes
    cur_counts = {c: int(n) for c, n in cur["pred"].value_counts().items()}
    out["class_mix"] = class_mix({c: ref.counts.get(c, 0) for c in classes},
                                       {c: cur_counts.get(c, 0) for c in classes})
    rule = ctx.inputs.get("ood_rule")
    if rule is not None and "ood_score" in cur.columns and cur["ood_score"].notna().any():
        out["unfamiliar"] = {"status": "complete", "score": rule["score"],
                             "threshold": rule["threshold"],
                             "fitted_on": rule["fitted_on"],
                             **unfamiliar_share(cur["ood_score"].to_numpy(float),
                                                      rule["threshold"], 1 - rule["coverage"],
                                                      rule.get("n_fit"), rule.get("rank"))}
    else:
        out["unfamiliar"] = {"status": "not_run", "share": None, "p_value": None,
                             "reason": "no OOD review rule (no calibration items to fix its "
                                       "threshold on)"}
    out["thresholds"] = {"min_ks": float(cfg.min_ks),
                         "min_domain_auroc": float(cfg.min_domain_auroc),
                         "min_class_mix_shift": float(cfg.min_class_mix_shift),
                         "min_unfamiliar_excess": float(cfg.min_unfamiliar_excess)}
    out["drifted"] = drift_verdicts(out, alpha=out["alpha"], **out["thresholds"])
    return out


def _drift_columns(ctx) -> tuple[str, ...]:
    """What drift reads of the item table: the features (the widest column) only when
    there is a reference to compare them with."""
    if ctx.inputs.get("reference") is None:
        return ()
    return ("pred", "ood_score", "prop.*", "features")


_FORMATS = Formats(_DRIFT_METRICS)  # labels and units of this check's own numbers

register(Check(
    section="drift", title="Drift", order=80, labelled=False,
    schema=fragment(__file__, "drift"),
    absent="no --reference audit was given",
    metrics=_DRIFT_METRICS,
    flags=_flags, flag_rank=40, findings=_findings, summary=_summary,
    hidden_when_absent=True, partial="drift.html.jinja2", context=_context,
    table=drift_table, table_columns=_drift_columns,
    lead="A new camera, light or background changes the input before any label shows it: "
         "these tests compare today's items with the reference ones.",
))
