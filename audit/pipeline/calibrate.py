"""The calibration stage, run by the runner after :func:`audit.pipeline.prepare.prepare`:
the forward engine chosen and checked, the calibration split (and a ``[drift] reference``
folder) scored, temperature and the OOD review rule fitted. It reads the
:class:`~audit.pipeline.prepare.Prepared` and changes nothing of it: what it fixes is a
new :class:`Calibrated`, which the evaluation stream and assemble read."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from audit.core.metrics import LABEL_FREE
from audit.core.progress import bar, say
from audit.core.stats import keep_count
from audit.pipeline.items import bad_file_warnings
from audit.pipeline.prepare import Prepared
from audit.pipeline.stream import stream

if TYPE_CHECKING:
    from audit.config import Config

#: Calibration items the LiteRT engine is checked against Keras on (the first ones).
ENGINE_CHECK_ITEMS = 256


@dataclass(frozen=True, kw_only=True)
class Calibrated(Prepared):
    """A :class:`Prepared` with what the calibration stage fixed: the stream's input."""

    engine: object
    deployed: object | None  # (classifier, engine) of --deployed
    cal_logits: np.ndarray
    cal_proba: np.ndarray
    cal_phash: np.ndarray
    cal_features: np.ndarray | None = None  # (n_cal, d) penultimate features
    features: dict = field(default_factory=dict)  # how the feature-space scores were fitted
    #: score name -> out-of-sample scores of the items the review rule was fitted on
    fit_scores: dict = field(default_factory=dict)
    fitted_on: str = ""  # which items those are ("calibration split", a reference's)
    reference: object | None = None  # audit.reference.ReferenceSample of [drift] reference
    unreadable: frozenset = frozenset()  # listed, then failed to decode


def calibrate(prep: Prepared, *, quiet: bool = False, advance=None) -> Calibrated:
    """Pick the engine and score the calibration split (kept: it is bounded, and
    temperature fitting needs its logits), score a reference folder, fit the review
    rule. ``prep`` is read, not changed: the plan fitted here is a copy of its plan."""
    from audit.pipeline.stages import Scored

    config, clf = prep.config, prep.clf
    warnings = list(prep.warnings)
    timings = dict(prep.timings)
    t = time.perf_counter()
    plan = dataclasses.replace(prep.plan)  # this stage's own, fitted below
    cal_set, data, cache = prep.cal_set, prep.data, prep.cache
    with bar(len(cal_set.paths), "calibration split (and the forward engine's check)",
             quiet or advance is not None) as own:
        engine, parts, check_images, engine_s = _calibration_engine(
            clf, config, cal_set, plan, advance or own, warnings,
            check_set=data.subset(prep.eval_idx[:ENGINE_CHECK_ITEMS]), cache=cache,
            on_workers=prep.runner_work)  # on Beam the workers score the split
    t_dep = time.perf_counter()
    deployed = _load_deployed(config, clf, check_images) if config.model.deployed else None
    timings["engine_s"] = engine_s + time.perf_counter() - t_dep
    if "runner_passes" in timings:
        timings["runner_passes"] = {**timings["runner_passes"],
                                    "calibration_items": len(cal_set.paths)}
    parts = parts or [Scored.empty(len(clf.classes))]
    cal_bad = [b for p in parts for b in p.bad]
    warnings += bad_file_warnings(cal_bad)
    # Decoded badly: listed among the bad files of the set they came from (subsets share
    # their parent's list), so each item is counted exactly once.
    cal_set.bad.extend(cal_bad)
    cal_set = cal_set.subset(np.concatenate([p.positions for p in parts]))
    cal_logits = np.concatenate([p.logits for p in parts])
    cal_features = np.concatenate([p.features for p in parts]) \
        if all(p.features is not None for p in parts) else None
    t_ref = time.perf_counter()
    sample = reference_sample(config, clf, plan, engine, prep.reference_source, cache)
    timings["reference_s"] = time.perf_counter() - t_ref
    fit = _fit_review(config, plan, cal_set, cal_logits, cal_features, sample, warnings,
                      engine.record)
    timings["calibration_s"] = (time.perf_counter() - t - timings["engine_s"]
                                - timings["reference_s"])
    kept = {f.name: getattr(prep, f.name) for f in dataclasses.fields(Prepared)}
    return Calibrated(**{**kept, "cal_set": cal_set, "plan": plan,
                         "warnings": tuple(warnings), "timings": timings},
                      engine=engine, deployed=deployed, cal_logits=cal_logits,
                      cal_proba=np.concatenate([p.proba for p in parts]),
                      cal_phash=np.concatenate([p.phash for p in parts]),
                      cal_features=cal_features, features=fit.record,
                      fit_scores=fit.fit_scores,
                      fitted_on=(fit.rule or {}).get("fitted_on", ""),
                      reference=sample, unreadable=frozenset(b.path for b in cal_bad))


