"""One model as .keras, .tflite and .onnx: forward rates of Keras, LiteRT and ONNX Runtime,
interleaved, and an audit of each artifact on the same items (identical per-class numbers?);
then the time ``--mlflow`` adds to an audit.

    KERAS_HOME=../shared/keras .venv/bin/python bench/bench_onnx.py MODEL.keras \
        [--rounds 3] [--images 256] [--audit] [--mlflow-rounds 3]

The artifacts are written by ``audit export`` (the path users take) into a temporary
folder. Rates: the audit's engine of each (raw pixels in, logits and features out), on
the same TrashNet images, round-robin ``--rounds`` times; the median is printed. With
``--audit``: ``audit run`` of each artifact on ../shared/data/trashnet at one severity
per corruption (the clean per-class numbers are what must agree). ``--mlflow-rounds``:
the embedded default audit with and without ``--mlflow sqlite:///...``, interleaved.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import TRASHNET, subset


def export(model: str, tmp: Path) -> dict[str, Path]:
    from audit.cli import main

    paths = {"keras": Path(model), "tflite": tmp / "m.tflite", "onnx": tmp / "m.onnx"}
    for kind in ("tflite", "onnx"):
        t = time.perf_counter()
        extra = ["--calibration", str(TRASHNET), "--max-images", "120"] if kind == "onnx" else []
        assert main(["export", model, f"--{kind}", str(paths[kind]), "--quiet", *extra]) == 0
        print(f"export to {kind}: {time.perf_counter() - t:.1f} s, "
              f"{paths[kind].stat().st_size / 1e6:.1f} MB")
    return paths


def rates(paths: dict[str, Path], images_dir: Path, n: int, rounds: int) -> None:
    import numpy as np

    from model.data import load_dataset
    from model.engines import build_engine
    from model.predict import run_batches
    from model.store import load_classifier

    clfs = {k: load_classifier(p) for k, p in paths.items()}
    images = load_dataset(images_dir, clfs["keras"].image_size,
                          classes=clfs["keras"].classes).images[:n]
    engines = {"keras": build_engine(clfs["keras"], "keras"),
               "litert (.tflite)": build_engine(clfs["tflite"], "litert"),
               "onnxruntime (.onnx)": build_engine(clfs["onnx"], "onnxruntime")}
    outputs = {}
    for name, e in engines.items():
        outputs[name] = run_batches(e.forward, images[:32], 32)  # trace / allocate
    ref = outputs["keras"]
    for name, out in outputs.items():
        print(f"{name}: largest |logit - keras| on 32 images {np.max(np.abs(out - ref)):.2g}, "
              f"same class {int(np.sum(out.argmax(1) == ref.argmax(1)))}/32")
    seen: dict[str, list[float]] = {k: [] for k in engines}
    for _ in range(rounds):
        for name, e in engines.items():
            t = time.perf_counter()
            run_batches(e.forward, images, 32)
            seen[name].append(len(images) / (time.perf_counter() - t))
    for name, r in seen.items():
        print(f"forward rate, {name}: {statistics.median(r):.1f} img/s "
              f"(rounds: {', '.join(f'{v:.1f}' for v in r)}; {len(images)} images at "
              f"{clfs['keras'].image_size} px, the audit's engine)")


def audits(paths: dict[str, Path], tmp: Path) -> None:
    cfg = tmp / "audit.toml"
    cfg.write_text("[robustness]\nseverities = [3]\n")
    results = {}
    for kind, path in paths.items():
        out = tmp / f"audit-{kind}"
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "audit", "run", "--config", str(cfg), "--model",
                        str(path), "--data", str(TRASHNET), "--out", str(out), "--quiet",
                        "--no-sim", "--no-report"], check=True, stdout=subprocess.DEVNULL)
        results[kind] = json.loads((out / "results.json").read_text())
        r = results[kind]
        print(f"audit of .{kind}: {time.perf_counter() - t:.0f} s, engine "
              f"{r['model']['engine']['name']}, {r['data']['eval']['n_eval']} items, accuracy "
              f"{r['checks']['performance']['accuracy']:.4f}, forward "
              f"{r['timings'].get('forward_s', float('nan')):.0f} s")
    base = results["keras"]["checks"]["per_class"]
    for kind in ("tflite", "onnx"):
        same = results[kind]["checks"]["per_class"] == base
        print(f".{kind} per-class numbers identical to .keras: {same}")
        if not same:
            for c in base:
                print(f"  {c}: keras {base[c]['recall']} {kind} "
                      f"{results[kind]['checks']['per_class'][c]['recall']}")


def mlflow_cost(rounds: int, tmp: Path) -> None:
    store = f"sqlite:///{tmp / 'mlflow.db'}"
    times: dict[str, list[float]] = {"without": [], "with --mlflow": []}
    for k in range(rounds):
        for name, extra in (("without", []), ("with --mlflow", ["--mlflow", store])):
            out = tmp / f"d{k}-{len(extra)}"
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "audit", "run", "--out", str(out), "--quiet",
                            *extra], check=True, stdout=subprocess.DEVNULL, cwd=tmp)
            times[name].append(time.perf_counter() - t)
    a, b = (statistics.median(v) for v in times.values())
    print(f"embedded default audit, median of {rounds}: {a:.1f} s without, {b:.1f} s with "
          f"--mlflow (local SQLite store): +{b - a:.1f} s "
          f"(rounds: {times})")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--images", type=int, default=256)
    ap.add_argument("--audit", action="store_true")
    ap.add_argument("--mlflow-rounds", type=int, default=0)
    args = ap.parse_args()
    from audit.core.tf_quiet import import_tensorflow

    import_tensorflow()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        paths = export(args.model, tmp)
        rates(paths, subset(tmp / "imgs", args.images + 8), args.images, args.rounds)
        if args.audit:
            audits(paths, tmp)
        if args.mlflow_rounds:
            mlflow_cost(args.mlflow_rounds, tmp)


if __name__ == "__main__":
    main()
