"""Arm replay at production size: distinct cycles vs the full replay, and 100 000 items.

Items are synthetic records drawn from a real audit's confusion matrix (``--results``,
default: the TrashNet class mix at 88 % accuracy), with a review confidence uniform in
[0.5, 1]; the replay reads no model. Item variation (seeded masses and pick points)
is on.

    .venv/bin/python bench/bench_sim.py --compare 1000     # full vs distinct agreement
    .venv/bin/python bench/bench_sim.py --n 100000         # the long stream, timed
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

CLASSES = ["cardboard", "glass", "metal", "paper", "plastic", "trash"]


def synthetic_results(n: int, seed: int, confusion: np.ndarray | None = None,
                      classes: list[str] | None = None, threshold: float = 0.6) -> dict:
    """Eval records whose (true, predicted) pairs follow ``confusion`` (counts)."""
    classes = classes or CLASSES
    if confusion is None:
        counts = np.array([322, 401, 328, 475, 386, 110], float)
        confusion = np.diag(counts * 0.88) + (counts * 0.12 / 5)[:, None] * (
            1 - np.eye(len(classes)))
    p = np.asarray(confusion, float).ravel()
    rng = np.random.default_rng(seed)
    cells = rng.choice(len(p), size=n, p=p / p.sum())
    k = len(classes)
    items = [{"id": i, "path": f"{classes[c // k]}/{i}.jpg", "split": "eval",
              "true": classes[c // k], "pred": classes[c % k],
              "confidence_calibrated": float(conf)}
             for i, (c, conf) in enumerate(zip(cells, rng.uniform(0.5, 1.0, n)))]
    return {"model": {"classes": classes}, "items": items,
            "checks": {"calibration": {"reject_threshold": threshold}}}


def from_audit(path: str, n: int, seed: int) -> dict:
    from audit.core.results import load_results

    res = load_results(path)
    cm = res["checks"]["performance"]["confusion_matrix"]
    return synthetic_results(n, seed, np.array(cm["counts"]), cm["labels"],
                             res["checks"]["calibration"]["reject_threshold"])


def run(res: dict, mode: str, optimise: bool) -> tuple[dict, float]:
    from audit.config import sim_settings
    from sim.section import simulate

    t = time.perf_counter()
    sec = simulate(res, sim_settings(optimise_layout=optimise, mode=mode, workers=2), 0)
    return sec, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--compare", type=int, help="full vs distinct on a stream of this size")
    ap.add_argument("--results", help="an audit's results.json: its confusion matrix")
    ap.add_argument("--optimise", action="store_true", help="also the layout optimisation")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    n = args.compare or args.n

    def make(m):
        return from_audit(args.results, m, args.seed) if args.results else \
            synthetic_results(m, args.seed)

    res = make(n)
    modes = ("full", "distinct") if args.compare else ("distinct",)
    out = {}
    for mode in modes:
        sec, wall = run(res, mode, args.optimise)
        s, iv = sec["summary"], sec["intervals"]["overall"]
        out[mode] = s
        print(f"{mode}: {n} items in {wall:.1f} s ({sec.get('distinct_cycles') or n} cycles "
              f"measured), energy/pick {s['energy_per_pick_j']:.3f} J "
              f"[{iv['energy_per_pick_j_ci'][0]:.2f}, {iv['energy_per_pick_j_ci'][1]:.2f}], "
              f"cycle {s['cycle_time_s']:.4f} s, {s['picks_per_minute']:.2f} picks/min "
              f"[{iv['picks_per_minute_ci'][0]:.2f}, {iv['picks_per_minute_ci'][1]:.2f}], "
              f"violations {s['violations']}, at extremes {s['violations_at_extremes']}, "
              f"misroute {s['misroute_rate']:.3f}", flush=True)
        if args.optimise:
            lo = sec["layout_optimisation"]
            print(f"  optimised layout saves {100 * lo['measured_saving']:.1f} % "
                  f"(recommended: {lo['recommended']})")
    if args.compare:
        f, d = out["full"], out["distinct"]
        print(json.dumps({
            "energy_rel_diff": d["energy_per_pick_j"] / f["energy_per_pick_j"] - 1,
            "cycle_time_rel_diff": d["cycle_time_s"] / f["cycle_time_s"] - 1,
            "path_rel_diff": d["tcp_path_per_pick_m"] / f["tcp_path_per_pick_m"] - 1,
            "violations": [f["violations"], d["violations"]]}, indent=1))


if __name__ == "__main__":
    main()
