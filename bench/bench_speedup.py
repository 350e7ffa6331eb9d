"""The full default audit, before and after: this checkout and another one, both engines.

    .venv/bin/python bench/bench_speedup.py MODEL --baseline-checkout DIR [--rounds 2]

Runs a full default audit (6 corruptions x 5 severities, no sim, no report) of
../shared/data/trashnet with MODEL, once per (checkout, engine) and round, each
in its own process, interleaved (this machine's speed drifts by 10-20 % over
minutes: only runs next to each other compare). DIR is a checkout of the
baseline commit (``git worktree add /tmp/old COMMIT``); it runs with this
checkout's virtual environment. Prints each run's wall time (TensorFlow
imported before the clock starts) and the per-class recall agreement.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from _common import ROOT, TRASHNET

ONE_RUN = r"""
import copy, json, sys, tempfile, time
from pathlib import Path
from audit.core.tf_quiet import import_tensorflow
import_tensorflow()
from audit.config import Config, apply_overrides
from audit.pipeline.run import run_audit
config = apply_overrides(Config(), model_path=sys.argv[1], data=sys.argv[2], no_sim=True,
                         no_report=True).replace(run__engine=sys.argv[3])
with tempfile.TemporaryDirectory() as tmp:
    t = time.perf_counter()
    res = run_audit(config, Path(tmp), quiet=True)
    wall = time.perf_counter() - t
print("RESULT " + json.dumps({"wall_s": wall, "timings": res["timings"],
      "engine": res["model"]["engine"]["name"],
      "recall": {c: v["recall"] for c, v in res["checks"]["per_class"].items()},
      "n_eval": res["data"]["eval"]["n_eval"]}))
"""


def one(checkout: Path, model: str, engine: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    out = subprocess.run([sys.executable, "-c", ONE_RUN, model, str(TRASHNET), engine],
                         cwd=checkout, env=env, capture_output=True, text=True, check=True)
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--baseline-checkout", type=Path, required=True)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    runs = [("before", args.baseline_checkout, "keras"), ("after", ROOT, "auto"),
            ("after", ROOT, "keras"), ("before", args.baseline_checkout, "auto")]
    seen: dict[tuple[str, str], list[dict]] = {}
    for r in range(args.rounds):
        for label, checkout, engine in (runs if r % 2 == 0 else runs[::-1]):
            res = one(checkout, args.model, engine)
            seen.setdefault((label, engine), []).append(res)
            t = res["timings"]
            print(f"round {r + 1} {label:6s} {engine:5s} ({res['engine']}): "
                  f"{res['wall_s']:.1f} s (forward {t['forward_s']:.1f} s, engine "
                  f"{t.get('engine_s', 0):.1f} s, calibration {t.get('calibration_s', 0):.1f} s)",
                  flush=True)
    base = min(x["wall_s"] for x in seen[("before", "keras")])
    for (label, engine), xs in seen.items():
        best = min(x["wall_s"] for x in xs)
        print(f"{label:6s} {engine:5s}: best {best:.1f} s, {base / best:.2f}x before/keras")
    ref = seen[("before", "keras")][0]["recall"]
    for (label, engine), xs in seen.items():
        diff = max(abs((xs[0]["recall"][c] or 0) - (ref[c] or 0)) for c in ref)
        print(f"{label:6s} {engine:5s}: largest per-class recall difference from "
              f"before/keras {diff:.4f} ({xs[0]['n_eval']} items)")


if __name__ == "__main__":
    main()
