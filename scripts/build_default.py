"""Build the embedded default audit (run by hand; its output is committed).

Picks ``--per-class`` TrashNet images per class (seeded), stores them small
under ``audit/default/images``, trains the ``tiny`` recipe on the *other*
TrashNet images and saves it as ``audit/default/model/tiny.keras``. The
embedded images are therefore never seen in training.

    KERAS_HOME=../shared/keras python scripts/build_default.py --trashnet ../shared/data/trashnet
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "audit" / "default"


def main() -> None:
    from PIL import Image, ImageOps

    from model.data import scan_folder
    from model.recipes import get_recipe
    from model.training import train_and_save

    ap = argparse.ArgumentParser()
    ap.add_argument("--trashnet", required=True)
    ap.add_argument("--per-class", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--side", type=int, default=128, help="stored image side, pixels")
    args = ap.parse_args()
    src = Path(args.trashnet)
    classes, files, _ = scan_folder(src)
    rng = np.random.default_rng(args.seed)
    images_dir = DEFAULT / "images"
    shutil.rmtree(images_dir, ignore_errors=True)
    with tempfile.TemporaryDirectory() as tmp:
        train_dir = Path(tmp) / "train"
        for c in classes:
            names = sorted(rel for rel, cls in files if cls == c)
            chosen = set(rng.choice(names, size=args.per_class, replace=False).tolist())
            (images_dir / c).mkdir(parents=True)
            (train_dir / c).mkdir(parents=True)
            for rel in names:
                if rel in chosen:
                    with Image.open(src / rel) as im:
                        im = ImageOps.exif_transpose(im).convert("RGB")
                        im.thumbnail((args.side, args.side), Image.LANCZOS)
                        im.save(images_dir / rel, quality=85)
                else:
                    os.symlink((src / rel).resolve(), train_dir / rel)
        model_dir = DEFAULT / "model"
        model_dir.mkdir(parents=True, exist_ok=True)
        meta = train_and_save(train_dir, get_recipe("tiny"), model_dir / "tiny.keras",
                              seed=args.seed, quiet=False, follow_symlinks=True)
    side = Path(str(model_dir / "tiny.keras") + ".json")
    # The training folder was temporary; keep the provenance, not the temp path.
    import json

    m = json.loads(side.read_text())
    m["data"]["root"] = "TrashNet (developers' part) minus the embedded images"
    side.write_text(json.dumps(m, indent=2))
    print("test accuracy", meta["metrics"]["test"]["accuracy"])


if __name__ == "__main__":
    main()
