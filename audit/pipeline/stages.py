"""The streaming stages of an audit, each a function over one bounded batch.

read items -> decode -> predict (clean, and every corruption while the pixels
are in memory) -> per-item records -> accumulate -> results. The local runner
(:mod:`audit.pipeline.run`) chains them over the stream; another runner (Apache
Beam) can call the same functions in its workers and merge the same
:class:`AuditAccumulator` with a ``CombineFn``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

#: Worst misclassified evaluation items kept (with a thumbnail) for the report.
N_WORST = 8


@dataclass
class Plan:
    """What every batch of the stream is scored with, fixed before it starts."""

    classes: list[str]
    image_size: int
    corruptions: list[str]
    severities: list[int]
    seed: int
    batch_size: int
    n_resamples: int
    calibration: dict  # audit.checks.calibration.fit_calibration(...)
    group_columns: list[str] = field(default_factory=list)
    #: A group's bootstrap starts once it has this many items (smaller ones are unscored).
    min_group_items: int = 0
    skip_bad: bool = False
    max_pixels: int = 89_478_485
    engine: str = "keras"
    #: Fitted feature-space OOD scores (audit.checks.feature_ood.fit), or None.
    features: dict | None = None
    #: The OOD review rule: {"score", "threshold", "coverage"} (fixed before the stream).
    ood_rule: dict | None = None


@dataclass
class Scored:
    """One decoded and predicted batch (positions index into the source Dataset)."""

    positions: np.ndarray
    ids: list[str]
    keys: np.ndarray
    paths: list[str]
    sha256: list[str]
    labels: np.ndarray  # -1: unlabelled
    meta: dict[str, list]
    pixels: np.ndarray
    logits: np.ndarray  # (n, k) float32 (log-probabilities when the model has no logits)
    proba: np.ndarray  # (n, k) float64
    phash: np.ndarray  # (n,) uint64
    corrupted: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (S, n)
    properties: dict[str, np.ndarray] = field(default_factory=dict)
    deployed: np.ndarray | None = None  # (n, k) probabilities of the deployed model
    bad: list = field(default_factory=list)
    features: np.ndarray | None = None  # (n, d) float32 penultimate features (clean pass)
    scores: dict | None = None  # OOD scores, name -> (n,): see ood_scores()

    @staticmethod
    def empty(n_classes: int) -> Scored:
        """A batch of no items (what an empty split is scored as)."""
        return Scored(positions=np.zeros(0, np.int64), ids=[], keys=np.zeros(0, np.uint64),
                      paths=[], sha256=[], labels=np.zeros(0, np.int64), meta={},
                      pixels=np.zeros((0,), np.uint8),
                      logits=np.zeros((0, n_classes), np.float32),
                      proba=np.zeros((0, n_classes)), phash=np.zeros(0, np.uint64))


def ood_scores(s: Scored, plan: Plan) -> dict[str, np.ndarray]:
    """The batch's OOD scores (:func:`audit.checks.ood.item_scores`), computed once and
    kept on ``s``: the accumulator and the item table both read them."""
    from audit.checks.confidence import softmax
    from audit.checks.ood import item_scores

    if s.scores is None:
        s.scores = item_scores(softmax(s.logits, plan.calibration["review_temperature"]),
                               s.logits, s.features, plan.features)
    return s.scores


def meta_values(meta: dict[str, list], column: str) -> list:
    """Each item's value of group column ``column`` (see :meth:`Batch.meta`)."""
    from audit.config import VALUE_JOIN, group_parts

    parts = group_parts(column)
    if len(parts) == 1:
        return meta[column]
    return [None if any(v is None or str(v) == "" for v in row)
            else VALUE_JOIN.join(str(v) for v in row)
            for row in zip(*(meta[c] for c in parts))]


def chunks(positions: np.ndarray, batch_size: int) -> Iterator[np.ndarray]:
    """Consecutive batches of ``positions``."""
    for start in range(0, len(positions), batch_size):
        yield positions[start : start + batch_size]


