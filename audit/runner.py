"""The audit pipeline: config -> model -> predictions -> checks -> results.json.

Side effects (loading files, running the network) happen here; the checks in
:mod:`audit.checks` are pure functions over the predictions this module makes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from audit import __version__
from audit.errors import ConfigError
from audit.metrics import LABEL_FREE, finite_number
from audit.progress import bar, say
from audit.results import SCHEMA_VERSION


def _reference(meta: dict, part: str):
    """The model's record of one split (paths, and hashes when the sidecar has them)."""
    from audit.checks.leakage import Reference, hex_to_hash

    split = (meta.get("data") or {}).get("split") or {}
    paths = list((split.get("paths") or {}).get(part) or [])
    sha = list((split.get("sha256") or {}).get(part) or [])
    phash = list((split.get("phash") or {}).get(part) or [])
    return Reference(paths, sha if len(sha) == len(paths) else [],
                     hex_to_hash(phash) if len(phash) == len(paths) else np.zeros(0, np.uint64))


def check_leakage(config: dict, meta: dict, eval_set, cal_set,
                  phash: np.ndarray | None = None) -> tuple[dict, np.ndarray, np.ndarray]:
    """Run the leakage check on the audited items; the report and the kept indices.

    ``eval_set`` and ``cal_set`` are Datasets (already the chosen items; their
    pixels are not needed). Without ``phash`` (before the stream) only exact
    matches are looked for, which is what decides exclusion; with the
    perceptual hashes gathered during the stream (0 for excluded items) the
    near-duplicate search runs too. With ``[data].leakage = "exclude"`` (the
    default) items identical to a training image are dropped from both;
    ``"error"`` refuses to audit them.
    """
    from audit.checks.leakage import leakage_report
    from audit.errors import DataError

    mode = config["data"]["leakage"]
    train, val = _reference(meta, "train"), _reference(meta, "val")
    n_eval, n_cal = len(eval_set.paths), len(cal_set.paths)
    everything = np.arange(n_eval), np.arange(n_cal)
    if not train.paths:
        return {"status": "not_run", "mode": mode,
                "reason": "the model's metadata does not list its training images (no "
                          "sidecar, or one written without a split)"}, *everything
    near = int(config["data"]["near_duplicate_distance"]) if phash is not None else -1
    report = leakage_report(eval_set.sha256 + cal_set.sha256,
                            phash if phash is not None else np.zeros(n_eval + n_cal, np.uint64),
                            eval_set.paths + cal_set.paths,
                            ["eval"] * n_eval + ["calibration"] * n_cal, train, val,
                            max_distance=near, mode=mode)
    exclude = report.pop("exclude")
    if report["status"] == "partial":
        report["reason"] = ("the model's metadata has no content hashes (an older sidecar): "
                            "items were matched by relative path only and not excluded")
    if exclude and mode == "error":
        first = report["exact_train"][0]
        raise DataError(f"{len(exclude)} audited items are training images of this model, "
                        f"e.g. {first['path']} = training image {first['matches']}",
                        'audit held-out data, or set [data] leakage = "exclude"')
    if mode != "exclude":
        return report, *everything
    drop = set(exclude)
    keep_eval = np.array([k for k in range(n_eval) if k not in drop], np.int64)
    keep_cal = np.array([k for k in range(n_cal) if k + n_eval not in drop], np.int64)
    if not len(keep_eval):
        raise DataError(f"all {n_eval} evaluation items are training images of this model "
                        f"(same content as files of its training split; first: "
                        f"{eval_set.paths[0]})", "audit images the model was not trained on")
    return report, keep_eval, keep_cal


def choose_items(data, meta: dict, calibration_fraction: float, seed: int
                 ) -> tuple[np.ndarray, np.ndarray, str]:
    """Evaluation and calibration indices into ``data`` (:func:`_choose_items`), the
    calibration items in content-key order: the temperature fit sums over them, and a
    float sum depends on its order, so a manifest listed in another order fits the same
    temperature to the last digit."""
    from audit.accumulators import content_keys

    keys = content_keys(getattr(data, "sha256", None) or [""] * len(data.paths), data.paths)
    ev, cal, source = _choose_items(data, meta, calibration_fraction, seed, keys)
    return ev, cal[np.argsort(keys[cal], kind="stable")], source