def _engine_for(clf, config: Config, check_images: np.ndarray):
    """The forward engine, checked on ``check_images`` (for a deployed model)."""
    from model.engines import choose_engine

    return choose_engine(clf, config.run.engine, check_images, int(config.batch_size),
                         float(config.run.engine_tolerance))


def _score_calibration(cal_set, plan, engine, clf, advance, cache=None):
    """The calibration split's scored batches (pixels dropped), and the pixels and raw
    outputs of its first :data:`ENGINE_CHECK_ITEMS` items: what an engine is checked
    against Keras on."""
    from audit.pipeline.cached import StreamCache

    parts, pixels, outputs, kept = [], [], [], 0
    cached = StreamCache.for_stream(cache, clf, plan, engine, corrupt=False, properties=False)
    for s in stream(cal_set, np.arange(len(cal_set.paths)), plan, engine, source=clf.path,
                    corrupt=False, advance=advance, cache=cached):
        take = min(len(s.ids), ENGINE_CHECK_ITEMS - kept)
        if take > 0:
            pixels.append(s.pixels[:take])
            outputs.append((s.logits if engine.has_logits else s.proba)[:take])
            kept += take
        s.pixels = np.zeros((0,), np.uint8)  # the split can be large: keep no pixels
        parts.append(s)
    if not pixels:
        size = plan.image_size
        return parts, np.zeros((0, size, size, 3), np.uint8), np.zeros((0, len(plan.classes)))
    return parts, np.concatenate(pixels), np.concatenate(outputs)


def _calibration_engine(clf, config: Config, cal_set, plan, advance, warnings: list,
                        check_set=None, cache=None, on_workers: str | None = None):
    """Score the calibration split on the engine the audit will use; the engine, its
    scored parts and the check pixels.

    LiteRT, when it is a candidate, scores the split first, and its outputs on the
    first items are compared with Keras' (:func:`model.engines.confirm_engine`),
    so the check costs one Keras pass and no extra decode or LiteRT pass. If it
    fails or disagrees, the split is scored again on Keras. Without calibration items
    (a label-free audit) the engine is checked on ``check_set`` (the first evaluation
    items), whose scores are then dropped: ([], ...) is returned for the parts.

    ``on_workers`` (the Beam runner's work location): the engine is chosen and checked
    here on the split's first items only, and the workers score the whole split
    (:func:`audit.pipeline.beam_passes.calibration_on_workers`)."""
    if on_workers is not None and len(cal_set.paths):
        from audit.pipeline.beam_passes import calibration_on_workers

        first = cal_set.subset(np.arange(min(ENGINE_CHECK_ITEMS, len(cal_set.paths))))
        engine, _, pixels, engine_s = _calibration_engine(clf, config, first, plan,
                                                          lambda n: None, warnings)
        return (engine, calibration_on_workers(cal_set, plan, clf, config, engine, on_workers,
                                               cache), pixels, engine_s)
    if not len(cal_set.paths) and check_set is not None:
        engine, _, pixels, engine_s = _calibration_engine(clf, config, check_set, plan,
                                                          lambda n: None, warnings,
                                                          cache=cache)
        return engine, [], pixels, engine_s
    from audit.core.errors import ConfigError, DataError
    from audit.core.itemcache import CacheDisagreement
    from model.engines import confirm_engine, engine_candidates, lite_failed

    t = time.perf_counter()
    engine, lite = engine_candidates(clf, config.run.engine)
    engine_s = time.perf_counter() - t
    parts = None
    if lite is not None:
        plan.engine = "litert"
        try:
            parts, pixels, outputs = _score_calibration(cal_set, plan, lite, clf, advance,
                                                        cache)
        except (ConfigError, DataError, CacheDisagreement):
            raise  # the data's (or the cache's) fault, not the engine's
        except Exception as exc:  # the interpreter (and NaN outputs) raise many types
            engine = lite_failed(engine, exc, lite)
        else:
            t = time.perf_counter()
            engine = confirm_engine(engine, lite, pixels, outputs, plan.batch_size,
                                    float(config.run.engine_tolerance))
            engine_s += time.perf_counter() - t
            if engine is not lite:
                parts = None
    if engine.record.get("fallback"):
        warnings.append(f"forward engine: {engine.record['fallback']}; using keras")
        say(f"warning: {warnings[-1]}")  # shown even with --quiet: the audit runs slower
    plan.engine = engine.name
    if parts is None:
        parts, pixels, _ = _score_calibration(cal_set, plan, engine, clf, advance, cache)
    return engine, parts, pixels, engine_s


