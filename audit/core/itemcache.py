"""The re-audit cache (``[run] cache``): what the stream computed for each item, and
each file's sha256, kept for the next audit so that it costs only what changed.

Two tables in one SQLite file (``items.sqlite3`` in the cache folder):

- ``items``: key -> one item's stream outputs (raw model outputs, penultimate
  features, predicted class under every corruption and severity, image properties,
  perceptual hash, the deployed model's probabilities). The key is the sha256 of the
  item's file sha256 and the *plan key*: everything that changes an item's outputs
  (the model's and the deployed artifact's sha256, the forward engine, input size,
  corruptions, severities, seed, pixel limit, this tool's version). The accumulators
  and the item table are computed from these outputs exactly as from a fresh forward
  pass, so a cached audit is the same audit. Labels, metadata and the splits are never
  cached: they come from the listing, every time.
- ``hashes``: (path, size, mtime, inode, pixel limit) -> sha256 of a file that passed
  the header check, so an unchanged file is not read again.

Every entry carries an HMAC-SHA256 of its payload under a key kept *outside* the cache
folder (:func:`cache_key`: ``$WASTE_AUDIT_CACHE_KEY``, else
``~/.config/waste-audit/cache.key``, made on first use, mode 0600), so whoever can write
the cache but not read the key cannot forge an entry; one that does not match, or whose
arrays do not have the shape this audit expects (:meth:`Entry.fits`), is counted as damaged
and recomputed, never used. On top, every stream re-scores a sample of its hits (chosen by
the key, so not predictable from outside) and compares: one disagreement sets the cache
aside and the audit is run again without it (:class:`CacheDisagreement`). The cache folder
is the tool's own (a marker file, as ``--out`` has): a folder holding anything else, or a
database that is a link, is refused. A file SQLite cannot read is moved aside (the next
audit rebuilds it). SQLite serialises concurrent audits on one cache (WAL); keep the
folder on a local disk, not a network share.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import os
import sqlite3
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from audit.core.errors import AuditError
from audit.core.files import OutputError, check_output_dir

#: Bumped whenever what an entry holds, or how an item's outputs are computed, changes
#: (2: entries authenticated by a key outside the cache).
CACHE_FORMAT = 2
DB_FILE = "items.sqlite3"
#: The file that makes a folder the tool's cache (what it may write into).
MARKER = ".waste-audit-cache.json"
KEY_ENV = "WASTE_AUDIT_CACHE_KEY"
#: One hit in this many is re-scored and compared, and each stream's first hit.
VERIFY_EVERY = 64


class CacheDisagreement(AuditError):
    """A cached entry differs from the same item scored afresh: the cache is not trusted."""


def cache_key(cache_folder: Path) -> bytes:
    """The secret that authenticates entries: 32 random bytes in ``$WASTE_AUDIT_CACHE_KEY``
    (a file path) or ``~/.config/waste-audit/cache.key``, created on first use (mode 0600,
    without a race between two audits). Refused inside the cache folder, where it would
    protect nothing."""
    path = Path(os.environ.get(KEY_ENV) or Path.home() / ".config" / "waste-audit" /
                "cache.key").absolute()
    folder = Path(cache_folder).absolute()
    if folder == path.parent or folder in path.parents:
        raise OutputError(f"the cache key {path} is inside the cache folder {folder}",
                          f"set {KEY_ENV} to a file outside the cache folder")
    try:
        key = path.read_bytes()
    except FileNotFoundError:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "wb") as fh:
                fh.write(os.urandom(32))
                os.fsync(fh.fileno())
            try:
                os.link(tmp, path)  # never replaces a key another audit just made
            except FileExistsError:
                pass
            finally:
                tmp.unlink(missing_ok=True)
            key = path.read_bytes()
        except OSError as exc:
            raise OutputError(f"the cache key {path} cannot be created ({exc.strerror})",
                              f"set {KEY_ENV} to a writable file, or pass --no-cache") from None
    except OSError as exc:
        raise OutputError(f"the cache key {path} cannot be read ({exc.strerror})",
                          f"set {KEY_ENV} to a readable file, or pass --no-cache") from None
    if len(key) < 16:
        raise OutputError(f"the cache key {path} holds {len(key)} bytes (16 at least)",
                          "delete it (a new one is made; the cache is then rebuilt)")
    return key


def claim_folder(folder: Path) -> None:
    """Make ``folder`` the tool's cache, or check it is: a new or empty folder gets the
    marker; one holding anything without it (a class folder, someone's files) is refused,
    and so is a database file that is a link (it would write into another file)."""
    from audit.core.files import atomic_write_json

    db = folder / DB_FILE
    if db.is_symlink():
        raise OutputError(f"[run] cache {db} is a link", "give [run] cache a folder of its "
                          "own (the tool creates its database there), or pass --no-cache")
    if (folder / MARKER).is_file():
        return
    others = sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []
    if others:
        raise OutputError(f"[run] cache {folder} holds {others[0]!r} and is not a cache "
                          f"folder of waste-audit (no {MARKER}), so nothing is written there",
                          "give [run] cache a new or empty folder, or pass --no-cache")
    atomic_write_json(folder / MARKER, {"tool": "waste-audit", "kind": "re-audit cache",
                                        "format": CACHE_FORMAT})

_SCHEMA = """
create table if not exists items (key text primary key, payload blob not null,
                                  digest text not null);
create table if not exists hashes (path text primary key, size integer, mtime_ns integer,
                                   ino integer, max_pixels integer, sha256 text,
                                   digest text not null);
create table if not exists phashes (sha256 text, variant text, phash text,
                                    digest text not null, primary key (sha256, variant));
"""


def plan_key(**parts) -> str:
    """The sha256 of what changes an item's outputs (canonical JSON of ``parts``)."""
    text = json.dumps({"format": CACHE_FORMAT, **parts}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class Entry:
    """One item's stream outputs (what :class:`audit.pipeline.stages.Scored` holds for it
    apart from pixels, labels and metadata)."""

    raw: np.ndarray  # (k,) float32: the forward's raw output
    phash: int  # 64-bit perceptual hash of the file
    features: np.ndarray | None = None  # (d,) float32
    corrupted: np.ndarray | None = None  # (J,) int64: class under each (corruption, severity)
    properties: np.ndarray | None = None  # (P,) float64
    deployed: np.ndarray | None = None  # (k,) float64

    _PARTS = (("raw", np.float32), ("features", np.float32), ("corrupted", np.int16),
              ("properties", np.float64), ("deployed", np.float64))

    def encode(self) -> bytes:
        arrays = [None if getattr(self, n) is None else np.ascontiguousarray(
            getattr(self, n), dtype) for n, dtype in self._PARTS]
        head = np.array([-1 if a is None else a.size for a in arrays], "<i4")
        return (head.tobytes() + np.array([self.phash], "<u8").tobytes()
                + b"".join(a.astype(a.dtype.newbyteorder("<")).tobytes()
                           for a in arrays if a is not None))

    def fits(self, n_classes: int, n_corrupted: int | None, n_features: int | None,
             n_properties: int | None, deployed: bool) -> bool:
        """The arrays have the shapes (and the classes the range) this audit expects:
        ``None`` sizes must be absent."""
        def size(a, n):
            return a is None if n is None else (a is not None and a.shape == (n,))

        return (size(self.raw, n_classes) and bool(np.isfinite(self.raw).all())
                and size(self.features, n_features) and size(self.properties, n_properties)
                and size(self.deployed, n_classes if deployed else None)
                and size(self.corrupted, n_corrupted)
                and (self.corrupted is None or bool(((self.corrupted >= 0)
                                                      & (self.corrupted < n_classes)).all())))

    def agrees(self, other: Entry) -> bool:
        """The same outputs (floats to 1e-5: what a fresh forward pass reproduces)."""
        def same(a, b, exact=False):
            if a is None or b is None:
                return a is None and b is None
            if a.shape != b.shape:
                return False
            return bool(np.array_equal(a, b) if exact else np.allclose(a, b, rtol=1e-5,
                                                                        atol=1e-6))

        return (self.phash == other.phash and same(self.raw, other.raw)
                and same(self.features, other.features)
                and same(self.corrupted, other.corrupted, exact=True)
                and same(self.properties, other.properties)
                and same(self.deployed, other.deployed))

    @classmethod
    def decode(cls, blob: bytes) -> Entry:
        n = len(cls._PARTS)
        head = np.frombuffer(blob, "<i4", n)
        at = 4 * n
        phash = int(np.frombuffer(blob, "<u8", 1, at)[0])
        at += 8
        values = {}
        for (name, dtype), size in zip(cls._PARTS, head.tolist()):
            if size < 0:
                values[name] = None
                continue
            dt = np.dtype(dtype).newbyteorder("<")
            values[name] = np.frombuffer(blob, dt, size, at).astype(dtype)
            at += size * dt.itemsize
        if at != len(blob):
            raise ValueError("entry length does not match its header")
        if values["corrupted"] is not None:
            values["corrupted"] = values["corrupted"].astype(np.int64)
        return cls(phash=phash, **values)


def _hex(h, parts) -> str:
    for p in parts:
        h.update(p if isinstance(p, bytes) else str(p).encode())
        h.update(b"\0")
    return h.hexdigest()


def _digest(*parts) -> str:
    """sha256 of ``parts`` (each NUL-terminated): keys, not authentication."""
    return _hex(hashlib.sha256(), parts)


def _mac(key: bytes, *parts) -> str:
    """HMAC-SHA256 under ``key`` of ``parts`` (each NUL-terminated)."""
    return _hex(hmac.new(key, digestmod=hashlib.sha256), parts)


@dataclass
class CacheStats:
    """What one audit read from and wrote to the cache (timings.cache in results.json)."""

    hits: int = 0
    misses: int = 0
    damaged: int = 0
    written: int = 0
    hash_hits: int = 0
    hash_misses: int = 0
    verified: int = 0  # hits re-scored and found equal
    notes: list[str] = field(default_factory=list)

    def record(self) -> dict:
        return {"hits": self.hits, "misses": self.misses, "damaged": self.damaged,
                "written": self.written, "hash_hits": self.hash_hits,
                "hash_misses": self.hash_misses, "verified": self.verified}

    def count(self, n_keys: int, n_found: int, *, first_look: bool) -> None:
        """``n_found`` of ``n_keys`` looked up were hits; ``first_look``: hits and misses
        counted, not a second look for the misses of the first (a miss turned hit)."""
        if first_look:
            self.misses += n_keys - n_found
        else:
            self.misses -= n_found
        self.hits += n_found

    def add(self, counts: dict) -> None:
        """Counts of :meth:`record` made elsewhere (a Beam worker's) added to these."""
        for name, n in counts.items():
            setattr(self, name, getattr(self, name) + int(n))


class ItemCache:
    """The cache folder's database (see the module docstring). Thread-safe: one
    connection per call, each short; SQLite's own locking orders concurrent audits. A
    read or write that fails mid-audit turns the cache off for the rest of the audit
    (with a warning), never the audit."""

    #: How long a read or write waits for another audit's transaction on the same cache.
    timeout_s: float = 60.0

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.path = self.folder / DB_FILE
        self.stats = CacheStats()
        self.broken = False  # a read or write failed mid-audit: the cache is left alone
        check_output_dir(self.folder, "[run] cache")
        if self.path.exists() and not self.path.is_file():
            raise OutputError(f"[run] cache {self.path} is not a file",
                              "give [run] cache a folder of its own, or pass --no-cache")
        claim_folder(self.folder)
        self.key = cache_key(self.folder)
        try:
            with self._db() as db:
                db.executescript(_SCHEMA)
                db.execute("select count(*) from items").fetchone()
        except sqlite3.OperationalError as exc:  # locked, read-only, full: not damage
            self._failed(exc)
        except sqlite3.DatabaseError as exc:  # not a database, or a malformed one
            self._set_aside(exc)

    @contextlib.contextmanager
    def _db(self) -> Iterator[sqlite3.Connection]:
        db = sqlite3.connect(self.path, timeout=self.timeout_s, isolation_level=None)
        try:
            db.execute("pragma journal_mode=wal")
            db.execute("pragma synchronous=normal")
            yield db
        finally:
            db.close()

    def _failed(self, exc: sqlite3.Error) -> None:
        """A read or write that failed mid-audit (a full disk, a lock held for minutes):
        the audit goes on without the cache, and says so."""
        if not self.broken:
            self.stats.notes.append(f"cache {self.path}: {exc}; the rest of this audit "
                                    "ran without it")
        self.broken = True

    def set_aside(self, why: str) -> None:
        """Stop using the cache and move its database aside (kept for a look): the next
        audit starts a new one."""
        self.broken = True
        aside = self._move_aside("distrusted")
        self.stats.notes.append(f"cache {self.path}: {why}; moved to {aside.name}, and this "
                                "audit ran without the cache")

    def _move_aside(self, why: str) -> Path:
        aside = self.path.with_name(f"{DB_FILE}.{why}-{time.strftime('%Y%m%dT%H%M%S')}")
        for suffix in ("", "-wal", "-shm"):
            src = Path(str(self.path) + suffix)
            if src.exists():
                os.replace(src, Path(str(aside) + suffix))
        return aside

    def wants_check(self, key: str) -> bool:
        """Whether the hit ``key`` is one of the sample re-scored this run (chosen by the
        secret key: an attacker cannot tell which entries are checked)."""
        return int(_mac(self.key, "verify", key)[:8], 16) % VERIFY_EVERY == 0

    def _set_aside(self, exc: Exception) -> None:
        """A file SQLite cannot read: moved aside (kept for a look), a new one started."""
        aside = self._move_aside("damaged")
        self.stats.notes.append(f"cache {self.path} could not be read ({exc}); moved to "
                                f"{aside.name} and rebuilt")
        with self._db() as db:
            db.executescript(_SCHEMA)

    # -- per-item outputs -------------------------------------------------------------

    @staticmethod
    def item_key(plan: str, sha256: str) -> str:
        return _digest(plan, sha256)

    def get(self, keys: list[str], count: bool = True) -> dict[str, Entry]:
        """The verified entries of ``keys`` (a damaged one is left out and counted).
        ``count``: a first look (hits and misses counted), not a second one for the
        misses of the first."""
        found: dict[str, Entry] = {}
        if not keys:
            return found
        try:
            rows = self._select_in("select key, payload, digest from items where key in", keys)
        except sqlite3.Error as exc:
            self._failed(exc)
            rows = []
        for key, payload, digest in rows:
            try:
                if not hmac.compare_digest(_mac(self.key, key, payload), digest):
                    raise ValueError("digest mismatch")
                found[key] = Entry.decode(payload)
            except (ValueError, TypeError):
                self.stats.damaged += 1
        self.stats.count(len(keys), len(found), first_look=count)
        return found

    def _select_in(self, query: str, values: list[str], *first) -> list[tuple]:
        """Rows of ``query (?, ?, ...)`` over ``values``, 500 at a time (SQLite's limit on
        parameters); ``first``: parameters before the list. sqlite3.Error when the cache
        is unusable."""
        if self.broken:
            raise sqlite3.OperationalError("unusable")
        rows: list[tuple] = []
        with self._db() as db:
            for start in range(0, len(values), 500):
                part = values[start:start + 500]
                rows += db.execute(f"{query} ({','.join('?' * len(part))})",
                                   [*first, *part]).fetchall()
        return rows

    def put(self, entries: dict[str, Entry]) -> None:
        self.put_encoded({key: entry.encode() for key, entry in entries.items()})

    def put_encoded(self, payloads: dict[str, bytes]) -> None:
        """Entries already encoded (:meth:`Entry.encode`: a Beam worker's), signed here:
        the key never leaves this process."""
        if not payloads or self.broken:
            return
        rows = [(key, payload, _mac(self.key, key, payload))
                for key, payload in payloads.items()]
        self._write("insert or replace into items values (?, ?, ?)", rows)
        self.stats.written += len(rows) if not self.broken else 0

    def payloads(self, keys: list[str]) -> dict[str, bytes]:
        """The encoded entries of ``keys`` whose digest verifies (for a Beam worker, which
        decodes them; a damaged one is counted here and left out, so the worker counts it
        a miss, as :meth:`get` does); hits and misses are counted where they are used."""
        try:
            rows = self._select_in("select key, payload, digest from items where key in",
                                   keys) if keys else []
        except sqlite3.Error as exc:
            self._failed(exc)
            rows = []
        out = {}
        for key, payload, digest in rows:
            if hmac.compare_digest(_mac(self.key, key, payload), digest):
                out[key] = payload
            else:
                self.stats.damaged += 1
        return out

    def _write(self, statement: str, rows: list[tuple]) -> None:
        """``rows`` in one transaction (all or none of them, also when killed)."""
        try:
            with self._db() as db:
                db.execute("begin immediate")
                db.executemany(statement, rows)
                db.execute("commit")
        except sqlite3.Error as exc:
            self._failed(exc)

    # -- perceptual hashes: of a file's bytes, the same for every model and setting ---

    def phashes(self, sha256s: list[str], variant: str) -> dict[str, int]:
        """sha256 -> the pHash (``variant``) kept for that content, verified."""
        try:
            rows = self._select_in("select * from phashes where variant = ? and sha256 in",
                                   sha256s, variant)
        except sqlite3.Error as exc:
            self._failed(exc)
            return {}
        out = {}
        for sha, var, value, digest in rows:
            if hmac.compare_digest(_mac(self.key, sha, var, value), digest):
                out[sha] = int(value, 16)
            else:
                self.stats.damaged += 1
        return out

    def put_phashes(self, hashed: dict[str, int], variant: str) -> None:
        rows = [(sha, variant, f"{h:016x}", _mac(self.key, sha, variant, f"{h:016x}"))
                for sha, h in hashed.items()]
        if rows and not self.broken:
            self._write("insert or replace into phashes values (?, ?, ?, ?)", rows)

    # -- file hashes ------------------------------------------------------------------

    def file_hashes(self, locations: list[str], max_pixels: int) -> dict[str, str]:
        """location -> sha256 for the files unchanged since they were hashed (same size,
        modification time and inode) under the same pixel limit."""
        stats = {}
        for loc in locations:
            try:
                stats[loc] = os.stat(loc)
            except OSError:
                continue
        out: dict[str, str] = {}
        rows = []
        try:
            rows = self._select_in("select * from hashes where path in", list(stats))
        except sqlite3.Error as exc:
            self._failed(exc)
        for path, size, mtime, ino, mp, sha, digest in rows:
            st = stats[path]
            if (hmac.compare_digest(_mac(self.key, path, size, mtime, ino, mp, sha), digest)
                    and (size, mtime, ino, mp) == (st.st_size, st.st_mtime_ns, st.st_ino,
                                                   max_pixels)):
                out[path] = sha
        self.stats.hash_hits += len(out)
        self.stats.hash_misses += len(locations) - len(out)
        return out

    def put_hashes(self, hashed: dict[str, tuple[os.stat_result, str]],
                   max_pixels: int) -> None:
        """Remember ``location -> (its stat before it was read, sha256)``; a file that
        changed while it was read is not remembered."""
        rows = []
        for path, (st, sha) in hashed.items():
            try:
                now = os.stat(path)
            except OSError:
                continue
            if (now.st_size, now.st_mtime_ns, now.st_ino) != (st.st_size, st.st_mtime_ns,
                                                              st.st_ino):
                continue
            key = (path, st.st_size, st.st_mtime_ns, st.st_ino, max_pixels, sha)
            rows.append((*key, _mac(self.key, *key)))
        if rows and not self.broken:
            self._write("insert or replace into hashes values (?, ?, ?, ?, ?, ?, ?)", rows)
