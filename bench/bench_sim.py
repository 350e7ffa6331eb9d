"""Arm replay speed and energy: a 500-item stream on the seed layout, then the optimised one.

Items are synthetic records shaped like results.json's (TrashNet class mix,
88 % correct, calibrated confidence uniform in [0.5, 1]); the replay reads no
model. PyBullet runs on one core.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def synthetic_results(n: int, seed: int) -> dict:
    classes = ["cardboard", "glass", "metal", "paper", "plastic", "trash"]
    counts = np.array([322, 401, 328, 475, 386, 110], float)
    rng = np.random.default_rng(seed)
    true = rng.choice(len(classes), size=n, p=counts / counts.sum())
    wrong = rng.uniform(size=n) > 0.88
    pred = np.where(wrong, (true + rng.integers(1, len(classes), n)) % len(classes), true)
    items = [{"id": i, "split": "eval", "true": classes[t], "pred": classes[p],
              "confidence_calibrated": float(c)}
             for i, (t, p, c) in enumerate(zip(true, pred, rng.uniform(0.5, 1.0, n)))]
    return {"model": {"classes": classes}, "items": items,
            "checks": {"calibration": {"reject_threshold": 0.6}}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from sim.section import simulate

    res = synthetic_results(args.n, args.seed)
    t = time.perf_counter()
    sim = simulate(res, {"layout": "seed", "optimise_layout": True})
    wall = time.perf_counter() - t
    s, lo = sim["summary"], sim["layout_optimisation"]
    keys = ("items", "energy_per_pick_j", "seed_proxy_per_pick", "seed_plastic_proxy",
            "cycle_time_s", "picks_per_minute", "peak_tcp_speed", "peak_joint_speed_ratio",
            "peak_joint_torque_ratio", "violations", "collisions", "failed_moves",
            "misroute_rate", "landed_in_bin_rate", "sim_time_s", "real_time_factor")
    print(json.dumps({k: s[k] for k in keys}, indent=1))
    replay_wall = s["sim_time_s"] / s["real_time_factor"]
    print(f"replay of {args.n} items (seed layout) wall: {replay_wall:.1f} s")
    print(f"whole sim section incl. slot costs and optimised replay: {wall:.1f} s")
    print(f"optimised assignment: {lo['assignment']}")
    print(f"measured saving: {100 * lo['measured_saving']:.1f} % "
          f"({lo['measured_energy_total_j']['given']:.0f} J -> "
          f"{lo['measured_energy_total_j']['optimised']:.0f} J); seed claims 25-30 %")
    print(f"seed proxy per pick {s['seed_proxy_per_pick']:.2f} units")


if __name__ == "__main__":
    main()
