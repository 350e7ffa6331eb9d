"""Are the evaluation items really unseen? Exact and near-duplicate leakage.

An audit's numbers are only as good as the separation between the images the
model was fitted on and the images it is scored on. Two kinds of overlap are
looked for:

- **exact**: the same file content (sha256), whatever its name or folder. An
  evaluation item identical to a *training* image is excluded from every
  metric by default; one identical to a *validation* image (used for early
  stopping) is flagged, since numbers on it are slightly optimistic.
- **near-duplicate**: the same picture re-encoded, resized or shot twice. A
  64-bit perceptual hash (pHash: sign of the low-frequency 8 x 8 DCT block of
  a 32 x 32 grey thumbnail against its median) is compared by Hamming
  distance; pairs at or below a threshold are listed and flagged. Items within
  ``near_leakage_distance`` bits (2 by default) of a *training* image are treated
  like exact copies (``[data] near_leakage``: excluded by default): at 2 bits every
  JPEG re-encode (quality 50-90) and PNG copy of a TrashNet photo, and 99.5 % of its
  half- and quarter-size copies, match, while only 1 % of distinct TrashNet photos
  have a neighbour that close (docs/checks.md, "Leakage"). Wider matches stay flags:
  there a perceptual match is a likelihood, not a proof.

Everything here is a pure function over hashes; the runner hashes the files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from audit.core.check import Check, fragment, register
from audit.core.imagehash import (
    HASH_BITS,
    PHASH_DESCRIPTION,
    PHASH_VARIANT,
    hamming,
    pair_hamming,
)
from audit.core.text import counted, flag
from audit.core.units import metric as _m

#: Hamming distance (of 64 bits) at or below which two images count as near-duplicates.
DEFAULT_NEAR_DISTANCE = 4


#: Pairs materialised per search (the count is exact beyond it).
MAX_PAIRS = 100_000
#: Above this many bands (max_distance + 1) an index no longer prunes: compare all pairs.
_MAX_BANDS = 8


def _candidates(ua: np.ndarray, ub: np.ndarray, max_distance: int) -> list[tuple[int, int]]:
    """Pairs of indices into the unique hashes ``ua`` x ``ub`` that may be within
    ``max_distance`` bits: by pigeonhole, such a pair is equal on at least one of
    ``max_distance + 1`` bands of bits, so only hashes sharing a band are compared."""
    n_bands = max_distance + 1
    if n_bands > _MAX_BANDS:  # a loose threshold: every pair, in bounded chunks
        out = []
        for start in range(0, len(ua), 1024):
            ii, jj = np.nonzero(hamming(ua[start:start + 1024], ub) <= max_distance)
            out += [(start + int(i), int(j)) for i, j in zip(ii, jj)]
        return out
    edges = np.linspace(0, HASH_BITS, n_bands + 1).astype(int)
    found: set[tuple[int, int]] = set()
    for lo, hi in zip(edges[:-1], edges[1:]):
        mask = np.uint64((1 << int(hi - lo)) - 1)
        bucket: dict[int, list[int]] = {}
        for j, v in enumerate(((ub >> np.uint64(lo)) & mask).tolist()):
            bucket.setdefault(v, []).append(j)
        for i, v in enumerate(((ua >> np.uint64(lo)) & mask).tolist()):
            for j in bucket.get(v, ()):
                found.add((i, j))
    return sorted(found)


def near_pairs(a: np.ndarray, b: np.ndarray | None, max_distance: int,
               limit: int = MAX_PAIRS) -> tuple[list[tuple[int, int, int]], int]:
    """(i, j, distance) with ``hamming(a[i], b[j]) <= max_distance``, and how many there are.

    With ``b=None`` the pairs are within ``a`` (i < j). Identical hashes are grouped
    and the rest searched through a band index, never all pairs of items; at most
    ``limit`` pairs are listed (sorted), the count is exact.

    Parameters
    ----------
    a : ndarray of shape (n,), uint64
        Perceptual hashes.
    b : ndarray of shape (m,), uint64, or None
        Hashes to compare with (None: pairs within ``a``).
    max_distance : int
        Hamming bits, of 64.
    limit : int, default=MAX_PAIRS
        Pairs materialised (the count is exact beyond it).
    """
    a = np.asarray(a, np.uint64)
    within = b is None
    b = a if within else np.asarray(b, np.uint64)
    if max_distance < 0 or not len(a) or not len(b):
        return [], 0
    ua, inv_a = np.unique(a, return_inverse=True)
    ub, inv_b = (ua, inv_a) if within else np.unique(b, return_inverse=True)
    members_a = _members(inv_a, len(ua))
    members_b = members_a if within else _members(inv_b, len(ub))
    close = []
    cand = _candidates(ua, ub, max_distance)
    if cand:
        ci, cj = np.array(cand).T
        d = pair_hamming(ua[ci], ub[cj])
        close = [(int(i), int(j), int(x)) for i, j, x in zip(ci, cj, d) if x <= max_distance
                 and (not within or i <= j)]
    pairs, count = [], 0
    for i, j, dist in close:
        ma, mb = members_a[i], members_b[j]
        if within and i == j:
            count += len(ma) * (len(ma) - 1) // 2
            if len(pairs) < limit:
                pairs += [(int(x), int(y), dist) for k, x in enumerate(ma) for y in ma[k + 1:]
                          ][: limit - len(pairs)]
            continue
        count += len(ma) * len(mb)
        if len(pairs) < limit:
            pairs += [(int(min(x, y)), int(max(x, y)), dist) if within else (int(x), int(y), dist)
                      for x in ma for y in mb][: limit - len(pairs)]
    return sorted(pairs), count


def near_any(a: np.ndarray, b: np.ndarray, max_distance: int) -> np.ndarray:
    """Whether each hash of ``a`` is within ``max_distance`` bits of any hash of ``b``.

    Parameters
    ----------
    a : ndarray of shape (n,), uint64
    b : ndarray of shape (m,), uint64
    max_distance : int
        Hamming bits, of 64; negative: none is.

    Returns
    -------
    ndarray of shape (n,), bool
        Searched through the band index of :func:`near_pairs` over the unique hashes,
        so the answer is complete however many pairs there are.
    """
    a, b = np.asarray(a, np.uint64), np.asarray(b, np.uint64)
    out = np.zeros(len(a), bool)
    if max_distance < 0 or not len(a) or not len(b):
        return out
    ua, inv_a = np.unique(a, return_inverse=True)
    ub = np.unique(b)
    close = np.zeros(len(ua), bool)
    cand = _candidates(ua, ub, max_distance)
    if cand:
        ci, cj = np.array(cand).T
        close[ci[pair_hamming(ua[ci], ub[cj]) <= max_distance]] = True
    return close[inv_a]


def _members(inverse: np.ndarray, n: int) -> list[np.ndarray]:
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(n + 1))
    return [order[bounds[u]:bounds[u + 1]] for u in range(n)]


@dataclass(frozen=True)
class Reference:
    """What the model's sidecar says it was fitted on (one split).

    ``sha256`` and ``phash`` are parallel to ``paths``; either may be empty for
    sidecars written before they were recorded.
    """

    paths: list[str]
    sha256: list[str]
    phash: np.ndarray
    #: The variant the sidecar's hashes are (None: none recorded); ``phash`` is empty
    #: unless it is :data:`audit.core.imagehash.PHASH_VARIANT`.
    phash_variant: str | None = None
    #: Each image's class name, parallel to ``paths`` (empty when not known).
    labels: tuple = ()


def _near(items: tuple, keep: np.ndarray, ref: Reference, label: str,
          max_distance: int) -> list[dict]:
    """Near-duplicate pairs of the kept items (sha256, phash, paths, splits) with one
    reference split, exact matches left out."""
    sha256, phash, paths, splits = items
    if not len(ref.phash):
        return []
    ref_sha = ref.sha256 or [None] * len(ref.paths)
    out = []
    pairs, _ = near_pairs(phash[keep], ref.phash, max_distance)
    for i, j, d in pairs:
        k = int(keep[i])
        if ref_sha[j] == sha256[k]:
            continue  # already an exact match
        out.append({"path": paths[k], "split": splits[k], "matches": ref.paths[j],
                    "reference": label, "distance": d})
    return out


def _near_reference(train: Reference, max_distance: int) -> str:
    """Whether the near-duplicate search against the model's images ran, and why not."""
    if max_distance < 0:
        return "not searched (exact matches only at this step)"
    if len(train.phash):
        return "searched"
    if train.phash_variant:
        return (f"not searched: the model's record holds pHashes of another variant "
                f"({train.phash_variant}); run scripts/backfill_hashes.py with the training "
                "folder, or retrain")
    return "not searched: the model's record holds no perceptual hashes"