def as_logits(out, has_logits: bool, source: str, n_classes: int | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """(logits, probabilities) of a forward function's raw outputs; ModelError when they
    are not (n, ``n_classes``), not finite (logits) or not probabilities (a softmax
    model)."""
    from audit.checks.confidence import softmax
    from audit.core.errors import ModelError
    from model.predict import check_probabilities

    out = np.asarray(out, np.float32)
    if n_classes is not None and (out.ndim != 2 or out.shape[1] != n_classes):
        # Every batch, not only the first: an engine whose outputs change width between
        # batches (two interpreters reading a file differently) is refused by name.
        raise ModelError(f"{source}: a batch of its outputs has shape {out.shape}, not "
                         f"(n, {n_classes}) for its {n_classes} classes",
                         "the model file's outputs are not its classes' scores; re-export it")
    if has_logits:
        if not np.all(np.isfinite(out)):
            check_probabilities(out, source)  # raises, naming the first bad item
        return out, softmax(out)
    check_probabilities(out, source)
    with np.errstate(divide="ignore"):
        logits = np.log(np.clip(out, 1e-30, None)).astype(np.float32)
    return logits, softmax(logits)


def predict_logits(forward: Callable, has_logits: bool, images, source: str,
                   n_classes: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(logits, probabilities) of one batch (:func:`as_logits` of ``forward(images)``)."""
    return as_logits(forward(images), has_logits, source, n_classes)


def _corruption_jobs(plan: Plan) -> list[tuple[str, int]]:
    return [(name, sev) for name in plan.corruptions for sev in plan.severities]


def n_passes(plan: Plan, corrupt: bool) -> int:
    """Forward passes per item of a stream (the progress bar's unit)."""
    return 1 + len(_corruption_jobs(plan)) * corrupt


def _score_share(share: slice, forward: Callable, pixels: np.ndarray, keys: np.ndarray,
                 plan: Plan, jobs: list, step: int | None
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Raw clean outputs (m, k), clean penultimate features (m, d) or None, and the
    predicted classes under each job (J, m) of one share.

    Each corruption is made ``step`` images at a time right before their forward
    pass, so the images are still in this core's cache: corruptions are stateless
    per item (:mod:`audit.core.corruptions`), so the cut changes nothing."""
    from audit.core.corruptions import corrupt

    both = getattr(forward, "both", None)
    step = step or max(share.stop - share.start, 1)
    clean, feats, corrupted = [], [], []
    for i in range(share.start, share.stop, step):
        x, k = pixels[i : min(i + step, share.stop)], keys[i : min(i + step, share.stop)]
        out, f = both(x) if both is not None else (forward(x), None)
        clean.append(np.asarray(out, np.float32))
        if f is not None:
            feats.append(np.asarray(f, np.float32))
        corrupted.append(np.stack([np.asarray(forward(corrupt(x, name, sev, plan.seed, k)))
                                   .argmax(axis=1) for name, sev in jobs])
                         if jobs else np.zeros((0, len(x)), np.int64))
    if not clean:
        return (np.zeros((0, len(plan.classes)), np.float32), None,
                np.zeros((len(jobs), 0), np.int64))
    return (np.concatenate(clean), np.concatenate(feats) if feats else None,
            np.concatenate(corrupted, axis=1))


def predict_batch(engine, pixels: np.ndarray, keys: np.ndarray, plan: Plan, *,
                  corrupt: bool) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
    """Raw clean outputs (n, k), the clean penultimate features (n, d) when the engine
    gives them (else None), and the predicted class under each corruption and
    severity (name -> (n_severities, n)) when ``corrupt``.

    The batch is cut into the engine's shares (one per core for LiteRT); each
    share's clean and corrupted passes run on one worker thread. BLAS (the blur's
    matrix products) is held to one thread meanwhile: the shares already use
    every core, and its own pool would fight them (2x slower blur, measured)."""
    from threadpoolctl import threadpool_limits

    jobs = _corruption_jobs(plan) if corrupt else []
    with threadpool_limits(1, user_api="blas"):
        parts = engine.map_shares(
            lambda share, forward: _score_share(share, forward, pixels, keys, plan, jobs,
                                                engine.micro_batch), len(pixels))
    parts = [p for p in parts if len(p[0])]
    if parts:
        clean = np.concatenate([c for c, _, _ in parts])
        feats = np.concatenate([f for _, f, _ in parts]) \
            if all(f is not None for _, f, _ in parts) else None
        pred = np.concatenate([p for _, _, p in parts], axis=1)
    else:
        clean = np.zeros((0, len(plan.classes)), np.float32)
        feats = None
        pred = np.zeros((len(jobs), 0), np.int64)
    out = {name: np.zeros((len(plan.severities), len(pixels)), np.int64)
           for name in plan.corruptions} if corrupt else {}
    for j, (name, sev) in enumerate(jobs):
        out[name][plan.severities.index(sev)] = pred[j]
    return clean, feats, out


@dataclass
class Decoded:
    """One batch after the decode stage: pixels and what is computed from them alone."""

    pixels: np.ndarray
    ok: np.ndarray  # which of the batch's items decoded
    bad: list
    phash: np.ndarray
    properties: dict[str, np.ndarray]


def decode_stage(data, positions: np.ndarray, plan: Plan, *, properties: bool,
                 pool=None) -> Decoded:
    """Decode a batch and compute its perceptual hashes (and image properties): all of
    it without the network, so a decode-ahead thread can run it during the forward
    passes of the batch before."""
    from audit.checks.slices import image_properties
    from model.items import decode_batch

    pixels, ok, bad, phash = decode_batch(data, positions, plan.image_size,
                                          skip_bad=plan.skip_bad, max_pixels=plan.max_pixels,
                                          pool=pool, with_phash=True)
    return Decoded(pixels, ok, bad, phash, image_properties(pixels) if properties else {})


def score_batch(data, positions: np.ndarray, plan: Plan, engine, *, source: str,
                corrupt: bool, decode_pool=None, deployed: Callable | None = None,
                advance: Callable[[int], None] = lambda n: None,
                decoded: Decoded | None = None) -> Scored:
    """Score one batch of ``data`` on ``engine``: clean, corrupted (``corrupt``), image
    properties and perceptual hashes; the deployed model's probabilities too.

    ``decoded`` is :func:`decode_stage`'s result when a decode-ahead thread already
    read the files; else the batch is decoded here."""
    from audit.core.accumulators import content_keys

    if decoded is None:
        decoded = decode_stage(data, positions, plan, properties=corrupt, pool=decode_pool)
    pixels = decoded.pixels
    positions = positions[decoded.ok]
    ids = [data.paths[i] for i in positions]
    sha256 = [data.sha256[i] for i in positions] if data.sha256 else [""] * len(ids)
    keys = content_keys(sha256, ids)
    raw, features, corrupted = predict_batch(engine, pixels, keys, plan, corrupt=corrupt)
    logits, proba = as_logits(raw, engine.has_logits, source, len(plan.classes))
    advance(len(pixels) * n_passes(plan, corrupt))
    scored = Scored(
        positions=positions, ids=ids, keys=keys, paths=ids, sha256=sha256,
        labels=data.labels[positions], meta={c: [v[i] for i in positions]
                                             for c, v in data.meta.items()},
        pixels=pixels, logits=logits, proba=proba, phash=decoded.phash, bad=decoded.bad,
        properties=decoded.properties, corrupted=corrupted, features=features)
    if deployed is not None:
        scored.deployed = deployed(pixels)
    return scored


class Batch:
    """One scored batch as the checks' accumulators read it: its labelled items' classes,
    predictions, keys, outputs, corruptions, properties and metadata (computed on first
    use), and every item's prediction and OOD scores."""

    def __init__(self, s: Scored, plan: Plan):
        self.scored, self.plan = s, plan
        self.mask = s.labels >= 0
        self.pred_all = s.proba.argmax(axis=1)
        m = self.mask
        self.y, self.pred, self.keys = s.labels[m], self.pred_all[m], s.keys[m]
        self.proba, self.logits = s.proba[m], s.logits[m]

    @property
    def any_labelled(self) -> bool:
        return bool(self.mask.any())

    @functools.cached_property
    def scores(self) -> dict[str, np.ndarray]:
        """Every item's OOD scores (:func:`ood_scores`)."""
        return ood_scores(self.scored, self.plan)

    @functools.cached_property
    def corrupted(self) -> dict[str, np.ndarray]:
        return {n: v[:, self.mask] for n, v in self.scored.corrupted.items()}

    @functools.cached_property
    def properties(self) -> dict[str, np.ndarray]:
        return {p: v[self.mask] for p, v in self.scored.properties.items()}

    def meta(self, column: str) -> list:
        """The labelled items' values of a metadata column, or of an intersection group
        ("site+camera": "north|cam1"; a missing part makes the whole value missing)."""
        return [v for v, keep in zip(meta_values(self.scored.meta, column), self.mask)
                if keep]


class AuditAccumulator:
    """Every aggregate of the evaluation (and OOD) stream, mergeable.

    One part per registered check that streams (:mod:`audit.core.registry`), plus what
    the pipeline itself keeps: the worst errors' thumbnails and the counts of unlabelled
    items by predicted class. ``add`` takes a :class:`Scored` evaluation batch,
    ``add_ood`` an OOD batch; ``merge`` another accumulator of the same plan;
    :meth:`result` the checks.
    """

    def __init__(self, plan: Plan):
        from audit.core.accumulators import TopK
        from audit.core.registry import checks

        self.plan = plan
        self.parts = {}
        for check in checks():
            part = check.stream(plan) if check.stream is not None else None
            if part is not None:
                self.parts[check.section] = part
        self.labelled = {c.section for c in checks() if c.labelled}
        self.worst = TopK(N_WORST)
        self.unlabelled = np.zeros(len(plan.classes), np.int64)

    def add(self, s: Scored) -> AuditAccumulator:
        batch = Batch(s, self.plan)
        self.unlabelled += np.bincount(batch.pred_all[~batch.mask],
                                       minlength=len(self.plan.classes))
        for section, part in self.parts.items():
            # Checks that need labels see batches with labelled items; the others (the
            # OOD check's in-distribution side) every audited item.
            if section not in self.labelled or batch.any_labelled:
                part.add(batch)
        if batch.any_labelled:
            self._add_worst(s, batch.mask, batch.pred_all)
        return self

    def _add_worst(self, s: Scored, m: np.ndarray, pred: np.ndarray) -> None:
        from reports.assets import jpeg

        wrong = np.flatnonzero(m & (pred != s.labels))
        conf = s.proba.max(axis=1)
        # Only the batch's own top candidates get a thumbnail (bounded work per batch).
        order = [i for i in sorted(wrong.tolist(), key=lambda i: (-conf[i], s.ids[i]))
                 [: self.worst.k] if self.worst.would_keep(conf[i], s.ids[i])]
        self.worst.add([conf[i] for i in order], [s.ids[i] for i in order],
                       [jpeg(s.pixels[i]) for i in order])

    def add_ood(self, s: Scored) -> AuditAccumulator:
        batch = Batch(s, self.plan)
        for part in self.parts.values():
            if hasattr(part, "add_ood"):
                part.add_ood(batch)
        return self

    def unlabelled_counts(self) -> dict[str, int]:
        """Unlabelled items by predicted class."""
        return {c: int(n) for c, n in zip(self.plan.classes, self.unlabelled)}

    def merge(self, other: AuditAccumulator) -> AuditAccumulator:
        for section, part in self.parts.items():
            part.merge(other.parts[section])
        self.worst.merge(other.worst)
        self.unlabelled += other.unlabelled
        return self

    def result(self, config, baseline: dict | None = None,
               train_counts: dict[str, int] | None = None, *,
               label_free: bool = False) -> dict:
        """Every section a check computes from the stream (or from the sections it
        ``needs``, computed first), in display order; in a label-free audit the labelled
        ones are null."""
        from audit.core.registry import Context, checks, compute_order

        ctx = Context(config=config, classes=list(self.plan.classes), baseline=baseline,
                      train_counts=train_counts)
        for check in compute_order():
            if check.compute is None:
                continue
            if label_free and check.labelled:
                ctx.done[check.section] = None
            else:
                ctx.done[check.section] = check.compute(self.parts.get(check.section), ctx)
        return {c.section: ctx.done[c.section] for c in checks() if c.section in ctx.done}


def table_fields(plan: Plan, meta_columns: list[str], deployed: bool) -> dict[str, str]:
    """Column -> type of items.parquet (see :mod:`audit.core.itemtable`)."""
    from audit.checks.ood import SCORE_NAMES
    from audit.checks.slices import PROPERTIES

    fields = {"id": "int64", "item_id": "string", "path": "string", "sha256": "string",
              "split": "string", "true": "string", "pred": "string",
              "confidence": "float64", "confidence_calibrated": "float64",
              "confidence_review": "float64", "proba": "list<float64>",
              "logits": "list<float32>", "engine": "string", "features": "binary",
              "ood_score": "float64", "phash": "string"}
    fields |= {f"score.{name}": "float64" for name in SCORE_NAMES}
    fields |= {f"corrupted.{n}.{s}": "string" for n in plan.corruptions for s in plan.severities}
    fields |= {f"prop.{p}": "float64" for p in PROPERTIES}
    fields |= {f"meta.{c}": "string" for c in meta_columns}
    if deployed:
        fields["pred_deployed"] = "string"
    return fields


def records(s: Scored, plan: Plan, split: str, first_id: int,
            meta_columns: list[str]) -> dict[str, list]:
    """The batch's rows of items.parquet, as columns."""
    from audit.checks.confidence import softmax
    from audit.checks.ood import SCORE_NAMES, as_counted
    from audit.core.itemtable import encode_features

    classes = plan.classes
    n = len(s.ids)
    fit = plan.calibration
    scores = ood_scores(s, plan)
    rule = plan.ood_rule["score"] if plan.ood_rule is not None else None
    cols: dict[str, list] = {
        "id": list(range(first_id, first_id + n)), "item_id": s.ids, "path": s.paths,
        "sha256": s.sha256, "split": [split] * n,
        "true": [classes[y] if y >= 0 and split != "ood" else None for y in s.labels],
        "pred": [classes[i] for i in s.proba.argmax(axis=1)],
        "confidence": s.proba.max(axis=1).tolist(),
        "confidence_calibrated": softmax(s.logits, fit["temperature"]).max(axis=1).tolist(),
        "confidence_review": softmax(s.logits, fit["review_temperature"]).max(axis=1).tolist(),
        "proba": s.proba.tolist(), "logits": s.logits.tolist(), "engine": [plan.engine] * n,
        # Penultimate features as float16 bytes (little-endian), clean items only; OOD
        # rows too, so their feature scores can be recomputed from the table.
        "features": encode_features(s.features) if s.features is not None else [None] * n,
        # The OOD review rule's score as compared with its threshold (full precision);
        # on the items it was fitted on, their out-of-sample scores (set on ``s``).
        "ood_score": scores[rule].tolist() if rule in scores else [None] * n,
        # The file's perceptual hash (audit.core.imagehash.phash_of), as 16 hex digits:
        # the near-duplicate searches can be redone from the table.
        "phash": [f"{int(h):016x}" for h in s.phash] if len(s.phash) == n else [None] * n,
    }
    for name in SCORE_NAMES:  # rounded as the detection metrics count them
        cols[f"score.{name}"] = as_counted(name, scores[name]).tolist() if name in scores \
            else [None] * n
    for name in plan.corruptions:
        for j, sev in enumerate(plan.severities):
            cols[f"corrupted.{name}.{sev}"] = (
                [classes[int(c)] for c in s.corrupted[name][j]] if s.corrupted else [None] * n)
    from audit.checks.slices import PROPERTIES

    for p in PROPERTIES:
        cols[f"prop.{p}"] = s.properties[p].tolist() if s.properties else [None] * n
    for c in meta_columns:
        cols[f"meta.{c}"] = list(s.meta.get(c, [None] * n))
    if s.deployed is not None:
        cols["pred_deployed"] = [classes[i] for i in s.deployed.argmax(axis=1)]
    return cols
