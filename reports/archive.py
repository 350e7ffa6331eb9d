"""The reviewer archive: one folder per audit, an append-only hash chain, an index, approval.

Layout of an archive folder::

    DIR/chain.jsonl                     append-only log: one line per archived audit,
                                        approval, revocation and signers change
    DIR/000042-<UTC time>-<model sha8>/ results.json, report.html, assets/, entry.json,
                                        manifest.json (and attestation.intoto.json)
    DIR/allowed_signers                 who may approve (a copy of the log's latest
                                        signers record; :mod:`reports.approvals`)
    DIR/index.html                      derived: regenerated after every change, or by
                                        ``audit archive index``; never trusted
    DIR/.lock                           the cross-process lock of appends

What the chain proves. Each entry's ``manifest.json`` holds the sha256 of every
file in the entry (entry.json's summary included). Every line of the log holds
``v = 2``, its ``seq``, its ``kind`` and its fields, ``previous`` (the line
before's link) and ``link = sha256`` of the line's canonical JSON without the
link: every field is covered. :meth:`verify` recomputes every file hash and every
link, so it finds an edited, added or missing file in any entry, an entry
removed, re-ordered or added outside the tool, a log edited or cut mid-way, and a
log cut inside its last line. A log whose last whole lines were removed is a
shorter valid log: only a head written down elsewhere (``verify --head``) tells.
Nothing ever rewrites an earlier line. Lines of the format before (no ``v``;
their link covered seq, entry, manifest and previous only) are accepted only
before the first v2 line, so a line cannot be downgraded to dodge the wider link.
Someone who can rewrite every file *and* the whole log consistently is not
caught from inside the archive: compare the head link that ``verify`` prints
with one written down elsewhere (``verify --head HASH``), and keep the
allowed_signers file outside the archive too (``--allowed-signers``).

Crash safety. An append holds the lock for all of it: pick the next sequence
number, write the entry under ``.tmp-<entry>`` and fsync it, append the log
line and fsync, rename the folder into place. Killed before the log line, the
archive is as before (the temp folder is ignored and removed by the next
append); killed after it, the entry is complete under its temp name, verify
accepts it there and the next append finishes the rename.

Archives written before the log (``chain.json``, entries linked by name) are
verified the old way; the first append converts them, keeping their history.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path

from audit.core.files import atomic_write_json, atomic_write_text
from audit.core.provenance import sha256_file, utc_now
from reports import archive_legacy
from reports.archive_log import (
    GENESIS,
    LOG_VERSION,
    ArchiveError,
    canonical,
    link_hash,
    record_link,
    repaired,
)
from reports.archive_log import parse as parse_log

_ENTRY_FILE = "entry.json"
_MANIFEST = "manifest.json"
_LOG = "chain.jsonl"
_LEGACY_CHAIN = "chain.json"
_TMP = ".tmp-"
#: An entry's attestation (``audit run --sign``), covered by its manifest.
ATTESTATION = "attestation.intoto.json"
#: Test hook: SIGKILL the process at this step of an append (see the tests).
CRASH_ENV = "WASTE_AUDIT_ARCHIVE_CRASH_AT"
STEPS = ("entry_written", "log_appended", "renamed")


def _crash_point(step: str) -> None:
    if os.environ.get(CRASH_ENV) == step:
        os.kill(os.getpid(), signal.SIGKILL)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)










def _file_hashes(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` except the manifest itself."""
    return {p.relative_to(folder).as_posix(): sha256_file(p)
            for p in sorted(folder.rglob("*"))
            if p.is_file() and p.relative_to(folder).as_posix() != _MANIFEST}