def leakage_report(sha256: list[str], phash: np.ndarray, paths: list[str], splits: list[str],
                   train: Reference, val: Reference, *, max_distance: int = DEFAULT_NEAR_DISTANCE,
                   mode: str = "exclude", max_listed: int = 50,
                   labels: list[str | None] | None = None, near_exclude_distance: int = -1,
                   near_mode: str = "flag") -> dict:
    """Exact and near-duplicate overlap of audited items with the model's training data.

    Parameters
    ----------
    sha256, paths : list of str, length n
        Content hash and path of each audited item (evaluation and calibration).
    phash : ndarray of shape (n,), uint64
        :func:`audit.core.imagehash.perceptual_hash` of each audited item.
    splits : list of {"eval", "calibration"}, length n
    train, val : Reference
        The model's training and validation images.
    max_distance : int
        Near-duplicate threshold in bits (of 64); negative disables the search.
    mode : {"exclude", "flag", "error"}
        What the caller does with exact training matches (recorded here).
    max_listed : int
        Matches listed per kind in results.json (all are counted).
    labels : list of str or None, length n, optional
        Each audited item's class (None: unlabelled). With the training images' classes
        (``train.labels``), a copy of a training image filed under another class is
        marked (``label``, ``train_label``) and counted (``exact_train_relabelled``):
        a label error in the training data or in the audited data.
    near_exclude_distance : int, default=-1
        Items not identical to a training image but within this many bits of one are
        near copies (``near_copies``); negative: none are looked for.
    near_mode : {"exclude", "flag", "error"}
        What the caller does with near copies (recorded here).

    Returns
    -------
    dict with ``status`` ("complete"; "partial" when the sidecar had no
    content hashes and paths were matched instead), ``exclude`` (indices of
    items identical to a training image, to drop when mode is "exclude"),
    ``exclude_near`` (indices of the near copies, to drop when near_mode is
    "exclude"), ``exact_train`` / ``exact_val`` / ``path_matches`` / ``near_copies``
    (listed records), ``near_train`` / ``near_val`` / ``within_eval`` pairs and counts.
    """
    n = len(sha256)
    if not (len(paths) == len(splits) == len(phash) == n):
        raise ValueError("sha256, phash, paths and splits must have the same length")
    status = "complete" if train.sha256 else "partial"
    exact_train, exact_val, path_matches, exclude = [], [], [], []
    train_by_sha = dict(zip(train.sha256, train.paths))
    train_label = dict(zip(train.paths, train.labels)) if len(train.labels) == len(
        train.paths) else {}
    relabelled = 0
    val_by_sha = dict(zip(val.sha256, val.paths))
    train_paths = set(train.paths)
    for k in range(n):
        if sha256[k] in train_by_sha:
            record = {"path": paths[k], "split": splits[k], "matches": train_by_sha[sha256[k]]}
            theirs = train_label.get(record["matches"])
            mine = labels[k] if labels else None
            if mine and theirs and mine != theirs:
                record.update(label=mine, train_label=theirs)
                relabelled += 1
            exact_train.append(record)
            exclude.append(k)
        elif splits[k] == "eval" and sha256[k] in val_by_sha:
            exact_val.append({"path": paths[k], "split": splits[k],
                              "matches": val_by_sha[sha256[k]]})
        elif status == "partial" and paths[k] in train_paths:
            path_matches.append({"path": paths[k], "split": splits[k], "matches": paths[k]})
    excluded = set(exclude)
    keep = np.array([k for k in range(n) if k not in excluded], dtype=np.int64)

    items = (sha256, phash, paths, splits)
    near_train = _near(items, keep, train, "train", max_distance)
    near_val = _near(items, keep, val, "val", max_distance)
    # Near copies of training images: the same photo re-encoded or resized.
    close = keep[near_any(phash[keep], train.phash, near_exclude_distance)] \
        if len(train.phash) else keep[:0]
    exclude_near = [int(k) for k in close]
    near_copies = [{"path": paths[k], "split": splits[k]} for k in exclude_near]
    if near_mode == "exclude":
        dropped = set(exclude_near)
        keep = np.array([k for k in keep if k not in dropped], dtype=np.int64)
    ev = [int(k) for k in keep if splits[k] == "eval"]
    within = []
    ev_hash = phash[ev] if ev else np.zeros(0, np.uint64)
    pairs, n_within = near_pairs(ev_hash, None, max_distance)
    for i, j, d in pairs:
        a, b = ev[i], ev[j]
        within.append({"path": paths[a], "matches": paths[b], "distance": d,
                       "exact": sha256[a] == sha256[b]})
    # Evaluation against calibration items: a calibration fitted on near copies of the
    # items it is then scored on looks better calibrated than it is.
    cal = [int(k) for k in keep if splits[k] == "calibration"]
    cross_pairs, n_cross = near_pairs(ev_hash, phash[cal] if cal else np.zeros(0, np.uint64),
                                      max_distance)
    cross = [{"path": paths[ev[i]], "matches": paths[cal[j]], "distance": d,
              "exact": sha256[ev[i]] == sha256[cal[j]]} for i, j, d in cross_pairs]
    n_eval = sum(s == "eval" for s in splits)
    counts = {
        "audited": n, "eval": n_eval,
        "exact_train": len(exact_train),
        "exact_train_eval": sum(r["split"] == "eval" for r in exact_train),
        "exact_train_relabelled": relabelled,
        "exact_val": len(exact_val), "path_matches": len(path_matches),
        "near_train": len(near_train), "near_val": len(near_val),
        "near_items": len({r["path"] for r in near_train + near_val}),
        "within_eval_pairs": n_within,
        "within_eval_exact": sum(r["exact"] for r in within),
        "eval_calibration_pairs": n_cross,
        "near_copies": len(exclude_near),
        "near_copies_eval": sum(splits[k] == "eval" for k in exclude_near),
        "near_excluded": len(exclude_near) if near_mode == "exclude" else 0,
        "excluded": (len(exclude) if mode == "exclude" else 0)
        + (len(exclude_near) if near_mode == "exclude" else 0),
    }
    return {
        "status": status, "mode": mode, "max_distance": int(max_distance),
        "near_mode": near_mode, "near_exclude_distance": int(near_exclude_distance),
        "hash": PHASH_DESCRIPTION, "hash_variant": PHASH_VARIANT,
        "near_reference": _near_reference(train, max_distance),
        "reference_sizes": {"train": len(train.paths), "val": len(val.paths)},
        "counts": counts,
        "exclude": exclude, "exclude_near": exclude_near,
        "near_copies": near_copies[:max_listed],
        "exact_train": exact_train[:max_listed], "exact_val": exact_val[:max_listed],
        "path_matches": path_matches[:max_listed],
        "near_train": near_train[:max_listed], "near_val": near_val[:max_listed],
        "within_eval": within[:max_listed], "eval_calibration": cross[:max_listed],
        "truncated": any(len(x) > max_listed for x in (exact_train, exact_val, path_matches,
                                                        near_train, near_val, within,
                                                        near_copies, cross)),
    }


