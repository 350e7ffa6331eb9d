"""The PyBullet arm replay: proxy energy, reach, collisions, energy, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from audit.core.errors import ConfigError
from sim.arm import Cell, Limits
from sim.layouts import REVIEW, SEED, Layout, seed_proxy_energy, validate_layout
from sim.replay import aggregate, optimal_assignment, replay, route


def test_seed_proxy_energy_exact_values():
    assert round(seed_proxy_energy(10, 4), 2) == 8.62
    assert seed_proxy_energy(3, 4) == pytest.approx(4.0)
    assert seed_proxy_energy(0, 0) == 0.0


def _layout(bins, pick=(0.45, -0.2), side=0.14):
    return Layout("test", 1.0, pick, {**bins}, side)


def _items(classes, n=3):
    return [{"id": k, "true": c, "pred": c, "confidence_calibrated": 0.99}
            for k, c in enumerate(classes * n)]


def test_reachable_bin_is_reached_within_tolerance():
    layout = _layout({"glass": (0.5, 0.2), REVIEW: (0.0, -0.55)})
    moves, robot = replay(_items(["glass"], 2), layout, Limits(), 0.5)
    assert all(m["reached"] and m["reach_error_m"] < 0.02 for m in moves)
    assert all(m["landed_in_bin"] and not m["collisions"] for m in moves)
    agg = aggregate(moves, robot, Limits(), layout)
    assert agg["summary"]["violations"] == 0 and agg["summary"]["energy_per_pick_j"] > 0


def test_unreachable_bin_is_a_failed_move_record():
    layout = _layout({"glass": (1.6, 0.0), REVIEW: (0.0, -0.55)})
    moves, robot = replay(_items(["glass"], 1), layout, Limits(max_steps_per_move=600), 0.5)
    assert moves[0]["failed"] and moves[0]["reach_error_m"] > 0.5
    viol = aggregate(moves, robot, Limits(), layout)["violations"]
    assert any(v["kind"] == "unreachable / failed move" and v["item_id"] == 0 for v in viol)


def test_energy_grows_with_distance():
    near = _layout({"glass": (0.45, 0.15), REVIEW: (0.0, -0.55)})
    far = _layout({"glass": (-0.1, 0.65), REVIEW: (0.0, -0.55)})
    e_near = replay(_items(["glass"], 1), near, Limits(), 0.5)[0][0]["energy_j"]
    e_far = replay(_items(["glass"], 1), far, Limits(), 0.5)[0][0]["energy_j"]
    assert e_far > e_near > 0


def test_bin_inside_the_arm_base_is_a_collision():
    layout = _layout({"glass": (0.0, 0.0), REVIEW: (0.0, -0.55)}, side=0.3)
    moves, robot = replay(_items(["glass"], 1), layout, Limits(max_steps_per_move=600), 0.5)
    viol = aggregate(moves, robot, Limits(), layout)["violations"]
    assert any(v["kind"].startswith("collision with glass") for v in viol)


def test_same_seed_same_numbers():
    a = replay(_items(["glass", "metal"], 2), SEED, Limits(), 0.5)[0]
    b = replay(_items(["glass", "metal"], 2), SEED, Limits(), 0.5)[0]
    assert a == b


def test_tcp_speed_limit_is_a_violation_when_set():
    layout = _layout({"glass": (0.5, 0.2), REVIEW: (0.0, -0.55)})
    moves, robot = replay(_items(["glass"], 1), layout, Limits(), 0.5)
    slow = Limits(tcp_speed_limit=0.25)
    assert any(v["kind"] == "TCP speed" for v in aggregate(moves, robot, slow,
                                                           layout)["violations"])


def test_routing_and_misroutes():
    assert route({"pred": "glass", "confidence_calibrated": 0.4}, 0.5) == REVIEW
    assert route({"pred": "glass", "confidence_calibrated": 0.6}, 0.5) == "glass"
    items = [{"id": 0, "true": "glass", "pred": "metal", "confidence_calibrated": 0.9},
             {"id": 1, "true": "metal", "pred": "metal", "confidence_calibrated": 0.9}]
    moves, robot = replay(items, SEED, Limits(), 0.5)
    agg = aggregate(moves, robot, Limits(), SEED)
    assert [m["misrouted"] for m in moves] == [True, False]
    assert agg["contamination"]["metal"] == pytest.approx(0.5)


def test_layout_validation():
    with pytest.raises(ConfigError, match="overlap"):
        validate_layout(_layout({"glass": (0.5, 0.2), "metal": (0.55, 0.2),
                                 REVIEW: (0, -0.5)}), ["glass", "metal"])
    with pytest.raises(ConfigError, match=r"no bin for \['metal'\]"):
        validate_layout(_layout({"glass": (0.5, 0.2), REVIEW: (0, -0.5)}), ["glass", "metal"])


def test_linear_assignment_puts_the_frequent_class_in_the_cheap_slot():
    import numpy as np

    classes = ["a", "b"]
    costs = np.array([[10.0, 1.0], [10.0, 1.0]])  # slot "b" is cheaper for everyone
    assert optimal_assignment({"a": 0.9, "b": 0.1}, costs, classes) == {"a": "b", "b": "a"}


def test_cell_urdf_limits_are_read():
    cell = Cell(SEED, Limits())
    try:
        assert len(cell.vmax) == 7 and math.isclose(cell.vmax[0], 2.175)
        assert math.isclose(cell.effort[0], 87.0)
    finally:
        cell.close()


def test_audit_run_includes_the_sim_section(tmp_path, tiny_model_file):
    from audit.cli import main
    from audit.core.results import load_results
    from tests.conftest import load_with_items, make_folder

    data = make_folder(tmp_path / "eval", per_class=5, seed=2)
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(tmp_path / "o"), "--quiet"]) == 0
    res = load_with_items(tmp_path / "o")
    sim = res["sim"]
    n_eval = sum(i["split"] == "eval" for i in res["items"])
    assert sim["summary"]["items"] == n_eval == len(sim["moves"])
    assert sim["summary"]["seed_plastic_proxy"] == pytest.approx(8.6163, abs=1e-4)
    assert "measured_saving" in sim["layout_optimisation"]
    html = (tmp_path / "o" / "report.html").read_text()
    assert "Cell top view" in html and "reproduced" in html
    # audit sim replays an existing results.json again, identically, into a new folder;
    # the audit it read is left as it was.
    before = res["sim"]["moves"]
    original = (tmp_path / "o" / "results.json").read_bytes()
    assert main(["sim", "--results", str(tmp_path / "o"), "--out", str(tmp_path / "again"),
                 "--quiet"]) == 0
    assert load_results(tmp_path / "again")["sim"]["moves"] == before
    assert (tmp_path / "o" / "results.json").read_bytes() == original
    assert "Cell top view" in (tmp_path / "again" / "report.html").read_text()
    assert main(["report", str(tmp_path / "again"), "--out", str(tmp_path / "r.html")]) == 0


def _stream(n: int, seed: int = 0) -> list[dict]:
    import numpy as np

    classes = ["cardboard", "glass", "metal", "paper", "plastic", "trash"]
    rng = np.random.default_rng(seed)
    true = rng.integers(0, 6, n)
    pred = np.where(rng.uniform(size=n) < 0.8, true, rng.integers(0, 6, n))
    return [{"id": k, "path": f"{classes[t]}/{k}.jpg", "true": classes[t],
             "pred": classes[p], "confidence_calibrated": float(c)}
            for k, (t, p, c) in enumerate(zip(true, pred, rng.uniform(0.5, 1, n)))]


def test_distinct_cycles_agree_with_the_full_replay():
    items = _stream(40)
    full, robot_f = replay(items, SEED, Limits(), 0.6, mode="full")
    dist, robot_d = replay(items, SEED, Limits(), 0.6, mode="distinct")
    assert robot_d["distinct_cycles"] < len(items)
    e_full = sum(m["energy_j"] for m in full)
    e_dist = sum(m["energy_j"] for m in dist)
    assert abs(e_dist / e_full - 1) < 0.03
    assert [m["bin"] for m in full] == [m["bin"] for m in dist]
    v_full = aggregate(full, robot_f, Limits(), SEED)["summary"]["violations"]
    v_dist = aggregate(dist, robot_d, Limits(), SEED)["summary"]["violations"]
    assert v_full == v_dist


def test_cycles_measured_in_workers_equal_cycles_measured_here():
    from sim.replay import CycleTable, distinct_keys, stream_draws

    items = _stream(60, seed=1)
    seq, keys, mass, _ = stream_draws(items, None, 0, True)
    wanted = sorted(set(distinct_keys(seq, keys, mass, 0.6, True)))[:20]
    here, there = CycleTable(SEED, Limits(), 0, 1), CycleTable(SEED, Limits(), 0, 2)
    here.measure(wanted)
    there.measure(wanted)
    for k in wanted:
        assert here.get(k)["energy_j"] == there.get(k)["energy_j"], k


def test_item_variation_gives_intervals_and_extremes():
    from audit.config import sim_settings
    from sim.section import simulate

    res = {"model": {"classes": ["cardboard", "glass", "metal", "paper", "plastic", "trash"]},
           "items": [{**i, "split": "eval"} for i in _stream(30, seed=2)],
           "checks": {"calibration": {"reject_threshold": 0.6}}}
    sec = simulate(res, sim_settings(optimise_layout=False, mode="distinct"), 0)
    s, ci = sec["summary"], sec["intervals"]["overall"]
    lo, hi = ci["energy_per_pick_j_ci"]
    assert lo < s["energy_per_pick_j"] < hi
    assert ci["picks_per_minute_ci"][0] < s["picks_per_minute"] < ci["picks_per_minute_ci"][1]
    assert set(sec["intervals"]["per_class"]) == set(sec["per_class"])
    masses = {m["mass_kg"] for m in sec["moves"]}
    assert len(masses) > 10  # seeded per item, not one constant per class
    assert sec["extremes"]["cycles"] >= 1 and sec["extremes"]["heaviest_kg"] > 0.35
    again = simulate(res, sim_settings(optimise_layout=False, mode="distinct"), 0)
    assert again["summary"]["energy_per_pick_j"] == s["energy_per_pick_j"]


@pytest.mark.parametrize("mode, vary", [("distinct", True), ("distinct", False),
                                        ("full", False)])
def test_layout_optimisation_on_a_real_audits_records(tmp_path, tiny_model_file, mode, vary):
    """A real audit's stream, where some classes are never routed (the tiny model predicts
    few classes): every cycle the optimiser costs is measured, in both modes."""
    from audit.cli import main
    from audit.config import sim_settings
    from sim.section import simulate
    from tests.conftest import load_with_items, make_folder

    data = make_folder(tmp_path / "eval", per_class=5, seed=3)
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(tmp_path / "o"), "--quiet", "--no-sim", "--no-report"]) == 0
    res = load_with_items(tmp_path / "o")
    sec = simulate(res, sim_settings(optimise_layout=True, mode=mode, variation=vary,
                                    workers=1), 0)
    opt = sec["layout_optimisation"]
    assert set(opt["assignment"]) == set(res["model"]["classes"])
    assert all(np.isfinite(v) for row in opt["slot_cycle_energy_j"].values()
               for v in row.values())
    assert sec["intervals"]["overall"]["energy_per_pick_j_ci"][0] is not None
