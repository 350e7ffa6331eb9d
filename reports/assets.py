"""Small thumbnails written next to results.json, for the report.

The report reads only results.json and these files, so it can be re-rendered
without the model or the data folder.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from audit.files import atomic_write_bytes

THUMB_SIDE = 80
N_WORST = 8


def _jpeg(pixels: np.ndarray, side: int = THUMB_SIDE) -> bytes:
    from PIL import Image

    im = Image.fromarray(np.clip(pixels, 0, 255).astype(np.uint8))
    im = im.resize((side, side), Image.BILINEAR)
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=80)
    return buf.getvalue()


def write_thumbnails(out_dir: str | Path, images: np.ndarray, items: list[dict],
                     corruptions: list[str], severities: list[int], seed: int) -> dict:
    """Write thumbnails of the worst errors and of one image under every corruption.

    Parameters
    ----------
    out_dir : path
        The audit's output folder; files go to ``out_dir/assets``.
    images : ndarray of shape (n_eval, s, s, 3)
        Evaluation images, in the order of the eval items.
    items : list of dict
        The eval items of results.json (id, true, pred, confidence).
    corruptions, severities, seed :
        As audited.

    Returns
    -------
    dict for ``results["assets"]`` with paths relative to ``out_dir``.
    """
    from audit.corruptions import corrupt

    assets = Path(out_dir) / "assets"
    wrong = sorted((i for i in items if i["true"] != i["pred"]),
                   key=lambda i: (-i["confidence"], i["id"]))[:N_WORST]
    worst = []
    for item in wrong:
        rel = f"assets/worst_{item['id']}.jpg"
        atomic_write_bytes(Path(out_dir) / rel, _jpeg(images[item["id"]]))
        worst.append({"id": item["id"], "file": rel})
    grid: dict = {}
    if len(images):
        k = 0
        grid = {"item_id": k, "clean": "assets/corrupt_clean.jpg", "corruptions": {}}
        atomic_write_bytes(assets / "corrupt_clean.jpg", _jpeg(images[k]))
        for name in corruptions:
            files = []
            for sev in severities:
                # the first image with the audit's seed and batch index, as audited
                x = corrupt(images[:1], name, sev, seed, 0)[0]
                rel = f"assets/corrupt_{name}_{sev}.jpg"
                atomic_write_bytes(Path(out_dir) / rel, _jpeg(x))
                files.append(rel)
            grid["corruptions"][name] = files
    return {"worst_misclassified": worst, "corruption_grid": grid,
            "note": "Grad-CAM overlays are not produced"}


N_PAIRS = 12


def write_pair_thumbnails(out_dir: str | Path, pairs: list[dict], pixels: dict[str, np.ndarray],
                          roots: list[str], reference_sha: dict[str, str]) -> list[dict]:
    """Thumbnails of near-duplicate pairs: the audited item and the image it resembles.

    Parameters
    ----------
    pairs : list of dict
        ``path`` (an audited item) and ``matches`` (a training or validation path).
    pixels : dict of path -> ndarray (s, s, 3)
        The audited items' decoded pixels.
    roots : list of str
        Folders where the training images may still be (the model's recorded data
        root, the audited folder); a file there is shown only when its content has
        the sha256 the model recorded (``reference_sha``), so a same-named other
        image is never shown as the match.

    Returns
    -------
    list of {"path", "matches", "file", "match_file" (None when not found)}.
    """
    import hashlib

    from audit.errors import DataError
    from model.data import decode_image

    out = []
    for k, pair in enumerate(pairs[:N_PAIRS]):
        rel = f"assets/near_{k}_item.jpg"
        atomic_write_bytes(Path(out_dir) / rel, _jpeg(pixels[pair["path"]]))
        match_rel = None
        for root in roots:
            candidate = Path(root) / pair["matches"]
            if not candidate.is_file():
                continue
            want = reference_sha.get(pair["matches"])
            if want and hashlib.sha256(candidate.read_bytes()).hexdigest() != want:
                continue
            try:
                match = decode_image(candidate, THUMB_SIDE)
            except DataError:
                continue
            match_rel = f"assets/near_{k}_match.jpg"
            atomic_write_bytes(Path(out_dir) / match_rel, _jpeg(match))
            break
        out.append({"path": pair["path"], "matches": pair["matches"], "file": rel,
                    "match_file": match_rel})
    return out