# -- the verdict, the terminal and the report ---------------------------------------
def _are(n: int, noun: str) -> str:
    """"1 audited item is", "3 audited items are"."""
    return f"{counted(n, noun)} {'is' if n == 1 else 'are'}"



def _flags(results: dict) -> list[dict]:
    """Leaked, partial or unchecked: what inflates the numbers."""
    leak = results["checks"].get("leakage")
    if not leak:
        return []
    if leak["status"] == "not_run":
        return [flag("leakage_not_checked", "leakage",
                      f"leakage not checked: {leak.get('reason')}; the numbers may include "
                      "training images")]
    out = []
    c = leak["counts"]
    if leak["status"] == "partial":
        out.append(flag("leakage_partial", "leakage", leak.get("reason", "partial check")))
    if c["exact_train"] and leak["mode"] == "exclude":
        out.append(flag("leakage_excluded", "leakage",
                         f"{_are(c['exact_train'], 'audited item')} byte-identical to training "
                         f"images of this model and were excluded from every metric"))
    elif c["exact_train"]:
        out.append(flag("leakage_inflated", "leakage",
                         f"{_are(c['exact_train'], 'audited item')} training images of this model "
                         f"(leakage = \"{leak['mode']}\"): the numbers are inflated"))
    if c["path_matches"]:
        out.append(flag("leakage_path_matches", "leakage",
                         f"{counted(c['path_matches'], 'audited item')} "
                         f"{'has' if c['path_matches'] == 1 else 'have'} the relative path of a "
                         "training image (matched by name only): numbers may be inflated"))
    if c["exact_val"]:
        out.append(flag("leakage_validation", "leakage",
                         f"{_are(c['exact_val'], 'evaluation item')} identical to validation "
                         "images used for early stopping: their numbers are slightly "
                         "optimistic"))
    near_ref = leak.get("near_reference") or "searched"
    if near_ref.startswith("not searched:"):
        out.append(flag("near_duplicates_not_checked", "leakage",
                         f"near-duplicates of training images {near_ref.split(': ', 1)[0]} "
                         f"({near_ref.split(': ', 1)[1]}): re-encoded copies of training "
                         "images may inflate the numbers"))
    copies = c.get("near_copies", 0)
    if copies:
        bits = leak["near_exclude_distance"]
        if leak.get("near_mode") == "exclude":
            out.append(flag("leakage_near_excluded", "leakage",
                             f"{_are(copies, 'audited item')} near copies of training images "
                             f"(pHash within {bits} bits: re-encoded or resized) and were "
                             "excluded from every metric"))
        else:
            out.append(flag("leakage_near_copies", "leakage",
                             f"{_are(copies, 'audited item')} near copies of training images "
                             f"(pHash within {bits} bits; near_leakage = "
                             f"\"{leak.get('near_mode')}\"): the numbers are inflated"))
    wider = c["near_items"] - copies
    if wider > 0:
        out.append(flag("near_duplicates", "leakage",
                         f"{counted(wider, ('more ' if copies else '') + 'item')} of the "
                         f"evaluation or calibration set {'looks' if wider == 1 else 'look'} "
                         "like near-duplicates of training or validation images (pHash "
                         f"distance <= {leak['max_distance']} bits; flagged, not excluded)"))
    if c["within_eval_pairs"]:
        out.append(flag("duplicates_within_eval", "leakage",
                         f"{counted(c['within_eval_pairs'], 'pair')} of evaluation items "
                         f"(duplicates or near-duplicates of each other, "
                         f"{c['within_eval_exact']} identical): "
                         "intervals are narrower than the data warrant", "info"))
    if c.get("eval_calibration_pairs"):
        out.append(flag("duplicates_eval_calibration", "leakage",
                         f"{counted(c['eval_calibration_pairs'], 'pair')} of an evaluation "
                         "and a calibration item (duplicates or near-duplicates, pHash distance "
                         f"<= {leak['max_distance']} bits): the calibration was fitted on "
                         "near copies of items it is scored on", "info"))
    return out


