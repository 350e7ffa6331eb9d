"""``audit sim``: replay an existing audit on the simulated arm and write its sim section."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--results", required=True, help="results.json (or its folder) to replay")
    p.add_argument("--layout", help="named layout (seed) or custom (from --config)")
    p.add_argument("--config", help="audit.toml whose [sim] section to use")
    p.add_argument("--shuffle", action="store_true", help="replay in a seeded random order")
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from audit.config import as_dict, load_config
    from audit.core.itemtable import attach_items
    from audit.core.progress import say
    from audit.core.results import load_results, write_results
    from audit.summary import summary_table
    from sim.section import simulate

    path = Path(args.results)
    path = path / "results.json" if path.is_dir() else path
    results = load_results(path)
    sim_cfg = as_dict(load_config(args.config).sim) if args.config else \
        dict(results["config"]["sim"])
    if args.layout:
        sim_cfg["layout"] = args.layout
    if args.shuffle:
        sim_cfg["shuffle"] = True
    with_items = attach_items(results, path.parent)
    n_eval = sum(i.get("split") == "eval" for i in with_items["items"])
    say(f"replaying the {n_eval} evaluation items on the simulated arm", args.quiet)
    results["sim"] = simulate(with_items, sim_cfg, results["seed"], progress=not args.quiet)
    write_results(results, path)
    report = path.parent / "report.html"
    if report.exists():
        from reports.render import write_report

        write_report(load_results(path), path.parent, report)
    s = results["sim"]["summary"]
    lo = results["sim"].get("layout_optimisation") or {}
    print(summary_table(results))
    print(f"  energy per pick {s['energy_per_pick_j']:.1f} J, "
          f"{s['picks_per_minute']:.1f} picks/min, {s['violations']} violations, "
          f"real-time factor {s['real_time_factor']:.0f}x")
    if lo.get("measured_saving") is not None:
        print(f"  optimised layout saves {100 * lo['measured_saving']:.1f} % of measured energy "
              "(seed paper claims 25-30 %)")
    print(f"results: {path.resolve()}")
    return 0
