"""The evaluation stream: decode -> clean and corrupted forward passes -> accumulate,
batch by batch (the same stages run on Apache Beam workers)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # an annotation only: prepare imports this module
    from audit.pipeline.calibrate import Calibrated



@dataclass
class StreamSide:
    """Per-item facts gathered during the stream that are not aggregates: what the item
    accounting and the deployed-model comparison need (ids, labels, probabilities; never
    pixels), the first item's pixels for the corruption grid. Joined
    (:meth:`concatenate`), ``positions`` and ``labels`` are arrays: a million items'
    side facts are their ids and 16 bytes each, not a dict entry and two objects each."""

    positions: list | np.ndarray = field(default_factory=list)
    source_proba: list = field(default_factory=list)
    deployed_proba: list = field(default_factory=list)
    labels: list | np.ndarray = field(default_factory=list)
    ids: list = field(default_factory=list)
    bad: list = field(default_factory=list)
    first: np.ndarray | None = None
    first_key: int = 0
    first_row: int = 0  # the item table's row of ids[0]; the rest follow in order

    def rows_of(self, wanted) -> dict[str, int]:
        """item id -> its item-table row, for the few ``wanted`` ids (the worst errors')."""
        wanted = set(wanted)
        return {i: self.first_row + k for k, i in enumerate(self.ids) if i in wanted}

    @staticmethod
    def concatenate(parts: Iterable[StreamSide]) -> StreamSide:
        """Parts of one stream (e.g. from Beam workers), joined in item order."""
        out = StreamSide()
        parts = sorted(parts, key=lambda p: p.first_row)
        for p in parts:
            for name in ("ids", "bad", "source_proba", "deployed_proba"):
                getattr(out, name).extend(getattr(p, name))
            if out.first is None and p.first is not None:
                out.first, out.first_key = p.first, p.first_key
        for name in ("positions", "labels"):
            setattr(out, name, np.concatenate([np.zeros(0, np.int64)] + [
                np.asarray(getattr(p, name), np.int64) for p in parts]))
        return out


def stream(data, positions: np.ndarray, plan, engine, *, source: str, corrupt: bool,
           deployed=None, advance=None, properties: bool | None = None, cache=None):
    """Scored batches of ``data`` at ``positions``, in order (a generator).

    The stages of one batch: decode (4 threads) -> clean and corrupted forward
    passes, on the engine's shares of the batch (one per core for LiteRT). The
    next batch is decoded ahead, during this one's forward passes. ``cache``: a
    :class:`~audit.pipeline.cached.StreamCache`; its items are neither decoded nor
    passed forward, and the fresh ones are kept in it.
    """
    from concurrent.futures import ThreadPoolExecutor

    from audit.pipeline.cached import merge
    from audit.pipeline.stages import chunks, decode_stage, n_passes, score_batch

    advance = advance or (lambda n: None)
    properties = corrupt if properties is None else properties
    batches = list(chunks(np.asarray(positions, np.int64), plan.batch_size))
    with ThreadPoolExecutor(max_workers=4) as decode_pool, \
            ThreadPoolExecutor(max_workers=1) as ahead:
        def decode(pos):
            hits, check = cache.lookup(data, pos) if cache is not None else ({}, {})
            todo = np.array([p for p in pos.tolist() if p not in hits], np.int64) \
                if hits else pos
            decoded = decode_stage(data, todo, plan, pool=decode_pool,
                                   properties=properties) if len(todo) else None
            return hits, check, todo, decoded

        pending = ahead.submit(decode, batches[0]) if batches else None
        for b, pos in enumerate(batches):
            hits, check, todo, decoded = pending.result()
            pending = ahead.submit(decode, batches[b + 1]) if b + 1 < len(batches) else None
            fresh = score_batch(data, todo, plan, engine, source=source, corrupt=corrupt,
                                deployed=deployed, advance=advance, decoded=decoded) \
                if decoded is not None else None
            if cache is None:
                yield fresh
                continue
            # A sample of the hits was scored afresh: it must agree with what was cached.
            cache.verify(data, fresh, plan, check, corrupt=corrupt, properties=properties)
            if fresh is not None:
                cache.keep(data, fresh, plan, corrupt=corrupt, properties=properties,
                           known=check)
            advance(len(hits) * n_passes(plan, corrupt))
            yield merge(data, pos, plan, hits, fresh, corrupt=corrupt, properties=properties,
                        deployed=cache.deployed)


def accumulate(prep: Calibrated, positions: np.ndarray, *, sink=None, advance=None,
               first_row: int = 0):
    """Stream the evaluation items at ``positions`` (into ``prep.data``) through the
    stages; the :class:`~audit.pipeline.stages.AuditAccumulator` and the :class:`StreamSide`.

    ``sink`` receives each batch's item-table rows.
    """
    from audit.pipeline.cached import StreamCache

    deployed = None
    if prep.deployed is not None:
        deployed = deployed_forward(*prep.deployed)
    cache = StreamCache.for_stream(prep.cache, prep.clf, prep.plan, prep.engine, corrupt=True,
                                   properties=True, deployed=prep.deployed)
    return accumulate_stream(prep.data, positions, prep.plan, prep.engine,
                             source=prep.clf.path, deployed=deployed, sink=sink,
                             advance=advance, first_row=first_row, cache=cache)


def deployed_forward(dep, engine):
    """Pixels -> the deployed model's probabilities."""
    from audit.pipeline.stages import predict_logits

    def forward(pixels):
        return predict_logits(engine.forward, engine.has_logits, pixels, dep.path,
                              len(dep.classes))[1]

    return forward


def accumulate_stream(data, positions: np.ndarray, plan, engine, *, source: str,
                      deployed=None, sink=None, advance=None, first_row: int = 0,
                      cache=None):
    """:func:`accumulate` for any Dataset and engine (a Beam worker calls this too, with
    no ``cache``)."""
    from audit.pipeline.stages import AuditAccumulator, records

    acc, side = AuditAccumulator(plan), StreamSide(first_row=first_row)
    meta_columns = sorted(data.meta)
    row = first_row
    for s in stream(data, positions, plan, engine, source=source, corrupt=True,
                    deployed=deployed, advance=advance, cache=cache):
        acc.add(s)
        side.bad += s.bad
        side.positions += s.positions.tolist()
        side.labels += s.labels.tolist()
        side.ids += s.ids
        if s.deployed is not None:
            side.source_proba.append(s.proba)
            side.deployed_proba.append(s.deployed)
        if side.first is None and len(s.pixels):
            side.first, side.first_key = s.pixels[0], int(s.keys[0])
        if sink is not None:
            sink(records(s, plan, "eval", row, meta_columns))
        row += len(s.ids)
    return acc, side


def calibration_rows(prep: Calibrated, first_row: int) -> dict:
    from audit.pipeline.stages import Scored, records

    cal = prep.cal_set
    n = len(cal.paths)
    s = Scored(positions=np.arange(n), ids=list(cal.paths), keys=np.zeros(n, np.uint64),
               paths=list(cal.paths), sha256=list(cal.sha256), labels=cal.labels,
               meta={c: list(v) for c, v in cal.meta.items()}, pixels=np.zeros((0,)),
               logits=prep.cal_logits, proba=prep.cal_proba, phash=prep.cal_phash,
               features=prep.cal_features)
    if prep.fitted_on == "calibration split":
        # The scores the review rule was fitted on (out of sample), not in-sample ones.
        s.scores = prep.fit_scores
    return records(s, prep.plan, "calibration", first_row, sorted(prep.data.meta))


def stream_ood(prep: Calibrated, acc, writer, row: int, advance) -> int:
    from audit.pipeline.cached import StreamCache
    from audit.pipeline.stages import records

    ood = prep.ood_data
    cache = StreamCache.for_stream(prep.cache, prep.clf, prep.plan, prep.engine, corrupt=False,
                                   properties=False)
    for s in stream(ood, np.arange(len(ood.paths)), prep.plan, prep.engine, source="ood",
                    corrupt=False, advance=advance, cache=cache):
        acc.add_ood(s)
        writer.write(records(s, prep.plan, "ood", row, sorted(prep.data.meta)))
        row += len(s.ids)
    return row



def reference_rows(prep: Calibrated, first_row: int, fields: dict[str, str]) -> dict:
    """The drift reference's items as item-table rows (split "reference"): a reference
    folder's scored items (their scores the out-of-sample ones when the review rule was
    fitted on them), or a reference audit's evaluation rows, copied in the columns both
    tables have, so drift can be recomputed from this table alone."""
    from audit.pipeline.stages import records

    ref = prep.reference
    meta = sorted(prep.data.meta)
    if ref.kind == "folder":
        parts, row, start = [], first_row, 0
        fitted_here = prep.fitted_on and prep.fitted_on == ref.labelled_from
        for s in ref.rows:
            n = len(s.ids)
            if fitted_here:
                s.scores = {k: v[start:start + n] for k, v in prep.fit_scores.items()}
            parts.append(records(s, prep.plan, "reference", row, meta))
            row, start = row + n, start + n
        return {c: [x for p in parts for x in p[c]] for c in parts[0]} if parts else {}
    frame = ref.rows
    n = len(frame)
    same_classes = list(ref.classes) == list(prep.clf.classes)
    cols: dict[str, list] = {}
    for column in fields:
        if column == "id":
            cols[column] = list(range(first_row, first_row + n))
        elif column == "split":
            cols[column] = ["reference"] * n
        elif column in frame.columns and (same_classes or not (
                column in ("true", "pred", "pred_deployed") or column.startswith(
                    "corrupted."))):
            cols[column] = [_plain(v) for v in frame[column].tolist()]
    return cols if n else {}


def _plain(value):
    """A pandas cell as the writer takes it (lists for array cells, None for NaN)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, float) and value != value:
        return None
    return value
