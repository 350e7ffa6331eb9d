"""After the stream: the checks that read the whole item table (leakage with near
duplicates, drift, deployment, Grad-CAM), thumbnails, and the results dict."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from audit import __version__
from audit.core.metrics import finite_number
from audit.core.results import SCHEMA_VERSION
from audit.pipeline.items import bad_file_warnings

if TYPE_CHECKING:  # annotations only: the stages import each other at run time lazily
    from audit.pipeline.calibrate import Calibrated
    from audit.pipeline.stream import StreamSide


#: Correctly classified items per class shown with Grad-CAM beside the worst errors.
SALIENCY_CORRECT_PER_CLASS = 4


def saliency_items(frame, worst_ids: list[str]):
    """The items Grad-CAM explains: the worst errors and the first
    :data:`SALIENCY_CORRECT_PER_CLASS` correct items of each class in content-key order
    (``frame``: the item table's evaluation rows); a small frame, with ``kind``."""
    import pandas as pd

    from audit.core.accumulators import content_keys

    frame = frame[(frame["split"] == "eval") & frame["true"].notna()]
    frame = frame.assign(key=content_keys(frame["sha256"].fillna("").astype(str).tolist(),
                                          frame["item_id"].astype(str).tolist()))
    picked = frame[frame["item_id"].isin(worst_ids)].assign(kind="error")
    correct = frame[frame["true"] == frame["pred"]].sort_values("key")
    return pd.concat([picked] + [g.head(SALIENCY_CORRECT_PER_CLASS).assign(kind="correct")
                                 for _, g in correct.groupby("true", sort=True)])


def saliency_check(prep: Calibrated, out_dir: Path, picked, warnings: list[str]
                   ) -> dict | None:
    """Grad-CAM of ``picked`` (:func:`saliency_items`: the worst errors for their
    predicted class, a few correct items per class), with each map's background share;
    overlays under ``assets/saliency``. None, with the reason in ``warnings``, when the
    model has no gradients to read."""
    from audit.checks import saliency
    from model.items import decode_batch
    from reports.assets import jpeg

    clf = prep.clf
    if clf.model is None:
        warnings.append(f"Grad-CAM not run: a {Path(clf.path).suffix} artifact has no "
                        "gradients to read (audit its .keras source for it)")
        return None
    layer = saliency.target_layer(clf.model)
    if layer is None:
        warnings.append("Grad-CAM not run: the model has no convolutional (4-D) layer")
        return None
    if not len(picked):
        return None
    wanted = set(picked["item_id"])  # a few dozen items: no dict of every item
    position = {p: k for k, p in enumerate(prep.data.paths) if p in wanted}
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


def add_history(perf: dict, meta: dict) -> None:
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


def finish(prep: Calibrated, acc, side: StreamSide, out_dir: Path, table: dict, *,
           started: str, t0: float, n_forward: int,
           stream_timings: dict[str, float] | None = None) -> dict:
    """The results dict from the merged accumulator and the stream's side facts
    (``stream_timings``: the runner's own). ``prep`` is read, never changed: the files
    that failed to decode mid-stream join the listed bad files in a new record."""
    import dataclasses

    from audit.core.provenance import library_versions, utc_now

    config = prep.config
    warnings = [*prep.warnings, *bad_file_warnings(side.bad)]
    prep = dataclasses.replace(
        prep, data=dataclasses.replace(prep.data, bad=[*prep.data.bad, *side.bad]),
        unreadable=prep.unreadable | {b.path for b in side.bad})
    timings = {**prep.timings, **(stream_timings or {})}
    checks, assets = _checks(prep, acc, side, out_dir, table, warnings, timings)
    timings["total_s"] = time.perf_counter() - t0
    timings["forward_items"] = n_forward
    timings["items_per_s"] = n_forward / timings["total_s"]
    if prep.cache is not None:  # what was reused: the only part of results it changes
        timings["cache"] = prep.cache.stats.record()
        warnings += prep.cache.stats.notes
    return {
        "schema_version": SCHEMA_VERSION,
        "tool": {"name": "waste-audit", "version": __version__},
        "created_at": started,
        "finished_at": utc_now(),
        "seed": int(config.seed),
        "config": config.to_dict(),
        "model": _model_record(prep),
        "data": _data_record(prep, acc, side),
        "libraries": library_versions(),
        "warnings": warnings,
        "timings": timings,
        "checks": checks,
        "items_table": table,
        "assets": assets,
        "gate": None,
        "sim": None,
    }


def _checks(prep: Calibrated, acc, side: StreamSide, out_dir: Path, table: dict,
            warnings: list[str], timings: dict[str, float]) -> tuple[dict, dict]:
    """Every check's section (the registry's computed ones, then those that read the item
    table), and the thumbnails they show."""
    from audit.core import corruptions as corr
    from audit.core.heap import release_memory
    from audit.core.itemtable import load_matrix, load_table
    from reports.assets import write_thumbnails

    config, clf = prep.config, prep.clf
    t2 = time.perf_counter()
    baseline = None
    if config.robustness.baseline:
        from audit.core.results import load_results

        baseline = load_results(config.robustness.baseline)["checks"]["robustness"]
    # A label-free audit's labelled sections are null: the gate skips their rules with
    # the reason (fails closed).
    checks = acc.result(config, baseline, _train_counts(clf.meta, clf.classes),
                        label_free=prep.label_free)
    if not prep.label_free:
        add_history(checks["performance"], clf.meta)
        rob = checks["robustness"]
        rob["parameters"] = corr.describe(config.robustness.corruptions, clf.image_size)
        rob["severities"] = list(config.robustness.severities)
        checks["calibration"]["logits_available"] = prep.engine.has_logits
    if checks["ood"] is not None:
        checks["ood"]["energy_meaningful"] = prep.engine.has_logits
        checks["ood"]["features"] = prep.features
    leakage = prep.leakage  # one check, before the stream (near copies left out there)
    checks["leakage"] = leakage
    if checks.get("labels") is not None:
        checks["labels"]["conflicts"] = prep.label_conflicts
    checks["deployment"] = deployment_check(prep, side) if prep.deployed is not None else None
    # Read once, for label issues and Grad-CAM: only the columns they read; the
    # probabilities as one array, not an array object per row.
    record = {"items_table": table, "model": {"classes": clf.classes}}
    frame = load_table(record, out_dir, columns=["sha256"])
    if checks.get("labels") is not None:
        checks["labels"]["likely_issues"] = label_issues_check(
            checks["labels"], frame, load_matrix(record, out_dir, "proba", verify=False),
            clf.classes)  # the files the frame's read has just verified
    picked = saliency_items(frame, [i for _, i, _ in acc.worst.items])
    # The frame goes before the other table reads and Grad-CAM's TensorFlow work, so
    # their memory does not stack on a million rows' ids and hashes.
    del frame
    release_memory()
    checks.update(table_checks(prep, checks, table, out_dir))
    timings["checks_s"] = time.perf_counter() - t2
    row_of = side.rows_of(i for _, i, _ in acc.worst.items)
    worst = [(row_of[i], data) for _, i, data in acc.worst.items]
    assets = write_thumbnails(out_dir, worst, side.first, side.first_key,
                              config.robustness.corruptions,
                              config.robustness.severities, int(config.seed))
    if leakage.get("status") != "not_run":
        assets["near_duplicates"] = _near_duplicate_thumbnails(out_dir, leakage, prep)
    issues = (checks.get("labels") or {}).get("likely_issues") or {}
    if issues.get("items"):
        from reports.assets import write_item_thumbnails

        listed = [i["path"] for i in issues["items"]]
        assets["label_issues"] = write_item_thumbnails(out_dir, listed,
                                                       _pixels_of(prep, listed), "label_issue")
    t3 = time.perf_counter()
    checks["saliency"] = saliency_check(prep, out_dir, picked, warnings)
    timings["saliency_s"] = time.perf_counter() - t3
    return checks, assets


def table_checks(prep: Calibrated, done: dict, table: dict, out_dir: Path) -> dict:
    """The sections of the registered whole-table checks (``Check.table``), in display
    order, from one read of the item table (the union of the columns they name); null in
    a label-free audit for those that need labels."""
    from audit.core.itemtable import load_table
    from audit.core.registry import Context, checks

    wanted = [c for c in checks() if c.table is not None]
    if not wanted:
        return {}
    ctx = Context(config=prep.config, classes=list(prep.clf.classes), done=dict(done),
                  inputs={"reference": prep.reference, "ood_rule": prep.plan.ood_rule})
    names = [n for c in wanted for n in (c.table_columns(ctx) if callable(c.table_columns)
                                         else c.table_columns)]
    # "prop.*": every column of that prefix this table has.
    columns = sorted({"id", "split", "true", "pred",
                      *(n for n in names if not n.endswith("*")),
                      *(k for n in names if n.endswith("*") for k in table["columns"]
                        if k.startswith(n[:-1]))})
    frame = load_table({"items_table": table, "model": {"classes": prep.clf.classes}},
                       out_dir, columns=columns)
    out = {}
    for check in wanted:
        out[check.section] = None if prep.label_free and check.labelled else \
            check.table(frame, ctx)
        ctx.done[check.section] = out[check.section]
    return out


def _model_record(prep: Calibrated) -> dict:
    clf, engine = prep.clf, prep.engine
    return {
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
    }


def _data_record(prep: Calibrated, acc, side: StreamSide) -> dict:
    data = prep.data
    unlabelled = int(np.sum(np.array(side.labels) < 0))
    described = data.describe(prep.unreadable)
    return {
        "eval": {**described, "source": prep.source,
                 "accounting": _accounting(prep, described, len(side.ids)),
                 "n_eval": int(len(side.ids) - unlabelled),
                 "n_unlabelled_eval": unlabelled, "label_free": prep.label_free,
                 "unlabelled_predicted": acc.unlabelled_counts(),
                 "n_calibration": int(len(prep.cal_set.paths))},
        "calibration": prep.cal_folder.describe(prep.unreadable)
        if prep.cal_folder is not None else None,
        "ood": prep.ood_data.describe() if prep.ood_data is not None else None,
    }


def _accounting(prep: Calibrated, described: dict, n_streamed: int) -> dict:
    """Where every listed item of the evaluation source went; the parts sum to ``listed``."""
    n_cal = len(prep.cal_set.paths) if prep.cal_folder is None else 0
    counts = prep.leakage.get("counts") or {}
    excluded = int(counts.get("excluded") or 0)
    if prep.cal_folder is not None and excluded:  # those of the calibration folder are its own
        leak = prep.leakage
        excluded = int(counts.get("exact_train_eval") or 0) * (leak.get("mode") == "exclude") \
            + int(counts.get("near_copies_eval") or 0) * (leak.get("near_mode") == "exclude")
    readable = described["n_items"]
    lc = prep.label_conflicts
    conflicts = lc.get("excluded_eval", 0) + (  # a calibration folder's are its own
        lc.get("excluded_calibration", 0) if prep.cal_folder is None else 0)
    return {"listed": readable + described["n_bad_files"], "bad": described["n_bad_files"],
            "excluded_leakage": excluded, "excluded_label_conflicts": conflicts,
            "evaluated": n_streamed, "calibration": n_cal,
            "not_selected": readable - n_streamed - n_cal - excluded - conflicts}


def label_issues_check(section: dict, frame, proba: np.ndarray, classes: list[str]) -> dict:
    """Confident learning over the labelled evaluation rows of the item table (``frame``;
    ``proba``: its rows' probabilities, (n_rows, n_classes)), with the thresholds the
    stream summed (the same numbers, from mergeable counts)."""
    from audit.checks.labels import find_label_issues, label_issues_report

    labelled = ((frame["split"] == "eval") & frame["true"].notna()).to_numpy()
    rows = frame[labelled]
    if not len(rows):
        return {"status": "not_run", "reason": "no labelled evaluation items"}
    index = {c: i for i, c in enumerate(classes)}
    y = rows["true"].map(index).to_numpy(np.int64)
    proba = proba[labelled]
    thresholds = np.array([np.nan if section["thresholds"][c] is None
                           else section["thresholds"][c] for c in classes])
    found = find_label_issues(y, proba, thresholds, keys=rows["item_id"].to_numpy())
    return label_issues_report(found, y, proba, rows["item_id"].tolist(), classes)


def deployment_check(prep: Calibrated, side: StreamSide) -> dict:
    from audit.checks.deployment import deployment_report

    dep, engine = prep.deployed
    labels = np.array(side.labels)
    m = labels >= 0
    source = np.concatenate(side.source_proba)[m]
    deployed = np.concatenate(side.deployed_proba)[m]
    config = prep.config
    report = deployment_report(labels[m], source, deployed, prep.clf.classes,
                               [i for i, k in zip(side.ids, m) if k],
                               n_resamples=int(config.fairness.bootstrap) or 1000,
                               seed=int(config.seed))
    report["deployed_model"] = {"path": dep.path, "file": Path(dep.path).name,
                                "sha256": dep.sha256, "engine": engine.record,
                                "format": dep.meta.get("format", "keras"),
                                "quantization": (dep.meta.get("tflite") or {}).get(
                                    "quantization")}
    return report


def _pixels_of(prep: Calibrated, paths: list[str]):
    """path -> pixels of an audited item (evaluation or calibration) among ``paths``,
    decoded again: for the few thumbnails the report lists."""
    from model.data import decode_image
    from model.items import read_bytes

    wanted = set(paths)
    where = {p: (d, k) for d in (prep.data, prep.cal_set) for k, p in enumerate(d.paths)
             if p in wanted}

    def pixels(path: str) -> np.ndarray:
        d, k = where[path]
        location = d.location(k)
        return decode_image(location, prep.clf.image_size, data=read_bytes(location))

    return pixels


def _near_duplicate_thumbnails(out_dir: Path, leakage: dict, prep: Calibrated) -> list[dict]:
    """Pair thumbnails of the listed near-duplicates (their few files decoded again)."""
    from reports.assets import write_pair_thumbnails

    pairs = leakage["near_train"] + leakage["near_val"]
    pixels = _pixels_of(prep, [pair["path"] for pair in pairs])
    meta = prep.clf.meta
    split = (meta.get("data") or {}).get("split") or {}
    reference_sha = {p: h for part in ("train", "val")
                     for p, h in zip((split.get("paths") or {}).get(part, []),
                                     (split.get("sha256") or {}).get(part, []))}
    roots = [r for r in ((meta.get("data") or {}).get("root"), prep.data.root) if r]
    def decode(path, side: int):
        from audit.core.errors import DataError
        from model.data import decode_image

        try:
            return decode_image(path, side)
        except DataError:
            return None

    return write_pair_thumbnails(out_dir, pairs, pixels, roots, reference_sha, decode)

