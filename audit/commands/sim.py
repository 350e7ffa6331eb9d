"""``audit sim``: replay an existing audit on the simulated arm, into a new output folder.

The audit it reads is never changed (it may be an archive entry, or an approved baseline):
``--out`` gets a copy of the audit (results.json with the new sim section, the item table,
the assets, the report rendered again), written aside and published whole like ``audit
run``'s, and replaced only when it is empty or an earlier output of the tool."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--results", required=True, help="results.json (or its folder) to replay")
    p.add_argument("--layout", help="named layout (seed) or custom (from --config)")
    p.add_argument("--config", help="audit.toml whose [sim] section to use")
    p.add_argument("--shuffle", action="store_true", help="replay in a seeded random order")
    p.add_argument("--out", default="sim-out", help="new output folder (default: sim-out); "
                   "never the audit it reads")
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    from audit.config import as_dict, load_config, sim_settings
    from audit.core.itemtable import attach_items
    from audit.core.outdir import Staging
    from audit.core.progress import say
    from audit.core.results import load_results, write_results
    from audit.summary import summary_table
    from sim.section import simulate

    path = Path(args.results)
    path = path / "results.json" if path.is_dir() else path
    out = _check_out(Path(args.out), path.parent)
    results = load_results(path)
    # One validator for both sources: a results.json edited by hand is checked like a file.
    recorded = as_dict(load_config(args.config).sim) if args.config else \
        (results.get("config") or {}).get("sim")
    changes = {k: v for k, v in (("layout", args.layout), ("shuffle", args.shuffle or None))
               if v is not None}
    sim_cfg = sim_settings(recorded, f"{args.config or path} [sim]", **changes)
    with_items = attach_items(results, path.parent)
    n_eval = sum(i.get("split") == "eval" for i in with_items["items"])
    say(f"replaying the {n_eval} evaluation items on the simulated arm", args.quiet)
    results["sim"] = simulate(with_items, sim_cfg, results["seed"], progress=not args.quiet)
    with Staging(out, "audit") as stage:
        _copy_audit(results, path.parent, stage.path)
        written = stage.path / "results.json"
        write_results(results, written)
        if (path.parent / "report.html").exists():
            from reports.render import write_report

            write_report(load_results(written), stage.path, stage.path / "report.html")
        stage.publish()
    path = out / "results.json"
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


def _check_out(out: Path, source: Path) -> Path:
    """``--out`` may be new, empty or an earlier output; never the audit read, a folder
    holding it, or a place inside an archive."""
    from audit.core.files import OutputError, archive_entry_of
    from audit.core.outdir import check_replaceable

    here, there = out.absolute(), source.absolute()
    if here == there or here in there.parents or there in here.parents:
        raise OutputError(f"--out {out} is (or holds, or is inside) the audit it replays "
                          f"({source}), which is never changed", "give --out a new folder")
    if archive_entry_of(out) is not None or (out.parent / "chain.jsonl").is_file():
        raise OutputError(f"--out {out} is inside an archive, which only the archive writes",
                          "give --out a folder outside the archive")
    check_replaceable(out)
    return out


def _copy_audit(results: dict, source: Path, target: Path) -> None:
    """The audit's own files beside the new results.json: the item table (its one file or
    every listed shard) and the assets the report shows. Its attestation is not copied:
    it signs the results.json before the replay."""
    import shutil

    from audit.core.itemtable import table_files

    files = [f for f, _ in table_files(results, source)] if results.get("items_table") else []
    for f in files:
        dst = target / f.relative_to(source)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dst)
    if (source / "assets").is_dir():
        shutil.copytree(source / "assets", target / "assets")
