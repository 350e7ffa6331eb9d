"""Sign-offs bound to a reviewer: signed approvals, revocations and signers in the log.

An approval is never a file that is overwritten: it is a line of the archive's
append-only log (:mod:`reports.archive`), of kind ``approval``, holding the entry, its
manifest and results.json sha256, the signer (identity, key fingerprint, public key),
the time and a note, and an SSHSIG signature (:mod:`audit.core.signing`) over all of them
and the previous line's link. ``revocation`` lines withdraw an approval; ``signers``
lines set who may approve: the first (``audit archive init``) is the trust anchor, each
later one must be signed by a signer of the set before it. An ``--allowed-signers``
file kept outside the archive (in the repository, say) wins over the log's set.

The approved baseline is the latest valid approval not revoked. Fail closed: when any
approval, revocation or signers line does not verify, or the approved entry's files
changed since, there is no trusted baseline and the gate refuses (it never falls back
to "no baseline"). An ``approved.json`` (the format before) is an unsigned approval:
named by verify, refused as a baseline unless ``--accept-unsigned``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from audit.core.provenance import sha256_file, utc_now
from audit.core.signing import (
    Signer,
    SigningError,
    SigningKey,
    parse_allowed_signers,
    read_allowed_signers,
    signer_of,
    sshsig_sign,
    sshsig_verify,
)
from reports.archive_log import ArchiveError, canonical

if TYPE_CHECKING:  # the archive reads the approvals (verify, its index): not the reverse
    from reports.archive import Archive

LEGACY_APPROVAL = "approved.json"
SIGNERS_FILE = "allowed_signers"
_NO_SIGNERS = ("no allowed signers: approvals cannot be checked (set them up with `audit "
               "archive init DIR --allowed-signers FILE`, or pass --allowed-signers FILE)")


@dataclass
class ApprovalState:
    """What the log says about approval, checked line by line."""

    entry: str | None = None  # the approved baseline's entry name
    record: dict | None = None  # its approval line
    approved_by: str | None = None
    problems: list[str] = field(default_factory=list)
    legacy: dict | None = None  # an approved.json (unsigned)
    signers: list[Signer] | None = None  # the set in force at the end of the log
    signers_text: str | None = None
    signers_source: str | None = None
    approvals: dict[int, dict] = field(default_factory=dict)  # valid ones, by log line
    revoked: set[int] = field(default_factory=set)
    #: approval lines that do not verify, by log line (each also a problem until a valid
    #: revocation supersedes it)
    invalid: dict[int, dict] = field(default_factory=dict)

    @property
    def valid(self) -> bool:
        return not self.problems


def _external(path: str | None) -> tuple[list[Signer] | None, str | None]:
    if not path:
        return None, None
    signers, _ = read_allowed_signers(path)
    return signers, f"--allowed-signers {path}"


def _signed_problem(rec: dict, signers: list[Signer] | None) -> str | None:
    """Why a signed line does not verify against ``signers``, or None."""
    signer, sig = rec.get("signer"), rec.get("signature")
    if not (isinstance(signer, dict) and all(isinstance(signer.get(k), str)
                                             for k in ("identity", "fingerprint", "key"))
            and isinstance(sig, str)):
        return "it has no signer or signature (written by hand?)"
    if signers is None:
        return _NO_SIGNERS
    key = sshsig_verify(sig, canonical(rec, "link", "signature"))
    if key is None:
        return "its signature does not verify (the line was edited, or forged)"
    if key.openssh != signer["key"] or key.fingerprint != signer["fingerprint"]:
        return "its signature is by another key than the one it names"
    allowed = signer_of(key, signers)
    if allowed is None:
        return f"signed by key {key.fingerprint}, which is not in allowed_signers"
    if allowed.identity != signer["identity"]:
        return (f"it names the signer {signer['identity']!r}, but allowed_signers gives "
                f"that key to {allowed.identity!r}")
    return None


def approval_state(archive: Archive, allowed_signers: str | None = None) -> ApprovalState:
    """Replay the log's approval, revocation and signers lines (see the module docstring).

    ``allowed_signers``: a file outside the archive; it wins over the log's signers.
    """
    state = ApprovalState()
    external, source = _external(allowed_signers)
    lines, _ = archive.records()
    entries: dict[str, dict] = {}
    approvals, revoked = state.approvals, state.revoked
    bad: dict[int, str] = {}  # problems of approval lines, which a revocation may supersede
    for rec in lines:
        kind, n = rec.get("kind", "entry"), rec["seq"]
        if kind == "entry":
            entries[rec["entry"]] = rec
            continue
        where = f"log line {n} ({kind}"
        if kind == "signers":
            text = rec.get("allowed_signers")
            try:
                new = parse_allowed_signers(text if isinstance(text, str) else "",
                                            f"{where}) signers")
            except SigningError as exc:
                state.problems.append(f"{where}): {exc.message}")
                continue
            if not new:
                state.problems.append(f"{where}): lists no ed25519 key")
                continue
            if state.signers is not None or rec.get("signature") is not None:
                why = _signed_problem(rec, state.signers)
                if why:
                    state.problems.append(f"{where}): {why}")
                    continue
            state.signers, state.signers_text = new, text
            state.signers_source = "the archive's signers record"
            continue
        signers = external or state.signers
        why = _signed_problem(rec, signers)
        if why is None and kind == "approval":
            why = _entry_problem(archive, rec, entries.get(rec["entry"]))
        target = rec.get("revokes")
        if why is None and kind == "revocation" and target not in approvals \
                and target not in state.invalid:
            why = f"it revokes line {target!r}, which is no approval"
        if why:
            if kind == "approval":
                state.invalid[n] = rec
                bad[n] = f"{where} of {rec.get('entry')}): {why}"
            else:
                state.problems.append(f"{where} of {rec.get('entry')}): {why}")
            continue
        if kind == "approval":
            approvals[n] = rec
        else:
            # A valid revocation of an approval line that does not verify supersedes it:
            # a bad record must not block the baseline for good.
            revoked.add(target)
            bad.pop(target, None)
    state.problems[:0] = [bad[n] for n in sorted(bad)]
    if external is not None:
        state.signers, state.signers_source = external, source
    live = [n for n in approvals if n not in revoked]
    if live:
        rec = approvals[max(live)]
        state.entry, state.record = rec["entry"], rec
        state.approved_by = rec["signer"]["identity"]
        why = _files_problem(archive, rec)
        if why:
            state.problems.append(f"approved entry {rec['entry']}: {why}")
    legacy = archive.root / LEGACY_APPROVAL
    if legacy.is_file():
        try:
            state.legacy = json.loads(legacy.read_text(encoding="utf-8"))
            if not isinstance(state.legacy, dict) or not isinstance(state.legacy.get("entry"),
                                                                    str):
                raise ValueError("no entry")
        except (RecursionError, OSError, ValueError):
            state.legacy = {"entry": None, "damaged": True}
    return state


def _entry_problem(archive: Archive, rec: dict, entry_line: dict | None) -> str | None:
    """An approval must name an entry archived before it, with that entry's hashes."""
    if entry_line is None:
        return f"entry {rec['entry']!r} is not archived before this line"
    if rec.get("manifest_sha256") != entry_line["manifest_sha256"]:
        return "its manifest sha256 is not the archived entry's"
    if not isinstance(rec.get("results_sha256"), str):
        return "it has no results sha256"
    return None


