"""The evaluation stream on Apache Beam vs the local runner, same items, same run.

A manifest of 5 000 TrashNet items (hard-linked under new names, as
bench_stream.py builds them), the shipped tiny model, one corruption at one
severity, no sim and no report: the local runner, Beam in process (one worker)
and Beam with two worker processes, each audit in its own process. Stream
throughput counts the evaluation stream's forward passes over its wall time
(for Beam: the whole pipeline, start-up included); the start-up overhead is
the Beam stream's time on one batch of items.

    KERAS_HOME=../shared/keras .venv/bin/python bench/bench_beam.py [--items 5000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from _common import ROOT
from bench_stream import build


def audit(manifest: Path, out: Path, work: Path, extra: list[str]) -> dict:
    config = work / "beam.toml"
    config.write_text('[data]\nleakage = "flag"\n[robustness]\ncorruptions = '
                      '["gaussian_noise"]\nseverities = [1]\n')
    cmd = [sys.executable, "-m", "audit", "run", "--config", str(config), "--model",
           str(ROOT / "audit/default/model/tiny.keras"), "--manifest", str(manifest),
           "--out", str(out), "--no-sim", "--no-report", "--quiet", *extra]
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    results = json.loads((out / "results.json").read_text())
    timings = results["timings"]
    stream_s = timings.get("beam_s", timings["forward_s"])
    passes = 2 * results["data"]["eval"]["n_eval"]
    return {"wall_s": time.perf_counter() - t, "stream_s": stream_s,
            "rate": passes / stream_s, "checks": results["checks"]}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--items", type=int, default=5000)
    p.add_argument("--work", default="/tmp/bench_stream")
    args = p.parse_args()
    import apache_beam

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    manifest, tiny = build(work, args.items), build(work, 100)
    two = ["--runner", "beam", "--beam-option", "direct_num_workers=2",
           "--beam-option", "direct_running_mode=multi_processing"]
    runs = {"local": audit(manifest, work / "b-local", work, []),
            "beam": audit(manifest, work / "b-beam", work, ["--runner", "beam"]),
            "beam2": audit(manifest, work / "b-beam2", work, two),
            "beam-startup": audit(tiny, work / "b-tiny", work, ["--runner", "beam"]),
            "beam2-startup": audit(tiny, work / "b-tiny2", work, two)}
    print(f"apache-beam {apache_beam.__version__}, {args.items} items")
    for name, r in runs.items():
        print(f"{name}: wall {r['wall_s']:.1f} s, stream {r['stream_s']:.1f} s, "
              f"{r['rate']:.0f} forward/s")
    local, beam, beam2 = runs["local"], runs["beam"], runs["beam2"]
    print(f"beam in process / local: {beam['rate'] / local['rate']:.2f} (target >= 0.8)")
    print(f"beam 2 workers / 1 worker: {beam2['rate'] / beam['rate']:.2f}")
    print(f"start-up of the Beam stream (100 items, 70 evaluated): in process "
          f"{runs['beam-startup']['stream_s']:.1f} s, 2 workers "
          f"{runs['beam2-startup']['stream_s']:.1f} s")
    same = all(json.dumps(r["checks"], sort_keys=True) == json.dumps(local["checks"],
                                                                      sort_keys=True)
               for r in (beam, beam2))
    print(f"aggregates identical across the three runners: {same}")
    per_worker = beam["rate"] / 2  # items/s: two forward passes per item here
    full = 31  # forward passes per item in a default audit (6 corruptions x 5 severities)
    print(f"per worker (2 cores): {per_worker:.0f} items/s at 2 passes/item; a default audit "
          f"({full} passes/item) at about {beam['rate'] / full:.0f} items/s per worker: "
          f"1 million images take {1e6 / (beam['rate'] / full) / 3600:.1f} worker-hours, "
          f"{1e6 / (beam['rate'] / full) / 3600 / 50:.2f} h on 50 such workers")


if __name__ == "__main__":
    main()
