"""The audit pipeline: config -> model -> predictions -> checks -> results.json.

Side effects (loading files, running the network) happen here; the checks in
:mod:`audit.checks` are pure functions over the predictions this module makes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from audit import __version__
from audit.errors import ConfigError
from audit.progress import bar, say
from audit.results import SCHEMA_VERSION


@dataclass
class Predictions:
    """Network outputs of one set of images."""

    logits: np.ndarray  # (n, k) float32; log-probabilities when has_logits is False
    proba: np.ndarray  # (n, k) float64, softmax(logits): what every check reads
    has_logits: bool


def _softmax(logits: np.ndarray) -> np.ndarray:
    # The checks compute softmax(logits / T) with this same function, so the stored
    # probabilities and every calibration number agree to the last bit.
    from audit.checks.calibration import softmax

    return softmax(logits)


def _predict(forward, has_logits: bool, images: np.ndarray, batch_size: int, source: str,
             advance) -> Predictions:
    from model.predict import check_probabilities, run_batches

    out = run_batches(forward, images, batch_size, advance)
    if has_logits:
        if not np.all(np.isfinite(out)):
            check_probabilities(out, source)  # raises, naming the first bad item
        return Predictions(out, _softmax(out), True)
    check_probabilities(out, source)
    with np.errstate(divide="ignore"):
        logits = np.log(np.clip(out, 1e-30, None)).astype(np.float32)
    return Predictions(logits, _softmax(logits), False)


def _corrupted_predictions(forward, images, name, severities, seed, bs, advance) -> np.ndarray:
    """Predicted class under ``name`` at each severity, shape (n_severities, n_items).

    The next batch is corrupted on a worker thread while the network runs on the
    current one: TensorFlow releases the GIL, and the forward pass alone does not
    keep both cores busy.
    """
    from concurrent.futures import ThreadPoolExecutor

    from audit.corruptions import corrupt

    jobs = [(sev, b, start) for sev in severities
            for b, start in enumerate(range(0, len(images), bs))]
    preds: dict[int, list[np.ndarray]] = {sev: [] for sev in severities}

    def make(job):
        sev, b, start = job
        return corrupt(images[start : start + bs], name, sev, seed, b, as_numpy=False)

    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(make, jobs[0]) if jobs else None
        for k, (sev, _, _) in enumerate(jobs):
            x = pending.result()
            pending = pool.submit(make, jobs[k + 1]) if k + 1 < len(jobs) else None
            preds[sev].append(np.asarray(forward(x)).argmax(axis=1))
            advance(int(x.shape[0]))
    return np.stack([np.concatenate(preds[sev]) if preds[sev] else np.zeros(0, np.int64)
                     for sev in severities])


def _prediction_record(pred: Predictions, k: int, classes: list[str], temperature: float,
                       review_temperature: float) -> dict:
    """Item ``k``'s predicted class, confidences (raw, calibrated, the one the review
    threshold applies to), probabilities, logits."""
    from audit.checks.calibration import softmax

    row = pred.logits[k : k + 1]
    return {
        "pred": classes[int(pred.proba[k].argmax())],
        "confidence": float(pred.proba[k].max()),
        "confidence_calibrated": float(softmax(row, temperature).max()),
        "confidence_review": float(softmax(row, review_temperature).max()),
        "proba": pred.proba[k].tolist(),
        "logits": pred.logits[k].tolist(),
    }


def _reference(meta: dict, part: str):
    """The model's record of one split (paths, and hashes when the sidecar has them)."""
    from audit.checks.leakage import Reference, hex_to_hash

    split = (meta.get("data") or {}).get("split") or {}
    paths = list((split.get("paths") or {}).get(part) or [])
    sha = list((split.get("sha256") or {}).get(part) or [])
    phash = list((split.get("phash") or {}).get(part) or [])
    return Reference(paths, sha if len(sha) == len(paths) else [],
                     hex_to_hash(phash) if len(phash) == len(paths) else np.zeros(0, np.uint64))


