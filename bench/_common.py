"""Paths and helpers shared by the benchmarks."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("WASTE_AUDIT_SHARED", ROOT.parent / "shared"))
TRASHNET = SHARED / "data" / "trashnet"
os.environ.setdefault("KERAS_HOME", str(SHARED / "keras"))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def subset(dst: Path, n_total: int, seed: int = 0) -> Path:
    """Copy a stratified subset of about ``n_total`` TrashNet images to ``dst``."""
    import numpy as np

    from model.data import scan_folder, stratified_split

    classes, files, _ = scan_folder(TRASHNET)
    labels = np.array([classes.index(c) for _, c in files])
    frac = min(1.0, n_total / len(files))
    keep = stratified_split(labels, (frac, 1 - frac), seed)[0] if frac < 1 else range(len(files))
    for i in keep:
        rel = files[i][0]
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(TRASHNET / rel, dst / rel)
    return dst
