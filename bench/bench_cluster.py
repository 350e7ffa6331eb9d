"""The launcher's share of a cluster audit: its CPU time and peak RSS, and each Dask
worker's peak RSS, for 2-worker Dask audits of growing manifests (bench_scale.py's rows:
the tiny model, one corruption at one severity, site groups).

The launcher's CPU per 1 000 rows beyond start-up is the slope between the smallest and
the largest manifest; a worker's RSS growth per 1 000 rows the same for its peak.

    KERAS_HOME=../shared/keras .venv/bin/python bench/bench_cluster.py [--rows 1000 4000]
        [--all-corruptions] [--cached N] [--max-calibration N]

Each run also prints what results.json says of the launcher's stages (``timings.peak_rss_mb``
and ``timings.stage_cpu_s``: prepare, calibrate, stream, finish). ``--max-calibration N``
bounds the calibration split the same at every size (``[data] max_calibration``; the default
50 000 changes nothing below 167 000 rows), so the slope is the launcher's cost beyond it.

``--cached N``: instead, the re-audit cache on the cluster: a 2-worker Dask audit of N rows
with an empty cache, one of N + 1 % rows with it, and the same without it (their checks and
item table compared).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench_scale import ALL_CORRUPTIONS, MAX_CALIBRATION, _same_checks, build, on_dask


def cached(work: Path, n: int) -> None:
    import shutil

    cache = work / f"cache-cluster-{n}"
    shutil.rmtree(cache, ignore_errors=True)
    grown = int(round(n * 1.01))
    first = on_dask(build(work, n), work / f"out-{n}-cluster-cache", work, 2,
                    "--cache", str(cache))
    again = on_dask(build(work, grown), work / f"out-{grown}-cluster-cached", work, 2,
                    "--cache", str(cache))
    plain = on_dask(build(work, grown), work / f"out-{grown}-cluster-plain", work, 2,
                    "--no-cache")
    print(json.dumps({
        "rows": n, "first_s": round(first["wall_s"], 1), "cached_s": round(again["wall_s"], 1),
        "plain_s": round(plain["wall_s"], 1), "ratio": round(again["wall_s"] / first["wall_s"], 3),
        "cache": again["results"]["timings"]["cache"],
        "launcher_cpu_s": [round(r["cpu_s"], 1) for r in (first, again, plain)],
        "same_as_no_cache": _same_checks(work / f"out-{grown}-cluster-cached",
                                         work / f"out-{grown}-cluster-plain")}, indent=1))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--rows", type=int, nargs="*", default=[1000, 4000])
    p.add_argument("--all-corruptions", action="store_true")
    p.add_argument("--work", default="/tmp/bench_scale")
    p.add_argument("--cached", type=int, default=0)
    p.add_argument("--max-calibration", type=int, default=None,
                   help="[data] max_calibration: the same bounded split at every size")
    args = p.parse_args()
    ALL_CORRUPTIONS[0] = args.all_corruptions
    MAX_CALIBRATION[0] = args.max_calibration
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if args.cached:
        cached(work, args.cached)
        return
    runs = {}
    # A first audit, not counted: it converts the model to LiteRT (cached after), which
    # would otherwise be charged to the smallest manifest's launcher.
    on_dask(build(work, min(args.rows)), work / "out-warm-up-cluster", work)
    for n in args.rows:
        run = on_dask(build(work, n), work / f"out-{n}-cluster", work)
        timings = run["results"]["timings"]
        runs[n] = {"wall_s": round(run["wall_s"], 1), "launcher_cpu_s": round(run["cpu_s"], 2),
                   "launcher_rss_mb": round(run["peak_rss_mb"]),
                   "worker_rss_mb": [round(r) for r in run["worker_rss_mb"]],
                   "n_calibration": run["results"]["data"]["eval"]["n_calibration"],
                   "stage_peak_mb": timings.get("peak_rss_mb"),
                   "stage_cpu_s": timings.get("stage_cpu_s")}
        print(n, runs[n], flush=True)
    lo, hi = min(runs), max(runs)
    per = (hi - lo) / 1000
    summary = {"runs": runs,
               "launcher_cpu_s_per_1000_rows": round(
                   (runs[hi]["launcher_cpu_s"] - runs[lo]["launcher_cpu_s"]) / per, 3),
               "worker_rss_mb_per_1000_rows": [
                   round((b - a) / per, 1) for a, b in zip(runs[lo]["worker_rss_mb"],
                                                           runs[hi]["worker_rss_mb"])]}
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
