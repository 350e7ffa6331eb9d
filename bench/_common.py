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


def archived_audit_folder(audit: Path, n_items: int = 6000, n_assets: int = 8) -> dict:
    """An audit folder the size of a real one (``n_items`` item rows, ``n_assets``
    4 kB assets) for the archive benchmarks; returns its results."""
    import json

    from tests.test_archive import fake_audit

    results = fake_audit(audit)
    results["items"] = [{"id": k, "path": f"glass/{k}.jpg", "proba": [0.1] * 6}
                        for k in range(n_items)]
    (audit / "results.json").write_text(json.dumps(results))
    for k in range(n_assets):
        (audit / "assets" / f"t{k}.jpg").write_bytes(os.urandom(4000))
    return results


def tiny_audit(manifest: Path, out: Path, config: Path, *extra: str) -> dict:
    """``audit run`` of the shipped tiny model on ``manifest`` (no sim, no report) in a
    child process: its wall time, peak RSS (from ``wait4``) and results. Its stderr goes
    to a file beside ``out``: a pipe left unread would stall a chatty audit."""
    import json
    import subprocess
    import sys
    import time

    cmd = [sys.executable, "-m", "audit", "run", "--config", str(config), "--model",
           str(ROOT / "audit/default/model/tiny.keras"), "--manifest", str(manifest),
           "--out", str(out), "--no-sim", "--no-report", "--quiet", *extra]
    log = out.with_name(out.name + ".stderr")
    t = time.perf_counter()
    with open(log, "wb") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    if status != 0:
        raise SystemExit(f"audit failed: {log.read_text(errors='replace')[-800:]}")
    results = json.loads((out / "results.json").read_text())
    return {"wall_s": wall, "peak_rss_mb": usage.ru_maxrss / 1024,
            "cpu_s": usage.ru_utime + usage.ru_stime, "results": results}
