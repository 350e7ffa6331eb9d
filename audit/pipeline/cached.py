"""The re-audit cache as the stream uses it: which items of a batch are already known,
the batch rebuilt from cached outputs and fresh ones in listing order, and the fresh
ones kept (see :mod:`audit.core.itemcache`).

A cached item costs no decode and no forward pass; what is built from its outputs
(accumulators, item-table rows) is computed as for a fresh one. Its pixels are decoded
only when something needs them (a worst-error thumbnail, the corruption grid's first
item, the engine check's items): :class:`LazyPixels`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass

import numpy as np

from audit.core.itemcache import CacheDisagreement, CacheStats, Entry, ItemCache, plan_key


def _versions() -> dict:
    from audit.core.provenance import library_versions

    return library_versions()


@dataclass
class StreamCache:
    """One stream's view of the cache: its plan key (what changes an item's outputs)."""

    store: ItemCache
    key: str
    #: Keys whose entries hold more than this stream needs (the evaluation stream's, for a
    #: clean stream): an item that moved from evaluation to calibration is not re-scored.
    fallback: tuple[str, ...] = ()
    deployed: bool = False  # the stream scores the deployed artifact too
    #: plan key -> the sizes its entries must have: (classes, corrupted, features,
    #: properties, deployed) as :meth:`Entry.fits` takes them.
    shapes: dict | None = None
    checked_any: bool = False  # the stream's first hit is always re-scored

    @classmethod
    def for_stream(cls, store: ItemCache | None, clf, plan, engine, *, corrupt: bool,
                   properties: bool, deployed: tuple | None = None) -> StreamCache | None:
        """The cache of a stream of ``clf`` on ``engine`` under ``plan`` (None without a
        store). ``deployed``: (classifier, engine) of the deployed artifact scored beside."""
        if store is None:
            return None
        side = hashlib.sha256(json.dumps(clf.meta, sort_keys=True, default=str).encode())
        versions = _versions()

        def key(corrupt: bool, properties: bool, deployed) -> str:
            return plan_key(
                model=clf.sha256, sidecar=side.hexdigest(), preprocessing=clf.preprocessing,
                engine=engine.name, has_logits=engine.has_logits, features=engine.feature_dim,
                micro_batch=engine.micro_batch, image_size=plan.image_size,
                corruptions=list(plan.corruptions) if corrupt else [],
                severities=list(plan.severities) if corrupt else [], seed=plan.seed,
                properties=properties, max_pixels=plan.max_pixels, classes=list(plan.classes),
                deployed=None if deployed is None else [deployed[0].sha256, deployed[1].name],
                versions=versions)

        from audit.checks.slices import PROPERTIES

        fuller = key(True, True, None)
        own = key(corrupt, properties, deployed)
        k, j = len(plan.classes), len(plan.corruptions) * len(plan.severities)
        d = engine.feature_dim or None
        shapes = {fuller: (k, j, d, len(PROPERTIES), False),
                  own: (k, j if corrupt else None, d, len(PROPERTIES) if properties else None,
                        deployed is not None)}
        return cls(store, own, () if own == fuller or deployed else (fuller,),
                   deployed is not None, shapes)

    def lookup(self, data, positions: np.ndarray) -> tuple[dict[int, Entry], dict[int, Entry]]:
        """(position -> cached entry to use, position -> cached entry to re-score and
        compare) for the items of ``positions`` with a file hash. An entry of the wrong
        shape is damaged: counted, and recomputed."""
        sha = data.sha256 or []
        out: dict[int, Entry] = {}
        todo = [int(p) for p in positions if int(p) < len(sha) and sha[p]]
        check: dict[int, Entry] = {}
        for n, plan in enumerate((self.key, *self.fallback)):
            keys = {p: ItemCache.item_key(plan, sha[p]) for p in todo}
            found = self.store.get(list(keys.values()), count=n == 0)
            shape = self.shapes[plan]
            for p, k in keys.items():
                if k not in found:
                    continue
                if not found[k].fits(*shape):
                    self.store.stats.damaged += 1
                    self.store.stats.hits -= 1
                    self.store.stats.misses += 1
                elif self.store.wants_check(k) or not self.checked_any:
                    check[p] = found[k]
                    self.checked_any = True
                else:
                    out[p] = found[k]
            todo = [p for p in todo if p not in out and p not in check]
            if not todo:
                break
        return out, check

    # -- on a Beam runner: the launcher reads and writes, the workers score ------------

    def ship(self, data, positions, seen_hit: bool) -> dict:
        """What a worker needs to use the cache for the items of ``data`` at
        ``positions``: the verified encoded entries of their keys (this stream's and the
        fuller fallback's), the sample to re-score, and whether an earlier chunk had a
        hit (the stream's first hit is re-scored once, not once per chunk)."""
        sha = data.sha256 or []
        keys = [ItemCache.item_key(plan, sha[p]) for plan in (self.key, *self.fallback)
                for p in map(int, positions) if p < len(sha) and sha[p]]
        payloads = self.store.payloads(keys)
        return {"payloads": payloads, "checks": {k for k in payloads
                                                 if self.store.wants_check(k)},
                "checked_any": seen_hit}

    def template(self) -> StreamCache:
        """This view without its store (for a worker: the secret key stays here)."""
        return dataclasses.replace(self, store=None)

    def absorb(self, fresh: dict[str, bytes], counts: dict) -> None:
        """A worker's fresh entries written (signed here) and its counts added."""
        self.store.put_encoded(fresh)
        self.store.stats.add(counts)

    def verify(self, data, fresh, plan, check: dict[int, Entry], *, corrupt: bool,
               properties: bool) -> None:
        """The re-scored sample ``check`` against its fresh outputs in ``fresh``: one
        disagreement is a :class:`CacheDisagreement` (the audit is run again without the
        cache)."""
        if not check or fresh is None:
            return
        entries = self._entries(data, fresh, plan, corrupt=corrupt, properties=properties)
        for p, cached in check.items():
            mine = entries.get(p)
            if mine is None:
                continue  # a file that turned bad since: never a hit again
            mine = mine[1]
            # A fuller entry (the evaluation stream's, read by a clean stream) holds more
            # than this stream makes: what both hold is compared.
            cached = Entry(**{f: getattr(cached, f) if getattr(mine, f) is not None else None
                              for f in ("raw", "phash", "features", "corrupted", "properties",
                                        "deployed")})
            if not cached.agrees(mine):
                raise CacheDisagreement(
                    f"the re-audit cache's entry for {data.paths[p]} differs from the item "
                    "scored afresh (the cache was edited, or written by another model)",
                    "the cache was set aside; the audit runs again without it")
            self.store.stats.verified += 1

    def keep(self, data, s, plan, *, corrupt: bool, properties: bool, known=()) -> None:
        """Store the fresh batch ``s`` (a :class:`~audit.pipeline.stages.Scored`), but for
        the positions ``known`` (re-scored hits, already stored and just verified)."""
        entries = self._entries(data, s, plan, corrupt=corrupt, properties=properties)
        self.store.put(dict(e for p, e in entries.items() if p not in known))

    def _entries(self, data, s, plan, *, corrupt: bool,
                 properties: bool) -> dict[int, tuple[str, Entry]]:
        """position -> (its key, its entry) for the items of the fresh batch ``s``."""
        from audit.checks.slices import PROPERTIES

        entries = {}
        for r, p in enumerate(s.positions.tolist()):
            sha = data.sha256[p] if data.sha256 else ""
            if not sha:
                continue
            entries[p] = ItemCache.item_key(self.key, sha), Entry(
                raw=s.logits[r], phash=int(s.phash[r]),
                features=None if s.features is None else s.features[r],
                corrupted=np.array([s.corrupted[n][j][r] for n in plan.corruptions
                                    for j in range(len(plan.severities))], np.int64)
                if corrupt else None,
                properties=np.array([s.properties[q][r] for q in PROPERTIES])
                if properties else None,
                deployed=None if s.deployed is None else s.deployed[r])
        return entries


class ChunkStore:
    """The cache as a Beam worker sees it for one chunk (:meth:`StreamCache.ship`): the
    encoded entries the launcher read and verified, the sample to re-score, and the fresh
    entries kept for the launcher to sign and write. No database and no key on a worker:
    the launcher is the cache's one reader and one writer, so it is safe with any number of
    workers (SQLite on shared storage is not)."""

    def __init__(self, payloads: dict[str, bytes], checks: set[str]):
        self.payloads, self.checks = payloads, checks
        self.stats = CacheStats()
        self.fresh: dict[str, bytes] = {}

    def get(self, keys: list[str], count: bool = True) -> dict[str, Entry]:
        found = {}
        for key in keys:
            if key in self.payloads:
                try:
                    found[key] = Entry.decode(self.payloads[key])
                except (ValueError, TypeError):
                    self.stats.damaged += 1
        self.stats.count(len(keys), len(found), first_look=count)
        return found

    def wants_check(self, key: str) -> bool:
        return key in self.checks

    def put(self, entries: dict[str, Entry]) -> None:
        self.fresh.update((key, entry.encode()) for key, entry in entries.items())

    def counts(self) -> dict:
        return {k: v for k, v in self.stats.record().items() if not k.startswith("hash_")}


def on_worker(template: StreamCache | None, shipped: dict | None) -> StreamCache | None:
    """A worker's :class:`StreamCache` for one chunk, from the launcher's ``template`` and
    what it ``shipped`` with the chunk (None without a cache)."""
    if template is None or shipped is None:
        return None
    return dataclasses.replace(template, store=ChunkStore(shipped["payloads"],
                                                          shipped["checks"]),
                               checked_any=shipped["checked_any"])


def with_cache(cache: StreamCache | None, elements):
    """Each chunk element (``data``, ``positions`` into it implied by its items) with what
    a worker needs of the cache, one at a time (a generator: the entries of one chunk are
    held at once, never all of them)."""
    seen_hit = False
    for element in elements:
        if cache is None:
            yield element
            continue
        data = element["data"]
        shipped = cache.ship(data, np.arange(len(data.paths)), seen_hit)
        seen_hit = seen_hit or bool(shipped["payloads"])
        yield {**element, "cache": shipped}


class LazyPixels:
    """A batch's pixels where some items were not decoded (cached): ``len``, an item
    (decoded on first use) or a slice (stacked)."""

    def __init__(self, data, plan, positions: np.ndarray, known: dict[int, np.ndarray]):
        self.data, self.plan, self.positions, self.known = data, plan, positions, known

    def __len__(self) -> int:
        return len(self.positions)

    def __getitem__(self, i):
        if isinstance(i, slice):
            rows = [self[j] for j in range(*i.indices(len(self)))]
            size = self.plan.image_size
            return np.stack(rows) if rows else np.zeros((0, size, size, 3), np.uint8)
        p = int(self.positions[i])
        if p not in self.known:
            from model.items import decode_batch

            pixels = decode_batch(self.data, np.array([p]), self.plan.image_size,
                                  skip_bad=False, max_pixels=self.plan.max_pixels)[0]
            self.known[p] = pixels[0]
        return self.known[p]


def merge(data, positions: np.ndarray, plan, hits: dict[int, Entry], fresh, *,
          corrupt: bool, properties: bool, deployed: bool):
    """One :class:`~audit.pipeline.stages.Scored` of the batch at ``positions``: cached
    items from ``hits``, the others from ``fresh`` (their Scored, or None), in listing
    order; bad files (only ever fresh ones) left out as the stream leaves them out."""
    from audit.checks.confidence import softmax
    from audit.checks.slices import PROPERTIES
    from audit.core.accumulators import content_keys
    from audit.pipeline.stages import Scored

    row = {} if fresh is None else {p: r for r, p in enumerate(fresh.positions.tolist())}
    order = np.array([p for p in positions.tolist() if p in hits or p in row], np.int64)

    def column(cached, fresh_rows, dtype):
        if not len(order):
            return None
        return np.stack([np.asarray(cached(hits[p]) if p in hits else fresh_rows[row[p]],
                                    dtype) for p in order.tolist()])

    logits = column(lambda e: e.raw, None if fresh is None else fresh.logits, np.float32)
    n_classes = len(plan.classes)
    if logits is None:
        logits = np.zeros((0, n_classes), np.float32)
    ids = [data.paths[i] for i in order]
    sha256 = [data.sha256[i] for i in order] if data.sha256 else [""] * len(ids)
    has_features = all(hits[p].features is not None for p in hits) and (
        fresh is None or fresh.features is not None)
    features = column(lambda e: e.features, None if fresh is None else fresh.features,
                      np.float32) if has_features and len(order) else None
    phash = np.array([hits[p].phash if p in hits else int(fresh.phash[row[p]])
                      for p in order.tolist()], np.uint64)
    corrupted = {}
    if corrupt:
        n_sev = len(plan.severities)
        for a, name in enumerate(plan.corruptions):
            corrupted[name] = np.array(
                [[hits[p].corrupted[a * n_sev + j] if p in hits
                  else fresh.corrupted[name][j][row[p]] for p in order.tolist()]
                 for j in range(n_sev)], np.int64).reshape(n_sev, len(order))
    props = {}
    if properties:
        for q, name in enumerate(PROPERTIES):
            props[name] = np.array([hits[p].properties[q] if p in hits
                                    else fresh.properties[name][row[p]]
                                    for p in order.tolist()], np.float64)
    deployed = column(lambda e: e.deployed, None if fresh is None else fresh.deployed,
                      np.float64) if deployed else None
    known = {} if fresh is None else {p: fresh.pixels[row[p]] for p in row}
    return Scored(
        positions=order, ids=ids, keys=content_keys(sha256, ids), paths=ids, sha256=sha256,
        labels=data.labels[order], meta={c: [v[i] for i in order] for c, v in data.meta.items()},
        pixels=LazyPixels(data, plan, order, known), logits=logits, proba=softmax(logits),
        phash=phash, corrupted=corrupted, properties=props, deployed=deployed,
        bad=[] if fresh is None else fresh.bad, features=features)