def _choose_items(data, meta: dict, calibration_fraction: float, seed: int,
                  keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """Evaluation and calibration indices into ``data``, and where they came from.

    When the data folder is the one the model was trained on (same fingerprint),
    only its held-out items are used: the test split for evaluation and the
    validation split for calibration (or, when only one of them is there, that one
    divided by ``calibration_fraction``). Otherwise the labelled items are split, stratified;
    unlabelled items (manifest rows without a label) are all evaluation items.
    """
    from model.data import stratified_split

    split = (meta.get("data") or {}).get("split") or {}
    if meta.get("data", {}).get("fingerprint") == data.fingerprint and split.get("paths"):
        where = {p: i for i, p in enumerate(data.paths)}
        paths = split["paths"]
        test = np.array([where[p] for p in paths.get("test", []) if p in where], np.int64)
        val = np.array([where[p] for p in paths.get("val", []) if p in where], np.int64)
        if len(test) and len(val):
            return test, val, "held-out test split of the model's training data (val = calibration)"
        # One held-out part (a model trained on its validation split too, or one without
        # a test split): divided, as a folder the model never saw would be.
        part, name = (test, "test") if len(test) else (val, "validation")
        cal, ev = stratified_split(data.labels[part], (calibration_fraction,
                                                       1 - calibration_fraction), seed,
                                   keys[part])
        return part[ev], part[cal], (f"held-out {name} split of the model's training data, "
                                     "stratified into calibration and evaluation parts")
    labelled = np.flatnonzero(data.labels >= 0)
    cal, ev = stratified_split(data.labels[labelled],
                               (calibration_fraction, 1 - calibration_fraction), seed,
                               keys[labelled])
    ev = np.sort(np.concatenate([labelled[ev], np.flatnonzero(data.labels < 0)]))
    what = "manifest" if data.manifest else "whole data folder"
    return ev, labelled[cal], f"{what}, stratified into calibration and evaluation parts"


def _check_sizes(n_eval: int, n_cal: int, leaked: bool, source: str,
                 label_free: bool = False) -> None:
    """Enough items to score and to calibrate on, before any forward pass. A label-free
    audit needs no calibration split (given one, it needs two items, as any audit)."""
    from audit.errors import DataError

    if n_eval >= 1 and (n_cal >= 2 or (label_free and n_cal == 0)):
        return
    why = " after excluding training images" if leaked else ""
    raise DataError(f"too few items to audit{why}: {n_eval} evaluation and {n_cal} "
                    f"calibration items (need >= 1 and >= 2) from the {source}",
                    "audit a larger folder, raise [data].calibration_fraction or give a "
                    "[data].calibration folder")


def _label_free_inputs(config: dict, where: str) -> None:
    """A label-free audit needs something to compare with; refuse one that has nothing."""
    from audit.errors import DataError

    if not (config["drift"]["reference"] or config["data"]["ood"]):
        raise DataError(f"{where} has no labelled items, so no performance check can run, and "
                        "neither --reference nor --ood was given: there is nothing to audit",
                        "add a label column, or pass --reference BASELINE_RESULTS_OR_TRAIN_DIR "
                        "for a drift audit (and --ood DIR)")


def file_options(config: dict) -> dict:
    """How image files are read: the bad-file rules of ``[data]``."""
    d = config["data"]
    return {"skip_bad": bool(d["skip_bad"]), "follow_symlinks": bool(d["follow_symlinks"]),
            "max_pixels": int(d["max_image_pixels"])}


def _train_if_asked(config: dict, out_dir: Path, quiet: bool) -> str:
    from audit.commands.train import train_and_save
    from model.recipes import get_recipe

    recipe = get_recipe(config["model"]["recipe"])
    target = out_dir / f"model-{recipe.name}.keras"
    say(f"training recipe {recipe.name!r} on {config['data']['eval']} -> {target}", quiet)
    train_and_save(config["data"]["eval"], recipe, target, seed=config["seed"], quiet=quiet,
                   **file_options(config))
    return str(target)


#: Calibration items the LiteRT engine is checked against Keras on (the first ones).
ENGINE_CHECK_ITEMS = 256


@dataclass
class Prepared:
    """Everything fixed before the evaluation stream starts."""

    config: dict
    clf: object
    data: object  # model.data.Dataset without pixels: the evaluation source
    eval_idx: np.ndarray
    cal_set: object  # Dataset of the calibration items (pixels not kept)
    cal_folder: object | None
    ood_data: object | None
    source: str
    leakage: dict
    plan: object  # audit.stages.Plan
    engine: object
    deployed: object | None  # (classifier, engine) of --deployed
    cal_logits: np.ndarray
    cal_proba: np.ndarray
    cal_phash: np.ndarray
    warnings: list[str]
    timings: dict[str, float]
    cal_features: np.ndarray | None = None  # (n_cal, d) penultimate features
    features: dict = field(default_factory=dict)  # how the feature-space scores were fitted
    reference: object | None = None  # audit.reference.ReferenceSample of [drift] reference
    label_free: bool = False  # no evaluation item has a label
    unreadable: set = field(default_factory=set)  # listed, then failed to decode


def _load_source(config: dict, classes: list[str] | None, files: dict):
    """The evaluation items: a class folder or a manifest, listed and checked, not decoded."""
    from model.items import read_manifest, scan_items

    if config["data"]["manifest"]:
        return read_manifest(config["data"]["manifest"], classes=classes,
                             skip_bad=files["skip_bad"], max_pixels=files["max_pixels"])
    return scan_items(config["data"]["eval"], classes=classes, **files)


@dataclass
class Listed:
    """The audit's files, listed, header-checked and hashed before any model is loaded."""

    classes: list[str]
    data: object  # model.data.Dataset without pixels
    cal_folder: object | None
    ood: object | None


def list_items(config: dict, *, quiet: bool = False) -> Listed:
    """List and check every input file against the model's classes (read from its
    sidecar, else the data's), with no TensorFlow: a bad file, an unknown class folder or
    an unlabelled manifest with nothing to compare it with is refused in this step."""
    from model.items import scan_items, scan_unlabelled
    from model.store import peek_classes

    classes = peek_classes(config["model"]["path"]) or _source_classes(config)
    files = file_options(config)
    say("listing and checking the input files", quiet)
    data = _load_source(config, classes, files)
    if len(data.labels) and not np.any(data.labels >= 0):
        _label_free_inputs(config, data.manifest or data.root)
    cal_dir = config["data"]["calibration"]
    cal_folder = scan_items(cal_dir, classes=classes, **files) \
        if cal_dir and cal_dir != "split" else None
    ood = scan_unlabelled(config["data"]["ood"], **files) if config["data"]["ood"] else None
    return Listed(classes, data, cal_folder, ood)


def _source_classes(config: dict) -> list[str]:
    """Class names the data holds (for a model file without its own list)."""
    from model.data import scan_folder

    if config["data"]["manifest"]:
        from model.items import manifest_classes

        return manifest_classes(config["data"]["manifest"])
    return scan_folder(config["data"]["eval"])[0]


def _engine_for(clf, config: dict, check_images: np.ndarray):
    """The forward engine, checked on ``check_images`` (for a deployed model)."""
    from model.engines import choose_engine

    return choose_engine(clf, config["run"]["engine"], check_images, int(config["batch_size"]),
                         float(config["run"]["engine_tolerance"]))


def _score_calibration(cal_set, plan, engine, source: str, advance):
    """The calibration split's scored batches (pixels dropped), and the pixels and raw
    outputs of its first :data:`ENGINE_CHECK_ITEMS` items: what an engine is checked
    against Keras on."""
    parts, pixels, outputs, kept = [], [], [], 0
    for s in stream(cal_set, np.arange(len(cal_set.paths)), plan, engine, source=source,
                    corrupt=False, advance=advance):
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


def _calibration_engine(clf, config: dict, cal_set, plan, advance, warnings: list,
                        check_set=None):
    """Score the calibration split on the engine the audit will use; the engine, its
    scored parts and the check pixels.

    LiteRT, when it is a candidate, scores the split first, and its outputs on the
    first items are compared with Keras' (:func:`model.engines.confirm_engine`),
    so the check costs one Keras pass and no extra decode or LiteRT pass. If it
    fails or disagrees, the split is scored again on Keras. Without calibration items
    (a label-free audit) the engine is checked on ``check_set`` (the first evaluation
    items), whose scores are then dropped: ([], ...) is returned for the parts."""
    if not len(cal_set.paths) and check_set is not None:
        engine, _, pixels, engine_s = _calibration_engine(clf, config, check_set, plan,
                                                          lambda n: None, warnings)
        return engine, [], pixels, engine_s
    from audit.errors import ConfigError, DataError
    from model.engines import confirm_engine, engine_candidates, lite_failed

    t = time.perf_counter()
    engine, lite = engine_candidates(clf, config["run"]["engine"])
    engine_s = time.perf_counter() - t
    parts = None
    if lite is not None:
        plan.engine = "litert"
        try:
            parts, pixels, outputs = _score_calibration(cal_set, plan, lite, clf.path, advance)
        except (ConfigError, DataError):
            raise  # the data's fault, not the engine's
        except Exception as exc:  # the interpreter (and NaN outputs) raise many types
            engine = lite_failed(engine, exc, lite)
        else:
            t = time.perf_counter()
            engine = confirm_engine(engine, lite, pixels, outputs, plan.batch_size,
                                    float(config["run"]["engine_tolerance"]))
            engine_s += time.perf_counter() - t
            if engine is not lite:
                parts = None
    if engine.record.get("fallback"):
        warnings.append(f"forward engine: {engine.record['fallback']}; using keras")
        say(f"warning: {warnings[-1]}")  # shown even with --quiet: the audit runs slower
    plan.engine = engine.name
    if parts is None:
        parts, pixels, _ = _score_calibration(cal_set, plan, engine, clf.path, advance)
    return engine, parts, pixels, engine_s


def _load_deployed(config: dict, clf, check_images: np.ndarray):
    from audit.errors import ModelError
    from model.store import load_classifier

    dep = load_classifier(config["model"]["deployed"], unsafe=config["model"]["unsafe"],
                          classes=clf.classes)
    if dep.classes != clf.classes or dep.image_size != clf.image_size:
        raise ModelError(f"{dep.path}: classes {dep.classes} at {dep.image_size} px do not "
                         f"match the source model's {clf.classes} at {clf.image_size} px",
                         "pass the artifact exported from this --model")
    return dep, _engine_for(dep, config, check_images)


def prepare(config: dict, out_dir: Path, *, quiet: bool = False, advance=None,
            listed: Listed | None = None) -> Prepared:
    """Load the model, list and check the items, exclude leaked ones, pick the engine
    and score the calibration split (kept: it is bounded, and temperature fitting
    needs its logits). ``listed`` (:func:`list_items`) is reused when its classes are
    the loaded model's."""
    from audit.checks.calibration import calibration_not_fitted, fit_calibration
    from audit.reference import load_reference
    from audit.stages import Plan, Scored
    from model.items import scan_unlabelled
    from model.store import load_classifier

    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    seed, bs = int(config["seed"]), int(config["batch_size"])
    if not (config["data"]["eval"] or config["data"]["manifest"]):
        raise ConfigError("no evaluation data: pass --data DIR, --manifest FILE or set "
                          "[data].eval")
    model_path = config["model"]["path"]
    if not model_path:
        if not config["model"]["recipe"]:
            raise ConfigError("no model: pass --model FILE or --recipe NAME")
        model_path = _train_if_asked(config, out_dir, quiet)
    from audit.progress import working

    with working(f"loading the model {Path(model_path).name}", quiet):
        clf = load_classifier(model_path, unsafe=config["model"]["unsafe"],
                              classes=_source_classes(config),
                              preprocessing=config["model"]["preprocessing"])
    warnings: list[str] = list(clf.assumptions)
    files = file_options(config)
    if listed is not None and listed.classes != clf.classes:
        listed = None  # a model trained by --recipe, or a sidecar that changed meanwhile
    data = listed.data if listed is not None else _load_source(config, clf.classes, files)
    warnings += bad_file_warnings(data.bad)
    _check_groups(config, data)
    eval_idx, cal_idx, source = choose_items(
        data, clf.meta, config["data"]["calibration_fraction"], seed)
    cal_dir = config["data"]["calibration"]
    cal_folder = None
    if cal_dir and cal_dir != "split":
        from model.items import scan_items

        cal_folder = listed.cal_folder if listed is not None else \
            scan_items(cal_dir, classes=clf.classes, **files)
        if source.startswith("held-out"):
            eval_idx = np.sort(np.concatenate([eval_idx, cal_idx]))
            source = "held-out items of the model's training data; calibration folder given"
        else:
            eval_idx = np.arange(len(data.paths))
            source = "whole data folder; calibration from a separate folder"
        cal_idx = np.array([], np.int64)
    cal_set = data.subset(cal_idx) if cal_folder is None else cal_folder
    leakage, keep_eval, keep_cal = check_leakage(config, clf.meta, data.subset(eval_idx),
                                                 cal_set)
    eval_idx = eval_idx[keep_eval]
    cal_set = cal_set.subset(keep_cal)
    n_labelled = int(np.sum(data.labels[eval_idx] >= 0))
    label_free = n_labelled == 0 and len(eval_idx) > 0
    if label_free:
        _label_free_inputs(config, data.manifest or data.root)
    _check_sizes(len(eval_idx) if label_free else n_labelled, len(cal_set.paths),
                 bool((leakage.get("counts") or {}).get("excluded")), source, label_free)
    ood_data = (listed.ood if listed is not None else scan_unlabelled(config["data"]["ood"],
                                                                       **files)) \
        if config["data"]["ood"] else None
    reference = load_reference(config["drift"]["reference"], {"skip_bad": True},
                               clf.classes) if config["drift"]["reference"] else None
    timings["load_s"] = time.perf_counter() - t0

    t = time.perf_counter()
    plan = Plan(classes=clf.classes, image_size=clf.image_size,
                # Corrupted passes only score labelled items: a label-free audit skips them.
                corruptions=[] if label_free else list(config["robustness"]["corruptions"]),
                severities=list(config["robustness"]["severities"]), seed=seed,
                batch_size=bs, n_resamples=int(config["fairness"]["bootstrap"]),
                calibration={}, group_columns=list(config["fairness"]["groups"]),
                min_group_items=int(config["fairness"]["min_group_items"]),
                skip_bad=files["skip_bad"], max_pixels=files["max_pixels"])
    with bar(len(cal_set.paths), "calibration split (and the forward engine's check)",
             quiet or advance is not None) as own:
        engine, parts, check_images, engine_s = _calibration_engine(
            clf, config, cal_set, plan, advance or own, warnings,
            check_set=data.subset(eval_idx[:ENGINE_CHECK_ITEMS]))
    t_dep = time.perf_counter()
    deployed = _load_deployed(config, clf, check_images) if config["model"]["deployed"] \
        else None
    engine_s += time.perf_counter() - t_dep
    timings["engine_s"] = engine_s
    k = len(clf.classes)
    parts = parts or [Scored.empty(k)]
    cal_bad = [b for p in parts for b in p.bad]
    warnings += bad_file_warnings(cal_bad)
    # Decoded badly: listed among the bad files of the set they came from (subsets share
    # their parent's list), so each item is counted exactly once.
    cal_set.bad.extend(cal_bad)
    cal_set = cal_set.subset(np.concatenate([p.positions for p in parts]))
    cal_logits = np.concatenate([p.logits for p in parts])
    cal_cfg = config["calibration"]
    sizes = {"n_bins": int(cal_cfg["bins"]), "target_accuracy": float(cal_cfg["target_accuracy"]),
             "min_calibration_items": int(cal_cfg["min_items"])}
    plan.calibration = fit_calibration(cal_logits, cal_set.labels, **sizes) if len(cal_logits) \
        else calibration_not_fitted(LABEL_FREE + "; no [data].calibration folder", **sizes)
    warnings += plan.calibration["warnings"]
    cal_features = np.concatenate([p.features for p in parts]) \
        if all(p.features is not None for p in parts) else None
    t_ref = time.perf_counter()
    sample = _reference_sample(config, clf.classes, plan, engine, reference)
    timings["reference_s"] = time.perf_counter() - t_ref
    fit_on = (cal_features, cal_set.labels, cal_logits, "calibration split")
    if not len(cal_logits) and sample is not None and sample.labelled is not None:
        lab = sample.labelled
        fit_on = (lab["features"], lab["labels"], lab["logits"], sample.labelled_from)
        warnings.append(f"label-free audit: the OOD scores and review threshold are fitted on "
                        f"{sample.labelled_from} ({len(lab['labels'])} items)")
    plan.features, plan.ood_rule, features, ood_warnings = fit_feature_ood(
        config, *fit_on[:3], plan.calibration, len(clf.classes), fitted_on=fit_on[3])
    warnings += ood_warnings
    timings["calibration_s"] = time.perf_counter() - t - engine_s - timings["reference_s"]
    return Prepared(config=config, clf=clf, data=data, eval_idx=eval_idx, cal_set=cal_set,
                    cal_folder=cal_folder, ood_data=ood_data, source=source, leakage=leakage,
                    plan=plan, engine=engine, deployed=deployed, cal_logits=cal_logits,
                    cal_proba=np.concatenate([p.proba for p in parts]),
                    cal_phash=np.concatenate([p.phash for p in parts]), warnings=warnings,
                    timings=timings, cal_features=cal_features, features=features,
                    reference=sample, label_free=label_free,
                    unreadable={b.path for b in cal_bad})


#: Why feature-space checks may not run.
NO_FEATURES = ("the forward engine gives no penultimate features (a model without a Dense "
               "layer, or a .tflite artifact, which is exported with its logits only)")


def fit_feature_ood(config: dict, features: np.ndarray | None, labels: np.ndarray,
                    cal_logits: np.ndarray, calibration: dict, n_classes: int, *,
                    fitted_on: str = "calibration split"):
    """Fit the feature-space OOD scores on labelled in-distribution items (the
    calibration split, or ``fitted_on`` in a label-free audit) and fix the OOD review
    rule's threshold: (params or None, rule or None, the record for results.json,
    warnings).

    Without features (or too few items to fit) the feature scores are not run, with
    the reason, and a rule asking for one falls back to max-softmax, with a warning;
    without any item there is no rule."""
    from audit.checks import feature_ood
    from audit.checks.calibration import softmax
    from audit.checks.ood import msp_score, neg_energy_score

    cfg = config["ood"]
    if not len(labels):
        reason = (f"{LABEL_FREE}; the scores need labelled in-distribution items: give a "
                  "[data].calibration folder, or --reference the model's training folder")
        return None, None, {"status": "not_run", "reason": reason}, [
            f"OOD review rule not run: {reason}"]
    params, reason, warnings = None, NO_FEATURES, []
    if features is not None:
        try:
            params = feature_ood.fit(features, labels, n_classes, int(cfg["k"]))
        except ValueError as exc:
            reason = str(exc)
    score = cfg["score"]
    if score in ("mahalanobis", "knn") and params is None:
        warnings.append(f"[ood] score = {score!r} needs penultimate features, but {reason}; "
                        "the OOD review rule uses max-softmax (msp)")
        score = "msp"
    scorers = {"msp": lambda: msp_score(softmax(cal_logits, calibration["review_temperature"])),
               "energy": lambda: neg_energy_score(cal_logits),
               "mahalanobis": lambda: feature_ood.mahalanobis_cross_scores(
                   features, labels, n_classes, seed=int(config["seed"])),
               "knn": lambda: feature_ood.knn_score(params, features, leave_one_out=True)}
    try:
        cal = scorers[score]()
    except ValueError as exc:  # a cross-fitting fold with too few distinct items
        warnings.append(f"[ood] score = {score!r} could not be scored out of sample on the "
                        f"calibration split ({exc}); the OOD review rule uses max-softmax (msp)")
        score = "msp"
        cal = scorers[score]()
    coverage = float(cfg["coverage"])
    rule = {"score": score, "threshold": feature_ood.review_threshold(cal, coverage),
            "coverage": coverage, "fitted_on": fitted_on, "n_fit": int(len(cal)),
            # numpy's "lower" quantile: the threshold is this order statistic of the scores
            "rank": int(np.floor((1 - coverage) * (len(cal) - 1))) + 1} if len(cal) else None
    record = {"status": "not_run", "reason": reason} if params is None else {
        "status": "fitted", "fitted_on": fitted_on, "n_fit": params["n_fit"],
        "dim": params["dim"], "k": params["k"], "covariance_shrinkage": params["shrinkage"],
        "layer": "input of the last Dense layer"}
    return params, rule, record, warnings


def bad_file_warnings(bad: list, listed: int = 10) -> list[str]:
    """One warning per skipped file, up to ``listed``, then one line counting the rest."""
    out = [f"skipped unreadable {b.path}: {b.reason}" for b in bad[:listed]]
    if len(bad) > listed:
        out.append(f"skipped {len(bad) - listed} more unreadable files (listed under "
                   "data.eval.bad_files)")
    return out


def _check_groups(config: dict, data) -> None:
    from audit.errors import DataError

    missing = [g for g in config["fairness"]["groups"] if g not in data.meta]
    if missing:
        where = data.manifest or data.root
        raise DataError(f"[fairness] groups names {missing}, which {where} has no column for "
                        f"(metadata columns: {sorted(data.meta) or 'none'})",
                        "audit a manifest with these columns, or drop them from groups")


@dataclass
class StreamSide:
    """Per-item facts gathered during the stream that are not aggregates: what the
    leakage search and the deployed-model comparison need (hashes, probabilities;
    never pixels), the first item's pixels for the corruption grid."""

    positions: list = field(default_factory=list)
    phash: list = field(default_factory=list)
    source_proba: list = field(default_factory=list)
    deployed_proba: list = field(default_factory=list)
    labels: list = field(default_factory=list)
    ids: list = field(default_factory=list)
    bad: list = field(default_factory=list)
    first: np.ndarray | None = None
    first_key: int = 0
    row_of: dict = field(default_factory=dict)
    first_row: int = 0

    @staticmethod
    def concatenate(parts: list[StreamSide]) -> StreamSide:
        """Parts of one stream (e.g. from Beam workers), joined in item order."""
        out = StreamSide()
        for p in sorted(parts, key=lambda p: p.first_row):
            for name in ("positions", "phash", "labels", "ids", "bad", "source_proba",
                         "deployed_proba"):
                getattr(out, name).extend(getattr(p, name))
            if out.first is None and p.first is not None:
                out.first, out.first_key = p.first, p.first_key
        out.row_of = {i: k for k, i in enumerate(out.ids)}
        return out


def stream(data, positions: np.ndarray, plan, engine, *, source: str, corrupt: bool,
           deployed=None, advance=None, properties: bool | None = None):
    """Scored batches of ``data`` at ``positions``, in order (a generator).

    The stages of one batch: decode (4 threads) -> clean and corrupted forward
    passes, on the engine's shares of the batch (one per core for LiteRT). The
    next batch is decoded ahead, during this one's forward passes.
    """
    from concurrent.futures import ThreadPoolExecutor

    from audit.stages import chunks, decode_stage, score_batch

    advance = advance or (lambda n: None)
    batches = list(chunks(np.asarray(positions, np.int64), plan.batch_size))
    with ThreadPoolExecutor(max_workers=4) as decode_pool, \
            ThreadPoolExecutor(max_workers=1) as ahead:
        def decode(pos):
            return decode_stage(data, pos, plan, pool=decode_pool,
                                properties=corrupt if properties is None else properties)

        pending = ahead.submit(decode, batches[0]) if batches else None
        for b, pos in enumerate(batches):
            decoded = pending.result()
            pending = ahead.submit(decode, batches[b + 1]) if b + 1 < len(batches) else None
            yield score_batch(data, pos, plan, engine, source=source, corrupt=corrupt,
                              deployed=deployed, advance=advance, decoded=decoded)


def accumulate(prep: Prepared, positions: np.ndarray, *, sink=None, advance=None,
               first_row: int = 0):
    """Stream the evaluation items at ``positions`` (into ``prep.data``) through the
    stages; the :class:`~audit.stages.AuditAccumulator` and the :class:`StreamSide`.

    ``sink`` receives each batch's item-table rows.
    """
    deployed = None
    if prep.deployed is not None:
        deployed = deployed_forward(*prep.deployed)
    return accumulate_stream(prep.data, positions, prep.plan, prep.engine,
                             source=prep.clf.path, deployed=deployed, sink=sink,
                             advance=advance, first_row=first_row)


def deployed_forward(dep, engine):
    """Pixels -> the deployed model's probabilities."""
    from audit.stages import predict_logits

    def forward(pixels):
        return predict_logits(engine.forward, engine.has_logits, pixels, dep.path)[1]

    return forward


def accumulate_stream(data, positions: np.ndarray, plan, engine, *, source: str,
                      deployed=None, sink=None, advance=None, first_row: int = 0):
    """:func:`accumulate` for any Dataset and engine (a Beam worker calls this too)."""
    from audit.stages import AuditAccumulator, records

    acc, side = AuditAccumulator(plan), StreamSide(first_row=first_row)
    meta_columns = sorted(data.meta)
    row = first_row
    for s in stream(data, positions, plan, engine, source=source, corrupt=True,
                    deployed=deployed, advance=advance):
        acc.add(s)
        side.bad += s.bad
        side.positions += s.positions.tolist()
        side.phash += s.phash.tolist()
        side.labels += s.labels.tolist()
        side.ids += s.ids
        for k, item_id in enumerate(s.ids):
            side.row_of[item_id] = row + k
        if s.deployed is not None:
            side.source_proba.append(s.proba)
            side.deployed_proba.append(s.deployed)
        if side.first is None and len(s.pixels):
            side.first, side.first_key = s.pixels[0], int(s.keys[0])
        if sink is not None:
            sink(records(s, plan, "eval", row, meta_columns))
        row += len(s.ids)
    return acc, side


def run_audit(config: dict, out_dir: str | Path, *, quiet: bool = False,
              listed: Listed | None = None) -> dict:
    """Run every check; write items.parquet and thumbnails into ``out_dir``; return the
    results dict (not yet written).

    Parameters
    ----------
    config : dict
        From :func:`audit.config.load_config` and ``apply_overrides``.
    out_dir : path
        Where items.parquet, thumbnails (``assets/``) and a model trained from
        ``[model].recipe`` are written.
    quiet : bool
        No progress bars or messages.
    """
    from audit.itemtable import TABLE_FILE, ItemTableWriter
    from audit.progress import working
    from audit.provenance import utc_now
    from audit.stages import table_fields
    from audit.tf_quiet import import_tensorflow

    started, t0 = utc_now(), time.perf_counter()
    with working("starting TensorFlow", quiet):
        import_tensorflow()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    severities = config["robustness"]["severities"]
    prep = prepare(config, out_dir, quiet=quiet, listed=listed)
    n_eval = len(prep.eval_idx)
    n_ood = len(prep.ood_data.paths) if prep.ood_data else 0
    # The plan's corruptions: none in a label-free audit (its bar must reach 100 %).
    total = n_eval * (1 + len(prep.plan.corruptions) * len(severities)) + n_ood
    writer = ItemTableWriter(out_dir / TABLE_FILE,
                             table_fields(prep.plan, sorted(prep.data.meta),
                                          prep.deployed is not None))
    t1 = time.perf_counter()
    runner = config["run"]["runner"]
    with bar(total, "forward passes", quiet or runner == "beam") as advance:
        if runner == "beam":
            acc, side = _beam_stream(prep, out_dir, writer, quiet)
        else:
            acc, side = accumulate(prep, prep.eval_idx, sink=writer.write, advance=advance)
        row = len(side.ids)
        writer.write(_calibration_rows(prep, row))
        row += len(prep.cal_set.paths)
        if prep.ood_data is not None:
            row = _stream_ood(prep, acc, writer, row, advance)
    prep.timings["forward_s"] = time.perf_counter() - t1
    table = writer.close()
    with working("checks after the stream (leakage, drift, thumbnails, Grad-CAM)", quiet):
        return finish(prep, acc, side, out_dir, table, started=started, t0=t0,
                      n_forward=total + len(prep.cal_set.paths))


def _beam_stream(prep: Prepared, out_dir: Path, writer, quiet: bool):
    """The evaluation stream on Apache Beam (``[run] runner = "beam"``)."""
    from audit.beam_runner import beam_options, clean_up, merge_shards, stream_on_beam

    options = beam_options(prep.config)
    say(f"streaming {len(prep.eval_idx)} items on Apache Beam ({' '.join(options)})", quiet)
    t = time.perf_counter()
    acc, side, shards, work = stream_on_beam(prep, out_dir, options)
    merge_shards(shards, writer)
    clean_up(work)
    prep.timings["beam_s"] = time.perf_counter() - t
    return acc, side


def _calibration_rows(prep: Prepared, first_row: int) -> dict:
    from audit.stages import Scored, records

    cal = prep.cal_set
    n = len(cal.paths)
    s = Scored(positions=np.arange(n), ids=list(cal.paths), keys=np.zeros(n, np.uint64),
               paths=list(cal.paths), sha256=list(cal.sha256), labels=cal.labels,
               meta={c: list(v) for c, v in cal.meta.items()}, pixels=np.zeros((0,)),
               logits=prep.cal_logits, proba=prep.cal_proba, phash=prep.cal_phash,
               features=prep.cal_features)
    return records(s, prep.plan, "calibration", first_row, sorted(prep.data.meta))


def _stream_ood(prep: Prepared, acc, writer, row: int, advance) -> int:
    from audit.stages import records

    ood = prep.ood_data
    for s in stream(ood, np.arange(len(ood.paths)), prep.plan, prep.engine, source="ood",
                    corrupt=False, advance=advance):
        acc.add_ood(s)
        writer.write(records(s, prep.plan, "ood", row, sorted(prep.data.meta)))
        row += len(s.ids)
    return row


def _reference_sample(config: dict, classes: list[str], plan, engine, ref):
    """The :class:`audit.reference.ReferenceSample` of ``[drift] reference`` (None
    without one): read from its item table, or scored now (clean passes, at most
    ``max_items`` seeded items) when it is a folder."""
    from audit import reference

    if ref is None:
        return None
    path = str(config["drift"]["reference"])
    if ref[0] == "audit":
        return reference.from_audit(path, ref[3], classes)
    data = ref[1]
    positions = reference.sample_positions(len(data.paths), int(config["drift"]["max_items"]),
                                           int(config["seed"]))
    return reference.from_folder(path, data, classes, stream(
        data, positions, plan, engine, source="reference", corrupt=False, properties=True))


def _drift(prep: Prepared, frame) -> dict | None:
    """The drift check against ``[drift] reference`` (an earlier audit's evaluation items, or
    a folder of images scored now): see :mod:`audit.checks.drift`. ``frame`` is this
    audit's item table."""
    from audit.checks import drift
    from audit.itemtable import decode_features
    from audit.reference import item_properties

    cfg = prep.config["drift"]
    ref = prep.reference
    if ref is None:
        return None
    cur = frame[frame["split"] == "eval"]
    seed = int(prep.config["seed"])
    out = {"reference": ref.path, "reference_kind": ref.kind,
           "n_reference": int(ref.n), "n_current": int(len(cur)), "alpha": float(cfg["alpha"])}
    out["properties"] = drift.property_drift(ref.properties, item_properties(cur))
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
        out["embedding"] = {"status": "complete", **drift.mmd_test(
            fa, fb, permutations=int(cfg["permutations"]), max_items=int(cfg["max_items"]),
            seed=seed)}
        out["domain_auroc"] = drift.domain_auroc(fa, fb, max_items=int(cfg["max_items"]),
                                                 seed=seed)
    classes = prep.clf.classes
    cur_counts = {c: int(n) for c, n in cur["pred"].value_counts().items()}
    out["class_mix"] = drift.class_mix({c: ref.counts.get(c, 0) for c in classes},
                                       {c: cur_counts.get(c, 0) for c in classes})
    rule = prep.plan.ood_rule
    if rule is not None and "ood_score" in cur.columns and cur["ood_score"].notna().any():
        out["unfamiliar"] = {"status": "complete", "score": rule["score"],
                             "threshold": rule["threshold"],
                             "fitted_on": rule["fitted_on"],
                             **drift.unfamiliar_share(cur["ood_score"].to_numpy(float),
                                                      rule["threshold"], 1 - rule["coverage"],
                                                      rule.get("n_fit"), rule.get("rank"))}
    else:
        out["unfamiliar"] = {"status": "not_run", "share": None, "p_value": None,
                             "reason": "no OOD review rule (no calibration items to fix its "
                                       "threshold on)"}
    alpha = out["alpha"]
    out["drifted"] = {
        "unfamiliar": bool((out["unfamiliar"].get("p_value") or 1) < alpha),
        "embedding": bool((out["embedding"].get("p_value") or 1) < alpha),
        "properties": sorted(p for p, v in out["properties"].items()
                             if v["p_value"] is not None and v["p_value"] < alpha),
        "class_mix": bool((out["class_mix"]["p_value"] or 1) < alpha)}
    return out


#: Correctly classified items per class shown with Grad-CAM beside the worst errors.
SALIENCY_CORRECT_PER_CLASS = 4


def _saliency(prep: Prepared, out_dir: Path, frame, worst_ids: list[str],
              warnings: list[str]) -> dict | None:
    """Grad-CAM of the worst errors (for their predicted class) and of a few correct items
    per class (``frame``: the item table), with each map's background share; overlays
    under ``assets/saliency``. None, with the reason in ``warnings``, when the model has
    no gradients to read."""
    import pandas as pd

    from audit.accumulators import content_keys
    from audit.checks import saliency
    from model.items import decode_batch
    from reports.assets import jpeg

    clf = prep.clf
    if clf.model is None:
        warnings.append("Grad-CAM not run: a .tflite artifact has no gradients (audit its "
                        ".keras source for it)")
        return None
    layer = saliency.target_layer(clf.model)
    if layer is None:
        warnings.append("Grad-CAM not run: the model has no convolutional (4-D) layer")
        return None
    frame = frame[(frame["split"] == "eval") & frame["true"].notna()]
    frame = frame.assign(key=content_keys(frame["sha256"].fillna("").astype(str).tolist(),
                                          frame["item_id"].astype(str).tolist()))
    picked = frame[frame["item_id"].isin(worst_ids)].assign(kind="error")
    correct = frame[frame["true"] == frame["pred"]].sort_values("key")
    picked = [picked] + [g.head(SALIENCY_CORRECT_PER_CLASS).assign(kind="correct")
                         for _, g in correct.groupby("true", sort=True)]
    picked = pd.concat(picked)
    if not len(picked):
        return None
    position = {p: k for k, p in enumerate(prep.data.paths)}
    idx = np.array([position[i] for i in picked["item_id"]])
    pixels, ok, _ = decode_batch(prep.data, idx, clf.image_size, skip_bad=True,
                                 max_pixels=prep.plan.max_pixels)
    picked = picked[ok]
    classes = np.array([clf.classes.index(c) for c in picked["pred"]])
    try:
        cams = saliency.gradcam(clf.model, clf.preprocessing, pixels, classes)
    except Exception as exc:  # Keras raises many types for graphs it cannot cut there
        warnings.append(f"Grad-CAM not run: its layer {layer.name!r} could not be read "
                        f"({type(exc).__name__}: {str(exc)[:120]})")
        return None
    share = saliency.background_share(cams, pixels)
    folder = Path(out_dir) / "assets" / "saliency"
    folder.mkdir(parents=True, exist_ok=True)
    items = []
    for k, (row, cam, img, b) in enumerate(zip(picked.itertuples(), cams, pixels, share)):
        name = f"assets/saliency/{k:03d}.jpg"
        (Path(out_dir) / name).write_bytes(jpeg(saliency.overlay(img, cam)))
        items.append({"id": int(row.id), "item_id": row.item_id, "true": row.true,
                      "pred": row.pred, "kind": row.kind, "file": name,
                      "background_share": None if np.isnan(b) else float(b)})

    def mean(values):
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    return {"method": "Grad-CAM on the last 4-D layer, class score read before the softmax",
            "layer": layer.name, "n_items": len(items),
            "object_mask": "pixels differing from the median border colour by more than 40 "
                           "grey levels (assumes a plain background reaching the border)",
            "background_share": mean(i["background_share"] for i in items),
            "per_class": {c: {"n": sum(i["true"] == c for i in items),
                              "background_share": mean(i["background_share"] for i in items
                                                       if i["true"] == c)}
                          for c in clf.classes},
            "items": items}


def _train_counts(meta: dict, classes: list[str]) -> dict[str, int] | None:
    paths = ((meta.get("data") or {}).get("split") or {}).get("paths")
    if not paths:
        return None
    counts = {c: 0 for c in classes}
    for p in paths["train"]:
        cls = p.split("/", 1)[0]
        counts[cls] = counts.get(cls, 0) + 1
    return counts


#: Checks that need labels: null in a label-free audit.
LABELLED_SECTIONS = ("performance", "per_class", "fairness", "slices", "robustness",
                     "calibration", "groups")


def _add_history(perf: dict, meta: dict) -> None:
    """The train/validation gap of the model's own training history, into ``perf``."""
    history = meta.get("history")
    # A sidecar is user input: only epochs that carry both accuracies as numbers count.
    epochs = [r for r in history if isinstance(r, dict) and finite_number(r.get("accuracy"))
              and finite_number(r.get("val_accuracy"))] if isinstance(history, list) else []
    members = {r["stage"]: r for r in epochs if str(r.get("stage", "")).startswith("member ")}
    # A model of several members (model.ensemble) trained them one after another: the
    # last epoch of each (the dict keeps each stage's last), averaged.
    last = list(members.values()) or epochs[-1:]
    if last:
        perf["train_accuracy_history"] = float(np.mean([r["accuracy"] for r in last]))
        perf["val_accuracy_history"] = float(np.mean([r["val_accuracy"] for r in last]))
        perf["train_val_gap"] = perf["train_accuracy_history"] - perf["val_accuracy_history"]
    else:
        perf["train_val_gap"] = None


def finish(prep: Prepared, acc, side: StreamSide, out_dir: Path, table: dict, *,
           started: str, t0: float, n_forward: int) -> dict:
    """The results dict from the merged accumulator and the stream's side facts."""
    from audit import corruptions as corr
    from audit.itemtable import load_table
    from audit.provenance import library_versions, utc_now
    from reports.assets import write_thumbnails

    config, clf = prep.config, prep.clf
    t2 = time.perf_counter()
    baseline = None
    if config["robustness"]["baseline"]:
        from audit.results import load_results

        baseline = load_results(config["robustness"]["baseline"])["checks"]["robustness"]
    if prep.label_free:
        # Null sections: the gate skips their rules with the reason (fails closed).
        checks = {name: None for name in LABELLED_SECTIONS} | {"ood": acc.ood_result()}
    else:
        checks = acc.result(config, baseline, _train_counts(clf.meta, clf.classes))
        _add_history(checks["performance"], clf.meta)
        rob = checks["robustness"]
        rob["parameters"] = corr.describe(config["robustness"]["corruptions"], clf.image_size)
        rob["severities"] = list(config["robustness"]["severities"])
        checks["calibration"]["logits_available"] = prep.engine.has_logits
    if checks["ood"] is not None:
        checks["ood"]["energy_meaningful"] = prep.engine.has_logits
        checks["ood"]["features"] = prep.features
    warnings = prep.warnings + bad_file_warnings(side.bad)
    prep.data.bad.extend(side.bad)  # decoded badly mid-stream: listed with the others
    prep.unreadable |= {b.path for b in side.bad}
    leakage = _leakage_with_near(prep, side)
    checks["leakage"] = leakage
    checks["deployment"] = _deployment(prep, side) if prep.deployed is not None else None
    # Read once, for drift and Grad-CAM.
    frame = load_table({"items_table": table, "model": {"classes": clf.classes}}, out_dir)
    checks["drift"] = _drift(prep, frame)
    unlabelled = int(np.sum(np.array(side.labels) < 0))
    prep.timings["checks_s"] = time.perf_counter() - t2
    worst = [(side.row_of[i], data) for _, i, data in acc.worst.items]
    assets = write_thumbnails(out_dir, worst, side.first, side.first_key,
                              config["robustness"]["corruptions"],
                              config["robustness"]["severities"], int(config["seed"]))
    if leakage.get("status") != "not_run":
        assets["near_duplicates"] = _near_duplicate_thumbnails(out_dir, leakage, prep)
    t3 = time.perf_counter()
    checks["saliency"] = _saliency(prep, out_dir, frame, [i for _, i, _ in acc.worst.items],
                                   warnings)
    prep.timings["saliency_s"] = time.perf_counter() - t3
    timings = prep.timings
    timings["total_s"] = time.perf_counter() - t0
    timings["forward_items"] = n_forward
    timings["items_per_s"] = n_forward / timings["total_s"]
    engine = prep.engine
    data = prep.data
    return {
        "schema_version": SCHEMA_VERSION,
        "tool": {"name": "waste-audit", "version": __version__},
        "created_at": started,
        "finished_at": utc_now(),
        "seed": int(config["seed"]),
        "config": config,
        "model": {
            "path": clf.path, "file": Path(clf.path).name, "sha256": clf.sha256,
            "classes": clf.classes, "image_size": clf.image_size,
            "preprocessing": clf.preprocessing, "logits_available": engine.has_logits,
            "engine": engine.record,
            "features": prep.features,
            "recipe": clf.meta.get("recipe"), "assumptions": clf.assumptions,
            "training": {k: clf.meta.get(k) for k in ("history", "metrics", "trained_at",
                                                      "weights", "seed", "wall_time_s")},
            "training_data": {k: v for k, v in (clf.meta.get("data") or {}).items()
                              if k != "split"} or None,
        },
        "data": {
            "eval": {**data.describe(prep.unreadable), "source": prep.source,
                     "accounting": _accounting(prep, data.describe(prep.unreadable),
                                               len(side.ids)),
                     "n_eval": int(len(side.ids) - unlabelled),
                     "n_unlabelled_eval": unlabelled, "label_free": prep.label_free,
                     "unlabelled_predicted": acc.unlabelled_counts(),
                     "n_calibration": int(len(prep.cal_set.paths))},
            "calibration": prep.cal_folder.describe(prep.unreadable)
            if prep.cal_folder is not None else None,
            "ood": prep.ood_data.describe() if prep.ood_data is not None else None,
        },
        "libraries": library_versions(),
        "warnings": warnings,
        "timings": timings,
        "checks": checks,
        "items_table": table,
        "assets": assets,
        "gate": None,
        "sim": None,
    }


def _accounting(prep: Prepared, described: dict, n_streamed: int) -> dict:
    """Where every listed item of the evaluation source went; the parts sum to ``listed``."""
    n_cal = len(prep.cal_set.paths) if prep.cal_folder is None else 0
    counts = prep.leakage.get("counts") or {}
    excluded = int(counts.get("excluded") or 0)
    if prep.cal_folder is not None and excluded:  # those of the calibration folder are its own
        excluded = int(counts.get("exact_train_eval") or 0)
    readable = described["n_items"]
    return {"listed": readable + described["n_bad_files"], "bad": described["n_bad_files"],
            "excluded_leakage": excluded, "evaluated": n_streamed, "calibration": n_cal,
            "not_selected": readable - n_streamed - n_cal - excluded}


def _leakage_with_near(prep: Prepared, side: StreamSide) -> dict:
    """The leakage check again, now with every streamed item's perceptual hash."""
    if prep.leakage.get("status") == "not_run":
        return prep.leakage
    eval_set = prep.data.subset(prep.eval_idx)
    where = {int(p): h for p, h in zip(side.positions, side.phash)}
    phash = np.array([where.get(int(p), 0) for p in prep.eval_idx]
                     + prep.cal_phash.tolist(), np.uint64)
    report, _, _ = check_leakage(prep.config, prep.clf.meta, eval_set, prep.cal_set, phash)
    # Items excluded before the stream were counted then; keep that record.
    report["counts"]["excluded"] = prep.leakage["counts"]["excluded"]
    report["counts"]["audited"] = prep.leakage["counts"]["audited"]
    for key in ("exact_train", "path_matches"):
        report[key] = prep.leakage[key]
        report["counts"][key] = prep.leakage["counts"][key]
    report["counts"]["exact_train_eval"] = prep.leakage["counts"]["exact_train_eval"]
    return report


def _deployment(prep: Prepared, side: StreamSide) -> dict:
    from audit.checks.deployment import deployment_report

    dep, engine = prep.deployed
    labels = np.array(side.labels)
    m = labels >= 0
    source = np.concatenate(side.source_proba)[m]
    deployed = np.concatenate(side.deployed_proba)[m]
    config = prep.config
    report = deployment_report(labels[m], source, deployed, prep.clf.classes,
                               [i for i, k in zip(side.ids, m) if k],
                               n_resamples=int(config["fairness"]["bootstrap"]) or 1000,
                               seed=int(config["seed"]))
    report["deployed_model"] = {"path": dep.path, "file": Path(dep.path).name,
                                "sha256": dep.sha256, "engine": engine.record,
                                "format": dep.meta.get("format", "keras"),
                                "quantization": (dep.meta.get("tflite") or {}).get(
                                    "quantization")}
    return report


def _near_duplicate_thumbnails(out_dir: Path, leakage: dict, prep: Prepared) -> list[dict]:
    """Pair thumbnails of the listed near-duplicates (their few files decoded again)."""
    from model.data import decode_image
    from model.items import read_bytes
    from reports.assets import write_pair_thumbnails

    sets = [prep.data, prep.cal_set]
    where = {p: (d, k) for d in sets for k, p in enumerate(d.paths)}

    def pixels(path: str) -> np.ndarray:
        d, k = where[path]
        location = d.location(k)
        return decode_image(location, prep.clf.image_size, data=read_bytes(location))

    meta = prep.clf.meta
    split = (meta.get("data") or {}).get("split") or {}
    reference_sha = {p: h for part in ("train", "val")
                     for p, h in zip((split.get("paths") or {}).get(part, []),
                                     (split.get("sha256") or {}).get(part, []))}
    roots = [r for r in ((meta.get("data") or {}).get("root"), prep.data.root) if r]
    return write_pair_thumbnails(out_dir, leakage["near_train"] + leakage["near_val"], pixels,
                                 roots, reference_sha)
