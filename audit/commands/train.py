"""``audit train``: train a classifier with a named recipe and save it with metadata."""

from __future__ import annotations

import argparse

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
    from audit.core.errors import ConfigError
    from model.recipes import for_backbone, get_recipe
    from model.training import train_and_save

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
