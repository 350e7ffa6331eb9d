"""Which items are audited: listing and checking the files (before any model is loaded),
the evaluation and calibration split, leakage exclusion, and the size checks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from audit.core.progress import say

if TYPE_CHECKING:
    from audit.config import Config


def _reference(meta: dict, part: str):
    """The model's record of one split (paths, and hashes when the sidecar has them)."""
    from audit.checks.leakage import Reference
    from audit.core.imagehash import PHASH_VARIANT, hex_to_hash

    split = (meta.get("data") or {}).get("split") or {}
    paths = list((split.get("paths") or {}).get(part) or [])
    sha = list((split.get("sha256") or {}).get(part) or [])
    phash = list((split.get("phash") or {}).get(part) or [])
    # Hashes of another pHash variant (older sidecars hashed the model's input) are not
    # comparable with the files' hashes: the near-duplicate search skips them and says so.
    same = split.get("phash_variant") == PHASH_VARIANT
    # Each training image's class: recorded since schema 2.3; for an older sidecar of a
    # class-folder model, the folder its path names.
    labels = list((split.get("labels") or {}).get(part) or [])
    classes = set(meta.get("classes") or [])
    if len(labels) != len(paths):
        first = [p.split("/", 1)[0] if "/" in p else None for p in paths]
        labels = first if paths and all(c in classes for c in first) else []
    return Reference(paths, sha if len(sha) == len(paths) else [],
                     hex_to_hash(phash) if same and len(phash) == len(paths)
                     else np.zeros(0, np.uint64),
                     phash_variant=split.get("phash_variant") or ("model-input" if phash
                                                                  else None),
                     labels=tuple(labels))


def check_leakage(config: Config, meta: dict, eval_set, cal_set,
                  phash: np.ndarray | None = None) -> tuple[dict, np.ndarray, np.ndarray]:
    """Run the leakage check on the audited items; the report and the kept indices.

    ``eval_set`` and ``cal_set`` are Datasets (already the chosen items; their
    pixels are not needed); ``phash``: the perceptual hash of each of their items, in
    that order (:func:`model.items.perceptual_hashes`), for the near-duplicate searches
    (without it only exact matches are looked for). With ``[data].leakage =
    "exclude"`` (the default) items identical to a training image are dropped from
    both, and with ``[data] near_leakage = "exclude"`` (the default) items within
    ``near_leakage_distance`` bits of one; ``"error"`` refuses to audit them.
    """
    from audit.checks.leakage import leakage_report
    from audit.core.errors import DataError

    mode, near_mode = config.data.leakage, config.data.near_leakage
    train, val = _reference(meta, "train"), _reference(meta, "val")
    n_eval, n_cal = len(eval_set.paths), len(cal_set.paths)
    everything = np.arange(n_eval), np.arange(n_cal)
    if not train.paths:
        return {"status": "not_run", "mode": mode,
                "reason": "the model's metadata does not list its training images (no "
                          "sidecar, or one written without a split)"}, *everything
    searched = phash is not None
    classes = eval_set.classes
    labels = [classes[int(y)] if y >= 0 else None
              for y in np.concatenate([eval_set.labels, cal_set.labels])]
    report = leakage_report(eval_set.sha256 + cal_set.sha256,
                            phash if searched else np.zeros(n_eval + n_cal, np.uint64),
                            eval_set.paths + cal_set.paths,
                            ["eval"] * n_eval + ["calibration"] * n_cal, train, val,
                            max_distance=int(config.data.near_duplicate_distance)
                            if searched else -1, mode=mode, labels=labels,
                            near_exclude_distance=int(config.data.near_leakage_distance)
                            if searched else -1, near_mode=near_mode)
    exclude, exclude_near = report.pop("exclude"), report.pop("exclude_near")
    if report["status"] == "partial":
        report["reason"] = ("the model's metadata has no content hashes (an older sidecar): "
                            "items were matched by relative path only and not excluded")
    if exclude and mode == "error":
        first = report["exact_train"][0]
        raise DataError(f"{len(exclude)} audited items are training images of this model, "
                        f"e.g. {first['path']} = training image {first['matches']}",
                        'audit held-out data, or set [data] leakage = "exclude"')
    if exclude_near and near_mode == "error":
        raise DataError(f"{len(exclude_near)} audited items are near copies of training "
                        f"images of this model (pHash within "
                        f"{config.data.near_leakage_distance} bits), e.g. "
                        f"{report['near_copies'][0]['path']}",
                        'audit held-out data, or set [data] near_leakage = "exclude"')
    drop = set(exclude if mode == "exclude" else ()) | set(
        exclude_near if near_mode == "exclude" else ())
    if not drop:
        return report, *everything
    keep_eval = np.array([k for k in range(n_eval) if k not in drop], np.int64)
    keep_cal = np.array([k for k in range(n_cal) if k + n_eval not in drop], np.int64)
    if not len(keep_eval):
        raise DataError(f"all {n_eval} evaluation items are training images of this model "
                        f"or near copies of them (first: {eval_set.paths[0]})",
                        "audit images the model was not trained on")
    return report, keep_eval, keep_cal