def _findings(results: dict, add) -> None:
    for f in results.get("flags") or []:
        if f.get("section") == "leakage" or f.get("code", "").startswith("leakage"):
            add(f["message"][0].upper() + f["message"][1:] + ".", "leakage",
                "bad" if f.get("severity") == "fail" else "warn")


def _summary(results: dict) -> list[tuple[str, str]]:
    leak = results["checks"].get("leakage") or {}
    if leak.get("status") not in ("complete", "partial"):
        return []
    n = leak["counts"]
    near = n.get("near_excluded", 0)
    return [("leakage", f"{n['excluded'] - near} training images and {near} near copies "
                        f"excluded, {n['exact_val']} validation copies, "
                        f"{n['near_items'] - n.get('near_copies', 0)} near-duplicates flagged")]


def _context(results: dict, asset) -> dict | None:
    """The leakage section: status, counts, listed matches and near-duplicate thumbnails."""
    leak = results["checks"].get("leakage")
    assets = results.get("assets") or {}
    if not leak:
        return None
    pairs = [{**p, "src": asset(p["file"]),
              "match_src": asset(p["match_file"]) if p.get("match_file") else None}
             for p in assets.get("near_duplicates") or []]
    return {"status": leak["status"], "mode": leak["mode"], "reason": leak.get("reason"),
            "counts": leak.get("counts") or {}, "max_distance": leak.get("max_distance"),
            "exact": (leak.get("exact_train") or []) + (leak.get("path_matches") or []),
            "exact_val": leak.get("exact_val") or [],
            "near": (leak.get("near_train") or []) + (leak.get("near_val") or []),
            "within": leak.get("within_eval") or [], "pairs": pairs,
            "truncated": leak.get("truncated", False)}