class Archive:
    """An archive folder (created on first write)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    # -- the log -------------------------------------------------------------------
    @property
    def log_path(self) -> Path:
        return self.root / _LOG

    def records(self) -> tuple[list[dict], list[str]]:
        """Every well-formed line of the log, and problems reading it.

        A partial last line (an append interrupted mid-write, or a cut) is a problem until
        the next append repairs it; a whole last line whose newline is missing counts. A
        line that is not JSON, or whose fields have the wrong types, is a problem, and left
        out (:func:`reports.archive_log.parse`).
        """
        if not self.log_path.is_file():
            return [], []
        try:
            raw = self.log_path.read_bytes()
        except OSError as exc:
            return [], [f"{_LOG} cannot be read ({exc.strerror})"]
        return parse_log(raw, _LOG)

    def log(self) -> tuple[list[dict], list[str]]:
        """The entry lines of the log (archived audits), and problems reading it."""
        lines, problems = self.records()
        return [r for r in lines if r.get("kind", "entry") == "entry"], problems

    def is_legacy(self) -> bool:
        """An archive of the format before the log (chain.json), not yet converted."""
        return self._legacy()

    def _legacy(self) -> bool:
        return not self.log_path.is_file() and (self.root / _LEGACY_CHAIN).is_file()

    # -- reading -------------------------------------------------------------------
    def _folder(self, name: str) -> Path:
        """Where an entry named in the log lives: its folder, or its completed temp folder."""
        final = self.root / name
        return final if final.is_dir() or not (self.root / f"{_TMP}{name}").is_dir() else \
            self.root / f"{_TMP}{name}"

    def entries(self) -> list[Path]:
        """Entry folders in append order (log order; legacy archives: name order)."""
        if not self.root.is_dir():
            return []
        if self._legacy() or not self.log_path.is_file():
            return sorted(p for p in self.root.iterdir()
                          if p.is_dir() and not p.name.startswith(".")
                          and (p / _ENTRY_FILE).is_file())
        return [self._folder(rec["entry"]) for rec in self.log()[0]
                if self._folder(rec["entry"]).is_dir()]

    def entry(self, name: str) -> Path:
        """The entry called ``name``: its full name, a unique prefix, its sequence number
        (``2`` for ``000002-...``) or 'latest'."""
        entries = self.entries()
        if name == "latest" and entries:
            return entries[-1]

        def plain(p: Path) -> str:
            return p.name[len(_TMP):] if p.name.startswith(_TMP) else p.name

        matches = [p for p in entries if plain(p) == name] or [
            p for p in entries if plain(p).startswith(name)]
        if not matches and name.isdigit():
            matches = [p for p in entries if plain(p).split("-", 1)[0].lstrip("0")
                       == name.lstrip("0")]
        if len(matches) != 1:
            names = ", ".join(plain(p) for p in entries[-5:]) or "none"
            raise ArchiveError(f"no single archive entry {name!r} in {self.root} "
                               f"({len(matches)} match)", f"latest entries: {names}")
        return matches[0]

    def latest(self) -> Path | None:
        entries = self.entries()
        return entries[-1] if entries else None

    def entry_record(self, name: str) -> dict | None:
        """The log line that archived entry ``name``."""
        return next((r for r in self.log()[0] if r["entry"] == name), None)

    @staticmethod
    def summary(entry: Path) -> dict | None:
        """An entry's summary, or None when its entry.json is missing or damaged."""
        try:
            rec = json.loads((entry / _ENTRY_FILE).read_text(encoding="utf-8"))
            return rec["summary"] if isinstance(rec.get("summary"), dict) else None
        except (RecursionError, OSError, ValueError, KeyError, AttributeError):
            return None

    # -- writing -------------------------------------------------------------------
    def _lock(self):
        from filelock import FileLock

        self.root.mkdir(parents=True, exist_ok=True)
        return FileLock(str(self.root / ".lock"), timeout=300)

    def locked(self, what: str):
        """The archive's lock, with one-line errors for a lock held too long or a folder
        that is not writable."""
        import contextlib

        from filelock import Timeout

        @contextlib.contextmanager
        def held():
            try:
                with self._lock():
                    self._repair_tail()
                    yield
            except Timeout:
                raise ArchiveError(f"archive {self.root} is locked by another audit ({what})",
                                   f"wait, or remove {self.root / '.lock'} if no audit runs") \
                    from None
            except PermissionError as exc:
                raise ArchiveError(f"archive {self.root} is not writable ({exc.strerror}: "
                                   f"{exc.filename})", "pass a writable --archive folder") \
                    from None

        return held()

    def add(self, audit_dir: str | Path, results: dict) -> Path:
        """Copy an audit folder (results.json, its item table, report.html, assets/, the
        attestation) in as a new entry."""
        audit_dir = Path(audit_dir)
        with self.locked("append"):
            notes = self._prepare()
            lines, problems = self.records()
            logged = {rec["entry"] for rec in lines if rec.get("kind", "entry") == "entry"}
            unlogged = [p.name for p in self.root.iterdir() if p.is_dir()
                        and not p.name.startswith(".") and p.name not in logged]
            if unlogged and not problems:
                problems = [f"entry folder {unlogged[0]} is not in {_LOG} (the log was "
                            "deleted or cut short, or the folder added by hand)"]
            if problems:
                raise ArchiveError(f"archive {self.root}: {problems[0]}",
                                   "run `audit archive verify` and restore the log")
            seq, previous = self._next(lines)
            stamp = results["created_at"].replace(":", "").replace("-", "")
            name = f"{seq:06d}-{stamp}-{results['model']['sha256'][:8]}"
            tmp = self.root / f"{_TMP}{name}"
            try:
                manifest_sha = self._write_entry(tmp, audit_dir, results, seq, name)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
            _crash_point("entry_written")
            self.append({"kind": "entry", "entry": name, "manifest_sha256": manifest_sha,
                         "archived_at": utc_now()}, lines)
            _crash_point("log_appended")
            os.rename(tmp, self.root / name)
            _fsync_dir(self.root)
            _crash_point("renamed")
            self.write_index()
        for note in notes:
            print(note)
        return self.root / name

    def _repair_tail(self) -> None:
        """Under the lock, before anything appends: a last line whose newline was lost gets
        it back, a partial last line (an append killed mid-write) is cut off, so that no
        record is ever appended into a torn line. Said on stderr."""
        import sys

        try:
            raw = self.log_path.read_bytes()
        except FileNotFoundError:
            return
        fixed = repaired(raw)
        if fixed is None:
            return
        with open(self.log_path, "r+b") as fh:
            if len(fixed) > len(raw):
                fh.seek(len(raw))
                fh.write(fixed[len(raw):])
            else:
                fh.truncate(len(fixed))
            os.fsync(fh.fileno())
        what = "restored the newline of its last line" if len(fixed) > len(raw) else \
            f"cut off a torn last line ({len(raw) - len(fixed)} bytes of an interrupted append)"
        print(f"audit: note: archive {self.root}: {_LOG} {what}", file=sys.stderr)

    @staticmethod
    def _next(lines: list[dict]) -> tuple[int, str]:
        return (lines[-1]["seq"] + 1, lines[-1]["link"]) if lines else (1, GENESIS)

    def append(self, fields: dict, lines: list[dict] | None = None,
               sign=None) -> dict:
        """Append a v2 line holding ``fields`` (under the lock, which the caller holds).

        ``sign(message) -> signature`` signs the line's canonical JSON without its link
        and signature (so the signature covers the previous link too)."""
        lines = self.records()[0] if lines is None else lines
        seq, previous = self._next(lines)
        record = {"v": LOG_VERSION, "seq": seq, **fields, "previous": previous}
        if sign is not None:
            record["signature"] = sign(canonical(record, "link", "signature"))
        record["link"] = record_link(record)
        self._append(record)
        return record

    def _write_entry(self, tmp: Path, audit_dir: Path, results: dict, seq: int,
                     name: str) -> str:
        """Fill ``tmp`` with the entry and its manifest, all fsynced; the manifest's sha256."""
        from audit.core.itemtable import table_files

        tmp.mkdir()
        # The table's one file, or the listed shards of a sharded table (nothing else there).
        table = [str(f.relative_to(audit_dir)) for f, _ in table_files(results, audit_dir)] \
            if results.get("items_table") else []
        for item in ("results.json", "report.html", ATTESTATION, *table):
            if (audit_dir / item).is_file():
                (tmp / item).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(audit_dir / item, tmp / item)
        if (audit_dir / "assets").is_dir():
            shutil.copytree(audit_dir / "assets", tmp / "assets")
        atomic_write_json(tmp / _ENTRY_FILE, {"entry": name, "seq": seq,
                                              "archived_at": utc_now(),
                                              "summary": summarise(results)})
        return self._seal(tmp)

    @staticmethod
    def _seal(folder: Path) -> str:
        files = _file_hashes(folder)
        for rel in files:
            with open(folder / rel, "rb") as fh:
                os.fsync(fh.fileno())
        atomic_write_json(folder / _MANIFEST, {"files": files})
        for sub in {folder, *[(folder / rel).parent for rel in files]}:
            _fsync_dir(sub)
        return sha256_file(folder / _MANIFEST)

    def _append(self, record: dict) -> None:
        line = (json.dumps(record, sort_keys=True, ensure_ascii=False) + "\n").encode("utf-8")
        fd = os.open(self.log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)
        _fsync_dir(self.root)

    def _prepare(self) -> list[str]:
        """Under the lock: finish or clear what a killed append left; convert a legacy archive."""
        notes = []
        lines, _ = self.log()
        logged = {rec["entry"] for rec in lines}
        # (A torn last line was repaired when the lock was taken: see _repair_tail.)
        for p in self.root.iterdir():
            if not p.name.startswith(_TMP):
                continue
            name = p.name[len(_TMP):]
            if name in logged and not (self.root / name).exists():
                os.rename(p, self.root / name)  # logged, then killed before the rename
            elif p.is_dir():
                shutil.rmtree(p, ignore_errors=True)  # killed before its log line
        for p in self.root.glob(".*.tmp"):  # atomic writes (index, signers) cut short
            if p.is_file():
                p.unlink(missing_ok=True)
        if self._legacy():
            notes.append(archive_legacy.convert(self))
        return notes

    # -- checking ------------------------------------------------------------------
    def head(self) -> str | None:
        lines, _ = self.records()
        return lines[-1]["link"] if lines else None

    def log_problems(self, head: str | None = None) -> list[str]:
        """What :meth:`verify` finds in the log and the entries it names (approvals and
        attestations aside): what any use of the log as evidence checks first."""
        if not self.root.is_dir():
            return [f"archive folder {self.root} does not exist"]
        return archive_legacy.verify(self) if self._legacy() else self._verify_log(head)

    def verify(self, head: str | None = None, allowed_signers: str | None = None,
               attestation_signers: str | None = None) -> list[str]:
        """Problems found (empty when the archive is intact): the entries and their files,
        the log's links, and every approval, revocation and signers change
        (:mod:`reports.approvals`).

        ``head`` is a link written down earlier: the archive must still extend it.
        ``allowed_signers`` is a file kept outside the archive; it wins over the log's.
        ``attestation_signers``: the keys that sign attestations (checked when given).
        """
        from reports.approvals import approval_problems

        if not self.root.is_dir():
            return [f"archive folder {self.root} does not exist"]
        return self.log_problems(head) + approval_problems(self, allowed_signers,
                                                           attestation_signers)

    def notes(self) -> list[str]:
        """What verify does not cover, said plainly."""
        out = [f"index.html is derived (regenerated from the entries by `audit archive index "
               f"{self.root}`) and not verified",
               "attestations are checked for the results.json they cover; their signatures "
               "only with --attestation-signers FILE"]
        lines, _ = self.records()
        old = sum("v" not in r for r in lines)
        if old:
            out.append(f"{old} log line(s) of the format before v2: their link covers seq, "
                       "entry, manifest and previous link, not archived_at")
        return out

    def _verify_log(self, head: str | None) -> list[str]:
        lines, problems = self.records()
        previous, links, seen_v2 = GENESIS, set(), False
        for n, rec in enumerate(lines, start=1):
            name = rec.get("entry") or rec.get("kind")
            if rec["seq"] != n:
                problems.append(f"{_LOG} line {n}: sequence number {rec['seq']} (lines were "
                                "removed, re-ordered or added)")
            if rec["previous"] != previous:
                problems.append(f"{_LOG} line {n} ({name}): does not link to the line before "
                                "it (a line was removed, re-ordered or inserted)")
            if "v" in rec:
                seen_v2 = True
                expected = record_link(rec)
            else:
                expected = link_hash(rec["seq"], rec["entry"], rec["manifest_sha256"],
                                     rec["previous"])
                if seen_v2:
                    problems.append(f"{_LOG} line {n} ({name}): a line of the older format "
                                    "after v2 lines (a line was rewritten)")
            if rec["link"] != expected:
                problems.append(f"{_LOG} line {n} ({name}): link hash does not match its "
                                "fields (the line was edited)")
            previous = rec["link"]
            links.add(rec["link"])
            if rec.get("kind", "entry") == "entry":
                problems += [f"{name}: {p}" for p in self._verify_entry(rec["entry"], rec)]
        logged = {rec["entry"] for rec in lines if rec.get("kind", "entry") == "entry"}
        for p in sorted(self.root.iterdir()):
            if p.is_dir() and not p.name.startswith(".") and p.name not in logged:
                problems.append(f"{p.name}: entry folder not in {_LOG} (added outside the tool, "
                                "or the log was cut short)")
        if head is not None and head not in links:
            problems.append(f"head {head[:16]}… is not in {_LOG}: the log was rewritten or "
                            "cut short since that head was written down")
        return problems

    def manifest_files(self, name: str) -> dict[str, str] | None:
        """An entry's manifest (file -> sha256) when it matches the log, else None."""
        rec = self.entry_record(name)
        folder = self._folder(name)
        try:
            if rec is None or sha256_file(folder / _MANIFEST) != rec["manifest_sha256"]:
                return None
            files = json.loads((folder / _MANIFEST).read_text(encoding="utf-8"))["files"]
        except (RecursionError, OSError, ValueError, KeyError, TypeError):
            return None
        return files if isinstance(files, dict) else None

    def _verify_entry(self, name: str, rec: dict) -> list[str]:
        folder = self._folder(name)
        if not folder.is_dir():
            return ["entry folder is missing (deleted)"]
        manifest = folder / _MANIFEST
        if not manifest.is_file():
            return ["manifest.json is missing"]
        if sha256_file(manifest) != rec["manifest_sha256"]:
            return ["manifest.json was edited (sha256 differs from the log)"]
        try:
            files = json.loads(manifest.read_text(encoding="utf-8"))["files"]
            if not isinstance(files, dict) or not all(
                    isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
                raise TypeError("files")
        except (RecursionError, OSError, ValueError, KeyError, TypeError):
            return ["manifest.json is unreadable"]
        problems = []
        actual = _file_hashes(folder)
        for rel, sha in files.items():
            if rel not in actual:
                problems.append(f"{rel} is missing")
            elif actual[rel] != sha:
                problems.append(f"{rel} was changed (sha256 differs)")
        problems += [f"{rel} was added after archiving" for rel in actual if rel not in files]
        return problems

    def write_index(self, allowed_signers: str | None = None) -> Path:
        """Regenerate index.html (derived, never trusted): every entry with its headline
        numbers and trends, and which one is the approved baseline."""
        from reports.approvals import approval_state
        from reports.index import render_index

        rows = []
        state = approval_state(self, allowed_signers)
        approved = state.entry if state.valid else None
        for e in self.entries():
            name = e.name.removeprefix(_TMP)
            summary = self.summary(e)
            needed = ("created_at", "model", "model_sha256", "data_fingerprint", "worst_class")
            damaged = summary is None or not all(isinstance(summary.get(k), str) for k in needed)
            rows.append({"entry": name, "approved": name == approved,
                         "approved_by": state.approved_by if name == approved else None,
                         "has_report": (e / "report.html").is_file(), "damaged": damaged,
                         **({} if damaged else summary)})
        return atomic_write_text(self.root / "index.html", render_index(rows, str(self.root)))


def _sha_or_none(path: Path) -> str | None:
    try:
        return sha256_file(path)
    except OSError:
        return None


def summarise(results: dict) -> dict:
    """The headline numbers an archive row shows, read from results.json."""
    c = results["checks"]
    sim = results.get("sim") or {}
    gate = results.get("gate") or {}
    perf, fair, cal = (c[k] or {} for k in ("performance", "fairness", "calibration"))
    return {
        "created_at": results["created_at"],
        "model": results["model"]["file"],
        "model_sha256": results["model"]["sha256"],
        "data_fingerprint": results["data"]["eval"]["fingerprint"],
        "data_root": results["data"]["eval"]["root"],
        "accuracy": perf.get("accuracy"),
        "worst_class": fair.get("worst_class"),
        "worst_recall": fair.get("worst_recall"),
        "ece": cal.get("ece"),
        "ece_after": cal.get("ece_after"),
        "energy_per_pick_j": (sim.get("summary") or {}).get("energy_per_pick_j"),
        "verdict": gate.get("status"),
        "verdict_enforced": gate.get("enforced", bool(gate)),
        "config_sha256": config_hash(results.get("config")),
    }


def config_hash(config) -> str | None:
    from reports.attestation import config_sha256

    return config_sha256(config) if isinstance(config, dict) else None
