"""What an audit is of, by content: the settings that shape its numbers and the bytes of
every input, never where a file lives or how its path was spelled.

``--if-changed`` skips an audit whose identity equals the latest archived one's, so
``--data ./sched`` after ``--data sched``, adding ``--cache``, or a copied archive is
still "unchanged", and one changed byte of any input is not.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

#: Settings that say where files live or how the work is spread, never what is measured:
#: results are identical whatever they are (docs/design.md, "Determinism").
PLACE_ONLY = {
    "batch_size": None,
    "run": ("runner", "beam_options", "cache", "table_shard_rows"),
    "report": None,
    "mlflow": None,
}
#: Settings naming an input file or folder: identified by its bytes instead of its path.
CONTENT_INPUTS = (
    ("model", "path"), ("model", "deployed"), ("data", "eval"), ("data", "manifest"),
    ("data", "calibration"), ("data", "ood"), ("robustness", "baseline"),
    ("drift", "reference"), ("thresholds", "rules_file"),
)


def audit_identity(config: dict, listed_fingerprints: dict[str, str | None]) -> dict:
    """The audit's identity: a sha256 over its settings and its inputs' contents.

    Parameters
    ----------
    config : dict
        The effective configuration (``Config.to_dict()``).
    listed_fingerprints : dict
        ``"data.eval"``, ``"data.calibration"``, ``"data.ood"`` -> the content fingerprint
        the file listing already computed (None when absent); other inputs are hashed here.

    Returns
    -------
    dict
        ``{"sha256": hex, "inputs": {"section.key": content sha256 or None}}`` (plain JSON,
        recorded in results.json as ``identity``).
    """
    doc = json.loads(json.dumps(config))  # a copy: the caller's dict is left as it was
    for section, keys in PLACE_ONLY.items():
        if keys is None:
            doc.pop(section, None)
        else:
            for key in keys:
                doc[section].pop(key, None)
    inputs: dict[str, str | None] = {}
    for section, key in CONTENT_INPUTS:
        name = f"{section}.{key}"
        value = doc[section].pop(key)
        if name in listed_fingerprints:
            inputs[name] = listed_fingerprints[name]
        elif value == "split":  # [data] calibration = "split": a setting, not a path
            inputs[name] = "split"
        else:
            inputs[name] = content_sha256(value) if value else None
    text = json.dumps({"settings": doc, "inputs": inputs}, sort_keys=True,
                      separators=(",", ":"), ensure_ascii=False)
    return {"sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(), "inputs": inputs}


def content_sha256(path: str | os.PathLike) -> str | None:
    """sha256 of a file's bytes, or over a folder's sorted (relative path, bytes) pairs;
    None when it cannot be read (the audit itself then says why)."""
    from audit.core.provenance import sha256_file

    root = Path(path)
    try:
        if root.is_file():
            return sha256_file(root)
        digest = hashlib.sha256()
        found = False
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames.sort()
            for name in sorted(filenames):
                full = Path(dirpath, name)
                rel = full.relative_to(root).as_posix()
                digest.update(rel.encode("utf-8") + b"\0" + bytes.fromhex(sha256_file(full)))
                found = True
        return digest.hexdigest() if found else None
    except OSError:
        return None