def check_label_conflicts(config: Config, eval_set, cal_set
                          ) -> tuple[dict, np.ndarray, np.ndarray]:
    """Identical files under different labels among the audited items; the report (with
    its mode) and the kept indices of ``eval_set`` and ``cal_set``. With ``[data]
    label_conflicts = "exclude"`` (the default) every copy is left out, since which label
    is right is not known."""
    from audit.checks.labels import label_conflicts
    from audit.core.errors import DataError

    n_eval, n_cal = len(eval_set.paths), len(cal_set.paths)
    sha = list(eval_set.sha256 or [""] * n_eval) + list(cal_set.sha256 or [""] * n_cal)
    report = label_conflicts(sha, np.concatenate([eval_set.labels, cal_set.labels]),
                             eval_set.paths + cal_set.paths, eval_set.classes)
    mode = config.data.label_conflicts
    report["mode"] = mode
    drop = np.array(report.pop("exclude") if mode == "exclude" else [], np.int64)
    report["excluded"] = len(drop)
    report["excluded_eval"] = int(np.sum(drop < n_eval))
    report["excluded_calibration"] = len(drop) - report["excluded_eval"]
    keep = np.ones(n_eval + n_cal, bool)
    keep[drop] = False
    keep_eval, keep_cal = np.flatnonzero(keep[:n_eval]), np.flatnonzero(keep[n_eval:])
    if n_eval and not len(keep_eval):
        raise DataError(f"all {n_eval} evaluation items are identical images under different "
                        f"labels (first: {eval_set.paths[0]})",
                        "fix the labels, or set [data] label_conflicts = \"flag\"")
    return report, keep_eval, keep_cal


