"""Feature-space OOD scores on TrashNet with the strong model, and what they cost.

    .venv/bin/python bench/bench_ood.py MODEL [--baseline-checkout DIR] [--shift]

Builds an out-of-distribution folder of things that are not waste on a white board:
real photos that ship inside packages (scikit-image's ``skimage.data``, when installed:
``pip install 'waste-audit[bench]'``; matplotlib's sample photos) and procedural images
(colour fields, gradients, stripes, checkerboards, blurred noise). Runs the full default
audit (no sim, no report) of ../shared/data/trashnet with it as ``--ood`` and prints
AUROC and FPR at 95 % TPR of max-softmax, energy, Mahalanobis and kNN, the OOD review
rule, and the wall time; with ``--baseline-checkout`` the same audit on that checkout
(before the feature scores) for the time they cost. ``--shift`` also audits a
brightness-and-blur shifted copy of the held-out split as --ood (a domain shift, not
new materials).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from _common import ROOT, TRASHNET

SKIMAGE = ("astronaut", "coffee", "chelsea", "rocket", "camera", "coins", "moon", "horse",
           "hubble_deep_field", "immunohistochemistry", "page", "text", "brick", "grass",
           "gravel", "cell", "clock", "colorwheel", "logo", "motorcycle_left", "retina")

ONE_RUN = r"""
import json, sys, tempfile, time
from pathlib import Path
from audit.core.tf_quiet import import_tensorflow
import_tensorflow()
from audit.cli import main
out = Path(tempfile.mkdtemp())
t = time.perf_counter()
code = main(["run", "--model", sys.argv[1], "--data", sys.argv[2], "--ood", sys.argv[3],
             "--out", str(out), "--quiet", "--no-sim", "--no-report"])
wall = time.perf_counter() - t
res = json.loads((out / "results.json").read_text())
print("RESULT " + json.dumps({"code": code, "wall_s": wall, "ood": res["checks"]["ood"],
                              "engine": res["model"]["engine"]["name"]}))
"""


def ood_folder(dst: Path, seed: int = 0) -> Path:
    """Write the OOD images to ``dst`` (PNG); returns it."""
    from PIL import Image, ImageFilter

    dst.mkdir(parents=True, exist_ok=True)
    n = 0
    try:
        import skimage.data as sk

        for name in SKIMAGE:
            try:
                img = np.asarray(getattr(sk, name)())
            except Exception:  # not bundled (needs a download) or not in this version
                continue
            if img.ndim == 2:
                img = np.stack([img] * 3, axis=-1)
            Image.fromarray(img[..., :3].astype(np.uint8)).save(dst / f"skimage_{name}.png")
            n += 1
    except ModuleNotFoundError:
        print("scikit-image not installed: no skimage.data photos", file=sys.stderr)
    import matplotlib.cbook as cbook

    for name in ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png"):
        with cbook.get_sample_data(name) as fh:
            Image.open(fh).convert("RGB").save(dst / f"mpl_{Path(name).stem}.png")
            n += 1
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:256, 0:256] / 255.0
    for i in range(40):
        kind = i % 5
        c1, c2 = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
        if kind == 0:  # a flat colour field
            img = np.broadcast_to(c1, (256, 256, 3))
        elif kind == 1:  # a gradient
            t = (xx * np.cos(i) + yy * np.sin(i))[..., None]
            img = c1 * (1 - t.clip(0, 1)) + c2 * t.clip(0, 1)
        elif kind == 2:  # stripes
            img = np.where((np.sin(xx * rng.uniform(10, 60)) > 0)[..., None], c1, c2)
        elif kind == 3:  # a checkerboard
            k = int(rng.integers(4, 32))
            img = np.where((((xx * 255) // k + (yy * 255) // k) % 2 == 0)[..., None], c1, c2)
        else:  # blurred colour noise (a textured surface)
            noise = Image.fromarray(rng.integers(0, 256, (256, 256, 3), dtype=np.uint8))
            img = np.asarray(noise.filter(ImageFilter.GaussianBlur(float(rng.uniform(1, 6)))))
        Image.fromarray(np.asarray(img, np.float64).clip(0, 255).astype(np.uint8)).save(
            dst / f"procedural_{i:02d}.png")
        n += 1
    print(f"OOD folder: {n} images in {dst}")
    return dst


def shifted_copy(dst: Path, n: int = 200, seed: int = 0) -> Path:
    """A brightness-and-blur shifted copy of a stratified sample of TrashNet (flat)."""
    from _common import subset
    from PIL import Image, ImageEnhance, ImageFilter

    src = subset(dst.parent / "shift_src", n, seed)
    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.rglob("*.jpg")):
        img = Image.open(p).convert("RGB")
        img = ImageEnhance.Brightness(img).enhance(0.6).filter(ImageFilter.GaussianBlur(2))
        img.save(dst / f"{p.parent.name}_{p.stem}.png")
    return dst


def one(checkout: Path, model: str, ood: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    out = subprocess.run([sys.executable, "-c", ONE_RUN, model, str(TRASHNET), str(ood)],
                         cwd=checkout, env=env, capture_output=True, text=True, check=True)
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def show(label: str, res: dict) -> None:
    ood = res["ood"]
    print(f"{label}: {res['wall_s']:.1f} s on {res['engine']}, {ood['n_ood']} OOD vs "
          f"{ood['n_id']} held-out items")
    for score in ("msp", "energy", "mahalanobis", "knn"):
        e = ood.get(score)
        if e and e.get("auroc") is not None:
            print(f"  {score:12s} AUROC {e['auroc']:.3f}  FPR@95%TPR {e['fpr_at_95_tpr']:.3f}")
    if ood.get("review"):
        r = ood["review"]
        print(f"  review rule {r['score']} (keeps {r['coverage']:.0%} of calibration): sends "
              f"{r['ood_sent_to_review']:.1%} of OOD and {r['id_sent_to_review']:.1%} of "
              "held-out items to review")
    print(f"  confidence threshold alone catches {ood['caught_by_reject_threshold']:.1%}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--baseline-checkout", type=Path)
    ap.add_argument("--shift", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        ood = ood_folder(Path(tmp) / "ood")
        show("this checkout", one(ROOT, args.model, ood))
        if args.baseline_checkout:
            show("baseline checkout", one(args.baseline_checkout, args.model, ood))
        if args.shift:
            show("shifted copy as OOD", one(ROOT, args.model, shifted_copy(Path(tmp) / "shift")))


if __name__ == "__main__":
    main()
