"""The reviewer archive: one folder per audit, a hash chain, an index page, approval.

Layout of an archive folder::

    DIR/index.html                      regenerated after every change
    DIR/chain.json                      head entry, its results sha256, entry count
    DIR/approved.json                   the approved baseline (entry, time, user)
    DIR/<UTC time>-<model sha8>/        results.json, report.html, assets/, entry.json

Each ``entry.json`` records the sha256 of its own results.json and of the
previous entry's, so :meth:`Archive.verify` finds an edited, inserted or
deleted entry. Entries are assembled in a hidden temp folder and renamed into
place under a file lock: a half-written entry never appears, and two audits
archiving at once both land.
"""

from __future__ import annotations

import getpass
import json
import os
import shutil
import uuid
from pathlib import Path

from audit.errors import AuditError
from audit.files import atomic_write_json, atomic_write_text
from audit.provenance import sha256_file, utc_now

_ENTRY_FILE = "entry.json"


class ArchiveError(AuditError):
    """An archive that is missing, locked too long, or inconsistent."""


class Archive:
    """An archive folder (created on first write)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    # -- reading -----------------------------------------------------------------
    def entries(self) -> list[Path]:
        """Entry folders in chronological (name) order."""
        if not self.root.is_dir():
            return []
        return sorted(p for p in self.root.iterdir()
                      if p.is_dir() and not p.name.startswith(".") and
                      (p / _ENTRY_FILE).is_file())

    def entry(self, name: str) -> Path:
        """The entry called ``name`` (a unique prefix is enough; 'latest' works)."""
        entries = self.entries()
        if name == "latest" and entries:
            return entries[-1]
        matches = [p for p in entries if p.name == name] or [
            p for p in entries if p.name.startswith(name)]
        if len(matches) != 1:
            names = ", ".join(p.name for p in entries[-5:]) or "none"
            raise ArchiveError(f"no single archive entry {name!r} in {self.root} "
                               f"({len(matches)} match)", f"latest entries: {names}")
        return matches[0]

    def latest(self) -> Path | None:
        entries = self.entries()
        return entries[-1] if entries else None

    def approved(self) -> Path | None:
        """The approved baseline entry, or None."""
        path = self.root / "approved.json"
        if not path.is_file():
            return None
        return self.entry(json.loads(path.read_text(encoding="utf-8"))["entry"])

    # -- writing -----------------------------------------------------------------
    def _lock(self):
        from filelock import FileLock

        self.root.mkdir(parents=True, exist_ok=True)
        return FileLock(str(self.root / ".lock"), timeout=120)

    def add(self, audit_dir: str | Path, results: dict) -> Path:
        """Copy an audit folder (results.json, report.html, assets/) in as a new entry."""
        from filelock import Timeout

        audit_dir = Path(audit_dir)
        stamp = results["created_at"].replace(":", "").replace("-", "")
        base = f"{stamp}-{results['model']['sha256'][:8]}"
        try:
            with self._lock():
                tmp = self.root / f".tmp-{uuid.uuid4().hex}"
                tmp.mkdir()
                try:
                    for name in ("results.json", "report.html"):
                        if (audit_dir / name).is_file():
                            shutil.copy2(audit_dir / name, tmp / name)
                    if (audit_dir / "assets").is_dir():
                        shutil.copytree(audit_dir / "assets", tmp / "assets")
                    prev = self.latest()
                    name, k = base, 1
                    while (self.root / name).exists():
                        k += 1
                        name = f"{base}-{k}"
                    record = {
                        "entry": name,
                        "archived_at": utc_now(),
                        "results_sha256": sha256_file(tmp / "results.json"),
                        "previous": prev.name if prev else None,
                        "previous_results_sha256": (
                            sha256_file(prev / "results.json") if prev else None),
                        "summary": summarise(results),
                    }
                    atomic_write_json(tmp / _ENTRY_FILE, record)
                    os.rename(tmp, self.root / name)
                except BaseException:
                    shutil.rmtree(tmp, ignore_errors=True)
                    raise
                self._write_chain()
                self.write_index()
        except Timeout:
            raise ArchiveError(f"archive {self.root} is locked by another audit",
                               f"wait, or remove {self.root / '.lock'} if no audit runs") from None
        return self.root / name

    def approve(self, name: str) -> dict:
        """Mark an entry as the approved baseline (time and user recorded)."""
        with self._lock():
            entry = self.entry(name)
            record = {"entry": entry.name, "approved_at": utc_now(),
                      "approved_by": os.environ.get("USER") or os.environ.get("LOGNAME")
                      or _user(),
                      "results_sha256": sha256_file(entry / "results.json")}
            atomic_write_json(self.root / "approved.json", record)
            self.write_index()
        return record

    def _write_chain(self) -> None:
        entries = self.entries()
        head = entries[-1] if entries else None
        atomic_write_json(self.root / "chain.json", {
            "head": head.name if head else None,
            "head_results_sha256": sha256_file(head / "results.json") if head else None,
            "count": len(entries)})

    # -- checking ----------------------------------------------------------------
    def verify(self) -> list[str]:
        """Problems found in the hash chain (empty when the archive is intact)."""
        problems = []
        entries = self.entries()
        prev = None
        for e in entries:
            rec = json.loads((e / _ENTRY_FILE).read_text(encoding="utf-8"))
            actual = sha256_file(e / "results.json") if (e / "results.json").is_file() else None
            if actual != rec["results_sha256"]:
                problems.append(f"{e.name}: results.json was edited (sha256 differs)")
            expected_prev = prev.name if prev else None
            if rec["previous"] != expected_prev:
                problems.append(f"{e.name}: previous entry should be {rec['previous']!r} but is "
                                f"{expected_prev!r} (an entry was inserted or deleted)")
            elif prev is not None:
                prev_sha = sha256_file(prev / "results.json")
                if rec["previous_results_sha256"] != prev_sha:
                    problems.append(f"{e.name}: previous entry {prev.name} does not match the "
                                    "hash recorded here")
            prev = e
        chain = self.root / "chain.json"
        if chain.is_file():
            c = json.loads(chain.read_text(encoding="utf-8"))
            head = entries[-1].name if entries else None
            if c["head"] != head or c["count"] != len(entries):
                problems.append(f"chain.json names head {c['head']!r} of {c['count']} entries "
                                f"but the archive has {head!r} of {len(entries)} (entries "
                                "deleted or added outside the tool)")
        elif entries:
            problems.append("chain.json is missing")
        return problems

    def write_index(self) -> Path:
        """Regenerate index.html: every entry with its headline numbers and trends."""
        from reports.index import render_index

        rows = []
        approved = None
        path = self.root / "approved.json"
        if path.is_file():
            approved = json.loads(path.read_text(encoding="utf-8"))["entry"]
        for e in self.entries():
            rec = json.loads((e / _ENTRY_FILE).read_text(encoding="utf-8"))
            rows.append({"entry": e.name, "approved": e.name == approved,
                         "has_report": (e / "report.html").is_file(), **rec["summary"]})
        return atomic_write_text(self.root / "index.html", render_index(rows, str(self.root)))


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


def summarise(results: dict) -> dict:
    """The headline numbers an archive row shows, read from results.json."""
    c = results["checks"]
    sim = results.get("sim") or {}
    gate = results.get("gate") or {}
    return {
        "created_at": results["created_at"],
        "model": results["model"]["file"],
        "model_sha256": results["model"]["sha256"],
        "data_fingerprint": results["data"]["eval"]["fingerprint"],
        "data_root": results["data"]["eval"]["root"],
        "accuracy": c["performance"]["accuracy"],
        "worst_class": c["fairness"]["worst_class"],
        "worst_recall": c["fairness"]["worst_recall"],
        "ece": c["calibration"]["ece"],
        "ece_after": c["calibration"]["ece_after"],
        "energy_per_pick_j": (sim.get("summary") or {}).get("energy_per_pick_j"),
        "verdict": gate.get("status"),
    }
