"""The ``sim`` section of results.json: replay, safety verdict, layout optimisation."""

from __future__ import annotations

import time

import numpy as np

from audit.core.progress import say
from sim.arm import Limits
from sim.layouts import REVIEW, layout_from_config
from sim.replay import (
    DEFAULT_MASS,
    HOME_START,
    MASSES,
    CycleTable,
    aggregate,
    extreme_keys,
    optimal_assignment,
    replay,
    route,
    slot_costs,
    violations,
)

#: How many items keep their TCP path in results.json (for the top-view plot).
PATHS_KEPT = 25
#: Assignments tried before the layout optimisation gives up on a violation-free layout.
MAX_LAYOUT_TRIES = 4
#: Streams longer than this replay by distinct cycles when ``[sim] mode = "auto"``.
DISTINCT_ABOVE = 300
#: Per-move records and violations kept in results.json (all are counted).
MOVES_KEPT = 500
VIOLATIONS_KEPT = 200
#: Poisson-bootstrap resamples of the arm's intervals.
SIM_RESAMPLES = 400
_MOVE_FIELDS = ("item_id", "true", "pred", "bin", "misrouted", "energy_j",
                "seed_proxy_energy", "duration_s", "path_m", "peak_tcp_speed", "reach_error_m",
                "collisions", "joint_limit_hits", "failed", "landed_in_bin", "mass_kg")


def limits_from_config(cfg: dict) -> Limits:
    """The arm's limits from the ``[sim]`` settings (complete and validated: see
    :func:`simulate`)."""
    tcp = cfg["tcp_speed_limit"]
    return Limits(speed_factor=float(cfg["speed_factor"]),
                  tcp_speed_limit=float(tcp) if tcp else None,
                  reach_tolerance=float(cfg["reach_tolerance"]),
                  max_steps_per_move=int(cfg["max_steps_per_move"]))


def simulate(results: dict, sim_cfg: dict, seed: int = 0, *, progress: bool = False) -> dict:
    """Replay the audited eval items on the arm and build the sim section.

    Parameters
    ----------
    results : dict
        A results.json (only ``items``, ``model.classes`` and the calibration
        check's ``reject_threshold`` are read).
    sim_cfg : dict
        The ``[sim]`` settings, every key present and validated by the one validator
        (``audit.config.sim_settings``, or ``as_dict(config.sim)``): layout, shuffle,
        speed_factor, tcp_speed_limit, reach_tolerance, max_steps_per_move,
        optimise_layout, custom, mode ("auto" | "full" | "distinct"), variation, workers.
        The arm reads no default of its own.
    """
    t0 = time.perf_counter()
    classes = results["model"]["classes"]
    layout = layout_from_config(sim_cfg, classes)
    limits = limits_from_config(sim_cfg)
    # A label-free audit has no calibration, so no reject threshold: every item is routed.
    threshold = (results["checks"]["calibration"] or {}).get("reject_threshold")
    items = [i for i in results["items"] if i["split"] == "eval"]
    order = None
    if sim_cfg["shuffle"]:
        order = np.random.default_rng(seed).permutation(len(items))
    mode = sim_cfg["mode"]
    if mode == "auto":
        mode = "distinct" if len(items) > DISTINCT_ABOVE else "full"
    vary = bool(sim_cfg["variation"])
    table = CycleTable(layout, limits, seed, int(sim_cfg["workers"])) \
        if mode == "distinct" else None
    moves, robot = replay(items, layout, limits, threshold, order=order, mode=mode,
                          vary=vary, seed=seed, table=table, progress=progress)
    section = aggregate(moves, robot, limits, layout)
    section["intervals"] = _intervals(section, moves, seed)
    say("replaying the extremes: the heaviest item at the farthest pick point, per pair "
        "of bins", not progress)
    section["extremes"] = _extremes(moves, layout, limits, seed, table, robot)
    section["summary"]["violations_at_extremes"] = section["extremes"]["n_violations"]
    section.update({
        "mode": mode, "variation": _variation_record(vary),
        "distinct_cycles": robot.get("distinct_cycles"),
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
        "moves": [{k: m[k] for k in _MOVE_FIELDS} for m in moves[:MOVES_KEPT]],
        "n_moves": len(moves),
        "paths": [m["trace_xy"] for m in moves[:PATHS_KEPT]],
    })
    section["n_violations_listed"] = min(len(section["violations"]), VIOLATIONS_KEPT)
    section["violations"] = section["violations"][:VIOLATIONS_KEPT]
    if sim_cfg["optimise_layout"]:
        say("optimising the bin layout and replaying it", not progress)
        section["layout_optimisation"] = _optimise(items, threshold, layout, limits, classes,
                                                   section, order, mode, vary, seed, table,
                                                   progress)
    section["summary"]["wall_s"] = time.perf_counter() - t0
    return section