def _files_problem(archive: Archive, rec: dict) -> str | None:
    """The approved entry's files still as approved (results.json above all)."""
    files = archive.manifest_files(rec["entry"])
    if files is None:
        return "its manifest is missing or differs from the log"
    if files.get("results.json") != rec["results_sha256"]:
        return "its manifest's results.json is not the one approved"
    try:
        actual = sha256_file(archive._folder(rec["entry"]) / "results.json")
    except OSError:
        return "results.json is missing"
    if actual != rec["results_sha256"]:
        return "results.json was changed after approval (sha256 differs from the approval)"
    return None


def approval_problems(archive: Archive, allowed_signers: str | None = None,
                      attestation_signers: str | None = None) -> list[str]:
    """What :meth:`Archive.verify` reports about approvals and attestations (empty when
    they all hold)."""
    try:
        state = approval_state(archive, allowed_signers)
    except SigningError as exc:
        return [exc.message]
    problems = list(state.problems)
    if state.legacy is not None:
        what = state.legacy.get("entry")
        problems.append(f"{LEGACY_APPROVAL}: an unsigned approval (older format, or written "
                        f"by hand) of entry {what!r}; it is not used as a baseline: approve "
                        "it again with `audit archive approve DIR ENTRY --key KEY`")
    from reports.attestation import entry_problems

    attesters, _ = _external(attestation_signers)
    for folder in archive.entries():
        name = folder.name.removeprefix(".tmp-")
        files = archive.manifest_files(name) or {}
        problems += [f"{name}: {p}" for p in entry_problems(folder, files.get("results.json"),
                                                            attesters)]
    copy = archive.root / SIGNERS_FILE
    if state.signers_text is not None and copy.is_file():
        try:
            text = copy.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            text = None
        if text != state.signers_text:
            problems.append(f"{SIGNERS_FILE} differs from the log's latest signers record "
                            "(edited by hand; the log's record is what counts)")
    return problems


