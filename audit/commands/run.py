"""``audit run``: audit a classifier and write OUT/results.json."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="audit.toml (default: ./audit.toml if present, else the "
                   "embedded default)")
    p.add_argument("--model", dest="model_path", help="model file (.keras or .h5)")
    p.add_argument("--recipe", help="train a model with this recipe on --data first")
    p.add_argument("--data", help="evaluation folder, one sub-folder per class")
    p.add_argument("--ood", help="folder of materials the model never saw")
    p.add_argument("--baseline", help="results.json to normalise corruption errors (CE)")
    p.add_argument("--out", default="audit-out", help="output folder (default: audit-out)")
    p.add_argument("--seed", type=int)
    p.add_argument("--skip-bad", action="store_true", help="skip and record unreadable images")
    p.add_argument("--unsafe", action="store_true",
                   help="allow model files holding Python code (Lambda layers)")
    p.add_argument("--gate", action="store_true",
                   help="apply the gate rules at the end; exit 1 when a fail rule breaks")
    p.add_argument("--rules", help="gate rules TOML (default: [thresholds].rules_file or the "
                   "shipped rules)")
    p.add_argument("--strict", action="store_true", help="with --gate: warnings fail too")
    p.add_argument("--junit", help="with --gate: write JUnit XML here")
    p.add_argument("--quiet", action="store_true", help="no progress bars (for CI)")


def resolve_config(args: argparse.Namespace) -> tuple[dict, str]:
    """The effective config and where it came from."""
    from pathlib import Path

    from audit.config import DEFAULT_CONFIG, apply_overrides, load_config

    if args.config:
        source = args.config
    elif Path("audit.toml").is_file():
        source = "audit.toml"
    elif not (args.model_path or args.recipe or args.data):
        source = str(DEFAULT_CONFIG)
    else:
        source = None
    config = load_config(source)
    config = apply_overrides(
        config, model_path=args.model_path, recipe=args.recipe, data=args.data, ood=args.ood,
        baseline=args.baseline, seed=args.seed, skip_bad=args.skip_bad, unsafe=args.unsafe)
    return config, source or "(defaults and flags)"


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from audit.progress import say
    from audit.results import write_results
    from audit.runner import run_audit
    from audit.summary import summary_table

    config, source = resolve_config(args)
    say(f"config: {source}", args.quiet)
    out = Path(args.out)
    results = run_audit(config, out, quiet=args.quiet)
    outcome = None
    if args.gate:
        from audit.commands.gate import apply_gate, write_junit
        from audit.results import to_jsonable

        rules = args.rules or config["thresholds"]["rules_file"]
        outcome = apply_gate(to_jsonable(results), rules, config["robustness"]["baseline"],
                             None, args.strict)
        results["gate"] = outcome
    path = write_results(results, out / "results.json")
    print(summary_table(results))
    if outcome is not None:
        from audit.gate import format_table

        print(format_table(outcome))
        if args.junit:
            write_junit(outcome, args.junit)
    print(f"results: {path.resolve()}")
    if outcome is not None and outcome["status"] == "fail":
        from audit import status_codes

        return status_codes.GATE_FAILED
    return 0
