"""Forward throughput of several models in one run, interleaved (issue 16's cost check).

    KERAS_HOME=../shared/keras .venv/bin/python bench/bench_backbone_speed.py A.keras B.keras \\
        [--rounds 3] [--images 512] [--audit-engine-only]

Each round measures every model once (``bench_engines.raw_rates``: the audit's engine and
one Keras ``tf.function`` on the same 512 TrashNet images), so a machine whose speed drifts
slows every model alike; the median over rounds is printed with each model's ratio to the
first one.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from _common import subset
from bench_engines import raw_rates


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("models", nargs="+")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--images", type=int, default=512)
    p.add_argument("--audit-engine-only", action="store_true",
                   help="time the audit's engine alone (more rounds in the same time)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        images = subset(Path(tmp) / "images", args.images)
        rates: dict[str, dict[str, list[float]]] = {m: {} for m in args.models}
        for _ in range(args.rounds):
            for model in args.models:
                for name, rate in raw_rates(model, images, args.images,
                                            args.audit_engine_only).items():
                    kind = "audit engine" if "audit's" in name and "litert" in name else \
                        "keras tf.function" if name.startswith("keras, one") else None
                    if kind:
                        rates[model].setdefault(kind, []).append(rate)
    first = args.models[0]
    for kind in ("audit engine",) + (() if args.audit_engine_only else ("keras tf.function",)):
        base = statistics.median(rates[first][kind])
        for model in args.models:
            r = statistics.median(rates[model][kind])
            rounds = ", ".join(f"{v:.0f}" for v in rates[model][kind])
            print(f"{kind:18s} {Path(model).name:20s} {r:6.0f} img/s  {r / base:.2f} x "
                  f"{Path(first).name}  (rounds: {rounds})")


if __name__ == "__main__":
    main()
