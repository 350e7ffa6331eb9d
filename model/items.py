"""Items to audit, listed but not decoded: a class folder or a manifest.

A streaming audit first lists every item (where its file is, its label, its
metadata, the sha256 of its bytes) and checks each file's header, so a
non-image, a missing file or a decompression bomb is named before any forward
pass; then it decodes bounded batches (:func:`decode_batch`). Pixels of all
items are never held at once.

A **manifest** is a CSV, JSON Lines or Parquet table with a ``path`` column
(relative to the manifest's folder, absolute, or a URI read through fsspec when
it is installed), an optional ``label`` column (a class name; empty for an
unlabelled item), an optional ``id`` column (default: the path as written) and
any other columns as item metadata (site, camera, robot, date, lighting).
Bad rows (missing or unreadable file, unknown label, duplicate path) follow the
bad-file rules: a DataError naming the row, or, with ``skip_bad``, skipped and
recorded.
"""

from __future__ import annotations

import functools
import hashlib
import os
import stat
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from audit.core.errors import DataError
from model.data import (
    _BAD_FILE_HINT,
    _EMPTY_CLASS,
    DEFAULT_MAX_PIXELS,
    BadFile,
    Dataset,
    decode_image,
    fingerprint_of,
    link_problem,
    scan_folder,
)

MANIFEST_FORMATS = {".csv": "csv", ".jsonl": "jsonl", ".ndjson": "jsonl", ".json": "jsonl",
                    ".parquet": "parquet"}
RESERVED = ("path", "label", "id")
#: Files header-checked per round of the listing's thread pool.
_CHECK_CHUNK = 256
#: Larger files are bad files (no image an audit reads comes near it).
MAX_FILE_BYTES = 512 * 2**20


def is_uri(location: str) -> bool:
    """A remote location (read through fsspec); ``file://`` URIs are local files."""
    return "://" in location and not location.startswith("file:")


def local_path(written: str, base: Path) -> str:
    """Where a manifest's local path points: a ``file://`` URI decoded (percent escapes,
    an optional ``localhost`` host), a relative path joined to the manifest's folder."""
    if written.startswith("file:"):
        from urllib.parse import unquote, urlparse
        from urllib.request import url2pathname

        parsed = urlparse(written)
        if parsed.netloc not in ("", "localhost"):
            raise DataError(f"{written}: a file:// URI on another host ({parsed.netloc})",
                            "use a local path, or mount the share and list its local path")
        return url2pathname(unquote(parsed.path))
    return str(Path(written) if Path(written).is_absolute() else base / written)


def _joiner(base: Path):
    """``local_path`` for many rows of one manifest: a plain relative path (no ``//``, no
    ``.`` component, no trailing slash) is joined as text, which is what pathlib makes of
    it, at a tenth of the cost; anything else goes through :func:`local_path`."""
    prefix = str(base)
    prefix = "" if prefix == "." else prefix.rstrip("/") + "/"

    def join(written: str) -> str:
        if written.startswith(("/", "./", "file:")) or "//" in written or "/./" in written \
                or written.endswith(("/", "/.")) or written == ".":
            return local_path(written, base)
        return prefix + written

    return join


def read_bytes(location: str) -> bytes:
    """The bytes of a local file or of a URI (through fsspec)."""
    if is_uri(location):
        try:
            import fsspec
        except ImportError:
            raise DataError(f"{location}: a URI, and fsspec is not installed",
                            "pip install fsspec (and its filesystem, e.g. s3fs)") from None
        try:
            with fsspec.open(location, "rb") as f:
                return f.read()
        except (OSError, ValueError, ImportError) as exc:
            raise DataError(f"{location}: cannot be read ({str(exc)[:120]})",
                            _BAD_FILE_HINT) from None
    if location.startswith("file:"):
        location = local_path(location, Path("."))
    path = Path(location)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise DataError(f"{location}: file does not exist", _BAD_FILE_HINT) from None
    except OSError as exc:
        raise DataError(f"{location}: cannot be read ({exc.strerror or exc})",
                        _BAD_FILE_HINT) from None
    # A device, a pipe or a folder named by a manifest would hang or fail the read.
    if not stat.S_ISREG(st.st_mode):
        raise DataError(f"{location}: not a regular file", _BAD_FILE_HINT)
    if st.st_size > MAX_FILE_BYTES:
        raise DataError(f"{location}: {st.st_size / 2**20:.0f} MiB, larger than any image an "
                        f"audit reads ({MAX_FILE_BYTES // 2**20} MiB)", _BAD_FILE_HINT)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{location}: file does not exist", _BAD_FILE_HINT) from None
    except OSError as exc:
        raise DataError(f"{location}: cannot be read ({exc.strerror or exc})",
                        _BAD_FILE_HINT) from None


def _check(location: str, max_pixels: int) -> str:
    """Header check of one item; its content sha256."""
    data = read_bytes(location)
    decode_image(location, 1, max_pixels, data=data, header_only=True)
    return hashlib.sha256(data).hexdigest()


def file_facts(location: str, max_pixels: int, with_phash: bool
               ) -> tuple[str, tuple[int, int, int], int] | None:
    """What the listing learns of one local file, in one read: (its sha256 as
    :func:`_check` gives it, (size, mtime_ns, inode) taken before the read, its
    perceptual hash as :func:`perceptual_hashes` gives it, 0 when not asked or not
    decodable); None for a file that fails the check (the listing then checks it
    again, to name the problem). A Beam worker runs this for the launcher."""
    try:
        st = os.stat(location)
        data = read_bytes(location)
        decode_image(location, 1, max_pixels, data=data, header_only=True)
    except (DataError, OSError):
        return None
    sha = hashlib.sha256(data).hexdigest()  # as _check hashes it
    phash = 0
    if with_phash:
        try:
            phash = int(decode_image(location, 1, max_pixels, data=data, with_phash=True)[1])
        except DataError:
            phash = 0
    return sha, (st.st_size, st.st_mtime_ns, st.st_ino), phash


def absolute(location: str) -> str:
    """``os.path.abspath(location)``; the same string object when it already is one (an
    absolute path with no ``.``, ``..``, empty or trailing parts): a million manifest rows
    joined to an absolute folder need no second copy of every path."""
    if location.startswith("/") and "/." not in location and "//" not in location \
            and not location.endswith("/"):
        return location
    return os.path.abspath(location)


def _check_all(jobs: list[tuple[str, str]], skip_bad: bool, workers: int, max_pixels: int,
               extra: dict[str, str] | None = None, rows: bool = False, hashes=None
               ) -> tuple[list[str | None], list[BadFile]]:
    """sha256 of each (name, location), None and a BadFile for a bad one.

    ``rows``: names are manifest rows, and errors name the row (and its file).
    ``hashes``: an :class:`audit.core.itemcache.ItemCache`: a local file unchanged since
    it passed this check (same size, mtime and inode) is not read again."""
    extra = extra or {}
    local = {loc: absolute(loc) for _, loc in jobs if loc and not is_uri(loc)
             and not loc.startswith("file:")} if hashes is not None else {}
    known = hashes.file_hashes(sorted(set(local.values())), max_pixels) if local else {}
    fresh: dict[str, tuple] = {}

    def hashed(location: str) -> str:
        where = local.get(location)
        if where is None:
            return _check(location, max_pixels)
        if where in known:
            return known[where]
        try:
            st = os.stat(where)
        except OSError:
            return _check(location, max_pixels)  # names the problem
        sha = _check(location, max_pixels)
        fresh[where] = (st, sha)
        return sha

    def one(job):
        name, location = job
        try:
            if name in extra:
                raise DataError(f"{name}: {extra[name]}", _BAD_FILE_HINT)
            try:
                return hashed(location)
            except DataError as exc:
                if not rows:
                    raise
                reason = exc.message.split(": ", 1)[-1]
                raise DataError(f"{name}: {location}: {reason}", exc.hint) from None
        except DataError as exc:
            if not skip_bad:
                raise
            return BadFile(name, exc.message.split(": ", 1)[-1])

    out = []
    with ThreadPoolExecutor(max_workers=workers) as pool:
        # In chunks: without skip_bad the first bad file stops the listing at once, not
        # after every other file of a large folder was read. A file whose hash is known
        # is answered here: a thread per item would cost more than the answer.
        for start in range(0, len(jobs), _CHECK_CHUNK):
            chunk = jobs[start:start + _CHECK_CHUNK]
            if known and all(local.get(loc) in known and name not in extra
                             for name, loc in chunk):
                out += [known[local[loc]] for _, loc in chunk]
            else:
                out += pool.map(one, chunk)
    if fresh:
        hashes.put_hashes(fresh, max_pixels)
    return ([None if isinstance(h, BadFile) else h for h in out],
            [h for h in out if isinstance(h, BadFile)])


def scan_items(root: str | os.PathLike, *, classes: list[str] | None = None,
               skip_bad: bool = False, follow_symlinks: bool = False,
               max_pixels: int = DEFAULT_MAX_PIXELS, workers: int = 4,
               hash_cache=None) -> Dataset:
    """List a class folder's items, check and hash every file; no pixels decoded.

    Same layout and bad-file rules as :func:`model.data.load_dataset`; the
    Dataset returned has ``images=None``. ``hash_cache``: see :func:`_check_all`.
    """
    root = Path(root)
    found, files, ignored = scan_folder(root)
    if classes is None:
        classes = found
    unknown = [c for c in found if c not in classes]
    if unknown:
        raise DataError(f"data folder {root} has classes the model does not know: {unknown}; "
                        f"the model's classes are {classes}",
                        "audit data with the model's classes, or retrain the model on these "
                        "classes")
    links, problems = [], {}
    for rel, _ in files:
        problem, target = link_problem(root, root / rel, follow_symlinks)
        if problem:
            problems[rel] = problem
        elif target:
            links.append(BadFile(rel, target))
    hashes, bad = _check_all([(rel, str(root / rel)) for rel, _ in files], skip_bad, workers,
                             max_pixels, problems, hashes=hash_cache)
    keep = [(f, h) for f, h in zip(files, hashes) if h is not None]
    for c in found:
        if not any(fc == c for (_, fc), _ in keep):
            raise DataError(_EMPTY_CLASS.format(root / c) + (" that could be read" if any(
                fc == c for _, fc in files) else ""), "add images or remove the folder")
    index = {c: i for i, c in enumerate(classes)}
    paths = [rel for (rel, _), _ in keep]
    sha = [h for _, h in keep]
    return Dataset(root=str(root), classes=list(classes), paths=paths,
                   labels=np.array([index[c] for (_, c), _ in keep], np.int64), images=None,
                   fingerprint=fingerprint_of(paths, sha), bad=bad, ignored=ignored,
                   sha256=sha, links=links)


def read_table(path: Path):
    """A manifest as a DataFrame (not to be modified: the last two are kept, since the
    pre-flight check, the class list and the item list all read the same file, until
    :func:`read_manifest` has listed it)."""
    return _parse_table(*_table_key(path))


def _table_key(path: Path) -> tuple:
    """What names one version of a manifest: its path, format, mtime and size."""
    fmt = MANIFEST_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise DataError(f"manifest {path}: unknown format {path.suffix or '(no extension)'}",
                        "use a .csv, .jsonl or .parquet file")
    if not path.is_file():
        raise DataError(f"manifest {path} does not exist", "pass the path of a manifest file")
    st = path.stat()
    return str(path), str(path.resolve()), fmt, st.st_mtime_ns, st.st_size


@functools.lru_cache(maxsize=2)
def _parse_table(shown: str, where: str, fmt: str, mtime_ns: int, size: int):
    import pandas as pd

    path = Path(shown)
    try:
        if fmt == "csv":
            return pd.read_csv(where, dtype=str, keep_default_na=False)
        if fmt == "jsonl":
            return pd.read_json(where, lines=True, dtype=False)
        return pd.read_parquet(where)
    except ImportError as exc:
        raise DataError(f"manifest {path}: cannot be read ({exc})",
                        "pip install pyarrow") from None
    except Exception as exc:  # pandas raises many parser errors; all mean "not a manifest"
        raise DataError(f"manifest {path}: not a readable {fmt} table "
                        f"({type(exc).__name__}: {str(exc)[:100]})",
                        "check the file; one row per image with a path column") from None


def _shared(values: list) -> list:
    """``values`` with equal strings one object: a metadata column (site, camera) repeats
    a few values over a million rows, each otherwise its own string for the whole audit."""
    one: dict = {}
    return [one.setdefault(v, v) for v in values]


def _text(value) -> str | None:
    if value is None:
        return None
    if isinstance(value, float) and np.isnan(value):
        return None
    text = str(value).strip()
    return text or None


def manifest_classes(manifest: str | os.PathLike) -> list[str]:
    """The class names a manifest's label column holds, sorted (kept per version of the
    file: the model is loaded with them after the listing has dropped the table)."""
    return list(_classes_of(*_table_key(Path(manifest))))


@functools.lru_cache(maxsize=8)
def _classes_of(*key) -> tuple[str, ...]:
    return tuple(_labels_in(_parse_table(*key)))


def _labels_in(table) -> list[str]:
    if "label" not in table.columns:
        return []
    return sorted({t for t in map(_text, table["label"]) if t})


def read_manifest(manifest: str | os.PathLike, *, classes: list[str] | None = None,
                  skip_bad: bool = False, max_pixels: int = DEFAULT_MAX_PIXELS,
                  workers: int = 4, hash_cache=None) -> Dataset:
    """List, check and hash a manifest's items (see the module docstring; ``hash_cache``:
    :func:`_check_all`).

    Returns a Dataset with ``images=None``, ``paths`` = item ids, ``locations``,
    ``labels`` (-1 for unlabelled rows), ``meta`` (the other columns, as text or
    None) and ``manifest`` = the file.
    """
    path = Path(manifest)
    table = read_table(path)
    if "path" not in table.columns:
        raise DataError(f"manifest {path} has no 'path' column (columns: "
                        f"{list(table.columns)[:8]})", "name the image column 'path'")
    if not len(table):
        raise DataError(f"manifest {path} has no rows", "list at least one image")
    base = path.parent
    names = list(classes) if classes is not None else _labels_in(table)
    index = {c: i for i, c in enumerate(names)}
    meta_cols = [str(c) for c in table.columns if c not in RESERVED]
    problems: dict[str, str] = {}
    jobs, ids, labels, seen = [], [], [], {}
    derived = True  # every location is the manifest's folder joined with the item's id
    join = _joiner(base)
    column = {c: list(map(_text, table[c].tolist())) if c in table.columns
              else [None] * len(table) for c in ("path", "label", "id")}
    for row, (written, label, given) in enumerate(zip(column["path"], column["label"],
                                                      column["id"]), start=1):
        name = f"{path.name} row {row}" + (f" ({written})" if written else "")
        location = written or ""
        try:
            if written and not is_uri(written):
                location = join(written)
        except DataError as exc:
            problems[name] = exc.message
        if not written:
            problems[name] = "empty path"
        elif location in seen:
            problems[name] = f"duplicate of row {seen[location]}"
        elif label is not None and label not in index:
            problems[name] = (f"label {label!r} is not one of the model's classes {names}")
        seen.setdefault(location, row)
        jobs.append((name, location))
        ids.append(given or written or name)
        derived = derived and bool(written) and not written.startswith("file:") \
            and not is_uri(written) and (not given or given == written)
        labels.append(index.get(label, -1))
    hashes, bad = _check_all(jobs, skip_bad, workers, max_pixels, problems, rows=True,
                             hashes=hash_cache)
    keep = [k for k, h in enumerate(hashes) if h is not None]
    if not keep:
        raise DataError(f"manifest {path}: none of its {len(jobs)} rows can be read",
                        "fix the paths (relative to the manifest's folder)")
    ids_kept = [ids[k] for k in keep]
    dupes = {i for i, n in Counter(ids_kept).items() if n > 1} \
        if len(set(ids_kept)) < len(ids_kept) else set()
    if dupes:
        raise DataError(f"manifest {path}: item id {sorted(dupes)[0]!r} is used by more than "
                        "one row", "give every row a unique id (or drop the id column)")
    sha = [hashes[k] for k in keep]
    meta = {c: _shared([_text(v) for v in table[c].iloc[keep].tolist()]) for c in meta_cols}
    # Listed: the parsed table is dropped (a million rows' frame is hundreds of MB that
    # the audit would otherwise hold to its end); the class list stays cached.
    del table
    _parse_table.cache_clear()
    return Dataset(root=str(base), classes=names, paths=ids_kept,
                   labels=np.array([labels[k] for k in keep], np.int64), images=None,
                   fingerprint=fingerprint_of(ids_kept, sha), bad=bad, ignored=[], sha256=sha,
                   # Not kept when each is the folder joined with the id (what
                   # Dataset.location makes of it): a second string per item otherwise.
                   locations=[] if derived else [jobs[k][1] for k in keep],
                   meta=meta,
                   manifest=str(path))


def decode_batch(data: Dataset, index: np.ndarray, image_size: int, *, skip_bad: bool,
                 max_pixels: int = DEFAULT_MAX_PIXELS, pool: ThreadPoolExecutor | None = None,
                 with_phash: bool = False):
    """Decode the items at ``index``.

    Returns
    -------
    pixels : ndarray of shape (n_ok, s, s, 3), uint8
    ok : ndarray of bool, shape (len(index),): which items decoded
    bad : list of BadFile (only with ``skip_bad``; otherwise DataError)
    phash : ndarray of shape (n_ok,), uint64, only ``with_phash``: each file's
        :func:`audit.core.imagehash.phash_of`, from its full-size decode.
    """
    def one(k: int):
        location = data.location(int(k))
        try:
            raw = read_bytes(location)
            out = decode_image(location, image_size, max_pixels, data=raw, with_phash=True) \
                if with_phash else (decode_image(location, image_size, max_pixels, data=raw), 0)
            return out
        except DataError as exc:
            if not skip_bad:
                raise
            return BadFile(data.paths[int(k)], exc.message.split(": ", 1)[-1])

    out = list(pool.map(one, index)) if pool is not None else [one(k) for k in index]
    ok = np.array([not isinstance(d, BadFile) for d in out], bool)
    good = [d for d in out if not isinstance(d, BadFile)]
    stack = np.stack([d[0] for d in good]) if good else \
        np.zeros((0, image_size, image_size, 3), np.uint8)
    bad = [d for d in out if isinstance(d, BadFile)]
    if with_phash:
        return stack, ok, bad, np.array([d[1] for d in good], np.uint64)
    return stack, ok, bad


def perceptual_hashes(data: Dataset, *, max_pixels: int = DEFAULT_MAX_PIXELS,
                      workers: int = 4, cache=None) -> np.ndarray:
    """Each item's :func:`audit.core.imagehash.phash_of` from its full-size decode (the
    value the stream computes), before any model is loaded.

    Returns
    -------
    ndarray of shape (n,), uint64
        0 for a file that does not decode now (the stream then names it as bad).
        ``cache`` (an :class:`audit.core.itemcache.ItemCache`) keeps each content's
        hash, so a re-audit decodes only new files.
    """
    from audit.core.imagehash import PHASH_VARIANT

    known = cache.phashes(sorted(set(data.sha256)), PHASH_VARIANT) if cache is not None else {}

    def one(k: int) -> int:
        if data.sha256[k] in known:
            return known[data.sha256[k]]
        location = data.location(k)
        try:
            return int(decode_image(location, 1, max_pixels, data=read_bytes(location),
                                    with_phash=True)[1])
        except DataError:
            return 0

    # Known hashes answered here: a thread pool's task per item costs more than the answer
    # (40 us; 4 s of a 100 000-row launcher whose workers had hashed every file).
    out = np.array([known.get(h, 0) for h in data.sha256], np.uint64)
    todo = [k for k, h in enumerate(data.sha256) if h not in known]
    if todo:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            out[todo] = np.array(list(pool.map(one, todo)), np.uint64)
    if cache is not None:
        fresh = {data.sha256[k]: int(h) for k, h in enumerate(out)
                 if h and data.sha256[k] not in known}
        cache.put_phashes(fresh, PHASH_VARIANT)
    return out


def scan_unlabelled(root: str | os.PathLike, *, skip_bad: bool = False,
                    follow_symlinks: bool = False, max_pixels: int = DEFAULT_MAX_PIXELS,
                    workers: int = 4, hash_cache=None) -> Dataset:
    """Every image under ``root`` (any depth), checked and hashed, for the OOD check.

    Labels are all -1 and ``classes`` is ``[]``; as :func:`model.data.load_unlabelled`
    without decoding.
    """
    from model.data import list_unlabelled

    root = Path(root)
    rels, ignored = list_unlabelled(root)
    problems = {}
    for rel in rels:
        problem, _ = link_problem(root, root / rel, follow_symlinks)
        if problem:
            problems[rel] = problem
    hashes, bad = _check_all([(rel, str(root / rel)) for rel in rels], skip_bad, workers,
                             max_pixels, problems, hashes=hash_cache)
    paths = [r for r, h in zip(rels, hashes) if h is not None]
    if not paths:
        raise DataError(f"folder {root} holds no readable images", "replace the bad files")
    sha = [h for h in hashes if h is not None]
    return Dataset(root=str(root), classes=["unknown"], paths=paths,
                   labels=np.full(len(paths), -1, np.int64), images=None,
                   fingerprint=fingerprint_of(paths, sha), bad=bad, ignored=ignored,
                   sha256=sha)
