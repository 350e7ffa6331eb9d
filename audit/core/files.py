"""Atomic file writes, and the checks that an output place is usable before work starts.

A reader (or a crash) never sees half a file: it sees the old one or the new one.
Every write failure (read-only mount, a folder where a file should go, a full
disk) becomes an :class:`OutputError` naming the path, at the point of writing.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from audit.core.errors import AuditError

_UMASK = os.umask(0)
os.umask(_UMASK)


class OutputError(AuditError):
    """An output path that cannot be written."""


def _cannot_write(path: Path, exc: OSError) -> OutputError:
    why = exc.strerror or type(exc).__name__
    return OutputError(f"cannot write {path}: {why}", "choose a writable path (the folder "
                       "must exist or be creatable, and the name must not be a folder)")


def archive_entry_of(path: str | Path) -> Path | None:
    """The archive entry folder ``path`` is in (or is), or None. An entry is a folder with
    ``entry.json`` and ``manifest.json`` whose parent holds the archive's ``chain.jsonl``;
    nothing but the archive itself ever writes there (``archive verify`` would call it
    tampered)."""
    path = Path(path).absolute()
    for folder in [path, *path.parents][:4]:
        if (folder / "entry.json").is_file() and (folder / "manifest.json").is_file() \
                and (folder.parent / "chain.jsonl").is_file():
            return folder
    return None


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_output_file(path: str | Path, flag: str, reads=()) -> Path:
    """Refuse, before any work, an output file that is a folder or cannot be created, that
    is one of the files the command ``reads`` (paths; a link to one counts), or that lies in
    an archive entry."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{flag} {path} is a folder", f"give {flag} a file name")
    for source in reads:
        if _same_file(path, Path(source)):
            raise OutputError(f"{flag} {path} is {source}, which this command reads, so it is "
                              "not overwritten", f"give {flag} another file")
    entry = archive_entry_of(path)
    if entry is not None:
        raise OutputError(f"{flag} {path} is inside the archive entry {entry}, which only the "
                          "archive writes (a change there reads as tampering)",
                          f"give {flag} a file outside the archive")
    check_output_dir(path.parent if str(path.parent) else Path("."), flag)
    return path


def check_output_dir(path: str | Path, flag: str) -> Path:
    """Create ``path`` (or check it) and check a file can be written in it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{flag} {path} is a file, not a folder",
                          f"give {flag} a folder (it is created when missing)")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-check-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{flag} {path} is not writable ({exc.strerror or exc})",
                          f"give {flag} a writable folder") from None
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    try:
        return _atomic_write(path, data)
    except OutputError:
        raise
    except OSError as exc:
        raise _cannot_write(path, exc) from None


def _atomic_write(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        # mkstemp makes the file private (0600); reports are for reviewers to read.
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, data) -> Path:
    """JSON with NaN refused (results must be valid JSON for every reader)."""
    text = json.dumps(data, indent=1, ensure_ascii=False, allow_nan=False) + "\n"
    return atomic_write_text(path, text)
