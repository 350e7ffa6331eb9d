"""Scale and re-audit cost: audits of N-row manifests locally, on Beam in process and on a
Dask cluster of 2 workers, and the wall time of a cached re-audit after 1 % new rows.

Every row is its own file with its own bytes: a TrashNet image downsized to 128 x 96 with
the row number written into its first pixels, saved as PNG (lossless, so no two rows share
a sha256; hard links would share one and the cache would count copies as hits). Each audit
runs the shipped tiny model with one corruption at one severity, no sim and no report, in
its own process, whose peak RSS is read from ``wait4``; a Dask worker's peak RSS is read
the same way (workers run without a nanny, as children of this script).

    KERAS_HOME=../shared/keras .venv/bin/python bench/bench_scale.py \\
        [--rows 10000 100000] [--grow 0.01] [--verify] [--cluster-rows 10000 100000]
        [--all-corruptions]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import socket
import subprocess
import sys
from multiprocessing import Pool
from pathlib import Path

from _common import ROOT, TRASHNET, tiny_audit

SITES = ("plant-a", "plant-b", "plant-c", "plant-d")
#: Item tables past this many rows are written as shards (as a production log's would be).
SHARD_ROWS = 25_000
_BASE: list = []


def _base_images() -> list:
    from PIL import Image

    from model.data import scan_folder

    _, files, _ = scan_folder(TRASHNET)
    out = []
    for rel, label in files:
        with Image.open(TRASHNET / rel) as im:
            out.append((label, Path(rel).stem, im.convert("RGB").resize((128, 96))))
    return out


def _init() -> None:
    _BASE.extend(_base_images())


def _write(job: tuple[int, str]) -> tuple[str, str]:
    import numpy as np
    from PIL import Image

    k, folder = job
    label, stem, im = _BASE[k % len(_BASE)]
    arr = np.array(im)
    arr[0, :8] = np.frombuffer(k.to_bytes(24, "little"), np.uint8).reshape(8, 3)
    rel = f"images/{label}/{k:07d}_{stem}.png"
    path = Path(folder) / rel
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        Image.fromarray(arr).save(tmp, format="PNG", compress_level=1)
        os.replace(tmp, path)
    return rel, label


def build(work: Path, n: int) -> Path:
    """A manifest of rows 0 .. n-1 (their files written once, reused by larger manifests)."""
    manifest = work / f"items-{n}.csv"
    if manifest.exists():
        return manifest
    with Pool(os.cpu_count(), initializer=_init) as pool:
        rows = pool.map(_write, [(k, str(work)) for k in range(n)], chunksize=256)
    with open(manifest, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["path", "label", "site"])
        writer.writerows((rel, label, SITES[k % len(SITES)]) for k, (rel, label) in
                         enumerate(rows))
    return manifest


#: Set by --all-corruptions: the default robustness grid instead of one pass.
ALL_CORRUPTIONS: list[bool] = [False]
#: Set by bench_cluster.py --max-calibration: [data] max_calibration (None: the default).
MAX_CALIBRATION: list[int | None] = [None]


def _config(work: Path) -> Path:
    config = work / "bench.toml"
    # The tiny model was trained on most of TrashNet: exact and near copies are flagged, not
    # excluded (every row is a stamped copy of a TrashNet photo), as this measures scale.
    robustness = "" if ALL_CORRUPTIONS[0] else \
        '[robustness]\ncorruptions = ["gaussian_noise"]\nseverities = [1]\n'
    cap = "" if MAX_CALIBRATION[0] is None else f"max_calibration = {MAX_CALIBRATION[0]}\n"
    config.write_text('[data]\nleakage = "flag"\nnear_leakage = "flag"\n' + cap + robustness +
                      '[fairness]\n'
                      f'groups = ["site"]\n[run]\ntable_shard_rows = {SHARD_ROWS}\n')
    return config


def audit(manifest: Path, out: Path, work: Path, *extra: str) -> dict:
    """One audit in a child process: wall time, peak RSS, results."""
    return tiny_audit(manifest, out, _config(work), *extra)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def on_dask(manifest: Path, out: Path, work: Path, n_workers: int = 2, *extra: str) -> dict:
    """The audit on a scheduler and ``n_workers`` worker processes on 127.0.0.1, and the
    workers' peak RSS."""
    from distributed import Client

    port = _free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def start(kind: str, *args: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", f"distributed.cli.dask_{kind}", *args,
                                 "--no-dashboard"], stdout=subprocess.DEVNULL,
                                stderr=(work / f"{kind}-{len(args)}.log").open("a"), env=env)

    scheduler = start("scheduler", "--host", "127.0.0.1", "--port", str(port))
    workers = [start("worker", f"tcp://127.0.0.1:{port}", "--no-nanny", "--nthreads", "1",
                     "--name", f"w{k}") for k in range(n_workers)]
    try:
        with Client(f"127.0.0.1:{port}", timeout=60) as client:
            client.wait_for_workers(n_workers, timeout=120)
        run = audit(manifest, out, work, "--runner", "beam", "--beam-option", "runner=dask",
                    "--beam-option", f"dask_client_address=127.0.0.1:{port}", *extra)
    finally:
        rss = []
        for w in workers:
            w.terminate()
            rss.append(os.wait4(w.pid, 0)[2].ru_maxrss / 1024)
        scheduler.terminate()
        scheduler.wait(30)
    run["worker_rss_mb"] = rss
    return run


