"""Trained models side by side (issue 16): held-out accuracy and per-class recall, the
synthetic background-shift accuracy, the mean corruption accuracy, training time and
forward throughput, each model measured the same way in one run.

    KERAS_HOME=../shared/keras .venv/bin/python bench/bench_backbones.py M1.keras M2.keras ...

Every model must have been trained by ``audit train --data ../shared/data/trashnet`` (its
sidecar names its held-out split). For each: ``audit run`` on the training folder (its
held-out test split; 6 corruptions x 5 severities), ``audit shift`` of that split and
``audit run`` on the shifted folder, and the raw img/s of the audit's engine and of one
Keras ``tf.function`` on 512 TrashNet images. Writes ``--json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from _common import TRASHNET, subset
from bench_engines import raw_rates


def _audit(model: str, data: Path, out: Path, *extra: str) -> dict:
    from audit.cli import main

    code = main(["run", "--model", model, "--data", str(data), "--out", str(out), "--quiet",
                 "--no-sim", "--no-report", *extra])
    if code != 0:
        raise SystemExit(f"audit of {model} on {data} failed ({code})")
    return json.loads((out / "results.json").read_text())


def _recall(results: dict) -> dict[str, float]:
    return {c: r["recall"] for c, r in results["checks"]["per_class"].items()}


def measure(model: str, tmp: Path, images: Path) -> dict:
    from audit.cli import main

    meta = json.loads(Path(model + ".json").read_text())
    recipe = meta["recipe"]
    name = Path(model).stem
    held = _audit(model, TRASHNET, tmp / f"{name}-held")
    shifted = tmp / f"{name}-shift"
    assert main(["shift", "--data", str(TRASHNET), "--model", model, "--out", str(shifted),
                 "--quiet"]) == 0
    # The shifted copy against the held-out audit: the drift checks should see the shift.
    shift = _audit(model, shifted, tmp / f"{name}-shift-audit", "--reference",
                   str(tmp / f"{name}-held"))
    drift = shift["checks"]["drift"]
    rates = raw_rates(model, images)
    return {
        "model": model, "backbone": recipe.get("backbone", "mobilenet_v2"),
        "background": recipe.get("augment_background", 0.0),
        "train_wall_s": meta.get("wall_time_s"),
        "held_out": {"n": held["checks"]["performance"]["n_items"],
                     "accuracy": held["checks"]["performance"]["accuracy"],
                     "recall": _recall(held)},
        "mean_corruption_accuracy": held["checks"]["robustness"]["mean_corruption_accuracy"],
        "shift": {"n": shift["checks"]["performance"]["n_items"],
                  "accuracy": shift["checks"]["performance"]["accuracy"],
                  "recall": _recall(shift)},
        "shift_drift": {"mmd_p": drift["embedding"]["p_value"],
                        "domain_auroc": drift["domain_auroc"],
                        "properties": {k: v for k, v in drift["properties"].items()},
                        "unfamiliar_share": drift["unfamiliar"].get("share"),
                        "unfamiliar_expected": drift["unfamiliar"].get("expected")},
        "saliency_background_share": (held["checks"].get("saliency") or {}).get(
            "background_share"),
        "audit_s": held["timings"]["total_s"],
        "img_per_s": {"audit_engine": max(v for k, v in rates.items() if "audit's" in k),
                      "keras_tf_function": rates.get("keras, one tf.function")},
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("models", nargs="+")
    p.add_argument("--json", default="bench_backbones.json")
    p.add_argument("--keep", help="keep the audits in this folder (default: a temporary one)")
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        tmp = Path(args.keep or scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        images = subset(Path(scratch) / "images", 512)
        for model in args.models:
            rows.append(measure(model, tmp, images))
            print(json.dumps(rows[-1]), flush=True)
    Path(args.json).write_text(json.dumps(rows, indent=1))
    print("\n| model | backbone | bg | held-out acc | worst recall | shift acc | shift worst "
          "| mean corr. acc | train s | img/s audit engine | img/s keras |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        worst = min(r["held_out"]["recall"].items(), key=lambda kv: kv[1])
        sworst = min(r["shift"]["recall"].items(), key=lambda kv: kv[1])
        print(f"| {Path(r['model']).name} | {r['backbone']} | {r['background']} | "
              f"{r['held_out']['accuracy']:.3f} (n={r['held_out']['n']}) | "
              f"{worst[0]} {worst[1]:.2f} | {r['shift']['accuracy']:.3f} (n={r['shift']['n']}) "
              f"| {sworst[0]} {sworst[1]:.2f} | {r['mean_corruption_accuracy']:.3f} | "
              f"{r['train_wall_s'] or 0:.0f} | {r['img_per_s']['audit_engine']:.0f} | "
              f"{r['img_per_s']['keras_tf_function'] or 0:.0f} |")


if __name__ == "__main__":
    main()
