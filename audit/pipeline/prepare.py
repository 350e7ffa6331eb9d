"""Everything fixed before any forward pass: the model loaded (or trained), the items
listed and chosen (leaked and conflicting ones left out), the stream's plan. The
calibration split is scored next, by the runner (:mod:`audit.pipeline.calibrate`)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from audit.core.errors import ConfigError
from audit.core.progress import say
from audit.pipeline.items import (
    Listed,
    bad_file_warnings,
    check_groups,
    check_label_conflicts,
    check_leakage,
    check_sizes,
    choose_items,
    compares_phashes,
    file_options,
    load_source,
    open_cache,
    require_comparison,
    runner_hashes,
    source_classes,
)

if TYPE_CHECKING:
    from audit.config import Config


def train_if_asked(config: Config, out_dir: Path, quiet: bool) -> str:
    from model.recipes import get_recipe
    from model.training import train_and_save

    recipe = get_recipe(config.model.recipe)
    target = out_dir / f"model-{recipe.name}.keras"
    say(f"training recipe {recipe.name!r} on {config.data.eval} -> {target}", quiet)
    train_and_save(config.data.eval, recipe, target, seed=config.seed, quiet=quiet,
                   **file_options(config))
    return str(target)


@dataclass(frozen=True)
class Prepared:
    """Everything fixed before any forward pass: the model, the audited items (leaked and
    conflicting ones left out), the stream's plan (nothing fitted yet). The runner hands
    it to :func:`audit.pipeline.calibrate.calibrate`, which scores the calibration split."""

    config: Config
    clf: object
    data: object  # model.data.Dataset without pixels: the evaluation source
    eval_idx: np.ndarray
    cal_set: object  # Dataset of the calibration items (not scored yet)
    cal_folder: object | None
    ood_data: object | None
    source: str
    leakage: dict
    label_conflicts: dict  # audit.checks.labels.label_conflicts, with its mode
    plan: object  # audit.pipeline.stages.Plan, before anything is fitted
    warnings: tuple[str, ...]
    timings: dict[str, float]
    label_free: bool = False  # no evaluation item has a label
    cache: object | None = None  # audit.core.itemcache.ItemCache of [run] cache
    #: ``[drift] reference`` as audit.reference.load_reference read it (None: none given)
    reference_source: tuple | None = None
    #: On the Beam runner: where its passes before the stream leave their outputs.
    runner_work: str | None = None


def prepare(config: Config, out_dir: Path, *, quiet: bool = False,
            listed: Listed | None = None) -> Prepared:
    """Load the model, list and check the items, exclude leaked ones and make the
    stream's plan: no forward pass. ``listed`` (:func:`list_items`) is reused when its
    classes are the loaded model's."""
    from audit.config import validate_config
    from audit.reference import load_reference

    config = validate_config(config)  # a Config, or nested dicts (the Python API)
    t0 = time.perf_counter()
    clf = _load_model(config, out_dir, quiet)
    warnings: list[str] = list(clf.assumptions)
    cache = listed.cache if listed is not None else open_cache(config)
    hashes = runner_hashes(config, clf.meta, cache, out_dir) if listed is None else \
        listed.hashes if listed.hashes is not None else cache
    chosen = _choose(config, clf, listed, warnings, hashes)
    if hasattr(hashes, "release"):
        hashes.release()  # the workers' answers: the chosen items have what they need
    work = None
    if config.run.runner == "beam":
        from audit.pipeline.beam import beam_options
        from audit.pipeline.beam_files import work_location

        work = work_location(beam_options(config), out_dir)
    reference = load_reference(config.drift.reference, {"skip_bad": True},
                               clf.classes) if config.drift.reference else None
    return Prepared(config=config, clf=clf, data=chosen["data"], eval_idx=chosen["eval_idx"],
                    cal_set=chosen["cal_set"], cal_folder=chosen["cal_folder"],
                    ood_data=chosen["ood"], source=chosen["source"],
                    leakage=chosen["leakage"], label_conflicts=chosen["label_conflicts"],
                    plan=_plan(config, clf, chosen["label_free"]), warnings=tuple(warnings),
                    timings={"load_s": time.perf_counter() - t0,
                             **_passes(hashes)},
                    label_free=chosen["label_free"], cache=cache,
                    reference_source=reference, runner_work=work)


def _passes(hashes) -> dict:
    """What the Beam runner's workers did before the stream, for timings.runner_passes."""
    n = getattr(hashes, "n_files", None)
    return {} if n is None else {"runner_passes": {"listing_files": n,
                                                   "perceptual_hashes": hashes.with_phash}}


