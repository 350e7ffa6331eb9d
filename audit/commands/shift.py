"""``audit shift``: the synthetic background-shift test set, for a domain-shift audit.

Each held-out image's object is cut out (border-colour mask, convex hull) and pasted on
a surface of :data:`model.backgrounds.SHIFT_FAMILIES` (never used in training) under
other light; images whose mask is not trusted are left out. The folder written has the
class layout, so ``audit run --model M --data OUT`` audits the shift.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="folder with one sub-folder per class")
    p.add_argument("--out", required=True, help="folder to write (replaced when it exists)")
    p.add_argument("--model", help="take only this model's held-out items (its test split, "
                   "else validation) when --data is its training folder, at its input size")
    p.add_argument("--size", type=int, default=224,
                   help="image side in pixels without --model (default 224)")
    p.add_argument("--seed", type=int, default=0, help="seed of the surfaces and light")
    p.add_argument("--quiet", action="store_true", help="no messages")


def held_out(meta: dict, fingerprint: str) -> tuple[list[str] | None, str]:
    """The model's held-out paths when its training data has ``fingerprint`` (test split,
    else validation), and where the items come from."""
    data = meta.get("data") or {}
    paths = (data.get("split") or {}).get("paths") or {}
    if data.get("fingerprint") != fingerprint:
        return None, "the whole data folder (not the model's training folder)"
    for part in ("test", "val"):
        if paths.get(part):
            return list(paths[part]), f"the model's held-out {part} split"
    return None, "the whole data folder (the model's sidecar lists no held-out split)"


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import numpy as np
    from PIL import Image

    from audit.core.accumulators import item_keys
    from audit.core.errors import ConfigError, DataError
    from audit.core.files import check_output_dir
    from audit.core.outdir import Staging, check_replaceable
    from audit.core.progress import say
    from model.backgrounds import SHIFT_FAMILIES, shifted_copy
    from model.data import load_dataset, scan_folder
    from model.recipes import check_image_size
    from model.store import check_model_file, read_metadata

    out = Path(args.out)
    if out.resolve() == Path(args.data).resolve():
        raise ConfigError(f"--out {out} is the --data folder", "write the shifted set elsewhere")
    data_dir = Path(args.data).resolve()
    if out.resolve() in data_dir.parents or data_dir in out.resolve().parents:
        raise ConfigError(f"--out {out} and --data {args.data} are inside one another",
                          "write the shifted set to a folder of its own")
    check_replaceable(out, what="shifted set")
    scan_folder(args.data)
    meta = read_metadata(check_model_file(args.model)) if args.model else {}
    if args.model and not meta:
        raise ConfigError(f"--model {args.model} has no metadata sidecar, so its held-out "
                          "split is unknown", "pass the model saved by `audit train`")
    size = int(meta.get("image_size") or check_image_size(args.size))
    check_output_dir(out.parent if str(out.parent) else Path("."), "--out")
    data = load_dataset(args.data, size, classes=meta.get("classes"))
    paths, source = held_out(meta, data.fingerprint) if meta else (None, "the whole data folder")
    index = np.arange(len(data.paths)) if paths is None else \
        np.array([data.paths.index(p) for p in paths if p in set(data.paths)], np.int64)
    if not len(index):
        raise DataError(f"no items of {args.data} to shift", "check --data and --model")
    say(f"shifting {len(index)} items of {source} onto unseen surfaces", args.quiet)
    written, kept_out = [], []
    with Staging(out, "shifted set") as stage:
        staging = stage.path
        for start in range(0, len(index), 64):
            part = index[start : start + 64]
            rels = [data.paths[i] for i in part]
            images, ok = shifted_copy(data.images[part], item_keys(rels), args.seed)
            for rel, img, good in zip(rels, images, ok):
                if not good:
                    kept_out.append(rel)
                    continue
                target = staging / Path(rel).with_suffix(".jpg")
                target.parent.mkdir(parents=True, exist_ok=True)
                Image.fromarray(np.round(img).astype(np.uint8)).save(target, quality=92)
                written.append(rel)
        if not written:
            raise DataError(f"no item of {args.data} has an object mask good enough to cut out",
                            "the shift needs objects on a plain background")
        (staging / "shift.json").write_text(json.dumps({
            "source": str(args.data), "items_from": source, "model": args.model,
            "image_size": size, "seed": args.seed, "families": list(SHIFT_FAMILIES),
            "light_change": 0.5, "written": len(written), "left_out": kept_out,
            "left_out_reason": "object mask under 2 % or over 90 % of the image"}, indent=1))
        stage.publish()
    say(f"wrote {len(written)} shifted images to {out} ({len(kept_out)} left out: mask not "
        "trusted); audit them with `audit run --model M --data " + str(out) + "`", args.quiet)
    return 0
