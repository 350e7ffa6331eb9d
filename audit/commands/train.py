"""``audit train``: train a classifier with a named recipe and save it with metadata."""

from __future__ import annotations

import argparse
import time

from model.recipes import RECIPES


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="folder with one sub-folder per class")
    p.add_argument("--recipe", default="strong", choices=sorted(RECIPES),
                   help="named recipe (default: strong)")
    p.add_argument("--out", required=True, help="model file to write (.keras)")
    p.add_argument("--epochs", type=int, help="override the recipe's epoch count")
    p.add_argument("--backbone", help="override the recipe's backbone: mobilenet_v2, "
                   "efficientnet_lite0, efficientnet_lite1, or a keras.applications name")
    p.add_argument("--background", type=float, metavar="P",
                   help="override the recipe's background-shift probability per view (0-1)")
    p.add_argument("--seed", type=int, default=0, help="seed for split, augmentation, init")
    p.add_argument("--weights", default="imagenet",
                   help="backbone weights: imagenet (default), none, or a .h5 path")
    p.add_argument("--skip-bad", action="store_true",
                   help="skip unreadable images and record them instead of failing")
    p.add_argument("--follow-symlinks", action="store_true",
                   help="use symbolic links to files outside --data (recorded in the sidecar)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from audit.errors import ConfigError
    from model.recipes import for_backbone, get_recipe

    if args.epochs is not None and args.epochs < 1:
        raise ConfigError(f"--epochs must be >= 1. Received `--epochs={args.epochs}`")
    if args.background is not None and not 0 <= args.background <= 1:
        raise ConfigError(f"--background must be in [0, 1]. Received "
                          f"`--background={args.background}`")
    recipe = for_backbone(get_recipe(args.recipe), args.backbone).with_overrides(
        epochs=args.epochs, augment_background=args.background)
    meta = train_and_save(args.data, recipe, args.out, seed=args.seed, weights=args.weights,
                          skip_bad=args.skip_bad, follow_symlinks=args.follow_symlinks,
                          quiet=args.quiet)
    m = meta["metrics"]
    held = "test" if "test" in m else "val"
    worst = min((r, c) for c, r in m[held]["recall"].items() if r is not None)
    print(f"trained {recipe.name} in {meta['wall_time_s']:.0f}s: "
          f"train acc {m['train']['accuracy']:.3f}, {held} acc {m[held]['accuracy']:.3f} "
          f"(n={m[held]['n']}), worst {held} recall {worst[1]} {worst[0]:.3f} -> {args.out}")
    return 0


def train_and_save(data_dir, recipe, out, *, seed=0, weights="imagenet", skip_bad=False,
                   quiet=True, follow_symlinks=False, max_pixels=None) -> dict:
    """Load ``data_dir``, train ``recipe``, save model + sidecar to ``out``; return the sidecar."""
    from pathlib import Path

    from audit.errors import ConfigError
    from audit.progress import bar, say
    from audit.provenance import library_versions, utc_now
    from model.classifier import train
    from model.data import load_dataset
    from model.store import save_classifier

    out = Path(out)
    if out.suffix not in (".keras", ".h5"):
        raise ConfigError(f"--out must end in .keras (or .h5). Received `--out={out}`")
    # Before TensorFlow and minutes of training: the output place and the data layout.
    from audit.files import check_output_file
    from model.data import scan_folder

    check_output_file(out, "--out")
    scan_folder(data_dir)
    from audit.tf_quiet import import_tensorflow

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

    from audit.checks.leakage import hash_to_hex, perceptual_hash

    where = {p: i for i, p in enumerate(data.paths)}
    phash = hash_to_hex(perceptual_hash(data.images))
    index = {k: np.array([where[p] for p in paths], np.int64) for k, paths in split.items()}
    return {"sha256": {k: [data.sha256[i] for i in ix] for k, ix in index.items()},
            "phash": {k: [phash[i] for i in ix] for k, ix in index.items()}}