def _variation_record(vary: bool) -> dict:
    from sim import variation as v

    return {"enabled": vary, "mass_median_kg": v.MASS_MEDIAN_KG,
            "mass_log_sd": v.MASS_LOG_SD if vary else None,
            "pick_zone_m": list(v.PICK_ZONE_M) if vary else None,
            "extreme_quantile": v.EXTREME_QUANTILE,
            "source": "sim/variation.py (log-normal masses per class; uniform pick zone)"}


def _bootstrap(moves: list[dict], seed: int, mask: np.ndarray | None = None) -> dict:
    """95 % Poisson-bootstrap intervals of energy per pick, cycle time and picks per
    minute over the items (``mask``: a subset, e.g. one class)."""
    from audit.core.accumulators import content_keys, poisson_weights

    idx = np.arange(len(moves)) if mask is None else np.flatnonzero(mask)
    if len(idx) < 2:
        return {}
    e = np.array([moves[i]["energy_j"] for i in idx])
    t = np.array([moves[i]["duration_s"] for i in idx])
    keys = content_keys([moves[i].get("sha256") or "" for i in idx],
                        [str(moves[i]["item_id"]) for i in idx])
    se, st, sw = (np.zeros(SIM_RESAMPLES) for _ in range(3))
    for start in range(0, len(idx), 4096):  # bounded memory for long streams
        w = poisson_weights(keys[start:start + 4096], seed, SIM_RESAMPLES).astype(float)
        se += w.T @ e[start:start + 4096]
        st += w.T @ t[start:start + 4096]
        sw += w.sum(axis=0)
    ok = sw > 0
    energy, cycle = se[ok] / sw[ok], st[ok] / sw[ok]

    def ci(x):
        return [float(np.percentile(x, 2.5)), float(np.percentile(x, 97.5))]

    return {"energy_per_pick_j_ci": ci(energy), "cycle_time_s_ci": ci(cycle),
            "picks_per_minute_ci": ci(60.0 / cycle),
            "energy_per_pick_j_p95": float(np.percentile(e, 95))}


def _intervals(section: dict, moves: list[dict], seed: int) -> dict:
    """95 % intervals overall and per true class (the per-class mean cycle time is added
    to ``per_class``)."""
    true = np.array([m["true"] for m in moves])
    out = {"level": 0.95, "method": f"Poisson bootstrap over items, {SIM_RESAMPLES} "
                                    "resamples (weights from the seed and item ids)",
           "overall": _bootstrap(moves, seed), "per_class": {}}
    for cls, entry in section["per_class"].items():
        m = true == cls
        entry["cycle_time_s"] = float(np.mean([x["duration_s"] for x, k in zip(moves, m)
                                               if k]))
        out["per_class"][cls] = _bootstrap(moves, seed, m)
    section["summary"]["energy_per_pick_j_p95"] = out["overall"].get("energy_per_pick_j_p95")
    return out


