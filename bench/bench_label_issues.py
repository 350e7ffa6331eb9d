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


def synthetic(problems: int) -> None:
    """Both on random noisy-label problems (2-7 classes, 50-2000 items, up to 30 %
    flipped labels): how often the lists are identical, and the smallest overlap."""
    import warnings

    from cleanlab.filter import find_label_issues as cleanlab_find

    from audit.checks.labels import find_label_issues

    warnings.filterwarnings("ignore")
    same, worst, tried = 0, 1.0, 0
    for seed in range(problems):
        rng = np.random.default_rng(seed)
        n, k = int(rng.integers(50, 2000)), int(rng.integers(2, 8))
        truth = rng.integers(0, k, n)
        alpha = np.ones((n, k))
        alpha[np.arange(n), truth] = rng.uniform(2, 15)
        p = np.array([rng.dirichlet(a) for a in alpha])
        y = truth.copy()
        flip = rng.uniform(size=n) < rng.uniform(0, 0.3)
        y[flip] = (truth[flip] + rng.integers(1, k, flip.sum())) % k
        if len(set(y.tolist())) < k:
            continue
        ours = set(np.flatnonzero(find_label_issues(y, p)["mask"]).tolist())
        theirs = set(np.flatnonzero(cleanlab_find(y, p, n_jobs=1)).tolist())
        tried += 1
        same += ours == theirs
        if ours | theirs:
            worst = min(worst, len(ours & theirs) / len(ours | theirs))
    print(f"{tried} random problems: identical lists in {same}; smallest overlap "
          f"(intersection / union) {worst:.3f}")


def main() -> None:
    import pandas as pd

    from audit.checks.labels import find_label_issues, label_issues_report

    ap = argparse.ArgumentParser()
    ap.add_argument("audit", type=Path, nargs="?",
                    help="an audit folder (results.json, items.parquet)")
    ap.add_argument("--show", type=int, default=15)
    ap.add_argument("--splits", default="eval",
                    help="item-table splits to look at (the audit: eval; eval,calibration "
                         "adds the calibration items, also out of sample)")
    ap.add_argument("--synthetic", type=int, metavar="N",
                    help="instead, compare on N random noisy-label problems")
    args = ap.parse_args()
    if args.synthetic:
        synthetic(args.synthetic)
        return
    res = json.loads((args.audit / "results.json").read_text())
    classes = res["model"]["classes"]
    table = pd.read_parquet(args.audit / "items.parquet")
    rows = table[table["split"].isin(args.splits.split(",")) & table["true"].notna()]
    y = rows["true"].map({c: i for i, c in enumerate(classes)}).to_numpy(np.int64)
    p = np.stack(rows["proba"].to_numpy()).astype(np.float64)
    ids = rows["item_id"].to_numpy()
    t = time.perf_counter()
    found = find_label_issues(y, p, keys=ids)
    report = label_issues_report(found, y, p, list(ids), classes)
    took = time.perf_counter() - t
    ours = set(np.flatnonzero(found["mask"]).tolist())
    print(f"{len(y)} labelled items ({args.splits}); confident learning here: {len(ours)} likely "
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