def _load_deployed(config: Config, clf, check_images: np.ndarray):
    from audit.core.errors import ModelError
    from model.store import load_classifier

    dep = load_classifier(config.model.deployed, unsafe=config.model.unsafe,
                          classes=clf.classes)
    if dep.classes != clf.classes or dep.image_size != clf.image_size:
        raise ModelError(f"{dep.path}: classes {dep.classes} at {dep.image_size} px do not "
                         f"match the source model's {clf.classes} at {clf.image_size} px",
                         "pass the artifact exported from this --model")
    return dep, _engine_for(dep, config, check_images)


def _fit_review(config: Config, plan, cal_set, cal_logits: np.ndarray,
                cal_features: np.ndarray | None, sample, warnings: list[str],
                engine: dict) -> FeatureFit:
    """Temperature and the review threshold (into ``plan.calibration``), the feature OOD
    scores and the OOD review rule (into ``plan``); what was fitted. ``engine``: the
    engine's record; an ONNX one says which tensor its features are (or why there are
    none: :mod:`model.onnx_graph`)."""
    from audit.checks.calibration import calibration_not_fitted, fit_calibration

    cal = config.calibration
    sizes = {"n_bins": int(cal.bins), "target_accuracy": float(cal.target_accuracy),
             "min_calibration_items": int(cal.min_items)}
    plan.calibration = fit_calibration(cal_logits, cal_set.labels, **sizes) if len(cal_logits) \
        else calibration_not_fitted(LABEL_FREE + "; no [data].calibration folder", **sizes)
    warnings += plan.calibration["warnings"]
    fit_on = (cal_features, cal_set.labels, cal_logits, "calibration split")
    if not len(cal_logits) and sample is not None and sample.labelled is not None:
        lab = sample.labelled
        fit_on = (lab["features"], lab["labels"], lab["logits"], sample.labelled_from)
        warnings.append(f"label-free audit: the OOD scores and review threshold are fitted on "
                        f"{sample.labelled_from} ({len(lab['labels'])} items)")
    found = engine.get("features_from")
    fit = fit_feature_ood(config, *fit_on[:3], plan.calibration, len(plan.classes),
                          fitted_on=fit_on[3], layer=found or FEATURE_LAYER,
                          no_features=f"the ONNX graph gives no penultimate features: {found}"
                          if found and engine.get("features") is None else NO_FEATURES)
    plan.features, plan.ood_rule = fit.params, fit.rule
    warnings += fit.warnings
    return fit


#: Where a Keras model's (and its LiteRT flatbuffer's) features are read.
FEATURE_LAYER = "input of the last Dense layer"
#: Why feature-space checks may not run.
NO_FEATURES = ("the forward engine gives no penultimate features (a model without a Dense "
               "layer, a .tflite artifact, which is exported with its logits only, or an "
               ".onnx graph whose features tensor was not found)")


class FeatureFit(NamedTuple):
    """What :func:`fit_feature_ood` fixes before the stream."""

    params: dict | None  # audit.checks.feature_ood.fit, or None
    rule: dict | None  # the OOD review rule
    record: dict  # for results.json (model.features)
    warnings: list[str]
    #: score name -> out-of-sample scores of the fitting items, shape (n_fit,)
    fit_scores: dict[str, np.ndarray]


