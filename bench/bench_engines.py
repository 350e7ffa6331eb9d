"""Forward engines side by side: raw img/s of keras and litert, and a full audit with each.

    KERAS_HOME=../shared/keras .venv/bin/python bench/bench_engines.py MODEL [MODEL ...]

For each model: raw throughput of each engine on the same 512 TrashNet images
(batch 32; a ``.tflite`` from ``audit export``, float32 or int8, runs on LiteRT
only). With ``--audit``, a full default audit (6 corruptions x 5 severities, no
sim, no report) of ../shared/data/trashnet with ``[run] engine = "keras"`` and
with ``"auto"``: wall time and whether the per-class numbers agree. Run it on a
quiet machine: the engines share the 2 cores.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from _common import TRASHNET, subset


def raw_rates(model_path: str, images_dir: Path, n: int = 512,
              audit_engine_only: bool = False) -> dict[str, float]:
    """img/s of each way to run the model on the same ``n`` images, batch 32 (or of the
    audit's LiteRT engine alone)."""
    from model.data import load_dataset
    from model.engines import choose_engine, interpreter_forward, keras_forward, micro_batch_for
    from model.predict import compiled_logits, run_batches
    from model.store import load_classifier

    clf = load_classifier(model_path)
    images = load_dataset(images_dir, clf.image_size, classes=clf.classes).images[:n]
    lite = choose_engine(clf, "litert", images[:64], 32)
    kind = lite.record.get("quantization") or "float32"
    path = Path(lite.record.get("flatbuffer") and _cached(lite.record["flatbuffer"]) or
                clf.path)
    engines = [
        (f"litert {kind}, one interpreter, XNNPACK 2 threads", interpreter_forward(path, 2, 32)),
        (f"litert {kind}, the audit's engine (a single-threaded interpreter per core, "
         f"{micro_batch_for(clf.image_size)} image(s) per call)", lite.forward)]
    if audit_engine_only:
        engines = engines[1:]
    elif clf.model is not None:  # a .tflite artifact has no Keras engine to compare with
        compiled = compiled_logits(clf.model, clf.preprocessing)[0]
        engines[:0] = [("keras, one tf.function", compiled),
                       ("keras, the audit's engine (two half-batch threads)",
                        keras_forward(compiled))]
    rates = {}
    for name, forward in engines:
        run_batches(forward, images[:64], 32)  # trace / allocate
        t = time.perf_counter()
        run_batches(forward, images, 32)
        rates[name] = len(images) / (time.perf_counter() - t)
    return rates


def _cached(name: str) -> Path:
    from model.engines import cache_dir

    return cache_dir() / name


def audit_times(model_path: str) -> dict:
    from audit.config import Config, apply_overrides
    from audit.pipeline.run import run_audit

    out = {}
    for engine in ("keras", "auto"):
        config = apply_overrides(Config(), model_path=model_path,
                                 data=str(TRASHNET))
        config = config.replace(run__engine=engine, sim__enabled=False,
                                report__enabled=False)
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            res = run_audit(config, Path(tmp), quiet=True)
            out[engine] = {"wall_s": time.perf_counter() - t, "timings": res["timings"],
                           "per_class": res["checks"]["per_class"],
                           "engine": res["model"]["engine"],
                           "n_eval": res["data"]["eval"]["n_eval"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="+")
    ap.add_argument("--audit", action="store_true", help="also a full audit with each engine")
    args = ap.parse_args()
    from audit.core.tf_quiet import import_tensorflow

    import_tensorflow()
    with tempfile.TemporaryDirectory() as tmp:
        images_dir = subset(Path(tmp) / "imgs", 520)
        for m in args.models:
            rates = raw_rates(m, images_dir)
            for k, v in rates.items():
                print(f"{Path(m).name}: {k}: {v:.1f} img/s")
    if args.audit:
        for m in [m for m in args.models if not m.endswith(".tflite")]:
            a = audit_times(m)
            k, lite = a["keras"], a["auto"]
            same = all(abs(k["per_class"][c]["recall"] - lite["per_class"][c]["recall"]) < 1e-9
                       for c in k["per_class"] if k["per_class"][c]["recall"] is not None)
            print(f"{Path(m).name}: full audit of {k['n_eval']} items: keras {k['wall_s']:.1f} s "
                  f"(forward {k['timings']['forward_s']:.1f} s), auto {lite['wall_s']:.1f} s "
                  f"(forward {lite['timings']['forward_s']:.1f} s, engine set-up "
                  f"{lite['timings']['engine_s']:.1f} s, engine {lite['engine']['name']}); "
                  f"speed-up {k['wall_s'] / lite['wall_s']:.2f}x; per-class recall identical: "
                  f"{same}")


if __name__ == "__main__":
    main()
