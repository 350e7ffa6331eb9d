"""Output folders the tool owns: written aside, published whole, never a user's files.

An audit (or ``audit shift``) writes into a staging folder beside ``--out`` and renames it
into place at the end. Three rules keep a user's files safe:

- **Ownership is recorded, not guessed.** Every published folder holds :data:`MARKER`, a
  JSON list of exactly the files the tool wrote. A folder is replaced only when it is
  empty or everything in it is listed there; anything else (a ``thesis.txt`` beside an
  earlier results.json, a folder with no marker) is refused, naming one foreign file.
- **Leftovers are named so they cannot be mistaken for a user's.** Staging folders are
  ``.<out>.waste-audit-tmp-<hex>`` and hold a lock file their process keeps locked
  (``flock``) while it runs; folders moved aside are ``.<out>.waste-audit-old-<hex>``.
  The next publish into the same parent removes those whose owner is gone (a killed run),
  and only those.
- **Publishing is serialised** by an ``flock`` on the parent folder itself, so no lock
  file is left beside the output.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

from audit.core.files import OutputError, atomic_write_json

#: The ownership record inside every folder the tool publishes.
MARKER = ".waste-audit-output.json"
_STAGING_LOCK = ".waste-audit-staging.lock"
_TMP, _OLD = ".waste-audit-tmp-", ".waste-audit-old-"
#: What versions before the marker left behind (``.<out>.tmp-<12 hex>``), cleared when old.
_LEGACY = re.compile(r"^\.(?P<name>.+)\.(tmp|old)-[0-9a-f]{12}$")
_LEGACY_AGE_S = 3600


def owned_files(folder: Path) -> list[str] | None:
    """The files the marker of ``folder`` lists (posix paths), or None without a marker."""
    try:
        record = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (RecursionError, OSError, ValueError):
        return None
    files = record.get("files") if isinstance(record, dict) else None
    if record.get("tool") != "waste-audit" or not isinstance(files, list) \
            or not all(isinstance(f, str) for f in files):
        return None
    return files


def _contents(folder: Path) -> Iterator[tuple[str, bool]]:
    """(relative posix path, is a plain file) of every entry under ``folder``; links and
    other non-files are not followed."""
    for dirpath, dirnames, filenames in os.walk(folder):
        base = Path(dirpath)
        for name in list(dirnames):
            if (base / name).is_symlink():
                dirnames.remove(name)
                filenames.append(name)
        for name in filenames:
            p = base / name
            yield p.relative_to(folder).as_posix(), p.is_file() and not p.is_symlink()
        if not dirnames and not filenames and base != folder:
            yield base.relative_to(folder).as_posix() + "/", False  # an empty folder


def foreign_entry(folder: Path) -> str | None:
    """The first entry of ``folder`` its marker does not list (None when it is all ours);
    ``MARKER`` itself when there is no marker."""
    listed = owned_files(folder)
    if listed is None:
        return MARKER
    listed_set = set(listed) | {MARKER}
    for rel, plain in _contents(folder):
        if rel not in listed_set or not plain:
            return rel
    return None


def check_replaceable(out: Path, flag: str = "--out", what: str = "audit") -> None:
    """Refuse (OutputError) an existing ``out`` that holds anything the tool did not write."""
    if not out.exists() and not out.is_symlink():
        return
    if out.is_symlink() or not out.is_dir():
        raise OutputError(f"{flag} {out} is {'a link' if out.is_symlink() else 'a file'}",
                          f"give {flag} a folder (created when missing)")
    try:
        empty = not any(out.iterdir())
    except OSError as exc:
        raise OutputError(f"{flag} {out} cannot be read ({exc.strerror})",
                          f"give {flag} a readable folder") from None
    if empty:
        return
    foreign = foreign_entry(out)
    if foreign == MARKER:
        example = next((rel for rel, _ in _contents(out)), "?")
        raise OutputError(f"{flag} {out} exists and is not an {what} folder written by "
                          f"waste-audit (no {MARKER}; it holds e.g. {example!r}), so it is "
                          "not replaced", f"give {flag} a new or empty folder; an earlier "
                          f"{what} is recognised by its marker, and one written by a version "
                          "without markers must be removed by hand")
    if foreign is not None:
        raise OutputError(f"{flag} {out} holds {foreign!r}, which no {what} wrote, so it is "
                          "not replaced", f"move your files out of {out}, or give {flag} a new "
                          "folder")


def adopt(path: str | Path) -> None:
    """Record a file the tool just wrote inside a published folder (a JUnit file, a
    regenerated report) in that folder's marker, so the next audit may replace it."""
    path = Path(path).absolute()
    for folder in list(path.parents)[:4]:
        listed = owned_files(folder)
        if listed is None:
            continue
        rel = path.relative_to(folder).as_posix()
        if rel not in listed:
            _write_marker(folder, sorted([*listed, rel]))
        return