def fit_feature_ood(config: Config, features: np.ndarray | None, labels: np.ndarray,
                    cal_logits: np.ndarray, calibration: dict, n_classes: int, *,
                    fitted_on: str = "calibration split", layer: str = FEATURE_LAYER,
                    no_features: str = NO_FEATURES):
    """Fit the feature-space OOD scores on labelled in-distribution items (the
    calibration split, or ``fitted_on`` in a label-free audit) and fix the OOD review
    rule's threshold: (params or None, rule or None, the record for results.json,
    warnings).

    Without features (or too few items to fit) the feature scores are not run, with
    the reason, and a rule asking for one falls back to max-softmax, with a warning;
    without any item there is no rule."""
    from audit.checks import feature_ood
    from audit.checks.confidence import softmax
    from audit.checks.ood import msp_score, neg_energy_score

    cfg = config.ood
    if not len(labels):
        reason = (f"{LABEL_FREE}; the scores need labelled in-distribution items: give a "
                  "[data].calibration folder, or --reference the model's training folder")
        return FeatureFit(None, None, {"status": "not_run", "reason": reason}, [
            f"OOD review rule not run: {reason}"], {})
    params, reason, warnings = None, no_features, []
    if features is not None:
        try:
            params = feature_ood.fit(features, labels, n_classes, int(cfg.k),
                                     max_bank=int(cfg.max_bank), seed=int(config.seed))
        except ValueError as exc:
            reason = str(exc)
    score = cfg.score
    if score in ("mahalanobis", "knn") and params is None:
        warnings.append(f"[ood] score = {score!r} needs penultimate features, but {reason}; "
                        "the OOD review rule uses max-softmax (msp)")
        score = "msp"
    scorers = {"msp": lambda: msp_score(softmax(cal_logits, calibration["review_temperature"])),
               "energy": lambda: neg_energy_score(cal_logits),
               "mahalanobis": lambda: feature_ood.mahalanobis_cross_scores(
                   features, labels, n_classes, seed=int(config.seed)),
               "knn": lambda: feature_ood.knn_score(params, features, leave_one_out=True)}
    # Every score out of sample on the fitting items: the rule's threshold is one of them,
    # and the item table stores them all (so the threshold can be re-derived).
    fit_scores, failed = {}, {}
    for name, scorer in scorers.items():
        if name in ("mahalanobis", "knn") and params is None:
            continue
        try:
            fit_scores[name] = scorer()
        except ValueError as exc:  # a cross-fitting fold with too few distinct items
            failed[name] = exc
    if score in failed:
        warnings.append(f"[ood] score = {score!r} could not be scored out of sample on the "
                        f"calibration split ({failed[score]}); the OOD review rule uses "
                        "max-softmax (msp)")
        score = "msp"
    cal = fit_scores[score]
    coverage = float(cfg.coverage)
    rule = {"score": score, "threshold": feature_ood.review_threshold(cal, coverage),
            "coverage": coverage, "fitted_on": fitted_on, "n_fit": int(len(cal)),
            # the threshold is this order statistic (1-based, ascending) of the scores:
            # the keep_count(n, coverage)-th highest
            "rank": len(cal) - keep_count(len(cal), coverage) + 1} if len(cal) else None
    record = {"status": "not_run", "reason": reason} if params is None else {
        "status": "fitted", "fitted_on": fitted_on, "n_fit": params["n_fit"],
        "dim": params["dim"], "k": params["k"], "n_bank": params["n_bank"],
        "covariance_shrinkage": params["shrinkage"],
        "layer": layer}
    return FeatureFit(params, rule, record, warnings, fit_scores)


def reference_sample(config: Config, clf, plan, engine, ref, cache=None):
    """The :class:`audit.reference.ReferenceSample` of ``[drift] reference`` (None
    without one): read from its item table, or scored now (clean passes, at most
    ``max_items`` seeded items) when it is a folder."""
    from audit import reference
    from audit.pipeline.cached import StreamCache

    if ref is None:
        return None
    classes = clf.classes
    path = str(config.drift.reference)
    if ref[0] == "audit":
        return reference.from_audit(path, ref[3], classes,
                                    (ref[1].get("model") or {}).get("classes"))
    data = ref[1]
    positions = reference.sample_positions(len(data.paths), int(config.drift.max_items),
                                           int(config.seed))
    cached = StreamCache.for_stream(cache, clf, plan, engine, corrupt=False, properties=True)
    return reference.from_folder(path, data, classes, stream(
        data, positions, plan, engine, source="reference", corrupt=False, properties=True,
        cache=cached))