def _extremes(moves: list[dict], layout, limits, seed: int, table, robot: dict) -> dict:
    """The safety check at the distributions' extremes: per (start, bin) pair of the
    stream, the heaviest item routed there at the farthest corner of the pick zone."""
    keys = extreme_keys(moves, layout)
    table = table or CycleTable(layout, limits, seed, 1)
    table.measure(keys)
    records = [{**table.get(k), "item_id": f"extreme {k[0]}->{k[1]} ({k[5]:.2f} kg)",
                "failed": not table.get(k)["reached"]} for k in keys]
    viol = violations(records, {**robot, "static_collisions": []}, limits)
    return {"cycles": len(keys), "n_violations": len(viol), "violations": viol[:50],
            "heaviest_kg": max((k[5] for k in keys), default=None),
            "method": "per (start bin, routed bin) pair of the stream: the 99.9th-percentile "
                      "mass of the heaviest class routed there, picked at the pick-zone "
                      "corner farthest from the bin"}


def _start_costs(items, threshold, layout, classes, table, order, seed: int,
                 vary: bool) -> np.ndarray:
    """Measured energy (J) of a cycle of class ``c`` into slot ``s``, shape (k, k),
    averaged over where the arm starts before a class-``c`` item in this stream
    (the start-bin dependence), at the class's median mass; cycles not yet in the
    table are measured."""
    from sim.replay import stream_draws
    from sim.variation import bucket_of

    seq, _, _, _ = stream_draws(items, order, seed, vary)
    routed = [route(i, threshold) for i in seq]
    starts = [HOME_START, *routed[:-1]]
    med = {c: int(bucket_of(np.array([MASSES.get(c, DEFAULT_MASS)]))[0]) for c in classes}
    # A class never routed in this stream is costed from home: exactly the keys the loop
    # below reads are measured (a class with no items once asked for an unmeasured one).
    before_of = {c: [a for a, b in zip(starts, routed) if b == c] or [HOME_START]
                 for c in classes}
    need = sorted({(a, slot, med[c], -1) for c in classes for a in before_of[c]
                   for slot in classes})
    table.measure(need)
    costs = np.zeros((len(classes), len(classes)))
    for i, c in enumerate(classes):
        before = before_of[c]
        for j, slot in enumerate(classes):
            costs[i, j] = float(np.mean([table.get((a, slot, med[c], -1))["energy_j"]
                                         for a in before]))
    return costs


def _optimise(items, threshold, layout, limits, classes, seed_section, order, mode, vary,
              seed, table, progress: bool = False) -> dict:
    routed = [route(i, threshold) for i in items]
    counts = {c: sum(r == c for r in routed) for c in classes}
    total = sum(counts.values()) or 1
    freq = {c: n / total for c, n in counts.items()}
    if mode == "distinct":
        costs = _start_costs(items, threshold, layout, classes, table, order, seed, vary)
        method = ("cost = routed-class frequency x measured cycle energy into the slot, "
                  "averaged over the bins the arm starts from before that class")
    else:
        costs = slot_costs(layout, limits, classes)
        method = "cost = routed-class frequency x measured cycle energy from home"
    # Only a layout whose own replay breaks no limit is recommended: after each replay
    # with violations, the (class, slot) pairs of the offending moves are ruled out and
    # the assignment solved again.
    forbidden = np.zeros(costs.shape, dtype=bool)
    rejected = []
    for _ in range(MAX_LAYOUT_TRIES):
        penalty = np.where(forbidden, costs.max() * 1e3 + 1e6, costs)
        assignment = optimal_assignment(freq, penalty, classes)
        best = layout.with_assignment(assignment, f"{layout.name}-optimised")
        opt_table = CycleTable(best, limits, seed, table.workers) if table else None
        moves, robot = replay(items, best, limits, threshold, order=order, mode=mode,
                              vary=vary, seed=seed, table=opt_table, progress=progress)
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
                  f"layout's bin slots, {method}",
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
