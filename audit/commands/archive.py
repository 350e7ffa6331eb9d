"""``audit archive ACTION DIR``: browse, check and sign off the reviewer archive."""

from __future__ import annotations

import argparse

_ACTIONS = (
    ("list", "one line per archived audit, the approved one marked"),
    ("show", "an entry's record, summary and approval status"),
    ("verify", "check every file, the hash chain, and every approval's signature"),
    ("approve", "sign an entry off as the approved baseline (a signed line in the log)"),
    ("revoke", "withdraw an approval (a signed line in the log)"),
    ("init", "set the first allowed signers (who may approve) of an archive"),
    ("signers", "replace the allowed signers (signed by a current signer)"),
    ("index", "regenerate index.html (derived from the entries; never trusted)"),
    ("export-signature", "write a signed log line's message and SSHSIG signature as files, "
     "for `ssh-keygen -Y verify`"),
)
_SIGNERS_HELP = ("an allowed_signers file kept outside the archive (ssh-keygen format); "
                 "wins over the archive's own list")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, text in _ACTIONS:
        a = sub.add_parser(name, help=text, description=text, allow_abbrev=False)
        a.add_argument("archive", help="archive folder")
        if name in ("show", "approve"):
            a.add_argument("entry", help="entry name, a unique prefix, its number (2 for "
                           "000002-...) or 'latest'")
        if name == "revoke":
            a.add_argument("entry", help="the approved entry (or the log line number of the "
                           "approval)")
        if name == "signers":
            a.add_argument("file", help="the new allowed_signers file")
        if name == "export-signature":
            a.add_argument("line", type=int, help="the log line number (as `archive show` and "
                           "`approve` print it)")
            a.add_argument("--out", default=".", help="folder to write LINE.msg and "
                           "LINE.msg.sig into (default: the current folder; never inside the "
                           "archive)")
        if name in ("approve", "revoke", "signers"):
            a.add_argument("--key", required=True, help="your OpenSSH ed25519 private key "
                           "(passphrase from WASTE_AUDIT_KEY_PASSPHRASE or asked on a "
                           "terminal)")
        if name in ("approve", "revoke"):
            a.add_argument("--note", help="why (kept in the signed record)")
        if name == "init":
            a.add_argument("--allowed-signers", required=True,
                           help="allowed_signers file: `name@example ssh-ed25519 AAAA...` "
                           "per reviewer")
        elif name in ("list", "show", "verify", "approve", "revoke", "index"):
            a.add_argument("--allowed-signers", help=_SIGNERS_HELP)
        if name == "verify":
            a.add_argument("--attestation-signers", help="the keys that sign attestations "
                           "(`audit run --sign`): each entry's attestation must be signed by "
                           "one of them")
            a.add_argument("--head", help="a head hash printed by an earlier verify (or by CI): "
                           "check that the archive still extends it")


def _approval_line(state, name: str) -> str:
    if not state.valid:
        return f"approval: cannot be trusted ({state.problems[0]})"
    if state.entry == name:
        rec = state.record
        note = f", note: {rec['note']}" if rec.get("note") else ""
        return (f"approval: APPROVED baseline, signed by {state.approved_by} "
                f"({rec['signer']['fingerprint']}) at {rec['at']}{note}")
    revoked = [r for n, r in state.approvals.items() if r["entry"] == name
               and n in state.revoked]
    if revoked:
        return "approval: approved once, revoked since"
    if state.legacy is not None and state.legacy.get("entry") == name:
        return "approval: unsigned approval (older format); not used as a baseline"
    return "approval: not approved"


def _list(archive, state) -> None:
    approved = state.entry if state.valid else None
    for e in archive.entries():
        s = archive.summary(e)
        name = e.name.removeprefix(".tmp-")
        mark = f" [approved by {state.approved_by}]" if approved == name else ""
        if state.legacy is not None and state.legacy.get("entry") == name and not mark:
            mark = " [unsigned approval, older format]"
        if s is None:
            print(f"{name}  [DAMAGED: entry.json missing or unreadable; run "
                  f"`audit archive verify`]")
            continue
        try:
            verdict = s["verdict"] or "not gated"
            if s["verdict"] and not s.get("verdict_enforced", True):
                verdict = f"not gated (would {s['verdict']})"
            acc, worst = _shown("accuracy", s["accuracy"]), _shown("worst_recall",
                                                                   s["worst_recall"])
            print(f"{name}  {s['model']}  acc {acc}  worst {s['worst_class']} {worst}  "
                  f"verdict {verdict}{mark}")
        except (KeyError, TypeError):
            print(f"{name}  [DAMAGED: summary fields missing; run `audit archive verify`]")
    if not state.valid:
        print(f"approval cannot be trusted: {state.problems[0]}")
    elif state.legacy is not None and state.entry is None:
        missing = state.legacy.get("entry") not in {e.name for e in archive.entries()}
        print(f"approved entry {state.legacy.get('entry')} is "
              + ("missing from the archive" if missing else "approved unsigned (older "
                 "format)"))


def _show(archive, state, name: str) -> int:
    import json

    from audit import status_codes

    e = archive.entry(name)
    plain = e.name.removeprefix(".tmp-")
    try:
        record = json.loads((e / "entry.json").read_text(encoding="utf-8"))
    except (RecursionError, OSError, ValueError):
        print(f"{plain}: entry.json missing or unreadable (run `audit archive verify`)")
        return status_codes.GATE_FAILED
    line = archive.entry_record(plain) or {}
    print(f"entry {plain} (log line {line.get('seq', '?')}, archived {line.get('archived_at')})")
    print(_approval_line(state, plain))
    print(f"attestation: {'present' if (e / 'attestation.intoto.json').is_file() else 'none'}")
    for key, value in (record.get("summary") or {}).items():
        print(f"  {key}: {_shown(key, value)}")
    return status_codes.SUCCESS


#: An entry summary's numbers -> the catalogue metric whose unit and format they take.
_SUMMARY_METRICS = {"accuracy": "performance.accuracy", "worst_recall": "fairness.worst_recall",
                    "ece": "calibration.ece", "ece_after": "calibration.ece_after",
                    "energy_per_pick_j": "sim.energy_per_pick_j"}


def _shown(key: str, value) -> str:
    """A summary value as the report prints it (numbers in their unit and format)."""
    from audit.core.metrics import finite_number, format_metric

    if key in _SUMMARY_METRICS and (value is None or finite_number(value)):
        return format_metric(_SUMMARY_METRICS[key], value)
    return str(value)


def _export_signature(archive, line: int, out: str) -> int:
    """The exact bytes a log line's signature covers and the signature, armored, so
    OpenSSH checks the sign-off without this tool."""
    from pathlib import Path

    from audit import status_codes
    from audit.core.files import OutputError, atomic_write_bytes, check_output_dir
    from audit.core.signing import armor
    from reports.archive import ArchiveError
    from reports.archive_log import canonical

    records, _ = archive.records()
    rec = next((r for r in records if r.get("seq") == line), None)
    if rec is None or not isinstance(rec.get("signature"), str):
        signed = [r["seq"] for r in records if isinstance(r.get("signature"), str)]
        raise ArchiveError(f"{archive.log_path}: line {line} is not a signed line",
                           f"signed lines: {', '.join(map(str, signed)) or 'none yet'}")
    folder = Path(out)
    if folder.resolve() == archive.root.resolve() or archive.root.resolve() in \
            folder.resolve().parents:
        raise OutputError(f"--out {folder} is inside the archive {archive.root}",
                          "give --out a folder outside it")
    check_output_dir(folder, "--out")
    msg = folder / f"archive-line-{line}.msg"
    atomic_write_bytes(msg, canonical(rec, "link", "signature"))
    atomic_write_bytes(msg.with_suffix(".msg.sig"), armor(rec["signature"]).encode("ascii"))
    signer = (rec.get("signer") or {}).get("identity", "IDENTITY")
    print(f"wrote {msg} and {msg}.sig ({rec.get('kind', 'signed')} line {line}, signed by "
          f"{signer}); check it with OpenSSH:")
    print(f"ssh-keygen -Y verify -f ALLOWED_SIGNERS -I {signer} -n waste-audit -s {msg}.sig "
          f"< {msg}")
    return status_codes.SUCCESS


def run(args: argparse.Namespace) -> int:
    from audit import status_codes
    from reports import approvals
    from reports.archive import Archive, ArchiveError

    archive = Archive(args.archive)
    if args.action == "init":
        archive.root.mkdir(parents=True, exist_ok=True)
        rec = approvals.init_signers(archive, args.allowed_signers)
        print(f"archive {archive.root}: allowed signers set (log line {rec['seq']}); only "
              "their signed approvals count from now on")
        return status_codes.SUCCESS
    if not archive.root.is_dir():
        raise ArchiveError(f"archive folder {archive.root} does not exist",
                           "create one with `audit run --archive DIR`")
    signers_file = getattr(args, "allowed_signers", None)
    if args.action in ("approve", "revoke", "signers"):
        from audit.core.signing import load_signing_key

        key = load_signing_key(args.key)
        if args.action == "approve":
            rec = approvals.approve(archive, args.entry, key, args.note, signers_file)
            print(f"approved {rec['entry']} as the baseline: signed by "
                  f"{rec['signer']['identity']} ({rec['signer']['fingerprint']}) at "
                  f"{rec['at']}, log line {rec['seq']}")
        elif args.action == "revoke":
            rec = approvals.revoke(archive, args.entry, key, args.note, signers_file)
            print(f"revoked the approval on log line {rec['revokes']} ({rec['entry']}), "
                  f"signed by {rec['signer']['identity']}")
        else:
            rec = approvals.set_signers(archive, args.file, key)
            print(f"allowed signers replaced (log line {rec['seq']}), signed by "
                  f"{rec['signer']['identity']}")
        return status_codes.SUCCESS
    if args.action == "index":
        print(f"wrote {archive.write_index(signers_file)}")
        return status_codes.SUCCESS
    if args.action == "export-signature":
        return _export_signature(archive, args.line, args.out)
    state = approvals.approval_state(archive, signers_file)
    if args.action == "list":
        _list(archive, state)
        return status_codes.SUCCESS
    if args.action == "show":
        return _show(archive, state, args.entry)
    problems = archive.verify(head=args.head, allowed_signers=signers_file,
                              attestation_signers=args.attestation_signers)
    for p in problems:
        print(f"TAMPERED: {p}")
    n = len(archive.entries())
    head = archive.head()
    if head:
        print(f"head {head}")
    for note in archive.notes():
        print(f"note: {note}")
    if problems:
        print(f"archive {archive.root}: {len(problems)} problem(s) in {n} entries")
        return status_codes.GATE_FAILED
    what = ("results files and the old-format chain intact (files other than results.json "
            "are covered once the next append converts the archive)" if archive.is_legacy()
            else "every file and the hash chain intact")
    signed = len(state.approvals)
    print(f"archive {archive.root}: {n} entries, {what}; {signed} signed approval(s) verified"
          + (f" against {state.signers_source}" if state.signers_source else "")
          + (f"; it extends head {args.head[:16]}…" if args.head else ""))
    return status_codes.SUCCESS
