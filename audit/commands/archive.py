"""``audit archive list|show|verify|approve``: browse and check the reviewer archive."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, text in (("list", "one line per archived audit"),
                       ("show", "an entry's record and summary"),
                       ("verify", "check the hash chain (edited, inserted or deleted entries)"),
                       ("approve", "mark an entry as the approved baseline")):
        a = sub.add_parser(name, help=text, description=text)
        a.add_argument("archive", help="archive folder")
        if name in ("show", "approve"):
            a.add_argument("entry", help="entry name (a unique prefix, or 'latest')")


def run(args: argparse.Namespace) -> int:
    import json

    from audit import status_codes
    from reports.archive import Archive, ArchiveError

    archive = Archive(args.archive)
    if not archive.root.is_dir():
        raise ArchiveError(f"archive folder {archive.root} does not exist",
                           "create one with `audit run --archive DIR`")
    if args.action == "list":
        approved = archive.approved()
        for e in archive.entries():
            s = json.loads((e / "entry.json").read_text(encoding="utf-8"))["summary"]
            mark = " [approved]" if approved == e else ""
            print(f"{e.name}  {s['model']}  acc {100 * s['accuracy']:.1f}%  worst "
                  f"{s['worst_class']} {100 * (s['worst_recall'] or 0):.1f}%  "
                  f"verdict {s['verdict'] or 'not gated'}{mark}")
        return status_codes.SUCCESS
    if args.action == "show":
        e = archive.entry(args.entry)
        print(json.dumps(json.loads((e / "entry.json").read_text(encoding="utf-8")), indent=1))
        return status_codes.SUCCESS
    if args.action == "approve":
        rec = archive.approve(args.entry)
        print(f"approved {rec['entry']} as the baseline ({rec['approved_by']}, "
              f"{rec['approved_at']})")
        return status_codes.SUCCESS
    problems = archive.verify()
    for p in problems:
        print(f"TAMPERED: {p}")
    n = len(archive.entries())
    if problems:
        print(f"archive {archive.root}: {len(problems)} problem(s) in {n} entries")
        return status_codes.GATE_FAILED
    print(f"archive {archive.root}: {n} entries, hash chain intact")
    return status_codes.SUCCESS