def check_leakage(config: dict, meta: dict, eval_set, cal_set) -> tuple[dict, np.ndarray,
                                                                       np.ndarray]:
    """Run the leakage check on the audited items; the report and the kept indices.

    ``eval_set`` and ``cal_set`` are Datasets (already the chosen items). With
    ``[data].leakage = "exclude"`` (the default) items identical to a training
    image are dropped from both; ``"error"`` refuses to audit them.
    """
    from audit.checks.leakage import leakage_report, perceptual_hash
    from audit.errors import DataError

    mode = config["data"]["leakage"]
    train, val = _reference(meta, "train"), _reference(meta, "val")
    n_eval, n_cal = len(eval_set.paths), len(cal_set.paths)
    everything = np.arange(n_eval), np.arange(n_cal)
    if not train.paths:
        return {"status": "not_run", "mode": mode,
                "reason": "the model's metadata does not list its training images (no "
                          "sidecar, or one written without a split)"}, *everything
    phash = perceptual_hash(np.concatenate([eval_set.images, cal_set.images]))
    report = leakage_report(eval_set.sha256 + cal_set.sha256, phash,
                            eval_set.paths + cal_set.paths,
                            ["eval"] * n_eval + ["calibration"] * n_cal, train, val,
                            max_distance=int(config["data"]["near_duplicate_distance"]),
                            mode=mode)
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
    """Evaluation and calibration indices into ``data``, and where they came from.

    When the data folder is the one the model was trained on (same fingerprint),
    only its held-out items are used: the test split for evaluation and the
    validation split for calibration (or, without a test split, the validation
    split divided in two). Otherwise the whole folder is split, stratified.
    """
    from model.data import stratified_split

    split = (meta.get("data") or {}).get("split") or {}
    if meta.get("data", {}).get("fingerprint") == data.fingerprint and split.get("paths"):
        where = {p: i for i, p in enumerate(data.paths)}
        paths = split["paths"]
        test = np.array([where[p] for p in paths.get("test", []) if p in where], np.int64)
        val = np.array([where[p] for p in paths.get("val", []) if p in where], np.int64)
        if len(test):
            return test, val, "held-out test split of the model's training data (val = calibration)"
        cal, ev = stratified_split(data.labels[val], (calibration_fraction,
                                                      1 - calibration_fraction), seed)
        return val[ev], val[cal], "held-out validation split of the model's training data, halved"
    cal, ev = stratified_split(data.labels, (calibration_fraction, 1 - calibration_fraction), seed)
    return ev, cal, "whole data folder, stratified into calibration and evaluation parts"


def _deployed_check(config: dict, clf, images: np.ndarray, y_eval: np.ndarray,
                    clean: Predictions, paths: list[str], cal_images: np.ndarray) -> dict:
    """Score the deployed artifact on the same evaluation items as the source model."""
    from audit.checks.deployment import deployment_report
    from audit.errors import ModelError
    from model.engines import choose_engine
    from model.store import load_classifier

    dep = load_classifier(config["model"]["deployed"], unsafe=config["model"]["unsafe"],
                          classes=clf.classes)
    if dep.classes != clf.classes or dep.image_size != clf.image_size:
        raise ModelError(f"{dep.path}: classes {dep.classes} at {dep.image_size} px do not "
                         f"match the source model's {clf.classes} at {clf.image_size} px",
                         "pass the artifact exported from this --model")
    bs = int(config["batch_size"])
    engine = choose_engine(dep, config["run"]["engine"], cal_images, bs,
                           float(config["run"]["engine_tolerance"]))
    pred = _predict(engine.forward, engine.has_logits, images, bs, dep.path, lambda n: None)
    report = deployment_report(y_eval, clean.proba, pred.proba, clf.classes, paths,
                               n_resamples=int(config["fairness"]["bootstrap"]) or 1000,
                               seed=int(config["seed"]))
    report["deployed_model"] = {"path": dep.path, "file": Path(dep.path).name,
                                "sha256": dep.sha256, "engine": engine.record,
                                "format": dep.meta.get("format", "keras"),
                                "quantization": (dep.meta.get("tflite") or {}).get(
                                    "quantization")}
    return report


