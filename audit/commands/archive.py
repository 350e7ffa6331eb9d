"""``audit archive list|show|verify|approve``: browse and check the reviewer archive."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, text in (("list", "one line per archived audit"),
                       ("show", "an entry's record and summary"),
                       ("verify", "check the hash chain (edited, inserted or deleted entries)"),
                       ("approve", "mark an entry as the approved baseline")):
        a = sub.add_parser(name, help=text, description=text, allow_abbrev=False)
        a.add_argument("archive", help="archive folder")
        if name in ("show", "approve"):
            a.add_argument("entry", help="entry name (a unique prefix, or 'latest')")
        if name == "verify":
            a.add_argument("--head", help="a head hash printed by an earlier verify (or by CI): "
                           "check that the archive still extends it")


def run(args: argparse.Namespace) -> int:
    import json

    from audit import status_codes
    from reports.archive import Archive, ArchiveError

    archive = Archive(args.archive)
    if not archive.root.is_dir():
        raise ArchiveError(f"archive folder {archive.root} does not exist",
                           "create one with `audit run --archive DIR`")
    if args.action == "list":
        rec = archive.approved_record()
        approved = archive.approved()
        for e in archive.entries():
            s = archive.summary(e)
            name = e.name.removeprefix(".tmp-")
            mark = " [approved]" if approved == e else ""
            if s is None:
                print(f"{name}  [DAMAGED: entry.json missing or unreadable; run "
                      f"`audit archive verify`]")
                continue
            try:
                verdict = s["verdict"] or "not gated"
                if s["verdict"] and not s.get("verdict_enforced", True):
                    verdict = f"not gated (would {s['verdict']})"
                print(f"{name}  {s['model']}  acc {100 * s['accuracy']:.1f}%  worst "
                      f"{s['worst_class']} {100 * (s['worst_recall'] or 0):.1f}%  "
                      f"verdict {verdict}{mark}")
            except (KeyError, TypeError):
                print(f"{name}  [DAMAGED: summary fields missing; run `audit archive verify`]")
        if rec is not None and approved is None:
            print(f"approved entry {rec['entry']} is missing from the archive")
        return status_codes.SUCCESS
    if args.action == "show":
        e = archive.entry(args.entry)
        try:
            print(json.dumps(json.loads((e / "entry.json").read_text(encoding="utf-8")),
                             indent=1))
        except (OSError, ValueError):
            print(f"{e.name}: entry.json missing or unreadable (run `audit archive verify`)")
            return status_codes.GATE_FAILED
        return status_codes.SUCCESS
    if args.action == "approve":
        rec = archive.approve(args.entry)
        print(f"approved {rec['entry']} as the baseline ({rec['approved_by']}, "
              f"{rec['approved_at']})")
        return status_codes.SUCCESS
    problems = archive.verify(head=args.head)
    for p in problems:
        print(f"TAMPERED: {p}")
    n = len(archive.entries())
    head = archive.head()
    if head:
        print(f"head {head}")
    if problems:
        print(f"archive {archive.root}: {len(problems)} problem(s) in {n} entries")
        return status_codes.GATE_FAILED
    what = ("results files and the old-format chain intact (files other than results.json "
            "are covered once the next append converts the archive)" if archive.is_legacy()
            else "every file and the hash chain intact")
    print(f"archive {archive.root}: {n} entries, {what}"
          + (f"; it extends head {args.head[:16]}…" if args.head else ""))
    return status_codes.SUCCESS
