"""``audit report``: render results.json into a self-contained HTML report."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", help="results.json (or the folder holding it)")
    p.add_argument("--out", help="HTML file to write (default: report.html beside results.json)")
    p.add_argument("--pdf", metavar="OUT.pdf",
                   help="also print the report to this PDF with headless Chromium (its print "
                        "stylesheet: no scroll boxes, a page per section)")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from audit.core.files import check_output_file
    from audit.core.results import load_results
    from reports.render import write_report

    path = Path(args.results)
    folder = path if path.is_dir() else path.parent
    from audit.core.itemtable import audit_files

    reads = audit_files(path)
    out = check_output_file(Path(args.out) if args.out else folder / "report.html", "--out",
                            reads)
    browser = None
    if args.pdf:
        from reports.pdf import find_browser

        pdf = check_output_file(Path(args.pdf), "--pdf", [*reads, out])
        browser = find_browser()  # refused before any work when there is none
    results = load_results(path)
    from audit.core.itemtable import attach_items

    problem = attach_items(results, folder, missing_ok=True).get("items_problem")
    if problem:  # the report still renders the aggregates, and says why the rest is missing
        print(f"audit: warning: item table unavailable, per-item views left out: {problem}",
              file=sys.stderr)
    from audit.core.itemtable import recompute_gaps

    for gap in recompute_gaps(results):
        print(f"audit: note: this schema {results.get('schema_version')} item table lacks {gap}",
              file=sys.stderr)
    written = write_report(results, folder, out)
    print(f"report: {written.resolve()} ({written.stat().st_size / 1024:.0f} KiB)")
    if args.pdf:
        from reports.pdf import print_pdf

        printed = print_pdf(written, pdf, browser)
        print(f"pdf: {printed.resolve()} ({printed.stat().st_size / 1024:.0f} KiB)")
    return 0
