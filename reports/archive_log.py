"""The archive's log format: one JSON line per event, each linked to the one before.

A v2 line is ``{"v": 2, "seq", "kind", ...fields..., "previous", "link"}`` with ``link`` the
sha256 of the line's canonical JSON without the link, so every field is covered. Lines of
the format before v2 (no ``v``; the link covered seq, entry, manifest and previous only) are
accepted only before the first v2 line.
"""

from __future__ import annotations

import hashlib
import json
import re

from audit.core.errors import AuditError


class ArchiveError(AuditError):
    """An archive that is missing, locked too long, or inconsistent."""


GENESIS = "0" * 64
LOG_VERSION = 2
KINDS = ("entry", "approval", "revocation", "signers")
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


def link_hash(seq: int, entry: str, manifest_sha256: str, previous: str) -> str:
    """The chain link of a line of the format before v2 (four fields covered)."""
    text = f"{seq}\n{entry}\n{manifest_sha256}\n{previous}"
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def canonical(record: dict, *drop: str) -> bytes:
    """The bytes a link (and a signature) covers: sorted, compact JSON without ``drop``."""
    return json.dumps({k: v for k, v in record.items() if k not in drop}, sort_keys=True,
                      separators=(",", ":"), ensure_ascii=False).encode("utf-8")


def record_link(record: dict) -> str:
    """The link of a v2 line: the sha256 of every field but the link itself."""
    return hashlib.sha256(canonical(record, "link")).hexdigest()


def line_problem(rec) -> str | None:
    """Why a parsed log line is not a well-formed line (types included), or None."""
    if not isinstance(rec, dict):
        return "not a JSON object"
    for key, kind in (("seq", int), ("previous", str), ("link", str)):
        if not isinstance(rec.get(key), kind) or isinstance(rec.get(key), bool):
            return f"field {key!r} is missing or not a{'n integer' if kind is int else ' string'}"
    for key in ("previous", "link"):
        if not _HEX64.match(rec[key]):
            return f"field {key!r} is not a sha256"
    kind = rec.get("kind", "entry")
    if "v" in rec and (rec["v"] != LOG_VERSION or kind not in KINDS):
        return f"unknown version {rec.get('v')!r} or kind {kind!r}"
    if kind in ("entry", "approval", "revocation") and (
            not isinstance(rec.get("entry"), str) or not rec["entry"]
            or "/" in rec["entry"] or rec["entry"].startswith(".")):
        return "field 'entry' is missing or not an entry name"
    if kind in ("entry", "approval") and (not isinstance(rec.get("manifest_sha256"), str) \
                or not _HEX64.match(rec["manifest_sha256"])):
        return "field 'manifest_sha256' is not a sha256"
    return None


def parse(raw: bytes, name: str) -> tuple[list[dict], list[str]]:
    """The well-formed lines of a log's bytes, and problems reading it (``name`` is the
    log's file name). The last chunk, without its newline, is an append interrupted
    before its fsync returned: ignored."""
    lines, problems = [], []
    chunks = raw.split(b"\n")
    for n, chunk in enumerate(chunks[:-1], start=1):
        try:
            rec = json.loads(chunk.decode("utf-8"))
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            problems.append(f"{name} line {n} is not a valid log line ({str(exc)[:80]})")
            continue
        why = line_problem(rec)
        if why:
            problems.append(f"{name} line {n} is not a valid log line ({why})")
            continue
        lines.append(rec)
    return lines, problems