def _load_model(config: Config, out_dir: Path, quiet: bool):
    """The model of ``[model] path``, or the one ``[model] recipe`` trains first."""
    from audit.core.progress import working
    from model.store import load_classifier

    if not (config.data.eval or config.data.manifest):
        raise ConfigError("no evaluation data: pass --data DIR, --manifest FILE or set "
                          "[data].eval")
    model_path = config.model.path
    if not model_path:
        if not config.model.recipe:
            raise ConfigError("no model: pass --model FILE or --recipe NAME")
        model_path = train_if_asked(config, out_dir, quiet)
    with working(f"loading the model {Path(model_path).name}", quiet):
        return load_classifier(model_path, unsafe=config.model.unsafe,
                               classes=source_classes(config),
                               preprocessing=config.model.preprocessing)


def _choose(config: Config, clf, listed: Listed | None, warnings: list[str], cache) -> dict:
    """The audited items: the source listed (or ``listed`` reused), the evaluation and
    calibration items chosen, leaked ones excluded, and the sizes checked."""
    from model.items import scan_items, scan_unlabelled

    files = file_options(config)
    if listed is not None and listed.classes != clf.classes:
        listed = None  # a model trained by --recipe, or a sidecar that changed meanwhile
    data = listed.data if listed is not None else load_source(config, clf.classes, files,
                                                              cache)
    warnings += bad_file_warnings(data.bad)
    check_groups(config, data)
    eval_idx, cal_idx, source = choose_items(
        data, clf.meta, config.data.calibration_fraction, int(config.seed),
        int(config.data.max_calibration))
    cal_dir = config.data.calibration
    cal_folder = None
    if cal_dir and cal_dir != "split":
        cal_folder = listed.cal_folder if listed is not None else \
            scan_items(cal_dir, classes=clf.classes, hash_cache=cache, **files)
        if source.startswith("held-out"):
            eval_idx = np.sort(np.concatenate([eval_idx, cal_idx]))
            source = "held-out items of the model's training data; calibration folder given"
        else:
            eval_idx = np.arange(len(data.paths))
            source = "whole data folder; calibration from a separate folder"
        cal_idx = np.array([], np.int64)
    cal_set = data.subset(cal_idx) if cal_folder is None else cal_folder
    eval_set = data.subset(eval_idx)
    leakage, keep_eval, keep_cal = check_leakage(
        config, clf.meta, eval_set, cal_set, _leakage_hashes(config, clf.meta, eval_set,
                                                             cal_set, cache))
    eval_idx = eval_idx[keep_eval]
    cal_set = cal_set.subset(keep_cal)
    conflicts, keep_eval, keep_cal = check_label_conflicts(config, data.subset(eval_idx),
                                                           cal_set)
    eval_idx = eval_idx[keep_eval]
    cal_set = cal_set.subset(keep_cal)
    n_labelled = int(np.sum(data.labels[eval_idx] >= 0))
    label_free = n_labelled == 0 and len(eval_idx) > 0
    if label_free:
        require_comparison(config, data.manifest or data.root)
    check_sizes(len(eval_idx) if label_free else n_labelled, len(cal_set.paths),
                bool((leakage.get("counts") or {}).get("excluded")), source, label_free)
    ood = None
    if config.data.ood:
        ood = listed.ood if listed is not None else scan_unlabelled(config.data.ood,
                                                                    hash_cache=cache, **files)
    return {"data": data, "eval_idx": eval_idx, "cal_set": cal_set, "cal_folder": cal_folder,
            "source": source, "leakage": leakage, "label_free": label_free, "ood": ood,
            "label_conflicts": conflicts}


def _leakage_hashes(config: Config, meta: dict, eval_set, cal_set, cache) -> np.ndarray | None:
    """The audited items' perceptual hashes (evaluation, then calibration), when the
    leakage check compares any: computed before the stream, so near copies of training
    images are left out of every metric like exact ones, in one leakage check."""
    from model.items import perceptual_hashes

    if not compares_phashes(config, meta):
        return None
    return np.concatenate([perceptual_hashes(s, max_pixels=config.data.max_image_pixels,
                                             cache=cache)
                           for s in (eval_set, cal_set)]).astype(np.uint64)


def _plan(config: Config, clf, label_free: bool):
    from audit.config import group_name
    from audit.pipeline.stages import Plan

    files = file_options(config)
    return Plan(classes=clf.classes, image_size=clf.image_size,
                # Corrupted passes only score labelled items: a label-free audit skips them.
                corruptions=[] if label_free else list(config.robustness.corruptions),
                severities=list(config.robustness.severities), seed=int(config.seed),
                batch_size=int(config.batch_size),
                n_resamples=int(config.fairness.bootstrap),
                calibration={},
                group_columns=[group_name(g) for g in config.fairness.groups],
                min_group_items=int(config.fairness.min_group_items),
                skip_bad=files["skip_bad"], max_pixels=files["max_pixels"])