def _near_duplicate_thumbnails(out_dir: Path, leakage: dict, meta: dict, images: np.ndarray,
                               eval_paths: list[str], cal_set, data_root: str) -> list[dict]:
    from reports.assets import write_pair_thumbnails

    pixels = dict(zip(eval_paths, images)) | dict(zip(cal_set.paths, cal_set.images))
    split = (meta.get("data") or {}).get("split") or {}
    reference_sha = {p: h for part in ("train", "val")
                     for p, h in zip((split.get("paths") or {}).get(part, []),
                                     (split.get("sha256") or {}).get(part, []))}
    roots = [r for r in ((meta.get("data") or {}).get("root"), data_root) if r]
    return write_pair_thumbnails(out_dir, leakage["near_train"] + leakage["near_val"], pixels,
                                 roots, reference_sha)


def _check_sizes(n_eval: int, n_cal: int, leaked: bool, source: str) -> None:
    """Enough items to score and to calibrate on, before any forward pass."""
    from audit.errors import DataError

    if n_eval >= 1 and n_cal >= 2:
        return
    why = " after excluding training images" if leaked else ""
    raise DataError(f"too few items to audit{why}: {n_eval} evaluation and {n_cal} "
                    f"calibration items (need >= 1 and >= 2) from the {source}",
                    "audit a larger folder, raise [data].calibration_fraction or give a "
                    "[data].calibration folder")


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


