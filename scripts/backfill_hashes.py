"""Add content and perceptual hashes to an older model sidecar (run by hand).

Sidecars written before the leakage check recorded only the relative paths of
each split; those written before pHash variant "phash-file/2" hashed the model's input
rather than the file (the audit then skips their near-duplicate search).
When the training folder is still at hand, this recomputes the hashes, but only
after checking that the folder's files under those paths give exactly the data
fingerprint the sidecar recorded at training time: the hashes are then those of
the images the model was trained on, not a guess.

    python scripts/backfill_hashes.py audit/default/model/tiny.keras --data ../shared/data/trashnet
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    from audit.core.files import atomic_write_text
    from model.data import Dataset, decode_image, file_fingerprint
    from model.store import metadata_path
    from model.training import split_hashes

    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--data", required=True, help="the folder the model was trained on")
    args = ap.parse_args()
    side = metadata_path(args.model)
    meta = json.loads(side.read_text(encoding="utf-8"))
    split = meta["data"]["split"]["paths"]
    paths = sorted(p for part in split.values() for p in part)
    if file_fingerprint(args.data, paths) != meta["data"]["fingerprint"]:
        raise SystemExit(f"{args.data}: these files do not give the recorded fingerprint "
                         f"{meta['data']['fingerprint'][:12]}; not the training data")
    import numpy as np

    from model.data import content_hashes

    decoded = [decode_image(Path(args.data, p), 8, with_phash=True) for p in paths]
    data = Dataset(root=args.data, classes=meta["classes"], paths=paths,
                   labels=np.zeros(len(paths), np.int64), images=None, fingerprint="",
                   sha256=content_hashes(args.data, paths), phash=[h for _, h in decoded])
    meta["data"]["split"].update(split_hashes(data, split))
    atomic_write_text(side, json.dumps(meta, indent=2))
    print(f"{side}: hashes of {len(paths)} images added")


if __name__ == "__main__":
    main()
