"""Archives of the format before the log (``chain.json``, entries linked by name and
results sha256): verified the old way, and converted once, keeping their history."""

from __future__ import annotations

import json
import os

from audit.core.provenance import sha256_file, utc_now
from reports.archive_log import ArchiveError

_ENTRY_FILE = "entry.json"
_LEGACY_CHAIN = "chain.json"
_LOG = "chain.jsonl"


def _sha_or_none(path) -> str | None:
    try:
        return sha256_file(path)
    except OSError:
        return None


def verify(archive) -> list[str]:
    """The chain.json format: entries linked by name and results sha256."""
    problems = []
    prev = None
    for e in archive.entries():
        try:
            rec = json.loads((e / _ENTRY_FILE).read_text(encoding="utf-8"))
            recorded, recorded_prev = rec["results_sha256"], rec["previous"]
        except (RecursionError, OSError, ValueError, KeyError, TypeError):
            problems.append(f"{e.name}: entry.json is unreadable or truncated")
            prev = e
            continue
        if _sha_or_none(e / "results.json") != recorded:
            problems.append(f"{e.name}: results.json was edited or removed")
        expected_prev = prev.name if prev else None
        if recorded_prev != expected_prev:
            problems.append(f"{e.name}: previous entry should be {recorded_prev!r} but is "
                            f"{expected_prev!r} (an entry was inserted or deleted)")
        elif prev is not None and rec.get("previous_results_sha256") != _sha_or_none(
                prev / "results.json"):
            problems.append(f"{e.name}: previous entry {prev.name} does not match the "
                            "hash recorded here")
        prev = e
    try:
        c = json.loads((archive.root / _LEGACY_CHAIN).read_text(encoding="utf-8"))
        entries = archive.entries()
        head = entries[-1] if entries else None
        if c.get("head") != (head.name if head else None) or c.get("count") != len(entries) \
                or c.get("head_results_sha256") != (
                    _sha_or_none(head / "results.json") if head else None):
            problems.append(f"chain.json names head {c.get('head')!r} of {c.get('count')} "
                            f"entries, which the folders do not match (entries deleted, "
                            "added or edited outside the tool)")
    except (RecursionError, OSError, ValueError, AttributeError):
        problems.append("chain.json is unreadable")
    return problems


def convert(archive) -> str:
    problems = verify(archive)
    if problems:
        raise ArchiveError(f"archive {archive.root} (old format) cannot be converted: "
                           f"{problems[0]}", "restore it from a backup or start a new "
                           "archive folder")
    entries = archive.entries()
    lines: list[dict] = []
    for folder in entries:
        manifest_sha = archive._seal(folder)
        lines.append(archive.append({"kind": "entry", "entry": folder.name,
                                  "manifest_sha256": manifest_sha,
                                  "archived_at": utc_now(),
                                  "converted_from": _LEGACY_CHAIN}, lines))
    os.replace(archive.root / _LEGACY_CHAIN, archive.root / f".{_LEGACY_CHAIN}.converted")
    return (f"archive {archive.root}: converted {len(entries)} entries from chain.json to "
            f"the append-only log {_LOG} (history kept)")