def choose_items(data, meta: dict, calibration_fraction: float, seed: int,
                 max_calibration: int | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """Evaluation and calibration indices into ``data`` (:func:`_choose_items`), the
    calibration items in content-key order: the temperature fit sums over them, and a
    float sum depends on its order, so a manifest listed in another order fits the same
    temperature to the last digit."""
    from audit.core.accumulators import content_keys

    keys = content_keys(getattr(data, "sha256", None) or [""] * len(data.paths), data.paths)
    ev, cal, source = _choose_items(data, meta, calibration_fraction, seed, keys,
                                    max_calibration)
    return ev, cal[np.argsort(keys[cal], kind="stable")], source


def _choose_items(data, meta: dict, calibration_fraction: float, seed: int,
                  keys: np.ndarray, max_calibration: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray, str]:
    """Evaluation and calibration indices into ``data``, and where they came from.

    When the data holds exactly the model's training data (the same folder, or the same
    files by content: :func:`_training_parts`), only its held-out items are used: the test
    split for evaluation and the validation split for calibration (or, when only one of
    them is there, that one divided by ``calibration_fraction``). Otherwise the labelled
    items are split, stratified;
    unlabelled items (manifest rows without a label) are all evaluation items. A split
    is at most ``max_calibration`` items (:func:`stable_split`); the model's own validation
    split is used whole.
    """
    parts = _training_parts(data, meta)
    if parts is not None:
        test, val = parts
        if len(test) and len(val):
            return test, val, "held-out test split of the model's training data (val = calibration)"
        # One held-out part (a model trained on its validation split too, or one without
        # a test split): divided, as a folder the model never saw would be.
        part, name = (test, "test") if len(test) else (val, "validation")
        cal, ev = stable_split(data.labels[part], calibration_fraction, seed, keys[part],
                               max_calibration)
        return part[ev], part[cal], (f"held-out {name} split of the model's training data, "
                                     "stratified into calibration and evaluation parts"
                                     + _capped(len(cal), data.labels[part],
                                               calibration_fraction))
    labelled = np.flatnonzero(data.labels >= 0)
    cal, ev = stable_split(data.labels[labelled], calibration_fraction, seed, keys[labelled],
                           max_calibration)
    ev = np.sort(np.concatenate([labelled[ev], np.flatnonzero(data.labels < 0)]))
    what = "manifest" if data.manifest else "whole data folder"
    return ev, labelled[cal], (f"{what}, stratified into calibration and evaluation parts"
                               + _capped(len(cal), data.labels[labelled],
                                         calibration_fraction))


def _capped(n_cal: int, labels: np.ndarray, fraction: float) -> str:
    """What the source says when [data] max_calibration made the split smaller."""
    if n_cal >= sum(_class_sizes(labels, fraction)[1]):
        return ""
    return (f" (calibration {n_cal} items, {n_cal / len(labels):.1%} instead of "
            f"{fraction:.0%}: [data] max_calibration)")


def _class_sizes(labels: np.ndarray, fraction: float) -> tuple[np.ndarray, list[int]]:
    """The classes of ``labels`` and each one's calibration part at ``fraction``."""
    from model.data import part_sizes

    classes = np.unique(labels)
    return classes, [int(part_sizes((fraction, 1 - fraction), int(np.sum(labels == c)))[0])
                     for c in classes]


def _training_parts(data, meta: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """(test, validation) indices into ``data`` when it holds exactly the model's training
    data, else None: the same folder (its fingerprint), or the same files by content
    however they are listed (a manifest of them, a renamed copy), so a folder and a
    manifest of one folder are audited on the same held-out items."""
    record = meta.get("data") or {}
    split = record.get("split") or {}
    paths, sha = split.get("paths") or {}, split.get("sha256") or {}
    if not paths:
        return None
    if record.get("fingerprint") == data.fingerprint:  # the folder itself: by path
        where = {p: i for i, p in enumerate(data.paths)}
        return tuple(np.array([where[p] for p in paths.get(part, []) if p in where], np.int64)
                     for part in ("test", "val"))
    mine = list(getattr(data, "sha256", None) or [])
    recorded = [h for part in ("train", "val", "test") for h in sha.get(part) or []]
    if not mine or len(mine) != len(recorded) or sorted(mine) != sorted(recorded):
        return None
    free: dict[str, list[int]] = {}  # content -> its rows; a byte-identical copy is
    for i, h in enumerate(mine):       # given to the record's parts in listing order
        free.setdefault(h, []).append(i)
    parts = {part: np.array([free[h].pop(0) for h in sha.get(part) or []], np.int64)
             for part in ("train", "val", "test")}
    return parts["test"], parts["val"]  # in the record's order, as for the folder itself


#: Salt of the calibration split's item order (apart from the other seeded draws).
_SPLIT_SALT = 0xCA11B


def stable_split(labels: np.ndarray, fraction: float, seed: int, keys: np.ndarray,
                 max_items: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Calibration and evaluation indices, stratified by class as
    :func:`model.data.stratified_split` (largest-remainder sizes per class), but each
    class taken in the order of its items' seeded content keys rather than a permutation
    drawn for its size. An item's part so depends only on where its key falls among its
    class's keys: a log that grows by a few items moves about as few across the parts,
    so a cached re-audit (``[run] cache``) re-scores only those.

    Parameters
    ----------
    labels : ndarray of shape (n,), int
    fraction : float
        Calibration share, in [0, 1].
    seed : int
    keys : ndarray of shape (n,), uint64
        :func:`audit.core.accumulators.content_keys` of the items.
    max_items : int, optional
        At most this many calibration items: when ``fraction`` gives more, the smaller
        share ``(max_items - n_classes) / n`` (each class's part rounds up by at most
        one item), stratified as before. Temperature and the review threshold need tens
        of thousands of items, and the launcher holds and cross-scores the whole split.

    Returns
    -------
    (calibration, evaluation) : sorted int64 indices into ``labels``.
    """
    from audit.core.accumulators import mix

    labels = np.asarray(labels)
    order_key = mix(np.asarray(keys, np.uint64), seed, _SPLIT_SALT)
    classes, sizes = _class_sizes(labels, fraction)
    if max_items is not None and sum(sizes) > max_items:
        sizes = _class_sizes(labels, max(0.0, (max_items - len(classes)) / len(labels)))[1]
    cal: list[int] = []
    for c, size in zip(classes, sizes):
        members = np.flatnonzero(labels == c)
        members = members[np.lexsort((members, order_key[members]))]
        cal += members[:size].tolist()
    cal_idx = np.array(sorted(cal), np.int64)
    return cal_idx, np.setdiff1d(np.arange(len(labels), dtype=np.int64), cal_idx)


def check_sizes(n_eval: int, n_cal: int, leaked: bool, source: str,
                 label_free: bool = False) -> None:
    """Enough items to score and to calibrate on, before any forward pass. A label-free
    audit needs no calibration split (given one, it needs two items, as any audit)."""
    from audit.core.errors import DataError

    if n_eval >= 1 and (n_cal >= 2 or (label_free and n_cal == 0)):
        return
    why = " after excluding training images" if leaked else ""
    raise DataError(f"too few items to audit{why}: {n_eval} evaluation and {n_cal} "
                    f"calibration items (need >= 1 and >= 2) from the {source}",
                    "audit a larger folder, raise [data].calibration_fraction or give a "
                    "[data].calibration folder")


def require_comparison(config: Config, where: str) -> None:
    """A label-free audit needs something to compare with; refuse one that has nothing."""
    from audit.core.errors import DataError

    if not (config.drift.reference or config.data.ood):
        raise DataError(f"{where} has no labelled items, so no performance check can run, and "
                        "neither --reference nor --ood was given: there is nothing to audit",
                        "add a label column, or pass --reference BASELINE_RESULTS_OR_TRAIN_DIR "
                        "for a drift audit (and --ood DIR)")


def file_options(config: Config) -> dict:
    """How image files are read: the bad-file rules of ``[data]``."""
    d = config.data
    return {"skip_bad": bool(d.skip_bad), "follow_symlinks": bool(d.follow_symlinks),
            "max_pixels": int(d.max_image_pixels)}


def open_cache(config: Config):
    """The :class:`audit.core.itemcache.ItemCache` of ``[run] cache``, or None."""
    if not config.run.cache:
        return None
    from audit.core.itemcache import ItemCache

    return ItemCache(config.run.cache)


def load_source(config: Config, classes: list[str] | None, files: dict, cache=None):
    """The evaluation items: a class folder or a manifest, listed and checked, not decoded
    (``cache``: an unchanged file's sha256 is read from it)."""
    from model.items import read_manifest, scan_items

    if config.data.manifest:
        return read_manifest(config.data.manifest, classes=classes,
                             skip_bad=files["skip_bad"], max_pixels=files["max_pixels"],
                             hash_cache=cache)
    return scan_items(config.data.eval, classes=classes, hash_cache=cache, **files)


@dataclass
class Listed:
    """The audit's files, listed, header-checked and hashed before any model is loaded."""

    classes: list[str]
    data: object  # model.data.Dataset without pixels
    cal_folder: object | None
    ood: object | None
    cache: object | None = None  # audit.core.itemcache.ItemCache of [run] cache
    #: What the listing asked for file hashes (:func:`runner_hashes`): the cache, or on
    #: Beam the workers' answers, which also hold the perceptual hashes they computed.
    hashes: object | None = None


def list_items(config: Config, *, quiet: bool = False) -> Listed:
    """List and check every input file against the model's classes (read from its
    sidecar, else the data's), with no TensorFlow: a bad file, an unknown class folder or
    an unlabelled manifest with nothing to compare it with is refused in this step."""
    import shutil
    import tempfile

    from model.items import scan_items, scan_unlabelled
    from model.store import peek_classes

    classes = peek_classes(config.model.path) or source_classes(config)
    files = file_options(config)
    cache = open_cache(config)
    say("listing and checking the input files", quiet)
    work = tempfile.mkdtemp(prefix="waste-audit-listing-") if config.run.runner == "beam" \
        else None
    try:
        from model.store import check_model_file, read_metadata

        meta = read_metadata(check_model_file(config.model.path)) if work else {}
        hashes = runner_hashes(config, meta, cache, work)
        data = load_source(config, classes, files, hashes)
        if len(data.labels) and not np.any(data.labels >= 0):
            require_comparison(config, data.manifest or data.root)
        cal_dir = config.data.calibration
        cal_folder = scan_items(cal_dir, classes=classes, hash_cache=hashes, **files) \
            if cal_dir and cal_dir != "split" else None
        ood = scan_unlabelled(config.data.ood, hash_cache=hashes, **files) \
            if config.data.ood else None
    finally:
        if work:
            shutil.rmtree(work, ignore_errors=True)
    return Listed(classes, data, cal_folder, ood, cache, hashes)


def runner_hashes(config: Config, meta: dict, cache, out_dir):
    """What the listing asks for file hashes: on Beam the listing pass on the workers
    (:class:`audit.pipeline.beam_passes.RunnerHashes`, over the re-audit cache when there
    is one, its work under ``out_dir`` unless ``temp_location`` is given); else the cache."""
    if config.run.runner != "beam":
        return cache
    from audit.pipeline.beam import beam_options
    from audit.pipeline.beam_files import work_location
    from audit.pipeline.beam_passes import RunnerHashes

    options = beam_options(config)
    return RunnerHashes(options, work_location(options, out_dir), cache,
                        with_phash=compares_phashes(config, meta))


def compares_phashes(config: Config, meta: dict) -> bool:
    """Whether the leakage search compares the items' perceptual hashes (it needs the
    model's record of its training files, and a near-copy distance)."""
    data = config.data
    return bool(_reference(meta, "train").paths) and not (
        data.near_duplicate_distance < 0 and data.near_leakage_distance < 0)


def source_classes(config: Config) -> list[str]:
    """Class names the data holds (for a model file without its own list)."""
    from model.data import scan_folder

    if config.data.manifest:
        from model.items import manifest_classes

        return manifest_classes(config.data.manifest)
    return scan_folder(config.data.eval)[0]


def bad_file_warnings(bad: list, listed: int = 10) -> list[str]:
    """One warning per skipped file, up to ``listed``, then one line counting the rest."""
    out = [f"skipped unreadable {b.path}: {b.reason}" for b in bad[:listed]]
    if len(bad) > listed:
        out.append(f"skipped {len(bad) - listed} more unreadable files (listed under "
                   "data.eval.bad_files)")
    return out


def check_groups(config: Config, data) -> None:
    from audit.config import group_name, group_parts
    from audit.core.errors import DataError

    missing = sorted({c for g in config.fairness.groups for c in group_parts(group_name(g))
                      if c not in data.meta})
    if missing:
        where = data.manifest or data.root
        raise DataError(f"[fairness] groups names {missing}, which {where} has no column for "
                        f"(metadata columns: {sorted(data.meta) or 'none'})",
                        "audit a manifest with these columns, or drop them from groups")

