"""Replay an audited sorting stream on the simulated arm, and find a cheaper layout.

Consumes only the per-item records of results.json (true class, predicted
class, calibrated confidence) and the calibration check's review threshold.
Aggregation and the safety verdict are pure functions of the per-move records.
"""

from __future__ import annotations

import time

import numpy as np

from sim.arm import BIN_HEIGHT, PICK_Z, TRAVEL_Z, Cell, Limits
from sim.layouts import REVIEW, Layout, seed_proxy_energy

#: Plausible single-item masses, kg.
MASSES = {"cardboard": 0.15, "glass": 0.35, "metal": 0.05, "paper": 0.04, "plastic": 0.03,
          "trash": 0.10}
DEFAULT_MASS = 0.10


def route(item: dict, threshold: float | None) -> str:
    """The bin an item goes to: its predicted class, or review when unsure.

    The threshold applies to the confidence the calibration check chose for review
    (``confidence_review``; results of schema 1.0 have only the calibrated one).
    """
    conf = item.get("confidence_review", item["confidence_calibrated"])
    if threshold is not None and conf < threshold:
        return REVIEW
    return item["pred"]


def _cycle(cell: Cell, layout: Layout, bin_name: str, mass: float) -> dict:
    """Pick at the pick point, carry to ``bin_name``, release: one item's moves."""
    px, py = layout.metres(layout.pick)
    bx, by = layout.bins_m()[bin_name]
    moves = [cell.move_to([px, py, TRAVEL_Z]), cell.move_to([px, py, PICK_Z])]
    body, constraint = cell.spawn_item(mass)
    moves.append(cell.move_to([px, py, TRAVEL_Z], carried=body))
    moves.append(cell.move_to([bx, by, TRAVEL_Z], carried=body))
    cell.release(constraint)
    cell.settle_item(body)
    pos = cell.item_position(body)
    cell.remove(body)
    half = layout.bin_side_m / 2
    landed = bool(abs(pos[0] - bx) <= half and abs(pos[1] - by) <= half
                  and pos[2] <= BIN_HEIGHT + 0.1)
    return {
        "energy_j": sum(m["energy_j"] for m in moves),
        "duration_s": sum(m["duration_s"] for m in moves),
        "path_m": sum(m["path_m"] for m in moves),
        "peak_tcp_speed": max(m["peak_tcp_speed"] for m in moves),
        "peak_joint_speed": np.max([m["peak_joint_speed"] for m in moves], axis=0).tolist(),
        "peak_joint_torque": np.max([m["peak_joint_torque"] for m in moves], axis=0).tolist(),
        "joint_limit_hits": [h for m in moves for h in m["joint_limit_hits"]],
        "collisions": sorted({c for m in moves for c in m["collisions"]}),
        "reach_error_m": max(m["reach_error_m"] for m in moves),
        "reached": all(m["reached"] for m in moves),
        "budget_exhausted": any(m["budget_exhausted"] for m in moves),
        "landed_in_bin": landed,
        "trace_xy": [xy for m in moves for xy in m["trace_xy"]],
    }


def replay(items: list[dict], layout: Layout, limits: Limits, threshold: float | None,
           *, order: np.ndarray | None = None) -> tuple[list[dict], dict]:
    """Replay ``items`` (eval records of results.json) in ``order``.

    Returns
    -------
    moves : list of dict
        One record per item: ids, classes, bin, energies (J and the seed's
        proxy), duration, path, peaks, collisions, reach error, outcome.
    robot : dict
        The arm's URDF limits (velocity rad/s, effort N m) for the verdict.
    """
    cell = Cell(layout, limits)
    t0 = time.perf_counter()
    try:
        moves = []
        for k in (range(len(items)) if order is None else order):
            item = items[int(k)]
            bin_name = route(item, threshold)
            rec = _cycle(cell, layout, bin_name, MASSES.get(item["true"], DEFAULT_MASS))
            bx, by = layout.bins[bin_name]
            rec.update({"item_id": item["id"], "true": item["true"], "pred": item["pred"],
                        "bin": bin_name, "misrouted": bin_name not in (item["true"], REVIEW),
                        "seed_proxy_energy": seed_proxy_energy(bx, by),
                        "failed": not rec["reached"]})
            moves.append(rec)
        robot = {"velocity_limit": cell.vmax.tolist(), "effort_limit": cell.effort.tolist(),
                 "static_collisions": cell.static_collisions,
                 "wall_s": time.perf_counter() - t0}
    finally:
        cell.close()
    return moves, robot


