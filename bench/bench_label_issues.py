"""Likely label issues: the audit's confident learning against cleanlab's, on one audit.

cleanlab (AGPL-3.0) is not a dependency of the tool; install it by hand to run this:
``pip install cleanlab``. The audit should keep TrashNet's two known label conflicts
(glass176 = plastic152, glass389 = plastic332) in, so that they can be looked for:

    audit run --model strong.keras --data ../shared/data/trashnet --out /tmp/tn \\
        --config keep.toml --no-sim        # keep.toml: [data] label_conflicts = "flag"
    python bench/bench_label_issues.py /tmp/tn

Prints the two lists' sizes and overlap, which of the known conflicts each flags, the
per-class counts and noise rates, the most doubtful items, and the time the check takes
on this item table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

KNOWN = {"glass/glass176.jpg", "plastic/plastic152.jpg", "glass/glass389.jpg",
         "plastic/plastic332.jpg"}


def main() -> None:
    import pandas as pd

    from audit.checks.labels import find_label_issues, label_issues_report

    ap = argparse.ArgumentParser()
    ap.add_argument("audit", type=Path, help="an audit folder (results.json, items.parquet)")
    ap.add_argument("--show", type=int, default=15)
    args = ap.parse_args()
    res = json.loads((args.audit / "results.json").read_text())
    classes = res["model"]["classes"]
    table = pd.read_parquet(args.audit / "items.parquet")
    rows = table[(table["split"] == "eval") & table["true"].notna()]
    y = rows["true"].map({c: i for i, c in enumerate(classes)}).to_numpy(np.int64)
    p = np.stack(rows["proba"].to_numpy()).astype(np.float64)
    ids = rows["item_id"].to_numpy()
    t = time.perf_counter()
    found = find_label_issues(y, p, keys=ids)
    report = label_issues_report(found, y, p, list(ids), classes)
    took = time.perf_counter() - t
    ours = set(np.flatnonzero(found["mask"]).tolist())
    print(f"{len(y)} labelled evaluation items; confident learning here: {len(ours)} likely "
          f"issues in {took * 1000:.0f} ms")
    try:
        from cleanlab.filter import find_label_issues as cleanlab_find
    except ImportError:
        print("cleanlab not installed: pip install cleanlab (AGPL-3.0, for this benchmark "
              "only) to compare")
        theirs = None
    else:
        t = time.perf_counter()
        theirs = set(np.flatnonzero(cleanlab_find(y, p)).tolist())
        print(f"cleanlab.filter.find_label_issues (defaults): {len(theirs)} in "
              f"{(time.perf_counter() - t) * 1000:.0f} ms; both {len(ours & theirs)}, only "
              f"here {len(ours - theirs)}, only cleanlab {len(theirs - ours)}")
        for name, extra in (("only here", ours - theirs), ("only cleanlab", theirs - ours)):
            if extra:
                print(f"  {name}: {sorted(ids[sorted(extra)].tolist())}")
    present = [k for k in KNOWN if k in set(ids)]
    for k in sorted(present):
        i = int(np.flatnonzero(ids == k)[0])
        print(f"known conflict {k}: given {classes[y[i]]}, predicted "
              f"{classes[int(p[i].argmax())]} ({p[i].max():.2f}); flagged here "
              f"{i in ours}" + ("" if theirs is None else f", by cleanlab {i in theirs}"))
    print("per class (given label): items, flagged, estimated noise")
    for c, v in report["per_class"].items():
        print(f"  {c:10s} {v['n']:5d} {v['flagged']:5d}  {100 * (v['noise_rate'] or 0):5.1f} %")
    print(f"most doubtful {args.show}:")
    for item in report["items"][:args.show]:
        print(f"  {item['rank']:3d} {item['path']:28s} given {item['given']:9s} "
              f"p={item['p_given']:.3f}  suggested {item['suggested']:9s} "
              f"p={item['p_suggested']:.3f}")


if __name__ == "__main__":
    main()
