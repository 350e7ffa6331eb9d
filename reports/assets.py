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
