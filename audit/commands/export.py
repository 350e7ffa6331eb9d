"""``audit export``: write the artifact a robot runs: a TFLite/LiteRT flatbuffer (float32
or int8) or an ONNX graph (checked against Keras before it is written)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="the source model (.keras or .h5) with its sidecar")
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("--tflite", help="flatbuffer to write (.tflite)")
    target.add_argument("--onnx", help="ONNX graph to write (.onnx; raw pixels in, logits out)")
    p.add_argument("--int8", action="store_true",
                   help="full-integer quantisation (needs --calibration)")
    p.add_argument("--calibration", help="image folder (class sub-folders): int8 ranges, or "
                   "the items an ONNX graph is checked against Keras on (default: the "
                   "model's training folder)")
    p.add_argument("--max-images", type=int, default=200,
                   help="images used for int8 calibration or the ONNX check (default 200)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--unsafe", action="store_true",
                   help="allow model files holding Python code (Lambda layers)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from audit.core.errors import ConfigError
    from audit.core.files import check_output_file
    from model.data import scan_folder
    from model.store import check_model_file

    flag, suffix = ("--onnx", ".onnx") if args.onnx else ("--tflite", ".tflite")
    out = Path(args.onnx or args.tflite)
    if out.suffix != suffix:
        raise ConfigError(f"{flag} must end in {suffix}. Received `{flag}={out}`")
    if args.int8 and (args.onnx or not args.calibration):
        raise ConfigError("--int8 needs --tflite and --calibration DIR (images to calibrate "
                          "the ranges)")
    if args.max_images < 1:
        raise ConfigError(f"--max-images must be >= 1. Received `--max-images={args.max_images}`")
    check_output_file(out, flag)
    check_model_file(args.model)
    if args.onnx:  # before TensorFlow: the folder the graph is checked on must be here
        args.calibration = _onnx_check_folder(args)
    if args.calibration:
        scan_folder(args.calibration)
    from audit.core.progress import working
    from audit.core.tf_quiet import import_tensorflow

    with working("starting TensorFlow", args.quiet):
        import_tensorflow()
    from model.store import load_classifier

    with working(f"loading {args.model}", args.quiet):
        clf = load_classifier(args.model, unsafe=args.unsafe)
    if clf.model is None:
        raise ConfigError(f"{clf.path} is an exported artifact already",
                          "export from the .keras (or .h5) source model")
    return (_export_onnx if args.onnx else _export_tflite)(args, clf, out)


def _onnx_check_folder(args: argparse.Namespace) -> str:
    """``--calibration``, else the training folder the model's sidecar names, when it is
    here; refused without TensorFlow otherwise."""
    from pathlib import Path

    from audit.core.errors import ConfigError
    from model.store import read_metadata

    if args.calibration:
        return args.calibration
    folder = ((read_metadata(Path(args.model)) or {}).get("data") or {}).get("root")
    if not folder or not Path(folder).is_dir():
        raise ConfigError(f"{args.model}: the ONNX graph is checked against Keras on images, "
                          f"and the model's training folder ({folder or 'not recorded'}) is "
                          "not here",
                          "pass --calibration DIR (class sub-folders of the model's classes)")
    return folder


def _sample(clf, folder, max_images: int):
    """A seeded, class-stratified sample of ``folder``'s images at the model's size."""
    import numpy as np

    from model.data import load_dataset, stratified_split

    data = load_dataset(folder, clf.image_size, classes=clf.classes)
    share = min(1.0, max_images / len(data.paths))
    pick = stratified_split(data.labels, (share, 1 - share), 0)[0] if share < 1 else \
        np.arange(len(data.paths))
    return data.images[pick]


def _write_sidecar(clf, out, fmt: str, table: dict) -> dict:
    import json

    from audit.core.files import atomic_write_text
    from audit.core.provenance import sha256_file
    from model.store import metadata_path

    meta = {k: v for k, v in clf.meta.items() if k not in ("model_file", "model_sha256")}
    meta.update({"format_version": 1, "classes": clf.classes, "image_size": clf.image_size,
                 "preprocessing": table.pop("preprocessing", clf.preprocessing),
                 "model_file": out.name, "model_sha256": sha256_file(out), "format": fmt,
                 fmt: table})
    atomic_write_text(metadata_path(out), json.dumps(meta, indent=2))
    return meta


def _export_tflite(args: argparse.Namespace, clf, out) -> int:
    from pathlib import Path

    from audit.core.files import atomic_write_bytes
    from audit.core.progress import working
    from audit.core.provenance import utc_now
    from model.engines import export_tflite
    from model.store import metadata_path

    # A seeded, class-stratified sample: ranges calibrated on every material.
    representative = _sample(clf, args.calibration, args.max_images) if args.int8 else None
    what = (f"converting to an int8 TFLite flatbuffer, ranges calibrated on "
            f"{len(representative)} images" if representative is not None
            else "converting to a float32 TFLite flatbuffer")
    with working(what + " (a minute or two on 2 cores)", args.quiet):
        flat, has_logits = export_tflite(clf, representative)
    atomic_write_bytes(out, flat)
    meta = _write_sidecar(clf, out, "tflite", {
        "input": "raw RGB pixels in [0, 255] (preprocessing inside)",
        "output": "logits" if has_logits else "probabilities",
        "quantization": "int8" if args.int8 else "float32",
        "calibration_images": None if representative is None else len(representative),
        "source_model": Path(clf.path).name, "source_sha256": clf.sha256,
        "exported_at": utc_now()})
    print(f"exported {clf.path} -> {out} ({len(flat) / 1e6:.1f} MB, "
          f"{meta['tflite']['quantization']}) with sidecar {metadata_path(out).name}")
    return 0


def _export_onnx(args: argparse.Namespace, clf, out) -> int:
    """Convert with tf2onnx, check the graph against Keras on calibration items (the same
    arg-max on every item, logits within the engine tolerance), and only then write it
    and its sidecar: a graph that disagrees is a ModelError and nothing is written."""
    from pathlib import Path

    from audit.core.errors import ModelError
    from audit.core.files import atomic_write_bytes
    from audit.core.progress import working
    from audit.core.provenance import utc_now
    from model.engines import DEFAULT_TOLERANCE, check_agreement
    from model.onnx_graph import export_onnx, exported_graph, session_forward
    from model.predict import compiled_logits, run_batches
    from model.store import metadata_path

    images = _sample(clf, args.calibration, args.max_images)
    with working("converting to ONNX with tf2onnx (a minute on 2 cores)", args.quiet):
        data, has_logits = export_onnx(clf)
    graph = exported_graph(data, has_logits, len(clf.classes), clf.image_size)
    tolerance = DEFAULT_TOLERANCE
    with working(f"checking the graph against Keras on {len(images)} images", args.quiet):
        candidate = run_batches(session_forward(graph, 8), images, 32)
        reference = run_batches(compiled_logits(clf.model, clf.preprocessing)[0], images, 32)
        agreement = check_agreement(reference, candidate, tolerance)
    if not agreement["agrees"]:
        raise ModelError(
            f"{out}: not written, the ONNX graph disagrees with Keras on {args.calibration} "
            f"({agreement['argmax_equal']} of {agreement['n']} same class, largest logit "
            f"difference {agreement['max_abs_diff']:.2g} > {tolerance:g})",
            "export to .tflite instead, or report the converter's failure")
    import tf2onnx

    atomic_write_bytes(out, data)
    _write_sidecar(clf, out, "onnx", {
        "preprocessing": "raw", "layout": "NHWC", "mean": [0.0, 0.0, 0.0],
        "std": [1.0, 1.0, 1.0], "output": graph.spec.output, "features": "auto",
        "input": "raw RGB pixels in [0, 255] (preprocessing inside)",
        "source_model": Path(clf.path).name, "source_sha256": clf.sha256,
        "converter": f"tf2onnx {tf2onnx.__version__}", "opset": 17,
        "agreement": agreement, "exported_at": utc_now()})
    print(f"exported {clf.path} -> {out} ({len(data) / 1e6:.1f} MB, ONNX, agrees with Keras "
          f"on {agreement['n']} images, largest logit difference "
          f"{agreement['max_abs_diff']:.1g}) with sidecar {metadata_path(out).name}")
    return 0
