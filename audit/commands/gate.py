"""``audit gate``: check a results.json against threshold rules; exit 1 when a rule fails."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", help="results.json (or the folder holding it)")
    p.add_argument("--rules", help="rules TOML (default: the shipped audit/rules/default.toml)")
    p.add_argument("--baseline", help="baseline results.json for change rules, or 'approved' "
                   "for the approved entry of --archive")
    p.add_argument("--archive", help="archive folder (for --baseline approved)")
    add_approval_arguments(p)
    p.add_argument("--junit", help="write JUnit XML here, one test case per rule")
    p.add_argument("--strict", action="store_true", help="warnings fail the gate too")
    p.add_argument("--list-metrics", action="store_true",
                   help="print the metric paths this results.json offers and exit")


def add_approval_arguments(p: argparse.ArgumentParser) -> None:
    """The flags that say which approvals of an archive are trusted (gate and run)."""
    p.add_argument("--allowed-signers", help="allowed_signers file kept outside the archive "
                   "(ssh-keygen format): only approvals signed by these keys count; wins "
                   "over the archive's own list")
    p.add_argument("--accept-unsigned", action="store_true",
                   help="use an unsigned approval of the older format (approved.json) as "
                   "the baseline; the gate's output says so")


def load_baseline(spec: str | None, archive: str | None, allowed_signers: str | None = None,
                  accept_unsigned: bool = False) -> tuple[dict | None, str | None]:
    """The baseline results (a file, or the archive's approved entry) and a note on it.

    An approval that exists but does not verify is an ArchiveError (exit 2), never
    "no baseline": see :func:`reports.approvals.trusted_baseline`."""
    from audit.core.errors import ConfigError
    from audit.core.results import load_results

    if not spec:
        return None, None
    if spec == "approved":
        if not archive:
            raise ConfigError("--baseline approved needs --archive DIR")
        from reports.approvals import trusted_baseline
        from reports.archive import Archive

        entry, note = trusted_baseline(Archive(archive), allowed_signers, accept_unsigned)
        if entry is None:
            return None, None
        return load_results(entry / "results.json"), f"baseline {entry.name}: {note}"
    return load_results(spec), None


def apply_gate(results: dict, rules: tuple[list[dict], str], baseline_spec, archive,
               strict: bool, allowed_signers: str | None = None,
               accept_unsigned: bool = False, baseline=None) -> dict:
    """Evaluate ``rules`` (from :func:`audit.gate.load_rules`); the outcome for results.json.

    ``baseline`` is :func:`load_baseline`'s answer when the caller has it already."""
    from audit.gate import evaluate

    rules, source = rules
    base, note = baseline if baseline is not None else load_baseline(
        baseline_spec, archive, allowed_signers, accept_unsigned)
    outcome = evaluate(results, rules, base, strict=strict)
    outcome["rules_file"] = source
    if note:
        outcome["baseline_note"] = note
        if "UNSIGNED" in note:
            outcome["warnings"].append(note)
    if baseline_spec and base is None:
        outcome["warnings"].append("no approved baseline in the archive; change rules skipped")
    return outcome


def write_junit(outcome: dict, path) -> None:
    from pathlib import Path

    from audit.core.files import atomic_write_text
    from audit.gate import junit_xml

    atomic_write_text(Path(path), junit_xml(outcome))


def run(args: argparse.Namespace) -> int:
    from audit import status_codes
    from audit.core.paths import metric_names, metric_namespace
    from audit.core.results import load_results
    from audit.gate import format_table, load_rules

    # The rules first: a bad rules file is refused before any results are read.
    rules = None if args.list_metrics else load_rules(args.rules)
    if args.junit:
        from pathlib import Path

        from audit.core.files import check_output_file
        from audit.core.itemtable import audit_files

        reads = [*audit_files(args.results), *([Path(args.rules)] if args.rules else [])]
        check_output_file(args.junit, "--junit", reads)
    results = load_results(args.results)
    if rules is None:
        from audit.core.metrics import lookup

        names = metric_names(metric_namespace(results))
        width = max([len(n) for n in names] + [6])
        print(f"{'metric':<{width}}  {'unit':<8}  {'better':<7}  label")
        for name in names:
            m = lookup(name)
            unit = {"fraction": "%", "1": "-"}.get(m.unit, m.unit) if m else "?"
            better = {"higher": "higher", "lower": "lower"}.get(m.direction, "-") if m else "?"
            print(f"{name:<{width}}  {unit:<8}  {better:<7}  {m.label if m else ''}")
        return status_codes.SUCCESS
    outcome = apply_gate(results, rules, args.baseline, args.archive, args.strict,
                         args.allowed_signers, args.accept_unsigned)
    print(format_table(outcome))
    if args.junit:
        write_junit(outcome, args.junit)
    return status_codes.GATE_FAILED if outcome["status"] == "fail" else status_codes.SUCCESS