def _rate(run: dict) -> float:
    return run["results"]["data"]["eval"]["n_items"] / run["wall_s"]


def _same(a: Path, b: Path) -> bool:
    """results.json equal but for timings, times and the cache path (so the item table's
    bytes too)."""
    def load(p: Path) -> dict:
        r = json.loads((p / "results.json").read_text())
        for key in ("timings", "created_at", "finished_at"):
            r.pop(key)
        r["config"]["run"].pop("cache")
        return r

    # items_table records every file's sha256 (the one file, or each shard).
    return load(a) == load(b)


def _same_checks(a: Path, b: Path) -> bool:
    """Every check and the item table's record (its sha256) equal: a cluster audit against
    the local one (their runner settings and timings differ)."""
    ra, rb = (json.loads((p / "results.json").read_text()) for p in (a, b))
    return ra["checks"] == rb["checks"] and ra["items_table"] == rb["items_table"]


def _show(name: str, run: dict) -> None:
    cache = run["results"]["timings"].get("cache")
    extra = f", workers' peak RSS {run['worker_rss_mb']}" if "worker_rss_mb" in run else ""
    print(f"{name}: {run['results']['data']['eval']['n_items']} eval items, wall "
          f"{run['wall_s']:.1f} s ({_rate(run):.0f} eval items/s), launcher peak RSS "
          f"{run['peak_rss_mb']:.0f} MB{extra}" + (f", cache {cache}" if cache else ""),
          flush=True)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--rows", type=int, nargs="*", default=[10000, 100000])
    p.add_argument("--grow", type=float, default=0.01)
    p.add_argument("--verify", action="store_true",
                   help="also audit each grown manifest without the cache and compare bytes")
    p.add_argument("--cluster-rows", type=int, nargs="*", default=[10000],
                   help="manifests audited on Beam in process and on the Dask cluster")
    p.add_argument("--all-corruptions", action="store_true",
                   help="the default robustness grid (every corruption and severity) instead "
                        "of one corruption at one severity")
    p.add_argument("--work", default="/tmp/bench_scale")
    args = p.parse_args()
    ALL_CORRUPTIONS[0] = args.all_corruptions
    tag = "-all" if args.all_corruptions else ""
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    summary = {}
    for n in args.rows:
        grown = int(round(n * (1 + args.grow)))
        first, more = build(work, n), build(work, grown)
        cache = work / f"cache-{n}{tag}"
        if cache.exists():
            import shutil

            shutil.rmtree(cache)
        full = audit(first, work / f"out-{n}{tag}", work, "--cache", str(cache))
        _show(f"local {n}, empty cache", full)
        again = audit(more, work / f"out-{n}{tag}-grown", work, "--cache", str(cache))
        _show(f"local {grown} (+{args.grow:.0%}), cached", again)
        summary[n] = {"first_s": full["wall_s"], "incremental_s": again["wall_s"],
                      "items_per_s": _rate(full),
                      "ratio": again["wall_s"] / full["wall_s"],
                      "rss_mb": full["peak_rss_mb"], "rss_incremental_mb": again["peak_rss_mb"]}
        if args.verify:
            plain = audit(more, work / f"out-{n}{tag}-plain", work, "--no-cache")
            _show(f"local {grown}, no cache", plain)
            summary[n]["identical"] = _same(work / f"out-{n}{tag}-grown",
                                            work / f"out-{n}{tag}-plain")
            summary[n]["plain_s"] = plain["wall_s"]
    for n in args.cluster_rows:
        manifest = build(work, n)
        local = work / f"out-{n}{tag}"
        for name, extra in (("beam in process", ("--runner", "beam")), ("dask", None)):
            out = work / f"out-{n}{tag}-{name.split()[0]}"
            run = on_dask(manifest, out, work) if extra is None else \
                audit(manifest, out, work, *extra)
            _show(f"{name} {n}", run)
            summary[f"{name} {n}"] = {"wall_s": run["wall_s"], "rss_mb": run["peak_rss_mb"],
                                      "items_per_s": _rate(run),
                                      **({"worker_rss_mb": run["worker_rss_mb"]}
                                         if "worker_rss_mb" in run else {})}
            if (local / "results.json").is_file():  # the local audit of the same manifest
                summary[f"{name} {n}"]["same_as_local"] = _same_checks(local, out)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