# -- declaration (audit.core.registry) --------------------------------------------------
_LEAKAGE_METRICS = (
    _m("leakage.max_distance", "near-duplicate threshold", "bits", "none"),
    *(_m(f"leakage.counts.{k}", label, "count", d, k in ("exact_train", "near_items"))
      for k, label, d in (
          ("audited", "items checked for leakage", "none"),
          ("eval", "evaluation items checked", "none"),
          ("exact_train", "items identical to a training image", "lower"),
          ("exact_train_eval", "evaluation items identical to a training image", "lower"),
          ("exact_train_relabelled", "items identical to a training image of another class",
           "lower"),
          ("exact_val", "evaluation items identical to a validation image", "lower"),
          ("path_matches", "items with a training image's path", "lower"),
          ("near_train", "near-duplicate pairs with training images", "lower"),
          ("near_val", "near-duplicate pairs with validation images", "lower"),
          ("near_items", "items near-duplicating a training or validation image", "lower"),
          ("within_eval_pairs", "near-duplicate pairs within the evaluation set", "lower"),
          ("within_eval_exact", "identical pairs within the evaluation set", "lower"),
          ("eval_calibration_pairs", "near-duplicate pairs of an evaluation and a "
           "calibration item", "lower"),
          ("near_copies", "items within near_leakage_distance of a training image", "lower"),
          ("near_copies_eval", "evaluation items within near_leakage_distance of a training "
           "image", "lower"),
          ("near_excluded", "near copies excluded", "none"),
          ("excluded", "items excluded as leaked (exact and near copies)", "none"))),
    *(_m(f"leakage.reference_sizes.{k}", f"{k} images in the model's record", "count", "none")
      for k in ("train", "val")),
)
def _missing(space: dict, path: str) -> str | None:
    """Why a leakage metric has no value (for a skipped gate rule)."""
    leak = space["leakage"]
    if leak.get("status") == "not_run":
        return "leakage check not run: " + str(leak.get("reason"))
    return None

register(Check(
    section="leakage", title="Leakage", order=60, labelled=False,
    requirements={"eu-ai-act-13": "flags"},
    missing=_missing,
    schema=fragment(__file__, "leakage"),
    absent="the leakage check did not run",
    metrics=_LEAKAGE_METRICS,
    flags=_flags, flag_rank=10, findings=_findings, summary=_summary,
    partial="leakage.html.jinja2", context=_context,
    lead="An item the model was trained on inflates every number: such items are found by "
         "content, not by name.",
    extra={"text": {"leakage.status": "a status word", "leakage.mode": "a setting"}},
))
