"""Audits of production size: 2 000 vs 20 000 items listed in a manifest.

TrashNet's images are hard-linked under new names (about ten names each) and
listed in a CSV manifest with a ``site`` column; each audit runs the shipped
tiny model with one corruption at one severity, no sim and no report, in its
own process, whose peak RSS is read from ``wait4``. Also: the raw forward rate
of the same engine in the same run, the results.json sizes, and whether batch
sizes 16 and 64 give the same aggregates (and the same items.parquet bytes).

    KERAS_HOME=../shared/keras .venv/bin/python bench/bench_stream.py [--big 20000]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from pathlib import Path

from _common import ROOT, TRASHNET, tiny_audit

SITES = ("plant-a", "plant-b", "plant-c", "plant-d")


def build(work: Path, n: int) -> Path:
    """A manifest of ``n`` items, TrashNet files hard-linked under new names."""
    from model.data import scan_folder

    classes, files, _ = scan_folder(TRASHNET)
    images = work / "images"
    rows = []
    for k in range(n):
        rel, label = files[k % len(files)]
        name = f"{label}/copy{k // len(files):02d}_{Path(rel).name}"
        target = images / name
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            os.link(TRASHNET / rel, target)
        rows.append((f"images/{name}", label, SITES[k % len(SITES)]))
    manifest = work / f"items-{n}.csv"
    with open(manifest, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["path", "label", "site"])
        writer.writerows(rows)
    return manifest


def audit(manifest: Path, out: Path, work: Path, batch: int) -> dict:
    """One audit in a child process; its wall time, peak RSS and results."""
    config = work / f"c{batch}.toml"
    # The tiny model was trained on most of TrashNet: keep those items (flagged), as the
    # benchmark measures scale, not accuracy.
    config.write_text(f'batch_size = {batch}\n[data]\nleakage = "flag"\n[robustness]\n'
                      'corruptions = ["gaussian_noise"]\nseverities = [1]\n[fairness]\n'
                      'groups = ["site"]\n')
    run = tiny_audit(manifest, out, config)
    return {**run, "results_bytes": (out / "results.json").stat().st_size,
            "table_bytes": (out / "items.parquet").stat().st_size}


def raw_rates(manifest: Path, batch: int = 64, n_items: int = 4000) -> tuple[str, float, float]:
    """The engine the audit picks, its img/s on one in-memory batch, and the img/s of the
    least any audit must do per item: decode it, forward it clean and noise-corrupted."""
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from audit.core.tf_quiet import import_tensorflow

    import_tensorflow()
    from audit.core.accumulators import item_keys
    from audit.core.corruptions import corrupt
    from model.engines import choose_engine
    from model.items import decode_batch, read_manifest
    from model.store import load_classifier

    clf = load_classifier(ROOT / "audit/default/model/tiny.keras")
    x = np.random.default_rng(0).integers(0, 256, (batch, clf.image_size, clf.image_size, 3),
                                          dtype=np.uint8)
    engine = choose_engine(clf, "auto", x, batch)
    engine.forward(x)
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < 8.0:
        engine.forward(x)
        n += batch
    pure = n / (time.perf_counter() - t)
    data = read_manifest(manifest, classes=clf.classes)
    idx = np.arange(min(n_items, len(data.paths)))
    t = time.perf_counter()
    with ThreadPoolExecutor(4) as pool:
        for start in range(0, len(idx), batch):
            pos = idx[start:start + batch]
            pixels, _, _ = decode_batch(data, pos, clf.image_size, skip_bad=False, pool=pool)
            engine.forward(pixels)
            engine.forward(corrupt(pixels, "gaussian_noise", 1, 0,
                                   item_keys([data.paths[i] for i in pos])))
    with_decode = 2 * len(idx) / (time.perf_counter() - t)
    return engine.name, pure, with_decode


def _stream_rate(results: dict) -> float:
    """Forward passes per second of the evaluation stream (calibration is scored before)."""
    rob = results["config"]["robustness"]
    per_item = 1 + len(rob["corruptions"]) * len(rob["severities"])
    return results["data"]["eval"]["n_eval"] * per_item / results["timings"]["forward_s"]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--small", type=int, default=2000)
    p.add_argument("--big", type=int, default=20000)
    p.add_argument("--work", default="/tmp/bench_stream")
    args = p.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    small, big = build(work, args.small), build(work, args.big)
    engine, rate, rate_decoding = raw_rates(big)
    runs = {}
    for name, manifest, batch in (("small", small, 64), ("big", big, 64), ("big16", big, 16)):
        runs[name] = audit(manifest, work / f"out-{name}", work, batch)
        r = runs[name]
        t = r["results"]["timings"]
        print(f"{name}: {r['results']['data']['eval']['n_items']} items, wall {r['wall_s']:.1f} s,"
              f" peak RSS {r['peak_rss_mb']:.0f} MB, results.json {r['results_bytes'] / 1e3:.0f}"
              f" kB, items.parquet {r['table_bytes'] / 1e6:.1f} MB, stream "
              f"{_stream_rate(r['results']):.0f} forward/s, whole audit "
              f"{t['items_per_s']:.0f} forward/s", flush=True)
    s, b = runs["small"], runs["big"]
    tb = b["results"]["timings"]
    print(f"raw forward ({engine}, batch 64, pixels in memory): {rate:.0f} img/s; decode + "
          f"forward clean and corrupted: {rate_decoding:.0f} forward/s")
    print(f"peak RSS big / small: {b['peak_rss_mb'] / s['peak_rss_mb']:.2f} (target <= 1.3)")
    print(f"results.json big / small: {b['results_bytes'] / s['results_bytes']:.2f} "
          "(target <= 1.5)")
    stream = _stream_rate(b["results"])
    print(f"stream throughput / raw forward: {stream / rate:.2f}; / decode + forward: "
          f"{stream / rate_decoding:.2f}; whole audit (listing, hashing, calibration "
          f"included) / decode + forward: {tb['items_per_s'] / rate_decoding:.2f} "
          "(target >= 0.9)")
    same = json.dumps(b["results"]["checks"], sort_keys=True) == json.dumps(
        runs["big16"]["results"]["checks"], sort_keys=True)
    same_table = b["results"]["items_table"]["sha256"] == \
        runs["big16"]["results"]["items_table"]["sha256"]
    print(f"batch 16 vs 64: same aggregates {same}, same items.parquet bytes {same_table}")


if __name__ == "__main__":
    main()