def violations(moves: list[dict], robot: dict, limits: Limits) -> list[dict]:
    """Every broken limit: item id, kind, joint, value and limit."""
    out = [{"item_id": None, "kind": f"collision with {b} (bin intersects the arm)",
            "joint": None, "value": 1.0, "limit": 0.0} for b in robot["static_collisions"]]
    vmax, effort = robot["velocity_limit"], robot["effort_limit"]
    for m in moves:
        i = m["item_id"]
        for j, v in enumerate(m["peak_joint_speed"]):
            if v > vmax[j] * 1.001:
                out.append({"item_id": i, "kind": "joint velocity", "joint": j, "value": v,
                            "limit": vmax[j]})
        for j, t in enumerate(m["peak_joint_torque"]):
            if t > effort[j] * limits.torque_margin * 1.001:
                out.append({"item_id": i, "kind": "joint torque", "joint": j, "value": t,
                            "limit": effort[j] * limits.torque_margin})
        for hit in m["joint_limit_hits"]:
            out.append({"item_id": i, "kind": "joint position limit", **hit})
        if limits.tcp_speed_limit is not None and m["peak_tcp_speed"] > limits.tcp_speed_limit:
            out.append({"item_id": i, "kind": "TCP speed", "joint": None,
                        "value": m["peak_tcp_speed"], "limit": limits.tcp_speed_limit})
        for body in m["collisions"]:
            out.append({"item_id": i, "kind": f"collision with {body}", "joint": None,
                        "value": 1.0, "limit": 0.0})
        if m["failed"]:
            out.append({"item_id": i, "kind": "unreachable / failed move", "joint": None,
                        "value": m["reach_error_m"], "limit": limits.reach_tolerance})
    return out


def aggregate(moves: list[dict], robot: dict, limits: Limits, layout: Layout) -> dict:
    """Summary, per-class and per-bin numbers, contamination, from the move records."""
    n = len(moves)
    total_e = sum(m["energy_j"] for m in moves)
    total_t = sum(m["duration_s"] for m in moves)
    viol = violations(moves, robot, limits)
    per_class: dict[str, dict] = {}
    for cls in sorted({m["true"] for m in moves}):
        ms = [m for m in moves if m["true"] == cls]
        per_class[cls] = {"n": len(ms),
                          "energy_per_pick_j": float(np.mean([m["energy_j"] for m in ms])),
                          "seed_proxy_per_pick": float(np.mean([m["seed_proxy_energy"]
                                                                for m in ms])),
                          "misrouted": sum(m["misrouted"] for m in ms),
                          "to_review": sum(m["bin"] == REVIEW for m in ms),
                          "violations": sum(v["item_id"] in {m["item_id"] for m in ms}
                                            for v in viol)}
    contamination, per_bin = {}, {}
    for b in layout.bins:
        ms = [m for m in moves if m["bin"] == b]
        per_bin[b] = {"n": len(ms), "foreign": sum(m["true"] != b for m in ms)}
        if b != REVIEW and ms:
            contamination[b] = per_bin[b]["foreign"] / len(ms)
    peak_v = np.max([m["peak_joint_speed"] for m in moves], axis=0) if n else np.zeros(7)
    peak_t = np.max([m["peak_joint_torque"] for m in moves], axis=0) if n else np.zeros(7)
    summary = {
        "items": n,
        "energy_total_j": total_e,
        "energy_per_pick_j": total_e / n if n else None,
        "seed_proxy_per_pick": float(np.mean([m["seed_proxy_energy"] for m in moves]))
        if n else None,
        "seed_plastic_proxy": seed_proxy_energy(10, 4),
        "cycle_time_s": total_t / n if n else None,
        "picks_per_minute": 60 * n / total_t if total_t else None,
        "tcp_path_per_pick_m": float(np.mean([m["path_m"] for m in moves])) if n else None,
        "peak_tcp_speed": max((m["peak_tcp_speed"] for m in moves), default=None),
        "peak_joint_speed_ratio": float(np.max(peak_v / np.array(robot["velocity_limit"]))),
        "peak_joint_torque_ratio": float(np.max(peak_t / np.array(robot["effort_limit"]))),
        "max_reach_error_m": max((m["reach_error_m"] for m in moves), default=None),
        "violations": len(viol),
        "collisions": sum(bool(m["collisions"]) for m in moves)
        + len(robot["static_collisions"]),
        "failed_moves": sum(m["failed"] for m in moves),
        "misrouted": sum(m["misrouted"] for m in moves),
        "misroute_rate": sum(m["misrouted"] for m in moves) / n if n else None,
        "landed_in_bin_rate": sum(m["landed_in_bin"] for m in moves) / n if n else None,
        "sim_time_s": total_t,
        "wall_s": robot["wall_s"],
        "real_time_factor": total_t / robot["wall_s"] if robot["wall_s"] else None,
    }
    return {"summary": summary, "per_class": per_class, "per_bin": per_bin,
            "contamination": contamination, "violations": viol}


def slot_costs(layout: Layout, limits: Limits, classes: list[str]) -> np.ndarray:
    """Measured energy (J) of one cycle for each (class mass, slot), shape (k, k)."""
    cell = Cell(layout, limits)
    try:
        costs = np.zeros((len(classes), len(classes)))
        for i, c in enumerate(classes):
            for j, slot in enumerate(classes):
                costs[i, j] = _cycle(cell, layout, slot, MASSES.get(c, DEFAULT_MASS))["energy_j"]
    finally:
        cell.close()
    return costs


def optimal_assignment(frequencies: dict[str, float], costs: np.ndarray,
                       classes: list[str]) -> dict[str, str]:
    """Class -> slot minimising expected energy sum_c f_c * cost[c, slot] (linear assignment)."""
    from scipy.optimize import linear_sum_assignment

    weights = np.array([frequencies.get(c, 0.0) for c in classes])[:, None] * costs
    rows, cols = linear_sum_assignment(weights)
    return {classes[r]: classes[c] for r, c in zip(rows, cols)}
