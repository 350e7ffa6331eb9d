"""Train a recipe on a folder and save the model with its sidecar (classes, input size,
preprocessing, recipe, seed, the data's fingerprint and split with every image's content
and perceptual hash, history, metrics, library versions).

``audit train`` and ``audit run --recipe`` both call :func:`train_and_save`.
"""

from __future__ import annotations

import time


def train_and_save(data_dir, recipe, out, *, seed=0, weights="imagenet", skip_bad=False,
                   quiet=True, follow_symlinks=False, max_pixels=None) -> dict:
    """Load ``data_dir``, train ``recipe``, save model + sidecar to ``out``; return the sidecar."""
    from pathlib import Path

    from audit.core.errors import ConfigError
    from audit.core.progress import bar, say
    from audit.core.provenance import library_versions, utc_now
    from model.classifier import train
    from model.data import load_dataset
    from model.store import save_classifier

    out = Path(out)
    if out.suffix not in (".keras", ".h5"):
        raise ConfigError(f"--out must end in .keras (or .h5). Received `--out={out}`")
    # Before TensorFlow and minutes of training: the output place and the data layout.
    from audit.core.files import check_output_file
    from model.data import scan_folder

    check_output_file(out, "--out")
    scan_folder(data_dir)
    from audit.core.tf_quiet import import_tensorflow

    import_tensorflow()
    started = utc_now()
    t0 = time.perf_counter()
    say(f"loading {data_dir} at {recipe.image_size} px", quiet)
    data = load_dataset(data_dir, recipe.image_size, skip_bad=skip_bad,
                        follow_symlinks=follow_symlinks,
                        **({"max_pixels": max_pixels} if max_pixels else {}))
    for b in data.bad:
        say(f"skipped {b.path}: {b.reason}", quiet)
    n_train = round(len(data.paths) * recipe.split[0])
    total = n_train * (recipe.augment_views + 1) + (len(data.paths) - n_train)

    def on_epoch(epoch: int, logs: dict) -> None:
        if not quiet:
            val = f" val_acc {logs['val_accuracy']:.3f}" if "val_accuracy" in logs else ""
            member = f"member {logs['member']}/{recipe.members} " if "member" in logs else ""
            say(f"{member}epoch {epoch}/{recipe.epochs} loss {logs['loss']:.4f} "
                f"acc {logs['accuracy']:.3f}{val}")

    with bar(total, "backbone features", quiet) as advance:
        result = train(data, recipe, seed=seed, weights=None if weights == "none" else weights,
                       on_items=advance, on_epoch=on_epoch)
    meta = {
        "classes": data.classes,
        "image_size": recipe.image_size,
        "preprocessing": recipe.preprocessing,
        "recipe": recipe.to_dict(),
        "seed": seed,
        "weights": weights,
        "data": {**data.describe(), "split": {
            "fractions": list(recipe.split), "seed": seed,
            "counts": {k: len(v) for k, v in result.split.items()},
            "paths": result.split, **split_hashes(data, result.split)}},
        "history": result.history,
        "metrics": result.metrics,
        "timings_s": {k: round(v, 3) for k, v in result.timings.items()},
        "trained_at": started,
        "wall_time_s": round(time.perf_counter() - t0, 2),
        "libraries": library_versions(),
    }
    return save_classifier(result.model, meta, out)


def split_hashes(data, split: dict[str, list[str]]) -> dict:
    """Content sha256 and perceptual hash of every image of each split, parallel to its paths.

    The audit's leakage check matches evaluation items against these by content, so a
    renamed or copied training folder is still recognised.
    """
    import numpy as np

    from audit.core.imagehash import PHASH_VARIANT, hash_to_hex, perceptual_hash

    where = {p: i for i, p in enumerate(data.paths)}
    # The files' own hashes (taken at decode time); pixels only for a Dataset built in
    # memory without them.
    phash = hash_to_hex(np.array(data.phash, np.uint64) if data.phash
                        else perceptual_hash(data.images))
    index = {k: np.array([where[p] for p in paths], np.int64) for k, paths in split.items()}
    return {"sha256": {k: [data.sha256[i] for i in ix] for k, ix in index.items()},
            "phash": {k: [phash[i] for i in ix] for k, ix in index.items()},
            "phash_variant": PHASH_VARIANT,
            # each image's class, so an audited copy filed under another class is found
            "labels": {k: [data.classes[int(data.labels[i])] for i in ix]
                       for k, ix in index.items()}}
