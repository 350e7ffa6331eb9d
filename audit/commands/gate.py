"""``audit gate``: check a results.json against threshold rules; exit 1 when a rule fails."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", help="results.json (or the folder holding it)")
    p.add_argument("--rules", help="rules TOML (default: the shipped audit/rules/default.toml)")
    p.add_argument("--baseline", help="baseline results.json for change rules, or 'approved' "
                   "for the approved entry of --archive")
    p.add_argument("--archive", help="archive folder (for --baseline approved)")
    p.add_argument("--junit", help="write JUnit XML here, one test case per rule")
    p.add_argument("--strict", action="store_true", help="warnings fail the gate too")
    p.add_argument("--list-metrics", action="store_true",
                   help="print the metric paths this results.json offers and exit")


def load_baseline(spec: str | None, archive: str | None) -> dict | None:
    """The baseline results: a file, or the archive's approved entry."""
    from audit.errors import ConfigError
    from audit.results import load_results

    if not spec:
        return None
    if spec == "approved":
        if not archive:
            raise ConfigError("--baseline approved needs --archive DIR")
        from reports.archive import Archive

        entry = Archive(archive).approved()
        if entry is None:
            return None
        return load_results(entry / "results.json")
    return load_results(spec)


def apply_gate(results: dict, rules: tuple[list[dict], str], baseline_spec, archive,
               strict: bool) -> dict:
    """Evaluate ``rules`` (from :func:`audit.gate.load_rules`); the outcome for results.json."""
    from audit.gate import evaluate

    rules, source = rules
    baseline = load_baseline(baseline_spec, archive)
    outcome = evaluate(results, rules, baseline, strict=strict)
    outcome["rules_file"] = source
    if baseline_spec and baseline is None:
        outcome["warnings"].append("no approved baseline in the archive; change rules skipped")
    return outcome


def write_junit(outcome: dict, path) -> None:
    from pathlib import Path

    from audit.files import atomic_write_text
    from audit.gate import junit_xml

    atomic_write_text(Path(path), junit_xml(outcome))


def run(args: argparse.Namespace) -> int:
    from audit import status_codes
    from audit.gate import format_table, load_rules, metric_names, metric_namespace
    from audit.results import load_results

    # The rules first: a bad rules file is refused before any results are read.
    rules = None if args.list_metrics else load_rules(args.rules)
    if args.junit:
        from audit.files import check_output_file

        check_output_file(args.junit, "--junit")
    results = load_results(args.results)
    if rules is None:
        print("\n".join(metric_names(metric_namespace(results))))
        return status_codes.SUCCESS
    outcome = apply_gate(results, rules, args.baseline, args.archive, args.strict)
    print(format_table(outcome))
    if args.junit:
        write_junit(outcome, args.junit)
    return status_codes.GATE_FAILED if outcome["status"] == "fail" else status_codes.SUCCESS
