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
from sim.variation import MASS_MEDIAN_KG

#: Median single-item masses, kg (the distributions are in :mod:`sim.variation`).
MASSES = MASS_MEDIAN_KG
DEFAULT_MASS = 0.10
#: The "true class" of an unlabelled item (its per-class row in the sim section).
UNLABELLED = "(unlabelled)"
#: Start of the first cycle of a stream: the arm at home.
HOME_START = "home"
#: Pick-offset samples measured per distinct cycle when item variation is on.
SAMPLES_PER_CYCLE = 2
#: Fields of a measured cycle that differ between cycles (the rest is per item).
CYCLE_FIELDS = ("energy_j", "duration_s", "path_m", "peak_tcp_speed", "peak_joint_speed",
                "peak_joint_torque", "joint_limit_hits", "collisions", "reach_error_m",
                "reached", "budget_exhausted", "landed_in_bin", "trace_xy")


def route(item: dict, threshold: float | None) -> str:
    """The bin an item goes to: its predicted class, or review when unsure.

    The threshold applies to the confidence the calibration check chose for review
    (``confidence_review``; results of schema 1.0 have only the calibrated one).
    """
    conf = item.get("confidence_review", item["confidence_calibrated"])
    if threshold is not None and conf < threshold:
        return REVIEW
    return item["pred"]


def _cycle(cell: Cell, layout: Layout, bin_name: str, mass: float,
           offset: tuple[float, float] = (0.0, 0.0)) -> dict:
    """Pick at the pick point (plus ``offset`` within the pick zone, m), carry to
    ``bin_name``, release: one item's moves."""
    px, py = layout.metres(layout.pick)
    px, py = px + float(offset[0]), py + float(offset[1])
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


def _item_record(item: dict, bin_name: str, cycle: dict, layout: Layout, mass: float) -> dict:
    bx, by = layout.bins[bin_name]
    rec = {k: cycle[k] for k in CYCLE_FIELDS}  # shared lists: never mutated
    known = item["true"] is not None  # an unlabelled manifest row: misroutes unknown
    rec.update({"item_id": item["id"], "true": item["true"] if known else UNLABELLED,
                "pred": item["pred"],
                "bin": bin_name, "misrouted": known and bin_name not in (item["true"], REVIEW),
                "seed_proxy_energy": seed_proxy_energy(bx, by), "failed": not cycle["reached"],
                "mass_kg": float(mass), "sha256": item.get("sha256") or ""})
    return rec


def _robot(cell: Cell, wall_s: float) -> dict:
    return {"velocity_limit": cell.vmax.tolist(), "effort_limit": cell.effort.tolist(),
            "static_collisions": cell.static_collisions, "wall_s": wall_s}


def stream_draws(items: list[dict], order, seed: int, vary: bool):
    """Per item in replay order: the item, its mass (kg) and pick offset (m)."""
    from audit.core.accumulators import content_keys
    from sim.variation import draws

    seq = [items[int(k)] for k in (range(len(items)) if order is None else order)]
    keys = content_keys([i.get("sha256") or "" for i in seq],
                        [str(i.get("path", i["id"])) for i in seq])
    # An unlabelled item's mass is drawn for the class it was predicted as.
    mass, offsets = draws(keys, [i["true"] or i["pred"] for i in seq], seed, vary)
    return seq, keys, mass, offsets


