"""Paper recipe: cached-feature training vs plain model.fit (same model, seed, split).

With --strong, also trains the strong recipe and prints held-out accuracy and
per-class recall.
"""

from __future__ import annotations

import argparse
import json
import time

from _common import TRASHNET


def _line(name: str, result, seconds: float) -> dict:
    m = result.metrics
    row = {"mode": name, "seconds": round(seconds, 1),
           "train_acc": round(m["train"]["accuracy"], 4), "val_acc": round(m["val"]["accuracy"], 4),
           "gap": round(m["train_val_gap"], 4),
           "last_epoch_train_acc": round(result.history[-1]["accuracy"], 4),
           "last_epoch_val_acc": round(result.history[-1]["val_accuracy"], 4)}
    print(json.dumps(row))
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--strong", action="store_true")
    ap.add_argument("--skip-plain", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from model.classifier import train
    from model.data import load_dataset
    from model.recipes import get_recipe

    paper = get_recipe("paper")
    data = load_dataset(TRASHNET, paper.image_size)
    t = time.perf_counter()
    cached = train(data, paper, seed=args.seed, cached=True)
    cached_row = _line("cached", cached, time.perf_counter() - t)
    if not args.skip_plain:
        t = time.perf_counter()
        plain = train(data, paper, seed=args.seed, cached=False)
        plain_row = _line("plain model.fit", plain, time.perf_counter() - t)
        diff = 100 * (cached_row["val_acc"] - plain_row["val_acc"])
        print(f"speed-up {plain_row['seconds'] / cached_row['seconds']:.1f}x, "
              f"val accuracy difference {diff:+.2f} pp")
    if args.strong:
        strong = get_recipe("strong")
        data = load_dataset(TRASHNET, strong.image_size)
        t = time.perf_counter()
        res = train(data, strong, seed=args.seed)
        secs = time.perf_counter() - t
        m = res.metrics
        print(json.dumps({"mode": "strong", "seconds": round(secs, 1),
                          "epochs_run": len(res.history),
                          "val_acc": round(m["val"]["accuracy"], 4),
                          "test_acc": round(m["test"]["accuracy"], 4),
                          "test_recall": {k: round(v, 3) for k, v in m["test"]["recall"].items()}}))


if __name__ == "__main__":
    main()
