"""A small search over the strong recipe's top: one feature cache, many tops, several seeds.

    KERAS_HOME=../shared/keras .venv/bin/python bench/search_strong.py \\
        --backbone efficientnet_lite0 --background 0.5 --seeds 0 1 --json search.json

The frozen part's features of the training split (with its augmented views) and of the
validation and test splits are computed once (``model.classifier.cached_features``);
each grid point then trains a fresh top on them (``fit_cached``) once per initialisation
seed (the split stays seed 0's, so every point sees the same items). Points are ranked by
mean validation accuracy over the seeds; test accuracy and per-class recall are printed
beside it, not used to choose.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from pathlib import Path

import numpy as np
from _common import TRASHNET

#: The default grid: the top's learning rate and label smoothing (the strong recipe's
#: class weights, dropout, epochs and early stopping stay).
GRID = {"learning_rate": (1e-4, 3e-4, 1e-3), "label_smoothing": (0.1, 0.2)}


#: Recipe fields the cached features depend on; the others only change the top.
FEATURE_FIELDS = ("split_seed", "image_size", "backbone", "alpha", "preprocessing", "split",
                  "finetune_from", "pool_layers", "augment_views", "augment_sensor",
                  "augment_background")


def _feature_key(recipe, split_seed: int, merged: bool = False) -> str:
    d = {**recipe.to_dict(), "split_seed": split_seed, "merged": True}
    # "merged" only when set, so caches written before it existed keep their key.
    fields = FEATURE_FIELDS + (("merged",) if merged else ())
    return json.dumps({k: d[k] for k in fields}, sort_keys=True)


def _save_cache(path: str, recipe, split_seed: int, feats: dict, merged: bool) -> None:
    arrays = {f"{k}_{i}": a for k, f in feats.items()
              for i, a in enumerate(f if isinstance(f, tuple) else (f,))}
    # The old key first, the new one last: a write cut short leaves no key that vouches
    # for a partial file.
    Path(path + ".key.npy").unlink(missing_ok=True)
    # Written aside and renamed: a second search reading the same cache meanwhile sees
    # the old file or the new one, never half of one.
    part = f"{path}.{os.getpid()}.part"
    np.savez(part + ".npz", **arrays)
    os.replace(part + ".npz", path)
    np.save(part + ".npy", np.array(_feature_key(recipe, split_seed, merged)))
    os.replace(part + ".npy", path + ".key.npy")


def _load_cache(path: str, recipe, split_seed: int, merged: bool) -> dict | None:
    try:
        if str(np.load(path + ".key.npy")) != _feature_key(recipe, split_seed, merged):
            return None
        with np.load(path) as z:
            parts: dict[str, list] = {}
            for name in sorted(z.files, key=lambda n: int(n.rsplit("_", 1)[1])):
                parts.setdefault(name.rsplit("_", 1)[0], []).append(z[name])
    except FileNotFoundError:
        return None
    return {k: tuple(v) if len(v) > 1 else v[0] for k, v in parts.items()}


def _accuracy(proba: dict, y: dict, split: str) -> float | None:
    """Accuracy of ``proba[split]`` (None when the split was merged into training)."""
    return float(np.mean(proba[split].argmax(1) == y[split])) if split in proba else None


def main() -> None:
    import keras
    import tensorflow as tf

    from model.classifier import (
        _accuracy_report,
        build_network,
        cached_features,
        fit_cached,
        split_indices,
    )
    from model.data import load_dataset
    from model.recipes import for_backbone, get_recipe

    p = argparse.ArgumentParser()
    p.add_argument("--backbone", default=None)
    p.add_argument("--background", type=float, default=None)
    p.add_argument("--views", type=int, default=None)
    p.add_argument("--finetune-from", default=None,
                   help="cut the backbone here instead (a deeper or shallower fine-tuning)")
    p.add_argument("--pool-layers", nargs="+", default=None,
                   help="pooled mid-level layers, all before --finetune-from")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1],
                   help="initialisation seeds of the top, each point trained once per seed")
    p.add_argument("--split-seed", type=int, default=0,
                   help="the seed of the split and of the augmented views")
    p.add_argument("--lr", type=float, nargs="+", default=list(GRID["learning_rate"]))
    p.add_argument("--smoothing", type=float, nargs="+", default=list(GRID["label_smoothing"]))
    p.add_argument("--views-per-epoch", type=int, nargs="+", default=[None],
                   help="train each epoch on a fresh draw of this many of the cached views")
    p.add_argument("--patience", type=int, nargs="+", default=[None],
                   help="early-stopping patience, epochs")
    p.add_argument("--ema", type=float, nargs="+", default=[None],
                   help="weight-averaging momentum per step (ema_momentum)")
    p.add_argument("--epochs", type=int, nargs="+", default=[None])
    p.add_argument("--schedule", nargs="+", default=[None], help="lr_schedule values")
    p.add_argument("--mixup", type=float, nargs="+", default=[None], help="mixup values")
    p.add_argument("--dropout", type=float, nargs="+", default=[None],
                   help="dropout before the top's dense layer")
    p.add_argument("--weight-decay", type=float, nargs="+", default=[None],
                   help="AdamW's decoupled weight decay")
    p.add_argument("--merge-val", action="store_true",
                   help="train on the training and validation splits together, for --epochs "
                        "epochs (no validation, so no early stopping); the test split stays")
    p.add_argument("--json", default="search.json")
    p.add_argument("--cache", default=None,
                   help="an .npz of the features: read when it was made for the same frozen "
                        "part and views, else computed and written")
    args = p.parse_args()
    grid = {"learning_rate": args.lr, "label_smoothing": args.smoothing,
            "views_per_epoch": args.views_per_epoch,
            "early_stopping_patience": args.patience, "ema_momentum": args.ema,
            "epochs": args.epochs, "lr_schedule": args.schedule,
            "mixup": args.mixup, "dropout": args.dropout, "weight_decay": args.weight_decay}
    base = for_backbone(get_recipe("strong"), args.backbone).with_overrides(
        augment_background=args.background, augment_views=args.views,
        finetune_from=args.finetune_from,
        pool_layers=tuple(args.pool_layers) if args.pool_layers else None)
    data = load_dataset(TRASHNET, base.image_size)
    idx = split_indices(data, base, args.split_seed)
    if args.merge_val:
        idx = {"train": np.sort(np.concatenate([idx["train"], idx["val"]])), "test": idx["test"]}
    y = {k: data.labels[v] for k, v in idx.items()}
    tf.config.experimental.enable_op_determinism()  # as model.classifier.train does
    keras.utils.set_random_seed(args.split_seed)
    t = time.perf_counter()
    feats = _load_cache(args.cache, base, args.split_seed, args.merge_val) if args.cache else None
    if feats is None:
        feats = cached_features(build_network(base, len(data.classes)), base, data.images, idx,
                                args.split_seed)
        if args.cache:
            _save_cache(args.cache, base, args.split_seed, feats, args.merge_val)
    print(f"features: {time.perf_counter() - t:.0f} s", flush=True)
    rows = []
    for values in itertools.product(*grid.values()):
        # with_overrides ignores None: a None keeps the base's value (all views, its patience).
        recipe = base.with_overrides(**dict(zip(grid, values)))
        runs, probas = [], []
        for seed in args.seeds:
            keras.utils.set_random_seed(seed)
            t = time.perf_counter()
            fit, proba = fit_cached(build_network(recipe, len(data.classes)), recipe, feats, y,
                                    len(data.classes), seed=seed)
            probas.append(proba)
            test = _accuracy_report(proba["test"], y["test"], data.classes)
            runs.append({"seed": seed, "fit_s": time.perf_counter() - t,
                         "epochs": len(fit.history["loss"]),
                         "val": _accuracy(proba, y, "val"),
                         "test": test["accuracy"], "test_recall": test["recall"]})
        # The seeds' tops as one ensemble (mean probability): what averaging would buy.
        ens = {k: np.mean([p[k] for p in probas], axis=0) for k in probas[0]}
        ens_test = _accuracy_report(ens["test"], y["test"], data.classes)
        row = {**dict(zip(grid, values)), "runs": runs,
               "val_mean": None if args.merge_val else float(np.mean([r["val"] for r in runs])),
               "test_mean": float(np.mean([r["test"] for r in runs])),
               "test_sd": float(np.std([r["test"] for r in runs])),
               "ens_val": _accuracy(ens, y, "val"),
               "ens_test": ens_test["accuracy"], "ens_test_recall": ens_test["recall"]}
        rows.append(row)
        worst = min(runs[0]["test_recall"].items(), key=lambda kv: kv[1])
        print(json.dumps({k: row[k] for k in (*grid, "val_mean", "test_mean", "test_sd",
                                              "ens_val", "ens_test")})
              + f" worst(seed {runs[0]['seed']}) {worst[0]} {worst[1]:.2f} "
              f"fit {np.mean([r['fit_s'] for r in runs]):.0f} s", flush=True)
        # Written after every point: a search of hours should not lose what it measured.
        if not args.merge_val:  # nothing to rank merged runs by but the test split
            rows.sort(key=lambda r: -r["val_mean"])
        with open(args.json, "w") as f:
            json.dump({"base": base.to_dict(), "split_seed": args.split_seed, "grid": grid,
                       "seeds": args.seeds, "rows": rows}, f, indent=1)
    print("best by validation:", json.dumps({k: rows[0][k] for k in
                                             (*grid, "val_mean", "test_mean", "test_sd")}))


if __name__ == "__main__":
    main()
