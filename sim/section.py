"""The ``sim`` section of results.json: replay, safety verdict, layout optimisation."""

from __future__ import annotations

import time

import numpy as np

from audit.errors import ConfigError
from sim.arm import Limits
from sim.layouts import REVIEW, layout_from_config
from sim.replay import aggregate, optimal_assignment, replay, route, slot_costs

#: How many items keep their TCP path in results.json (for the top-view plot).
PATHS_KEPT = 25
#: Assignments tried before the layout optimisation gives up on a violation-free layout.
MAX_LAYOUT_TRIES = 4
_MOVE_FIELDS = ("item_id", "true", "pred", "bin", "misrouted", "energy_j",
                "seed_proxy_energy", "duration_s", "path_m", "peak_tcp_speed", "reach_error_m",
                "collisions", "joint_limit_hits", "failed", "landed_in_bin")


def limits_from_config(cfg: dict) -> Limits:
    speed = float(cfg.get("speed_factor", 0.5))
    if not 0 < speed <= 1:
        raise ConfigError(f"[sim].speed_factor must be in (0, 1]. Received `{speed=}`")
    tcp = cfg.get("tcp_speed_limit")
    return Limits(speed_factor=speed, tcp_speed_limit=float(tcp) if tcp else None,
                  reach_tolerance=float(cfg.get("reach_tolerance", 0.02)),
                  max_steps_per_move=int(cfg.get("max_steps_per_move", 1200)))


def simulate(results: dict, sim_cfg: dict, seed: int = 0) -> dict:
    """Replay the audited eval items on the arm and build the sim section.

    Parameters
    ----------
    results : dict
        A results.json (only ``items``, ``model.classes`` and the calibration
        check's ``reject_threshold`` are read).
    sim_cfg : dict
        The ``[sim]`` config: layout, shuffle, speed_factor, tcp_speed_limit,
        reach_tolerance, max_steps_per_move, optimise_layout, custom.
    """
    t0 = time.perf_counter()
    classes = results["model"]["classes"]
    layout = layout_from_config(sim_cfg, classes)
    limits = limits_from_config(sim_cfg)
    threshold = results["checks"]["calibration"]["reject_threshold"]
    items = [i for i in results["items"] if i["split"] == "eval"]
    order = None
    if sim_cfg.get("shuffle"):
        order = np.random.default_rng(seed).permutation(len(items))
    moves, robot = replay(items, layout, limits, threshold, order=order)
    section = aggregate(moves, robot, limits, layout)
    section.update({
        "layout": layout.to_dict(), "bins": {k: list(v) for k, v in layout.bins_m().items()},
        "pick": list(layout.metres(layout.pick)),
        "limits": {"speed_factor": limits.speed_factor,
                   "tcp_speed_limit": limits.tcp_speed_limit,
                   "reach_tolerance": limits.reach_tolerance,
                   "max_steps_per_move": limits.max_steps_per_move,
                   "joint_velocity_limit": robot["velocity_limit"],
                   "joint_effort_limit": robot["effort_limit"]},
        "robot": "Franka Panda (pybullet_data franka_panda/panda.urdf)",
        "review_threshold": threshold, "order": "shuffled" if order is not None else "stream",
        "moves": [{k: m[k] for k in _MOVE_FIELDS} for m in moves],
        "paths": [m["trace_xy"] for m in moves[:PATHS_KEPT]],
    })
    if sim_cfg.get("optimise_layout", True):
        section["layout_optimisation"] = _optimise(items, threshold, layout, limits, classes,
                                                   section, order)
    section["summary"]["wall_s"] = time.perf_counter() - t0
    return section


def _optimise(items, threshold, layout, limits, classes, seed_section, order) -> dict:
    routed = [route(i, threshold) for i in items]
    counts = {c: sum(r == c for r in routed) for c in classes}
    total = sum(counts.values()) or 1
    freq = {c: n / total for c, n in counts.items()}
    costs = slot_costs(layout, limits, classes)
    # Only a layout whose own replay breaks no limit is recommended: after each replay
    # with violations, the (class, slot) pairs of the offending moves are ruled out and
    # the assignment solved again.
    forbidden = np.zeros(costs.shape, dtype=bool)
    rejected = []
    for _ in range(MAX_LAYOUT_TRIES):
        penalty = np.where(forbidden, costs.max() * 1e3 + 1e6, costs)
        assignment = optimal_assignment(freq, penalty, classes)
        best = layout.with_assignment(assignment, f"{layout.name}-optimised")
        moves, robot = replay(items, best, limits, threshold, order=order)
        opt = aggregate(moves, robot, limits, best)
        n_viol = opt["summary"]["violations"]
        if n_viol == 0:
            break
        rejected.append({"assignment": assignment, "violations": n_viol})
        bad = {v["item_id"] for v in opt["violations"]}
        newly = False
        for m in moves:
            if m["item_id"] in bad and m["bin"] in assignment:
                i, j = classes.index(m["bin"]), classes.index(assignment[m["bin"]])
                newly |= not forbidden[i, j]
                forbidden[i, j] = True
        if not newly:  # violations not tied to a slot (e.g. a bin inside the arm's reach)
            break
    e_seed = seed_section["summary"]["energy_total_j"]
    e_opt = opt["summary"]["energy_total_j"]
    expected_seed = float(sum(freq[c] * costs[i, i] for i, c in enumerate(classes)))
    expected_opt = float(sum(freq[c] * costs[i, classes.index(assignment[c])]
                             for i, c in enumerate(classes)))
    return {
        "method": "linear assignment (scipy linear_sum_assignment) of classes to the "
                  "layout's bin slots, cost = routed-class frequency x measured cycle energy",
        "frequencies": freq,
        "assignment": assignment,
        "slot_cycle_energy_j": {c: {s: float(costs[i, j]) for j, s in enumerate(classes)}
                                for i, c in enumerate(classes)},
        "expected_energy_per_pick_j": {"given": expected_seed, "optimised": expected_opt},
        "measured_energy_total_j": {"given": e_seed, "optimised": e_opt},
        "measured_saving": (1 - e_opt / e_seed) if e_seed else None,
        "optimised_bins": {k: list(v) for k, v in best.bins_m().items()},
        "optimised_violations": opt["summary"]["violations"],
        "recommended": opt["summary"]["violations"] == 0,
        "rejected_layouts": rejected,
        "review_bin_fixed": REVIEW,
    }
