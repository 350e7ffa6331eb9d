"""Small thumbnails written next to results.json, for the report.

The report reads only results.json and these files, so it can be re-rendered
without the model or the data folder.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from audit.core.files import atomic_write_bytes

THUMB_SIDE = 80
N_WORST = 8


def jpeg(pixels: np.ndarray, side: int = THUMB_SIDE) -> bytes:
    from PIL import Image

    im = Image.fromarray(np.clip(pixels, 0, 255).astype(np.uint8))
    im = im.resize((side, side), Image.BILINEAR)
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=80)
    return buf.getvalue()


def write_thumbnails(out_dir: str | Path, worst: list[tuple[int, bytes]],
                     first: np.ndarray | None, first_key: int, corruptions: list[str],
                     severities: list[int], seed: int) -> dict:
    """Write thumbnails of the worst errors and of one image under every corruption.

    Parameters
    ----------
    out_dir : path
        The audit's output folder; files go to ``out_dir/assets``.
    worst : list of (row id, JPEG bytes)
        The most confident misclassified evaluation items, kept during the stream.
    first : ndarray of shape (s, s, 3), or None
        The first evaluation item's pixels (for the corruption grid).
    first_key : int
        Its item key (the corruption's random draws depend on it).
    corruptions, severities, seed :
        As audited.

    Returns
    -------
    dict for ``results["assets"]`` with paths relative to ``out_dir``.
    """
    from audit.core.corruptions import corrupt

    assets = Path(out_dir) / "assets"
    files = []
    for row, data in worst:
        rel = f"assets/worst_{row}.jpg"
        atomic_write_bytes(Path(out_dir) / rel, data)
        files.append({"id": row, "file": rel})
    grid: dict = {}
    if first is not None:
        grid = {"item_id": 0, "clean": "assets/corrupt_clean.jpg", "corruptions": {}}
        atomic_write_bytes(assets / "corrupt_clean.jpg", jpeg(first))
        keys = np.array([first_key], np.uint64)
        for name in corruptions:
            names = []
            for sev in severities:
                x = corrupt(first[None], name, sev, seed, keys)[0]  # as audited
                rel = f"assets/corrupt_{name}_{sev}.jpg"
                atomic_write_bytes(Path(out_dir) / rel, jpeg(x))
                names.append(rel)
            grid["corruptions"][name] = names
    return {"worst_misclassified": files, "corruption_grid": grid,
            "note": "Grad-CAM overlays are not produced"}


N_PAIRS = 12


def write_pair_thumbnails(out_dir: str | Path, pairs: list[dict], pixels,
                          roots: list[str], reference_sha: dict[str, str],
                          decode) -> list[dict]:
    """Thumbnails of near-duplicate pairs: the audited item and the image it resembles.

    Parameters
    ----------
    pairs : list of dict
        ``path`` (an audited item) and ``matches`` (a training or validation path).
    pixels : callable, path -> ndarray (s, s, 3)
        Decodes an audited item (only the few listed pairs are decoded again).
    roots : list of str
        Folders where the training images may still be (the model's recorded data
        root, the audited folder); a file there is shown only when its content has
        the sha256 the model recorded (``reference_sha``), so a same-named other
        image is never shown as the match.
    decode : callable, (path, side) -> ndarray (side, side, 3) or None
        Decodes a matched training image (None when it does not decode): the caller's
        decoder, so the report never imports the data layer.

    Returns
    -------
    list of {"path", "matches", "file", "match_file" (None when not found)}.
    """
    import hashlib

    out = []
    for k, pair in enumerate(pairs[:N_PAIRS]):
        rel = f"assets/near_{k}_item.jpg"
        atomic_write_bytes(Path(out_dir) / rel, jpeg(pixels(pair["path"])))
        match_rel = None
        for root in roots:
            candidate = Path(root) / pair["matches"]
            if not candidate.is_file():
                continue
            want = reference_sha.get(pair["matches"])
            if want and hashlib.sha256(candidate.read_bytes()).hexdigest() != want:
                continue
            match = decode(candidate, THUMB_SIDE)
            if match is None:
                continue
            match_rel = f"assets/near_{k}_match.jpg"
            atomic_write_bytes(Path(out_dir) / match_rel, jpeg(match))
            break
        out.append({"path": pair["path"], "matches": pair["matches"], "file": rel,
                    "match_file": match_rel})
    return out


def write_item_thumbnails(out_dir: str | Path, paths: list[str], pixels,
                          prefix: str) -> list[dict]:
    """Thumbnails of the first :data:`N_PAIRS` items of ``paths`` (decoded again by
    ``pixels``, path -> ndarray (s, s, 3)), as ``assets/<prefix>_<k>.jpg``.

    Returns
    -------
    list of {"path", "file"}.
    """
    out = []
    for k, path in enumerate(paths[:N_PAIRS]):
        rel = f"assets/{prefix}_{k}.jpg"
        atomic_write_bytes(Path(out_dir) / rel, jpeg(pixels(path)))
        out.append({"path": path, "file": rel})
    return out
