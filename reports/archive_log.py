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


TORN = "ends in a torn line"


def _complete(rec: dict) -> bool:
    """A parsed line whose link matches its fields: whole, whatever its line ending."""
    if "v" in rec:
        return rec["link"] == record_link(rec)
    return all(isinstance(rec.get(k), str) for k in ("entry", "manifest_sha256")) and \
        rec["link"] == link_hash(rec["seq"], rec["entry"], rec["manifest_sha256"],
                                 rec["previous"])


def _line(chunk: bytes):
    """A chunk's record and why it is not a well-formed line (None when it is one)."""
    try:
        rec = json.loads(chunk.decode("utf-8"))
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        return None, str(exc)[:80]
    return rec, line_problem(rec)


def tail(raw: bytes) -> str:
    """How a log's bytes end: ``"clean"`` (empty, or a newline), ``"unterminated"`` (the
    last line is whole, only its newline is missing) or ``"torn"`` (a partial line: an
    append interrupted mid-write, or a log cut inside its last line)."""
    if not raw or raw.endswith(b"\n"):
        return "clean"
    rec, why = _line(raw[raw.rfind(b"\n") + 1:])
    return "unterminated" if why is None and _complete(rec) else "torn"


def parse(raw: bytes, name: str) -> tuple[list[dict], list[str]]:
    """The well-formed lines of a log's bytes, and problems reading it (``name`` is the
    log's file name).

    A last line whose newline is missing but whose link matches its fields is a whole
    line, and counted (stripping the final newline must not hide a revocation). A partial
    last line is a problem (:data:`TORN`): every command that appends repairs it first
    (:func:`repaired`), and until then nothing trusts the log."""
    lines, problems = [], []
    chunks = raw.split(b"\n")
    end = tail(raw)
    whole = chunks if end == "unterminated" else chunks[:-1]
    for n, chunk in enumerate(whole, start=1):
        rec, why = _line(chunk)
        if why:
            problems.append(f"{name} line {n} is not a valid log line ({why})")
            continue
        lines.append(rec)
    if end == "torn":
        problems.append(f"{name} {TORN} (line {len(chunks)}: an append interrupted mid-write, "
                        "or the log cut inside its last line); the next archive command that "
                        "appends cuts it off")
    return lines, problems


def repaired(raw: bytes) -> bytes | None:
    """The log's bytes with its end repaired (a lost newline restored, a partial last line
    cut off), or None when it ends clean."""
    end = tail(raw)
    if end == "clean":
        return None
    return raw + b"\n" if end == "unterminated" else raw[:raw.rfind(b"\n") + 1]