def _user_signers(archive: Archive, allowed_signers: str | None) -> list[Signer]:
    """Who may append a signed line: the archive's own signers when it has a record of
    them (an ``--allowed-signers`` file cannot widen them), else that file's."""
    own = approval_state(archive).signers
    if own is not None:
        if allowed_signers:
            outside, _ = _external(allowed_signers)
            # Both must hold the key: the file may narrow who signs, never widen it.
            return [s for s in own if signer_of(s.key, outside) is not None]
        return own
    state = approval_state(archive, allowed_signers)
    if state.signers is None:
        raise ArchiveError(f"archive {archive.root}: {_NO_SIGNERS}")
    return state.signers


def _signer_record(key: SigningKey, signers: list[Signer]) -> dict:
    allowed = signer_of(key.public, signers)
    if allowed is None:
        raise SigningError(f"key {key.path} ({key.public.fingerprint}) is not in "
                           "allowed_signers", "ask a current signer to add it with `audit "
                           "archive signers DIR FILE --key THEIR_KEY`")
    return {"identity": allowed.identity, "fingerprint": key.public.fingerprint,
            "key": key.public.openssh}


def approve(archive: Archive, name: str, key: SigningKey, note: str | None = None,
            allowed_signers: str | None = None) -> dict:
    """Append a signed approval of entry ``name``; the line written."""
    with archive.locked("approval"):
        signer = _signer_record(key, _user_signers(archive, allowed_signers))
        entry = archive.entry(name)
        plain = entry.name.removeprefix(".tmp-")
        files = archive.manifest_files(plain)
        if files is None or files.get("results.json") is None or \
                sha256_file(entry / "results.json") != files["results.json"]:
            raise ArchiveError(f"archive entry {plain} is damaged (its files differ from the "
                               "log)", "run `audit archive verify`; approve an intact entry")
        rec = archive.entry_record(plain)
        record = archive.append({"kind": "approval", "entry": plain,
                                 "manifest_sha256": rec["manifest_sha256"],
                                 "results_sha256": files["results.json"], "signer": signer,
                                 "at": utc_now(), "note": note},
                                sign=lambda m: sshsig_sign(key, m))
        _retire_legacy(archive)
        archive.write_index(allowed_signers)
    return record


def revoke(archive: Archive, what: str, key: SigningKey, note: str | None = None,
           allowed_signers: str | None = None) -> dict:
    """Append a signed revocation of the latest valid approval of entry ``what`` (named as
    ``approve`` names it: full name, unique prefix, sequence number or 'latest'); with
    none, of its latest approval line that does not verify, which the revocation
    supersedes."""
    with archive.locked("revocation"):
        signer = _signer_record(key, _user_signers(archive, allowed_signers))
        state = approval_state(archive, allowed_signers)
        plain = archive.entry(what).name.removeprefix(".tmp-")
        candidates = [r for n, r in sorted(state.approvals.items())
                      if n not in state.revoked and r["entry"] == plain] or \
            [r for n, r in sorted(state.invalid.items())
             if n not in state.revoked and r.get("entry") == plain]
        if not candidates:
            raise ArchiveError(f"entry {plain} has no approval to revoke in {archive.root}",
                               "name the approved entry (see `audit archive list`)")
        target = candidates[-1]
        record = archive.append({"kind": "revocation", "revokes": target["seq"],
                                 "entry": target["entry"], "signer": signer, "at": utc_now(),
                                 "note": note}, sign=lambda m: sshsig_sign(key, m))
        archive.write_index(allowed_signers)
    return record


