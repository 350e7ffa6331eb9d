"""Full audit throughput vs the raw forward throughput of the same model, same run.

~500 evaluation images (plus a calibration part) x (clean + 3 corruptions x 5
severities). The subset is drawn from TrashNet, so for a model trained on it
the accuracies are not held-out numbers: this measures speed only.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from _common import subset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--n-eval", type=int, default=500)
    args = ap.parse_args()
    import numpy as np

    from audit.config import Config, apply_overrides
    from audit.core.tf_quiet import import_tensorflow
    from audit.pipeline.run import run_audit
    from model.data import load_dataset
    from model.predict import compiled_logits, run_batches
    from model.store import load_classifier

    import_tensorflow()  # interpreter start-up is not part of the audit being timed
    frac = 0.3
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = subset(Path(tmp) / "data", int(round(args.n_eval / (1 - frac))))
        config = apply_overrides(Config(), model_path=args.model, data=str(data_dir),
                                 no_sim=True, no_report=True).replace(
            robustness__corruptions=["gaussian_noise", "gaussian_blur", "occlusion"],
            data__calibration_fraction=frac)
        t = time.perf_counter()
        results = run_audit(config, Path(tmp) / "out", quiet=True)
        audit_s = time.perf_counter() - t
        n_forward = results["timings"]["forward_items"]
        # Raw forward throughput of the same model on the same images, in this process.
        clf = load_classifier(args.model)
        images = load_dataset(data_dir, clf.image_size, classes=clf.classes).images
        forward, _ = compiled_logits(clf.model, clf.preprocessing)
        run_batches(forward, images[:64], 64)
        t = time.perf_counter()
        for _ in range(2):
            run_batches(forward, images, 64)
        raw = 2 * len(images) / (time.perf_counter() - t)
    n_eval = results["data"]["eval"]["n_eval"]
    audit_rate = n_forward / audit_s
    print(f"images: {n_eval} eval + {results['data']['eval']['n_calibration']} calibration, "
          f"{results['model']['image_size']} px; forward passes {n_forward}")
    print(f"audit wall time      : {audit_s:.1f} s  ({results['timings']})")
    print(f"audit throughput     : {audit_rate:.1f} img/s")
    print(f"raw forward          : {raw:.1f} img/s")
    print(f"ratio                : {audit_rate / raw:.3f}")
    del np


if __name__ == "__main__":
    main()
