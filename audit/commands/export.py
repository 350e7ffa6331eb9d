"""``audit export``: write the TFLite/LiteRT flatbuffer a robot runs, float32 or int8."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="the source model (.keras or .h5) with its sidecar")
    p.add_argument("--tflite", required=True, help="flatbuffer to write (.tflite)")
    p.add_argument("--int8", action="store_true",
                   help="full-integer quantisation (needs --calibration)")
    p.add_argument("--calibration", help="image folder (class sub-folders) for int8 ranges")
    p.add_argument("--max-images", type=int, default=200,
                   help="representative images used for int8 calibration (default 200)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--unsafe", action="store_true",
                   help="allow model files holding Python code (Lambda layers)")


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from audit.core.errors import ConfigError
    from audit.core.files import atomic_write_bytes, atomic_write_text, check_output_file
    from audit.core.provenance import sha256_file, utc_now
    from model.data import scan_folder
    from model.store import check_model_file, metadata_path

    out = Path(args.tflite)
    if out.suffix != ".tflite":
        raise ConfigError(f"--tflite must end in .tflite. Received `--tflite={out}`")
    if args.int8 and not args.calibration:
        raise ConfigError("--int8 needs --calibration DIR (images to calibrate the ranges)")
    if args.max_images < 1:
        raise ConfigError(f"--max-images must be >= 1. Received `--max-images={args.max_images}`")
    check_output_file(out, "--tflite")
    check_model_file(args.model)
    if args.calibration:
        scan_folder(args.calibration)
    from audit.core.progress import working
    from audit.core.tf_quiet import import_tensorflow

    with working("starting TensorFlow", args.quiet):
        import_tensorflow()
    from model.data import load_dataset
    from model.engines import export_tflite
    from model.store import load_classifier

    with working(f"loading {args.model}", args.quiet):
        clf = load_classifier(args.model, unsafe=args.unsafe)
    representative = None
    if args.int8:
        import numpy as np

        from model.data import stratified_split

        data = load_dataset(args.calibration, clf.image_size, classes=clf.classes)
        # A seeded, class-stratified sample: ranges calibrated on every material.
        share = min(1.0, args.max_images / len(data.paths))
        pick = stratified_split(data.labels, (share, 1 - share), 0)[0] if share < 1 else \
            np.arange(len(data.paths))
        representative = data.images[pick]
    what = (f"converting to an int8 TFLite flatbuffer, ranges calibrated on "
            f"{len(representative)} images" if representative is not None
            else "converting to a float32 TFLite flatbuffer")
    with working(what + " (a minute or two on 2 cores)", args.quiet):
        flat, has_logits = export_tflite(clf, representative)
    atomic_write_bytes(out, flat)
    meta = {k: v for k, v in clf.meta.items() if k not in ("model_file", "model_sha256")}
    meta.update({
        "format_version": 1, "classes": clf.classes, "image_size": clf.image_size,
        "preprocessing": clf.preprocessing, "model_file": out.name,
        "model_sha256": sha256_file(out), "format": "tflite",
        "tflite": {"input": "raw RGB pixels in [0, 255] (preprocessing inside)",
                   "output": "logits" if has_logits else "probabilities",
                   "quantization": "int8" if args.int8 else "float32",
                   "calibration_images": None if representative is None else len(representative),
                   "source_model": Path(clf.path).name, "source_sha256": clf.sha256,
                   "exported_at": utc_now()}})
    atomic_write_text(metadata_path(out), json.dumps(meta, indent=2))
    print(f"exported {clf.path} -> {out} ({len(flat) / 1e6:.1f} MB, "
          f"{meta['tflite']['quantization']}) with sidecar {metadata_path(out).name}")
    return 0