def init_signers(archive: Archive, allowed_signers: str) -> dict:
    """The archive's first signers record (the trust anchor); refused when it has one."""
    _, text = read_allowed_signers(allowed_signers)
    with archive.locked("init"):
        lines, problems = archive.records()
        if problems:
            raise ArchiveError(f"archive {archive.root}: {problems[0]}",
                               "run `audit archive verify` and restore the log")
        if any(r.get("kind") == "signers" for r in lines):
            raise ArchiveError(f"archive {archive.root} already has allowed signers",
                               "change them with `audit archive signers DIR FILE --key KEY`, "
                               "signed by a current signer")
        record = archive.append({"kind": "signers", "allowed_signers": text,
                                 "signer": None, "signature": None, "at": utc_now()}, lines)
        _write_copy(archive, text)
        archive.write_index()
    return record


def set_signers(archive: Archive, allowed_signers: str, key: SigningKey) -> dict:
    """A new signers set, signed by a signer of the current one."""
    _, text = read_allowed_signers(allowed_signers)
    with archive.locked("signers"):
        state = approval_state(archive)
        if state.signers is None:
            raise ArchiveError(f"archive {archive.root} has no allowed signers yet",
                               "set the first ones with `audit archive init DIR "
                               "--allowed-signers FILE`")
        signer = _signer_record(key, state.signers)
        record = archive.append({"kind": "signers", "allowed_signers": text,
                                 "signer": signer, "at": utc_now()},
                                sign=lambda m: sshsig_sign(key, m))
        _write_copy(archive, text)
        archive.write_index()
    return record


def _write_copy(archive: Archive, text: str) -> None:
    from audit.core.files import atomic_write_text

    atomic_write_text(archive.root / SIGNERS_FILE, text)


def _retire_legacy(archive: Archive) -> None:
    """An approved.json of the older format is superseded by the first signed approval."""
    legacy = archive.root / LEGACY_APPROVAL
    if legacy.is_file():
        os.replace(legacy, archive.root / f".{LEGACY_APPROVAL}.superseded")


def trusted_baseline(archive: Archive, allowed_signers: str | None = None,
                     accept_unsigned: bool = False) -> tuple[Path | None, str | None]:
    """The approved baseline's entry folder and a note on how it was approved, or
    (None, None) when nothing was ever approved; ArchiveError when an approval exists
    but cannot be trusted (the gate then refuses rather than skip its change rules)."""
    if not archive.root.is_dir():
        return None, None
    hint = "run `audit archive verify` to see what changed"
    # The log is evidence only when all of it holds: the same checks as `archive verify`
    # (links, sequence, every entry's files), not a replay that skips what it cannot read.
    damage = archive.log_problems()
    if damage:
        more = f" (and {len(damage) - 1} more)" if len(damage) > 1 else ""
        raise ArchiveError(f"archive {archive.root}: the approved baseline cannot be trusted: "
                           f"the log is damaged: {damage[0]}{more}", hint)
    state = approval_state(archive, allowed_signers)
    if state.problems:
        raise ArchiveError(f"archive {archive.root}: the approved baseline cannot be trusted: "
                           f"{state.problems[0]}", hint)
    if state.entry is not None:
        return archive.entry(state.entry), (f"approved by {state.approved_by} "
                                            f"({state.record['signer']['fingerprint']}) at "
                                            f"{state.record['at']}")
    if state.legacy is not None:
        name = state.legacy.get("entry")
        if not accept_unsigned:
            raise ArchiveError(f"archive {archive.root}: the approval of entry {name!r} is "
                               f"unsigned ({LEGACY_APPROVAL}: older format, or written by "
                               "hand) and is not used as a baseline",
                               "approve it with `audit archive approve DIR ENTRY --key KEY`, "
                               "or pass --accept-unsigned to use it anyway")
        try:
            entry = archive.entry(str(name))
        except ArchiveError:
            raise ArchiveError(f"archive {archive.root}: {LEGACY_APPROVAL} names entry "
                               f"{name!r}, which is not in the archive", hint) from None
        if state.legacy.get("results_sha256") != sha256_file(entry / "results.json"):
            raise ArchiveError(f"archive {archive.root}: entry {name}'s results.json was "
                               "changed after its (unsigned) approval", hint)
        return entry, (f"UNSIGNED approval (older format) of {name}, used because "
                       "--accept-unsigned was given")
    return None, None
