"""The same audit with two checkouts of the tool, interleaved: what a change costs.

    git archive OLD | tar -x -C /tmp/before
    python bench/bench_versions.py /tmp/before . --runs 2 -- \\
        --data ../shared/data/trashnet --ood /tmp/ood --no-sim --no-report

Each run is ``python -m audit run ARGS --out TMP --quiet`` with the checkout as the working
directory (so its own packages are imported), alternating old and new so that the
machine's load falls on both alike. Prints each run's wall time and the audit's own
step timings, then the medians.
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


def one(checkout: Path, args: list[str]) -> tuple[float, dict]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "audit", "run", *args, "--out", str(out),
                               "--quiet"], cwd=checkout, capture_output=True, text=True)
        wall = time.perf_counter() - t
        if proc.returncode not in (0, 1):
            raise SystemExit(f"{checkout}: audit failed: {proc.stderr[-1500:]}")
        return wall, json.loads((out / "results.json").read_text()).get("timings") or {}


def main() -> None:
    ap = argparse.ArgumentParser(usage="%(prog)s BEFORE AFTER [--runs N] -- AUDIT ARGS")
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--runs", type=int, default=2)
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    a = ap.parse_args(argv[:cut])
    args = argv[cut + 1:]
    walls: dict[str, list[float]] = {"before": [], "after": []}
    for k in range(a.runs):
        for name, checkout in (("before", a.before), ("after", a.after)):
            wall, timings = one(checkout.resolve(), args)
            walls[name].append(wall)
            steps = ", ".join(f"{s} {v:.1f}" for s, v in timings.items()
                              if isinstance(v, (int, float)) and v >= 0.5)
            print(f"run {k + 1} {name:6s} {wall:7.1f} s  ({steps})", flush=True)
    b, c = statistics.median(walls["before"]), statistics.median(walls["after"])
    print(f"median: before {b:.1f} s, after {c:.1f} s ({100 * (c - b) / b:+.1f} %)")


if __name__ == "__main__":
    main()