def replay(items: list[dict], layout: Layout, limits: Limits, threshold: float | None,
           *, order: np.ndarray | None = None, mode: str = "full", vary: bool = False,
           seed: int = 0, table: CycleTable | None = None,
           progress: bool = False) -> tuple[list[dict], dict]:
    """Replay ``items`` (eval records of results.json) in ``order``.

    ``mode="full"`` runs every item's cycle one after another, the arm carrying
    its state from cycle to cycle. ``mode="distinct"`` measures each distinct
    cycle (start bin, routed bin, mass bucket; and a pick-offset sample when
    ``vary``) once, from the arm's state after a cycle into its start bin
    (:class:`CycleTable`), and gives every item the record of its cycle.

    Returns
    -------
    moves : list of dict
        One record per item: ids, classes, bin, mass, energies (J and the seed's
        proxy), duration, path, peaks, collisions, reach error, outcome.
    robot : dict
        The arm's URDF limits (velocity rad/s, effort N m) for the verdict.
    """
    seq, keys, mass, offsets = stream_draws(items, order, seed, vary)
    t0 = time.perf_counter()
    if mode == "distinct":
        table = table or CycleTable(layout, limits, seed)
        cycle_keys = distinct_keys(seq, keys, mass, threshold, vary)
        table.measure(sorted(set(cycle_keys)), progress=progress)
        moves = [_item_record(item, k[1], table.get(k), layout, mass[i])
                 for i, (item, k) in enumerate(zip(seq, cycle_keys))]
        return moves, {**table.robot, "wall_s": time.perf_counter() - t0,
                       "distinct_cycles": len(set(cycle_keys)),
                       "cycles_measured": table.n_measured}
    from audit.core.progress import bar

    cell = Cell(layout, limits)
    try:
        moves = []
        with bar(len(seq), f"arm cycles ({layout.name} layout)", not progress,
                 unit="pick") as advance:
            for i, item in enumerate(seq):
                bin_name = route(item, threshold)
                rec = _cycle(cell, layout, bin_name, mass[i], offsets[i])
                moves.append(_item_record(item, bin_name, rec, layout, mass[i]))
                advance(1)
        robot = _robot(cell, time.perf_counter() - t0)
    finally:
        cell.close()
    return moves, robot


def distinct_keys(seq: list[dict], keys: np.ndarray, mass: np.ndarray,
                  threshold: float | None, vary: bool) -> list[tuple]:
    """(start bin, routed bin, mass bucket, offset sample) of each item's cycle; sample
    -1 is the pick point itself (no item variation)."""
    from sim.variation import bucket_of

    buckets = bucket_of(mass)
    samples = (keys % np.uint64(SAMPLES_PER_CYCLE)).astype(int) if vary else np.full(
        len(seq), -1)
    out, start = [], HOME_START
    for item, b, k in zip(seq, buckets, samples):
        target = route(item, threshold)
        out.append((start, target, int(b), int(k)))
        start = target
    return out


class CycleTable:
    """Measured cycles of one layout, keyed by (start bin, target bin, mass bucket,
    offset sample); each measured once, in worker processes when there are many.

    A cycle is measured from the arm's state at the end of a cycle from home into
    its start bin (``canonical``), so a measurement does not depend on which cycle
    came before it in any stream; the replay's comparison with the full replay
    (bench/bench_sim.py) shows what that costs.
    """

    def __init__(self, layout: Layout, limits: Limits, seed: int = 0, workers: int = 1):
        self.layout, self.limits, self.seed, self.workers = layout, limits, seed, workers
        self.cycles: dict[tuple, dict] = {}
        self.robot: dict = {}
        self.n_measured = 0

    def get(self, key: tuple) -> dict:
        return self.cycles[key]

    def measure(self, keys: list[tuple], progress: bool = False) -> None:
        """Measure the keys not measured yet; a progress bar over them with ``progress``."""
        from audit.core.progress import bar

        todo = [k for k in keys if k not in self.cycles]
        if not todo and self.robot:
            return
        args = (self.layout, self.limits, self.seed)
        with bar(len(todo), "distinct arm cycles", not progress) as advance:
            if self.workers > 1 and len(todo) >= 8 * self.workers:
                import multiprocessing as mp

                # spawn: the audit's process may hold TensorFlow threads (fork would copy
                # them); each worker keeps one PyBullet client for all its chunks.
                ctx = mp.get_context("spawn")
                chunks = [todo[i:i + CHUNK] for i in range(0, len(todo), CHUNK)]
                with ctx.Pool(self.workers, initializer=_worker_cell, initargs=args) as pool:
                    for measured, robot in pool.imap_unordered(_measure_in_worker, chunks):
                        self.cycles.update(measured)
                        self.robot = robot
                        advance(len(measured))
            else:
                measurer = _Measurer(*args)
                try:
                    for key in todo:
                        self.cycles[key] = measurer.cycle(key)
                        advance(1)
                    self.robot = measurer.robot()
                finally:
                    measurer.close()
        self.n_measured += len(todo)


