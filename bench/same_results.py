"""Same inputs, same results: canonical hashes of three audits' results.json and items.parquet.

Used across a refactor (issue 32): run before and after, the hashes must match. Volatile
fields are dropped before hashing: wall-clock times (``created_at``, ``finished_at``,
``timings``, the arm's ``wall_s`` and ``real_time_factor``) and the output folder's path.

Volatile fields are dropped, and the folders of the checkout and of the work are named,
so two checkouts compare.

1. the embedded default audit (``audit run``, sim and report on);
2. the whole TrashNet folder (2022 images) with the shipped tiny model, --ood of a few
   other images, sim in distinct mode;
3. a manifest of the embedded images with a ``site`` column, fairness groups, and the first
   audit as the drift reference.

    .venv/bin/python bench/same_results.py OUTDIR [--json hashes.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
from pathlib import Path

from _common import ROOT, TRASHNET

# ``identity`` hashes the inputs' bytes: the third audit's reference is the first audit's
# folder, whose results.json carries its own timestamps, so it differs on every run.
VOLATILE = {"created_at", "finished_at", "timings", "wall_s", "real_time_factor",
            "archived_at", "cycles_per_s", "identity"}


def canonical(doc, places: dict[str, str]):
    """``doc`` without volatile fields, with machine-specific folders named."""
    if isinstance(doc, dict):
        return {k: canonical(v, places) for k, v in doc.items() if k not in VOLATILE}
    if isinstance(doc, list):
        return [canonical(v, places) for v in doc]
    if isinstance(doc, str):
        for where, name in places.items():
            doc = doc.replace(where, name)
        return doc
    return doc


def audit(args: list[str], out: Path) -> dict:
    proc = subprocess.run([sys.executable, "-m", "audit", "run", *args, "--out", str(out),
                           "--quiet"], cwd=ROOT, capture_output=True, text=True)
    if proc.returncode not in (0, 1):
        raise SystemExit(f"audit failed: {proc.stderr[-2000:]}")
    doc = json.loads((out / "results.json").read_text())
    places = {str(out): "<OUT>", str(out.parent): "<WORK>", str(ROOT): "<ROOT>"}
    text = json.dumps(canonical(doc, places), sort_keys=True)
    return {"results": hashlib.sha256(text.encode()).hexdigest(),
            "items_parquet": hashlib.sha256((out / "items.parquet").read_bytes()).hexdigest()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("work", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    images = ROOT / "audit" / "default" / "images"
    hashes = {"default": audit([], work / "default")}
    ood = work / "ood"
    if not ood.exists():
        from PIL import Image

        ood.mkdir()
        for k, p in enumerate(sorted((images / "trash").iterdir())[:8]):
            Image.open(p).rotate(90).save(ood / f"rot_{k}.png")
    hashes["trashnet"] = audit(["--data", str(TRASHNET), "--ood", str(ood), "--no-report"],
                               work / "trashnet")
    import shutil

    copy = work / "images"  # inside the work folder: the manifest's rows name the same paths
    if not copy.exists():
        shutil.copytree(images, copy)
    manifest = work / "items.csv"
    files = sorted(p for p in copy.rglob("*.*") if p.parent.parent == copy)
    manifest.write_text("path,label,site\n" + "".join(
        f"{p},{p.parent.name},{('north', 'south', 'east')[k % 3]}\n"
        for k, p in enumerate(files)))
    cfg = work / "groups.toml"
    cfg.write_text('[fairness]\ngroups = ["site"]\nmin_group_items = 10\n'
                   '[robustness]\ncorruptions = ["gaussian_noise", "occlusion"]\n'
                   "severities = [1, 3]\n[sim]\nenabled = false\n")
    hashes["manifest"] = audit(["--config", str(cfg), "--model",
                                str(ROOT / "audit" / "default" / "model" / "tiny.keras"),
                                "--manifest", str(manifest), "--reference",
                                str(work / "default")], work / "manifest")
    print(json.dumps(hashes, indent=1))
    if args.json:
        args.json.write_text(json.dumps(hashes, indent=1))


if __name__ == "__main__":
    main()