def run_audit(config: dict, out_dir: str | Path, *, quiet: bool = False) -> dict:
    """Run every check and return the results dict (not yet written).

    Parameters
    ----------
    config : dict
        From :func:`audit.config.load_config` and ``apply_overrides``.
    out_dir : path
        Where thumbnails (``assets/``) and a model trained from ``[model].recipe``
        are written.
    quiet : bool
        No progress bars or messages.
    """
    from audit import corruptions as corr
    from audit.checks.calibration import calibration_report, softmax
    from audit.checks.fairness import fairness_report
    from audit.checks.ood import ood_report
    from audit.checks.performance import performance_report
    from audit.checks.robustness import robustness_report
    from audit.checks.slices import image_properties, slice_report
    from audit.provenance import library_versions, utc_now
    from audit.tf_quiet import import_tensorflow
    from model.data import load_dataset, load_unlabelled, scan_folder
    from model.engines import choose_engine
    from model.store import load_classifier

    started, t0 = utc_now(), time.perf_counter()
    import_tensorflow()
    timings: dict[str, float] = {}
    seed, bs = int(config["seed"]), int(config["batch_size"])
    out_dir = Path(out_dir)
    if not config["data"]["eval"]:
        raise ConfigError("no evaluation data: pass --data DIR or set [data].eval")
    model_path = config["model"]["path"]
    if not model_path:
        if not config["model"]["recipe"]:
            raise ConfigError("no model: pass --model FILE or --recipe NAME")
        model_path = _train_if_asked(config, out_dir, quiet)
    data_classes = scan_folder(config["data"]["eval"])[0]
    clf = load_classifier(model_path, unsafe=config["model"]["unsafe"], classes=data_classes,
                          preprocessing=config["model"]["preprocessing"])
    warnings: list[str] = list(clf.assumptions)
    files = file_options(config)
    data = load_dataset(config["data"]["eval"], clf.image_size, classes=clf.classes, **files)
    warnings += [f"skipped unreadable {b.path}: {b.reason}" for b in data.bad]
    cal_dir = config["data"]["calibration"]
    eval_idx, cal_idx, source = choose_items(
        data, clf.meta, config["data"]["calibration_fraction"], seed)
    cal_data = None
    if cal_dir and cal_dir != "split":
        cal_data = load_dataset(cal_dir, clf.image_size, classes=clf.classes, **files)
        if source.startswith("held-out"):
            eval_idx = np.sort(np.concatenate([eval_idx, cal_idx]))
            source = "held-out items of the model's training data; calibration folder given"
        else:
            eval_idx = np.arange(len(data.paths))
            source = "whole data folder; calibration from a separate folder"
        cal_idx = np.array([], np.int64)
    cal_folder = cal_data  # a separate calibration folder, or None
    cal_set = data.subset(cal_idx) if cal_data is None else cal_data
    t_leak = time.perf_counter()
    leakage, keep_eval, keep_cal = check_leakage(config, clf.meta, data.subset(eval_idx),
                                                 cal_set)
    timings["leakage_s"] = time.perf_counter() - t_leak
    eval_idx = eval_idx[keep_eval]
    cal_set = cal_set.subset(keep_cal)
    _check_sizes(len(eval_idx), len(cal_set.paths),
                 bool((leakage.get("counts") or {}).get("excluded")), source)
    timings["load_s"] = time.perf_counter() - t0

    names = config["robustness"]["corruptions"]
    severities = config["robustness"]["severities"]
    ood_data = None
    if config["data"]["ood"]:
        ood_data = load_unlabelled(config["data"]["ood"], clf.image_size, **files)
    n_cal = len(cal_set.paths)
    total = len(eval_idx) * (1 + len(names) * len(severities)) + n_cal + (
        len(ood_data.paths) if ood_data else 0)
    t_engine = time.perf_counter()
    engine = choose_engine(clf, config["run"]["engine"], cal_set.images, bs,
                           float(config["run"]["engine_tolerance"]))
    forward, has_logits = engine.forward, engine.has_logits
    if engine.record.get("fallback"):
        warnings.append(f"forward engine: {engine.record['fallback']}; using keras")
    timings["engine_s"] = time.perf_counter() - t_engine
    t1 = time.perf_counter()
    with bar(total, "forward passes", quiet) as advance:
        images = data.images[eval_idx]
        clean = _predict(forward, has_logits, images, bs, clf.path, advance)
        cal = _predict(forward, has_logits, cal_set.images, bs, clf.path, advance)
        corrupted: dict[str, np.ndarray] = {}
        for name in names:
            corrupted[name] = _corrupted_predictions(forward, images, name, severities, seed,
                                                     bs, advance)
        ood = _predict(forward, has_logits, ood_data.images, bs, "ood", advance) if ood_data \
            else None
    timings["forward_s"] = time.perf_counter() - t1
    n_forward = total
    deployment = None
    if config["model"]["deployed"]:
        t_dep = time.perf_counter()
        deployment = _deployed_check(config, clf, images, data.labels[eval_idx], clean,
                                     [data.paths[i] for i in eval_idx], cal_set.images)
        timings["deployment_s"] = time.perf_counter() - t_dep

    t2 = time.perf_counter()
    y_eval = data.labels[eval_idx]
    y_cal = cal_set.labels
    fair_cfg = config["fairness"]
    perf = performance_report(y_eval, clean.proba, clf.classes,
                              n_resamples=int(fair_cfg["bootstrap"]), seed=seed)
    history = clf.meta.get("history") or []
    if history and "val_accuracy" in history[-1]:
        perf["train_val_gap"] = history[-1]["accuracy"] - history[-1]["val_accuracy"]
        perf["train_accuracy_history"] = history[-1]["accuracy"]
        perf["val_accuracy_history"] = history[-1]["val_accuracy"]
    else:
        perf["train_val_gap"] = None
    train_counts = None
    if clf.meta.get("data", {}).get("split", {}).get("paths"):
        train_paths = clf.meta["data"]["split"]["paths"]["train"]
        train_counts = {c: 0 for c in clf.classes}
        for p in train_paths:
            train_counts[p.split("/", 1)[0]] = train_counts.get(p.split("/", 1)[0], 0) + 1
    eval_counts = {c: int(np.sum(y_eval == j)) for j, c in enumerate(clf.classes)}
    fairness = fairness_report(perf["per_class"], eval_counts, train_counts)
    props = image_properties(images)
    slices = slice_report(props, clean.proba.argmax(1) == y_eval,
                          n_bins=int(fair_cfg["slice_bins"]), alpha=float(fair_cfg["alpha"]))
    baseline = None
    if config["robustness"]["baseline"]:
        from audit.results import load_results

        baseline = load_results(config["robustness"]["baseline"])["checks"]["robustness"]
    robustness = robustness_report(y_eval, clean.proba.argmax(1), corrupted, clf.classes,
                                   baseline, severities)
    robustness["parameters"] = corr.describe(names, clf.image_size)
    robustness["severities"] = list(severities)
    cal_cfg = config["calibration"]
    calibration = calibration_report(
        cal.logits, y_cal, clean.logits, y_eval, n_bins=int(cal_cfg["bins"]),
        target_accuracy=float(cal_cfg["target_accuracy"]),
        min_calibration_items=int(cal_cfg["min_items"]))
    calibration["logits_available"] = has_logits
    warnings += calibration["warnings"]
    temp, review_t = calibration["temperature"], calibration["review_temperature"]
    ood_check = None
    if ood is not None:
        ood_check = ood_report(softmax(clean.logits, review_t), clean.logits,
                               softmax(ood.logits, review_t), ood.logits,
                               calibration["reject_threshold"])
        ood_check["energy_meaningful"] = has_logits
    timings["checks_s"] = time.perf_counter() - t2

    classes = clf.classes
    cal_paths = cal_set.paths
    items = [
        {"id": k, "path": data.paths[i], "split": "eval", "true": classes[y_eval[k]],
         **_prediction_record(clean, k, classes, temp, review_t),
         "corrupted": {n: [classes[int(c)] for c in corrupted[n][:, k]] for n in names},
         "properties": {p: float(v[k]) for p, v in props.items()}}
        for k, i in enumerate(eval_idx)
    ] + [
        {"id": len(eval_idx) + k, "path": path, "split": "calibration",
         "true": classes[y_cal[k]], **_prediction_record(cal, k, classes, temp, review_t)}
        for k, path in enumerate(cal_paths)
    ]
    ood_items = [] if ood is None else [
        {"id": k, "path": path, **_prediction_record(ood, k, classes, temp, review_t)}
        for k, path in enumerate(ood_data.paths)
    ]
    from reports.assets import write_thumbnails

    assets = write_thumbnails(out_dir, images, items[: len(eval_idx)], names, severities, seed)
    if leakage.get("status") != "not_run":
        assets["near_duplicates"] = _near_duplicate_thumbnails(
            out_dir, leakage, clf.meta, images, [data.paths[i] for i in eval_idx], cal_set,
            data.root)
    timings["total_s"] = time.perf_counter() - t0
    timings["forward_items"] = n_forward
    timings["items_per_s"] = n_forward / timings["total_s"]
    return {
        "schema_version": SCHEMA_VERSION,
        "tool": {"name": "waste-audit", "version": __version__},
        "created_at": started,
        "finished_at": utc_now(),
        "seed": seed,
        "config": config,
        "model": {
            "path": clf.path, "file": Path(clf.path).name, "sha256": clf.sha256,
            "classes": clf.classes, "image_size": clf.image_size,
            "preprocessing": clf.preprocessing, "logits_available": has_logits,
            "engine": engine.record,
            "recipe": clf.meta.get("recipe"), "assumptions": clf.assumptions,
            "training": {k: clf.meta.get(k) for k in ("history", "metrics", "trained_at",
                                                      "weights", "seed", "wall_time_s")},
            "training_data": {k: v for k, v in (clf.meta.get("data") or {}).items()
                              if k != "split"} or None,
        },
        "data": {
            "eval": {**data.describe(), "source": source, "n_eval": int(len(eval_idx)),
                     "n_calibration": int(n_cal)},
            "calibration": cal_folder.describe() if cal_folder is not None else None,
            "ood": ood_data.describe() if ood_data is not None else None,
        },
        "libraries": library_versions(),
        "warnings": warnings,
        "timings": timings,
        "checks": {
            "performance": perf,
            "per_class": perf["per_class"],
            "fairness": fairness,
            "slices": slices,
            "robustness": robustness,
            "calibration": calibration,
            "ood": ood_check,
            "leakage": leakage,
            "deployment": deployment,
        },
        "items": items,
        "ood_items": ood_items,
        "assets": assets,
        "gate": None,
        "sim": None,
    }

