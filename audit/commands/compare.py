"""``audit compare A B``: headline metrics of two audits side by side, regressions flagged.

Exit 0 when B has no significant regression against A, 1 when it has one (a
metric with a direction moved the bad way beyond its noise), 2 on bad input.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("a", help="results.json, an audit folder, or an archive entry folder")
    p.add_argument("b", help="the same, for the newer audit")
    p.add_argument("--html", help="also write the comparison as HTML here")


def run(args: argparse.Namespace) -> int:
    from audit import status_codes
    from audit.core.files import atomic_write_text
    from audit.core.itemtable import attach_items, results_folder
    from audit.core.results import load_results
    from reports.compare import compare, differences, format_table, render_html

    if args.html:
        from audit.core.files import check_output_file
        from audit.core.itemtable import audit_files

        check_output_file(args.html, "--html", [*audit_files(args.a), *audit_files(args.b)])
    import sys

    a, b = (attach_items(load_results(p), results_folder(p), missing_ok=True)
            for p in (args.a, args.b))
    for name, res in ((args.a, a), (args.b, b)):
        if res.get("items_problem"):  # said, as `audit report` says it: not a silent gap
            print(f"audit: warning: {name}: item table unavailable, per-item comparisons "
                  f"left out: {res['items_problem']}", file=sys.stderr)
    rows, method = compare(a, b)
    diffs = differences(a, b)
    print(format_table(rows, args.a, args.b, method, diffs))
    if args.html:
        atomic_write_text(args.html, render_html(rows, args.a, args.b, method, diffs))
    # Like the gate: 1 when B is significantly worse than A on a metric with a direction.
    return status_codes.GATE_FAILED if any(r["regression"] for r in rows) else \
        status_codes.SUCCESS