#: Cycles per task of a worker process (the progress bar advances per chunk).
CHUNK = 16


def _cycle_args(key: tuple, seed: int) -> tuple[float, tuple[float, float]]:
    """The mass (kg) and pick offset (m) a key's cycle is measured with."""
    from audit.core.accumulators import item_keys
    from sim.variation import PICK_ZONE_M, _uniforms, bucket_mass

    if len(key) == 6:  # an extreme cycle (extreme_keys): offset and mass are in the key
        return key[5], key[4]
    if key[3] < 0:
        return bucket_mass(key[2]), (0.0, 0.0)
    # Antithetic samples: sample 1 is sample 0 mirrored through the zone's centre, so
    # the part of the cost linear in the offset averages out over the two.
    h = item_keys([repr(key[:3])])
    sign = 1.0 if key[3] % 2 == 0 else -1.0
    return bucket_mass(key[2]), (sign * float(_uniforms(h, seed, 4)[0] - 0.5) * PICK_ZONE_M[0],
                                 sign * float(_uniforms(h, seed, 5)[0] - 0.5) * PICK_ZONE_M[1])


class _Measurer:
    """One PyBullet client measuring cycles, each from its start bin's canonical state."""

    def __init__(self, layout: Layout, limits: Limits, seed: int):
        self.layout, self.seed = layout, seed
        self.cell = Cell(layout, limits)
        self.home = self.cell.state()
        self.canonical: dict[str, np.ndarray] = {}

    def cycle(self, key: tuple) -> dict:
        cell, start = self.cell, key[0]
        if start == HOME_START:
            cell.set_state(self.home)
        else:
            if start not in self.canonical:
                cell.set_state(self.home)
                _cycle(cell, self.layout, start, DEFAULT_MASS)
                self.canonical[start] = cell.state()
            cell.set_state(self.canonical[start])
        return _cycle(cell, self.layout, key[1], *_cycle_args(key, self.seed))

    def robot(self) -> dict:
        return _robot(self.cell, 0.0)

    def close(self) -> None:
        self.cell.close()


_WORKER: dict = {}


def _worker_cell(layout: Layout, limits: Limits, seed: int) -> None:
    _WORKER["measurer"] = _Measurer(layout, limits, seed)


def _measure_in_worker(keys: list[tuple]) -> tuple[dict, dict]:
    m = _WORKER["measurer"]
    return {k: m.cycle(k) for k in keys}, m.robot()


def extreme_keys(moves: list[dict], layout: Layout) -> list[tuple]:
    """One extreme cycle per distinct (start, bin) pair of a stream: the heaviest item
    routed there (99.9th percentile of its class's mass) picked at the pick-zone corner
    farthest from the bin. Key: (start, bin, -1, -2, offset, mass)."""
    from sim.variation import extreme_mass, farthest_corner

    heaviest: dict[tuple, float] = {}
    start = HOME_START
    for m in moves:
        pair = (start, m["bin"])
        cls = m["pred"] if m["true"] == UNLABELLED else m["true"]
        heaviest[pair] = max(heaviest.get(pair, 0.0), extreme_mass(cls))
        start = m["bin"]
    pick = layout.metres(layout.pick)
    bins = layout.bins_m()
    return [(a, b, -1, -2, farthest_corner(pick, bins[b]), mass)
            for (a, b), mass in sorted(heaviest.items())]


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
        per_bin[b] = {"n": len(ms), "foreign": sum(m["true"] not in (b, UNLABELLED)
                                                   for m in ms)}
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