def _write_marker(folder: Path, files: list[str], kind: str | None = None) -> None:
    previous = {}
    with contextlib.suppress(OSError, ValueError, RecursionError):
        previous = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    atomic_write_json(folder / MARKER, {"tool": "waste-audit",
                                        "kind": kind or previous.get("kind", "audit"),
                                        "files": files})


def seal(folder: Path, kind: str) -> None:
    """Write the marker of a finished staging folder: every file in it is the tool's."""
    files = sorted(rel for rel, plain in _contents(folder)
                   if plain and rel not in (MARKER, _STAGING_LOCK))
    _write_marker(folder, files, kind)


class Staging:
    """A staging folder beside ``out``, locked by this process while it exists.

    Use as a context manager: the folder is removed on any exit unless
    :meth:`publish` moved it into place.
    """

    def __init__(self, out: str | Path, kind: str = "audit") -> None:
        self.out = Path(out)
        self.kind = kind
        parent = self.out.parent if str(self.out.parent) else Path(".")
        self.path = parent / f".{self.out.name}{_TMP}{uuid.uuid4().hex[:12]}"
        self._fd: int | None = None

    def __enter__(self) -> Staging:
        self.path.mkdir(parents=False)
        self._fd = os.open(self.path / _STAGING_LOCK, os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.path.exists():
            shutil.rmtree(self.path, ignore_errors=True)
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def publish(self) -> None:
        """Seal the staging folder and put it in place of ``out`` (see :func:`publish`)."""
        (self.path / _STAGING_LOCK).unlink(missing_ok=True)
        seal(self.path, self.kind)
        publish(self.path, self.out, self.kind)


@contextlib.contextmanager
def _parent_lock(parent: Path, timeout_s: float = 120.0):
    fd = os.open(parent, os.O_RDONLY)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise OutputError(f"{parent} is being published into by another run for "
                                      f"over {timeout_s:.0f} s", "wait for it and retry") \
                        from None
                time.sleep(0.05)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def publish(staging: Path, out: Path, kind: str = "audit") -> None:
    """Put a finished, sealed folder in place of ``out``, keeping the old one until then.

    Under the parent's lock: ``out`` is checked again (a user may have put a file in it
    during the run: then nothing is replaced and OutputError names the file), moved
    aside, the new folder takes its name, the old one is removed. A reader sees the
    old output or the new one, never a mix.
    """
    out = Path(out)
    parent = out.parent if str(out.parent) else Path(".")
    with _parent_lock(parent):
        check_replaceable(out, what=kind)
        old = None
        if out.exists():
            old = parent / f".{out.name}{_OLD}{uuid.uuid4().hex[:12]}"
            os.rename(out, old)
        os.rename(staging, out)
        clear_leftovers(out, keep=old)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _abandoned(staging: Path) -> bool:
    """A staging folder whose process is gone: its lock file can be locked (or, created
    without one, it is over an hour old)."""
    lock = staging / _STAGING_LOCK
    try:
        fd = os.open(lock, os.O_RDWR)
    except FileNotFoundError:
        try:
            return time.time() - staging.stat().st_mtime > _LEGACY_AGE_S
        except OSError:
            return False
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    finally:
        os.close(fd)


def clear_leftovers(out: Path, keep: Path | None = None) -> list[Path]:
    """Remove what killed or interrupted runs into ``out`` left beside it (only the
    tool's own: the names above, whose process is gone); the paths removed."""
    parent = out.parent if str(out.parent) else Path(".")
    removed = []
    try:
        siblings = list(parent.iterdir())
    except OSError:
        return removed
    prefix = f".{out.name}"
    for p in siblings:
        if p == keep or not p.name.startswith(prefix) or not p.is_dir() or p.is_symlink():
            continue
        rest = p.name[len(prefix):]
        legacy = _LEGACY.match(p.name)
        stale = (rest.startswith(_OLD) or (rest.startswith(_TMP) and _abandoned(p))
                 or (legacy is not None and legacy["name"] == out.name
                     and time.time() - p.stat().st_mtime > _LEGACY_AGE_S))
        if stale:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed
