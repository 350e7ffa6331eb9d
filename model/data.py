"""Image folders: scanning, decoding, fingerprinting and splitting.

A dataset is a folder with one sub-folder per class (``root/<class>/<image>``).
Images are decoded once, with EXIF orientation applied, converted to RGB and
resized to a square of ``image_size`` pixels, into a ``uint8`` array of shape
``(n_images, image_size, image_size, 3)``. Items keep a stable order: classes
sorted by name, files sorted by name inside each class.

Files that cannot be used are never dropped silently: a corrupt, truncated,
zero-byte, unreadable or non-image file, an image over the pixel limit (a
decompression bomb), a dangling or looping symbolic link, and a link to a file
outside the data folder (unless ``follow_symlinks=True``, which records it)
raises :class:`~audit.core.errors.DataError` naming it, or, with ``skip_bad=True``,
is left out and recorded in ``Dataset.bad``.
Hidden files (``.DS_Store``) and nested folders are recorded in
``Dataset.ignored``.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from audit.core.errors import DataError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".webp")

_NOT_A_FOLDER = "data folder {0} does not exist or is not a folder"
_NO_CLASSES = "data folder {0} has no class sub-folders"
_EMPTY_CLASS = "class folder {0} holds no images"
_NESTED = "nested folder (only files directly in a class folder are read)"
_LAYOUT_HINT = "expected one sub-folder per class, e.g. DIR/glass/img1.jpg"
_BAD_FILE_HINT = "remove or replace it, or pass --skip-bad to skip and record it"
#: Bad and ignored files listed in a dataset's description (all are counted).
LISTED_FILES = 100
#: Pillow's default decompression-bomb limit (pixels).
DEFAULT_MAX_PIXELS = 89_478_485


@dataclass(frozen=True)
class BadFile:
    """A file that could not be used, with the reason."""

    path: str
    reason: str


@dataclass
class Dataset:
    """Decoded images of one folder.

    Attributes
    ----------
    root : str
        The folder the images came from.
    classes : list of str
        Class names in label order (sorted).
    paths : list of str
        Paths relative to ``root``, shape ``(n_images,)``, in item order.
    labels : ndarray of shape (n_images,), dtype int64
        Index into ``classes`` for each item.
    images : ndarray of shape (n_images, size, size, 3), dtype uint8
        RGB pixels in [0, 255].
    fingerprint : str
        sha256 over the sorted relative paths and contents of the used files.
    sha256 : list of str
        Content sha256 (hex) of each item's file, shape ``(n_images,)``: what the
        leakage check matches training and evaluation items by.
    bad : list of BadFile
        Files skipped with ``skip_bad=True``.
    ignored : list of BadFile
        Hidden files and nested folders that were not read.
    """

    root: str
    classes: list[str]
    paths: list[str]
    labels: np.ndarray
    images: np.ndarray
    fingerprint: str
    bad: list[BadFile] = field(default_factory=list)
    ignored: list[BadFile] = field(default_factory=list)
    sha256: list[str] = field(default_factory=list)
    #: :func:`audit.core.imagehash.phash_of` of each item's file (decoded datasets only).
    phash: list[int] = field(default_factory=list)
    links: list[BadFile] = field(default_factory=list)  # followed links: path, target
    #: Where each item is read from (absolute path or URI); empty: ``root / path``.
    locations: list[str] = field(default_factory=list)
    #: Metadata columns of a manifest (site, camera, ...): column -> value per item.
    meta: dict[str, list] = field(default_factory=dict)
    #: "folder", or the manifest file the items were listed in.
    manifest: str | None = None

    @property
    def class_counts(self) -> dict[str, int]:
        """Number of images per class, in class order."""
        counts = np.bincount(self.labels[self.labels >= 0], minlength=len(self.classes))
        return {c: int(n) for c, n in zip(self.classes, counts)}

    def subset(self, index: np.ndarray) -> Dataset:
        """The items at ``index`` (same classes; fingerprint of the parent)."""
        index = np.asarray(index, dtype=np.int64)
        return Dataset(
            root=self.root,
            classes=self.classes,
            paths=[self.paths[i] for i in index],
            labels=self.labels[index],
            images=self.images[index] if self.images is not None else None,
            fingerprint=self.fingerprint,
            bad=self.bad,
            ignored=self.ignored,
            sha256=[self.sha256[i] for i in index] if self.sha256 else [],
            phash=[self.phash[i] for i in index] if self.phash else [],
            links=self.links,
            locations=[self.locations[i] for i in index] if self.locations else [],
            meta={c: [v[i] for i in index] for c, v in self.meta.items()},
            manifest=self.manifest,
        )

    def location(self, k: int) -> str:
        """Where item ``k`` is read from."""
        return self.locations[k] if self.locations else str(Path(self.root, self.paths[k]))

    def describe(self, unreadable: set[str] | None = None) -> dict:
        """A JSON-ready summary: root, fingerprint, counts, bad and ignored files.

        ``unreadable``: listed items that failed to decode later (they are among ``bad``):
        not counted in ``n_items`` or the class counts, so every item counts once."""
        from audit.core.stats import imbalance_ratio

        if unreadable:
            keep = [i for i, p in enumerate(self.paths) if p not in unreadable]
            return self.subset(np.array(keep, np.int64)).describe()
        counts = self.class_counts
        return {
            "root": self.root,
            "fingerprint": self.fingerprint,
            "n_items": len(self.paths),
            "classes": self.classes,
            "class_counts": counts,
            "imbalance_ratio": imbalance_ratio(counts),
            # Listed up to a bound (counted in full) so results.json stays small.
            "bad_files": [vars(b) for b in self.bad[:LISTED_FILES]],
            "n_bad_files": len(self.bad),
            "ignored_files": [vars(b) for b in self.ignored[:LISTED_FILES]],
            "n_ignored_files": len(self.ignored),
            "followed_links": [{"path": b.path, "target": b.reason} for b in self.links],
            "manifest": self.manifest,
            "metadata_columns": sorted(self.meta),
            "n_unlabelled": int(np.sum(self.labels < 0)),
        }


def scan_folder(root: str | os.PathLike) -> tuple[list[str], list[tuple[str, str]], list[BadFile]]:
    """List a class-per-folder tree without reading any image.

    Returns
    -------
    classes : list of str
        Sorted class folder names.
    files : list of (relative path, class name)
        Candidate files, sorted by class then name.
    ignored : list of BadFile
        Hidden files, loose files at the top level and nested folders.
    """
    root = Path(root)
    if not root.is_dir():
        raise DataError(_NOT_A_FOLDER.format(root), _LAYOUT_HINT)
    classes: list[str] = []
    files: list[tuple[str, str]] = []
    ignored: list[BadFile] = []
    for entry in sorted(_listdir(root), key=lambda p: p.name):
        if entry.name.startswith("."):
            continue
        if not entry.is_dir():
            ignored.append(BadFile(entry.name, "file outside a class folder"))
            continue
        classes.append(entry.name)
        for item in sorted(_listdir(entry), key=lambda p: p.name):
            rel = f"{entry.name}/{item.name}"
            if item.name.startswith("."):
                ignored.append(BadFile(rel, "hidden file"))
            elif item.is_dir() and not item.is_symlink():
                ignored.append(BadFile(rel, _NESTED))
            else:
                files.append((rel, entry.name))
    if not classes:
        raise DataError(_NO_CLASSES.format(root), _LAYOUT_HINT)
    return classes, files, ignored


def _listdir(folder: Path) -> list[Path]:
    try:
        return list(folder.iterdir())
    except OSError as exc:
        raise DataError(f"folder {folder} cannot be listed ({exc.strerror or exc})",
                        "check its permissions") from None


def link_problem(root: Path, path: Path, follow_symlinks: bool) -> tuple[str | None, str | None]:
    """Why a symbolic link (``path`` or a folder above it inside ``root``) is a bad file.

    Returns ``(problem, target)``: ``problem`` is None for a usable file; ``target``
    is the resolved target of a followed link leaving ``root`` (to record), else None.
    """
    top = root.resolve()
    inside = [path, *(p for p in path.parents if root in p.parents)]
    if not any(p.is_symlink() for p in inside):
        return None, None
    try:
        target = path.resolve(strict=True)
    except FileNotFoundError:
        return "dangling symbolic link (its target does not exist)", None
    except (RuntimeError, OSError) as exc:
        return f"symbolic link that cannot be resolved ({exc})", None
    if top == target or top in target.parents:
        return None, None
    if not follow_symlinks:
        return (f"symbolic link to {target}, outside the data folder; set [data] "
                "follow_symlinks = true to allow such links"), None
    return None, str(target)


def decode_image(path: str | os.PathLike, image_size: int,
                 max_pixels: int = DEFAULT_MAX_PIXELS, *, data: bytes | None = None,
                 header_only: bool = False, with_phash: bool = False):
    """Decode one image file to RGB ``uint8`` of shape (image_size, image_size, 3).

    EXIF orientation is applied before resizing (bilinear, antialiased).
    An image of more than ``max_pixels`` pixels is refused before it is decoded
    (a decompression bomb). ``data`` gives the file's bytes (read through a URI);
    ``header_only`` checks the file and its header and returns None without
    decoding the pixels (the cheap check run on every item before streaming);
    ``with_phash`` returns ``(pixels, phash)``, the file's
    :func:`audit.core.imagehash.phash_of` taken from the full-size decode, so it does
    not depend on the model's input size.

    Raises
    ------
    DataError
        If the file is empty, unreadable, not an image, too large, truncated or
        corrupt.
    """
    import io

    from PIL import Image, ImageOps, UnidentifiedImageError

    name = str(path)
    suffix = os.path.splitext(name.split("?", 1)[0])[1]
    if suffix.lower() not in IMAGE_EXTENSIONS:
        raise DataError(
            f"{name}: not an image file (extension {suffix or 'none'}; "
            f"expected one of {', '.join(IMAGE_EXTENSIONS)})",
            _BAD_FILE_HINT,
        )
    if data is None:
        path = Path(path)
        try:
            size = path.stat().st_size
        except OSError as exc:
            raise DataError(f"{path}: cannot be read ({exc.strerror or exc})", _BAD_FILE_HINT) \
                from None
        if not os.access(path, os.R_OK):
            raise DataError(f"{path}: not readable (permission denied)", _BAD_FILE_HINT)
    else:
        size = len(data)
    if size == 0:
        raise DataError(f"{name}: zero-byte file", _BAD_FILE_HINT)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            Image.MAX_IMAGE_PIXELS = max_pixels
            with Image.open(path if data is None else io.BytesIO(data)) as im:
                if header_only:
                    if not _ends_whole(im.format, path if data is None else data):
                        im.load()  # raises for a truncated file; a whole one is let be
                    return None
                im = ImageOps.exif_transpose(im).convert("RGB")
                pixels = np.asarray(im.resize((image_size, image_size), Image.BILINEAR),
                                    dtype=np.uint8)
                if with_phash:
                    from audit.core.imagehash import phash_of

                    return pixels, phash_of(im)
                return pixels
    except UnidentifiedImageError:
        raise DataError(f"{name}: not a readable image", _BAD_FILE_HINT) from None
    except (Image.DecompressionBombWarning, Image.DecompressionBombError) as exc:
        raise DataError(f"{name}: image too large, a possible decompression bomb ({exc})",
                        _BAD_FILE_HINT + "; or raise [data] max_image_pixels") from None
    except PermissionError:
        raise DataError(f"{name}: not readable (permission denied)", _BAD_FILE_HINT) from None
    except (OSError, SyntaxError, ValueError, MemoryError) as exc:
        raise DataError(f"{name}: corrupt or truncated image ({exc})", _BAD_FILE_HINT) from None


def _ends_whole(fmt: str | None, source: bytes | Path) -> bool:
    """Whether a JPEG, PNG or WebP file's bytes end as a whole file ends, from its last
    bytes only: a truncated file (a cut download, a full disk) is then found by the cheap
    check before any model loads, not in the middle of the audit.

    False only means "not sure" (e.g. data appended after the image, as some cameras do):
    the caller then decodes the file to be certain.
    """
    if isinstance(source, bytes):
        tail, size, head = source[-_TAIL:], len(source), source[:12]
    else:
        with open(source, "rb") as fh:
            head = fh.read(12)
            size = fh.seek(0, os.SEEK_END)
            fh.seek(max(0, size - _TAIL))
            tail = fh.read()
    if fmt == "JPEG":
        # The end-of-image marker after the last start-of-scan: in entropy-coded data
        # every 0xFF byte is stuffed, so neither marker appears there by chance.
        sos, eoi = tail.rfind(b"\xff\xda"), tail.rfind(b"\xff\xd9")
        return eoi >= 0 and eoi > sos
    if fmt == "PNG":
        return b"IEND" in tail[-64:]
    if fmt == "WEBP":  # RIFF size field: the bytes after the 8-byte RIFF header
        return head[:4] == b"RIFF" and int.from_bytes(head[4:8], "little") + 8 <= size
    return True


_TAIL = 4096


def content_hashes(root: str | os.PathLike, rel_paths: list[str]) -> list[str]:
    """sha256 (hex) of each file's bytes, in the order of ``rel_paths``."""
    return [hashlib.sha256(Path(root, rel).read_bytes()).hexdigest() for rel in rel_paths]


def fingerprint_of(rel_paths: list[str], hashes: list[str]) -> str:
    """sha256 over the sorted (relative path, content sha256) pairs."""
    digest = hashlib.sha256()
    for rel, h in sorted(zip(rel_paths, hashes)):
        digest.update(rel.encode("utf-8") + b"\0")
        digest.update(bytes.fromhex(h))
    return digest.hexdigest()


def file_fingerprint(root: str | os.PathLike, rel_paths: list[str]) -> str:
    """sha256 over the sorted relative paths and the bytes of each file."""
    return fingerprint_of(list(rel_paths), content_hashes(root, rel_paths))


def load_dataset(
    root: str | os.PathLike,
    image_size: int,
    *,
    skip_bad: bool = False,
    classes: list[str] | None = None,
    workers: int = 4,
    follow_symlinks: bool = False,
    max_pixels: int = DEFAULT_MAX_PIXELS,
) -> Dataset:
    """Scan, decode and fingerprint an image folder.

    Parameters
    ----------
    root : path
        Folder with one sub-folder per class.
    image_size : int
        Side of the square the images are resized to, in pixels.
    skip_bad : bool, default=False
        Skip unreadable files and record them instead of raising.
    classes : list of str, optional
        The class order a model expects. Every data class must be in it;
        classes of the model that the data lacks are allowed (their count is 0).
    workers : int, default=4
        Decoding threads (PIL releases the GIL while decoding).
    follow_symlinks : bool, default=False
        Use links to files outside ``root`` (recorded in ``Dataset.links``)
        instead of treating them as bad files.
    max_pixels : int
        Images with more pixels are bad files (decompression bombs).

    Raises
    ------
    DataError
        Wrong layout, an empty class folder, a bad file (without
        ``skip_bad``), or a data class the model does not know.
    """
    root = Path(root)
    found, files, ignored = scan_folder(root)
    if classes is None:
        classes = found
    else:
        unknown = [c for c in found if c not in classes]
        if unknown:
            raise DataError(
                f"data folder {root} has classes the model does not know: {unknown}; "
                f"the model's classes are {classes}",
                "audit data with the model's classes, or retrain the model on these classes",
            )
    counts = Counter(c for _, c in files)
    for c in found:
        if counts[c] == 0:
            raise DataError(_EMPTY_CLASS.format(root / c), "add images or remove the folder")

    decoded, bad, links = _decode_all(root, [rel for rel, _ in files], image_size, skip_bad,
                                      workers, follow_symlinks, max_pixels)
    keep = [(f, d) for f, d in zip(files, decoded) if d is not None]
    kept_counts = Counter(c for (_, c), _ in keep)
    for c in found:
        if kept_counts[c] == 0:
            raise DataError(
                _EMPTY_CLASS.format(root / c) + " that could be read",
                "replace the unreadable files listed with --skip-bad",
            )
    index = {c: i for i, c in enumerate(classes)}
    paths = [rel for (rel, _), _ in keep]
    hashes = content_hashes(root, paths)
    images = (
        np.stack([d for _, (d, _) in keep])
        if keep
        else np.zeros((0, image_size, image_size, 3), np.uint8)
    )
    return Dataset(
        root=str(root),
        classes=list(classes),
        paths=paths,
        labels=np.array([index[c] for (_, c), _ in keep], dtype=np.int64),
        images=images,
        fingerprint=fingerprint_of(paths, hashes),
        bad=bad,
        ignored=ignored,
        sha256=hashes,
        phash=[h for _, (_, h) in keep],
        links=links,
    )


def _decode_all(root: Path, rels: list[str], image_size: int, skip_bad: bool, workers: int,
                follow_symlinks: bool = False, max_pixels: int = DEFAULT_MAX_PIXELS
                ) -> tuple[list[np.ndarray | None], list[BadFile], list[BadFile]]:
    """Decode files in parallel to (pixels, phash); bad ones raise, or become None and a
    BadFile.

    Also returns the followed links leaving ``root`` (path, target).
    """

    def _decode(rel: str) -> tuple[np.ndarray | BadFile, str | None]:
        try:
            problem, target = link_problem(root, root / rel, follow_symlinks)
            if problem:
                raise DataError(f"{root / rel}: {problem}", _BAD_FILE_HINT)
            return decode_image(root / rel, image_size, max_pixels, with_phash=True), target
        except DataError as exc:
            if not skip_bad:
                raise
            return BadFile(rel, exc.message.split(": ", 1)[-1]), None

    with ThreadPoolExecutor(max_workers=workers) as pool:
        results = list(pool.map(_decode, rels))
    decoded = [d for d, _ in results]
    links = [BadFile(rel, t) for rel, (_, t) in zip(rels, results) if t is not None]
    bad = [d for d in decoded if isinstance(d, BadFile)]
    return [None if isinstance(d, BadFile) else d for d in decoded], bad, links


def list_unlabelled(root: Path) -> tuple[list[str], list[BadFile]]:
    """Relative paths of every file under ``root`` (any depth), and the hidden ones."""
    if not root.is_dir():
        raise DataError(_NOT_A_FOLDER.format(root), "pass a folder of images")
    rels, ignored = [], []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            rel = Path(dirpath, name).relative_to(root).as_posix()
            (ignored.append(BadFile(rel, "hidden file")) if name.startswith(".")
             else rels.append(rel))
    if not rels:
        raise DataError(f"folder {root} holds no images", "add images or drop the setting")
    return rels, ignored


def load_unlabelled(root: str | os.PathLike, image_size: int, *, skip_bad: bool = False,
                    workers: int = 4, follow_symlinks: bool = False,
                    max_pixels: int = DEFAULT_MAX_PIXELS) -> Dataset:
    """Every image under ``root`` (any depth), for out-of-distribution checks.

    Labels are all 0 and ``classes`` is ``["unknown"]``. Hidden files are
    recorded in ``ignored``; other non-image files are bad files as usual.
    """
    root = Path(root)
    rels, ignored = list_unlabelled(root)
    decoded, bad, links = _decode_all(root, rels, image_size, skip_bad, workers,
                                      follow_symlinks, max_pixels)
    paths = [r for r, d in zip(rels, decoded) if d is not None]
    if not paths:
        raise DataError(f"folder {root} holds no readable images", "replace the bad files")
    hashes = content_hashes(root, paths)
    return Dataset(root=str(root), classes=["unknown"], paths=paths,
                   labels=np.zeros(len(paths), np.int64),
                   images=np.stack([d[0] for d in decoded if d is not None]),
                   fingerprint=fingerprint_of(paths, hashes), bad=bad, ignored=ignored,
                   sha256=hashes, phash=[d[1] for d in decoded if d is not None], links=links)


def part_sizes(fractions: tuple[float, ...], n: int) -> np.ndarray:
    """How many of ``n`` items each part gets: ``fractions * n`` rounded by largest
    remainder (the leftover items go to the parts that lost most), shape (n_parts,)."""
    exact = np.array(fractions, np.float64) * n
    sizes = np.floor(exact).astype(int)
    for k in np.argsort(-(exact - sizes), kind="stable")[: n - sizes.sum()]:
        sizes[k] += 1
    return sizes


def stratified_split(
    labels: np.ndarray, fractions: tuple[float, ...], seed: int,
    keys: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Split item indices into parts with the same class mix, deterministically.

    Parameters
    ----------
    labels : ndarray of shape (n_items,)
        Class index per item.
    fractions : tuple of float
        Share of items per part, e.g. ``(0.7, 0.15, 0.15)``; must sum to 1.
    seed : int
        The same seed and labels always give the same parts.
    keys : ndarray of shape (n_items,), uint64, optional
        Item keys (:func:`audit.core.accumulators.content_keys`): each class is put in key
        order before it is shuffled, so the parts do not depend on the order the items
        were listed in (a folder and a manifest of the same files split alike).

    Returns
    -------
    list of ndarray of int64
        Sorted indices of each part, in the order of ``fractions``.

    Every class is split on its own (largest-remainder rounding), so each part
    gets its share of every class, even the rare ones.
    """
    fractions = tuple(float(f) for f in fractions)
    if any(f < 0 for f in fractions) or abs(sum(fractions) - 1.0) > 1e-6:
        raise DataError(f"split fractions must be >= 0 and sum to 1; received {fractions}")
    rng = np.random.default_rng(seed)
    parts: list[list[int]] = [[] for _ in fractions]
    labels = np.asarray(labels)
    for c in np.unique(labels):
        members = np.flatnonzero(labels == c)
        if keys is not None:
            members = members[np.argsort(np.asarray(keys)[members], kind="stable")]
        members = members[rng.permutation(len(members))]
        sizes = part_sizes(fractions, len(members))
        start = 0
        for part, size in zip(parts, sizes):
            part.extend(members[start : start + size].tolist())
            start += size
    return [np.array(sorted(p), dtype=np.int64) for p in parts]
