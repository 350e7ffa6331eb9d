"""The drift reference of an audit: an earlier audit's item table, or a folder of images.

It is read (and, for a folder, scored) before the evaluation stream starts, because
a label-free audit fits its feature-space OOD scores and review threshold on the
reference's labelled items when it has no calibration split of its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class ReferenceSample:
    """What drift compares the audited items with, and what a label-free audit fits on.

    ``properties`` name -> (n,) image properties; ``features`` (n, d) penultimate
    features or None; ``counts`` predicted class -> items; ``labelled`` the
    reference's labelled in-distribution items (``features`` (m, d), ``labels``
    (m,), ``logits`` (m, k)) or None, with ``labelled_from`` saying which they are.
    """

    path: str
    kind: str  # "audit" | "folder"
    n: int
    properties: dict[str, np.ndarray]
    features: np.ndarray | None
    counts: dict[str, int]
    labelled: dict | None = None
    labelled_from: str = ""
    bad: list = field(default_factory=list)
    #: The items themselves, for the item table's reference rows: a reference audit's
    #: evaluation rows (a DataFrame), or a folder's scored batches (pixels dropped).
    rows: object = None
    #: The reference audit's model classes (its rows' true and pred are in them).
    classes: list = field(default_factory=list)


def _class_layout(root: Path, classes: list[str]) -> bool:
    """Whether ``root`` is a class folder of the model's classes (its training folder)."""
    subdirs = [p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")]
    return bool(subdirs) and set(subdirs) <= set(classes)


def _is_folder(ref: Path) -> bool:
    return ref.is_dir() and not (ref / "results.json").is_file()


def _audit_results(path: str) -> tuple[dict, Path]:
    """An earlier audit's results and folder, with its item table present (not read)."""
    from audit.core.errors import ConfigError
    from audit.core.itemtable import table_path
    from audit.core.results import load_results

    ref = Path(path)
    folder = ref if ref.is_dir() else ref.parent
    results = load_results(path)
    if not results.get("items_table"):
        raise ConfigError(f"--reference {path}: this results.json has no item table (an "
                          "audit from before schema 2.0)",
                          "re-run that audit with this version, or pass a newer one")
    table_path(results, folder, must_exist=True)
    return results, folder


def check_reference(path: str) -> None:
    """The cheap checks of :func:`load_reference`, before TensorFlow is imported: a folder
    that holds files, or a results.json whose item table is there. The files' hashes and
    the table's sha256 are checked when the audit loads it."""
    from model.data import list_unlabelled

    if _is_folder(Path(path)):
        list_unlabelled(Path(path))
    else:
        _audit_results(path)


def load_reference(path: str, files: dict | None = None, classes: list[str] | None = None):
    """A drift reference: ``("audit", results, folder, item table)`` for an earlier
    audit's results.json (or its folder), ``("folder", dataset)`` for a folder of images
    (labelled when its subfolders are the model's ``classes``, any layout otherwise).
    ResultsError, ConfigError or DataError naming the path and the fix when it can
    serve as neither."""
    from audit.core.itemtable import load_table

    ref = Path(path)
    if _is_folder(ref):
        from model.items import scan_items, scan_unlabelled

        if classes and _class_layout(ref, classes):
            return ("folder", scan_items(ref, classes=classes, **(files or {})))
        return ("folder", scan_unlabelled(ref, **(files or {})))
    results, folder = _audit_results(path)
    return ("audit", results, folder, load_table(results, folder))


def from_audit(path: str, frame, classes: list[str],
               ref_classes: list[str] | None = None) -> ReferenceSample:
    """The sample of an earlier audit's item table: its evaluation rows for drift, its
    calibration rows (labelled, with features) for fitting."""
    from audit.checks.slices import item_properties
    from audit.core.itemtable import decode_features

    ev = frame[frame["split"] == "eval"]
    feats = decode_features(ev["features"]) if "features" in ev.columns else None
    sample = ReferenceSample(
        path=path, kind="audit", n=len(ev),
        properties=item_properties(ev), features=feats,
        counts={c: int(n) for c, n in ev["pred"].value_counts().items()},
        rows=ev, classes=list(ref_classes or classes))
    cal = frame[(frame["split"] == "calibration") & frame["true"].isin(classes)]
    if "features" in cal.columns and len(cal) and cal["features"].notna().all():
        sample.labelled = {
            "features": decode_features(cal["features"]),
            "labels": np.array([classes.index(c) for c in cal["true"]], np.int64),
            "logits": np.array(cal["logits"].tolist(), np.float32)}
        sample.labelled_from = "the reference audit's calibration items"
    return sample


def from_folder(path: str, data, classes: list[str], scored) -> ReferenceSample:
    """The sample of a folder, from its scored batches (``scored``: an iterable of
    :class:`audit.pipeline.stages.Scored`, clean passes with properties)."""
    import dataclasses

    from audit.checks.slices import PROPERTIES

    props, feats, labels, logits, counts, bad, n = {p: [] for p in PROPERTIES}, [], [], [], \
        {}, [], 0
    kept = []
    for s in scored:
        kept.append(dataclasses.replace(s, pixels=np.zeros((0,), np.uint8)))
        for p in PROPERTIES:
            props[p].append(s.properties[p])
        feats.append(s.features)
        labels.append(s.labels)
        logits.append(s.logits)
        bad += s.bad
        for i in s.proba.argmax(axis=1):
            counts[classes[i]] = counts.get(classes[i], 0) + 1
        n += len(s.ids)
    has = bool(feats) and all(f is not None for f in feats)
    sample = ReferenceSample(
        path=path, kind="folder", n=n,
        properties={p: np.concatenate(v) if v else np.zeros(0) for p, v in props.items()},
        features=np.concatenate(feats) if has else None, counts=counts, bad=bad,
        rows=kept, classes=list(classes))
    if has and n and np.all(np.concatenate(labels) >= 0):
        sample.labelled = {"features": sample.features, "labels": np.concatenate(labels),
                           "logits": np.concatenate(logits)}
        sample.labelled_from = "the reference folder's items (labelled by class folder)"
    return sample


def sample_positions(n: int, cap: int, seed: int) -> np.ndarray:
    """At most ``cap`` of ``n`` items, seeded, in order."""
    if n <= cap:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, cap, replace=False))
