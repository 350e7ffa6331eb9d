"""The passes before the evaluation stream, on the Beam runner's workers.

A local audit lists and hashes its files (sha256 and header check, then the perceptual
hashes the leakage search compares) and scores its calibration split in one process. On
``[run] runner = "beam"`` those are passes of their own, so the launching process reads no
image and makes no forward pass beyond the engine's check (at most
:data:`audit.pipeline.calibrate.ENGINE_CHECK_ITEMS` items):

    Create(chunks) -> Reshuffle -> ParDo(task): one file per chunk -> read back in order

- **the listing pass** (:class:`RunnerHashes`, given to the listing where a local audit
  gives the re-audit cache): each file's sha256, its (size, mtime, inode) and, when the
  leakage search needs it, its perceptual hash, from one read (:func:`model.items.file_facts`).
  A file that fails there is checked again by the listing, which names the problem as a
  local audit does; the answers go into the re-audit cache when there is one.
- **the calibration pass** (:func:`calibration_on_workers`): the calibration split's clean
  forward passes with the engine the launcher checked; the scored batches, without pixels.

Every chunk's file is named by its first item, written under another name and renamed (a
retried chunk rewrites the same file), and must come back: a missing one fails the audit
in one line (:class:`~audit.core.errors.PipelineError`). The values are those a local audit
computes, so the results are the same bytes (``tests/test_beam.py``).
"""

from __future__ import annotations

import contextlib
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

#: Files per chunk of the listing pass.
FILES_PER_CHUNK = 2048


def _run_task_fn():
    import apache_beam as beam

    class RunTask(beam.DoFn):
        """One chunk through ``task``; its value pickled to the chunk's file."""

        def __init__(self, task, work: str):
            self.task, self.work = task, work

        def setup(self):
            from audit.core.heap import bound_arenas

            bound_arenas()
            self.task.setup()

        def process(self, staged):
            from audit.core.heap import release_memory
            from audit.pipeline.beam_files import read_pickle, write_pickle

            value = self.task(read_pickle(staged["file"]))
            write_pickle(value, _chunk_file(self.work, staged["first_rank"]))
            del value
            release_memory()
            yield staged["first_rank"]

    return RunTask


def _chunk_file(work: str, first_rank: int) -> str:
    return f"{work}/chunk-{first_rank:012d}.pkl"


def map_chunks(options: list[str], base: str, elements, task,
               ranks: list[int] | None = None) -> list:
    """``task(element)`` of every element on the runner, in the elements' order (each
    element a dict with a ``first_rank``; an iterable, staged one at a time, with
    ``ranks`` their first ranks); fails closed when a chunk's value is missing."""
    return list(iter_chunks(options, base, elements, task, ranks))


def iter_chunks(options: list[str], base: str, elements, task,
                ranks: list[int] | None = None) -> Iterator:
    """:func:`map_chunks`' values read one at a time as they are consumed (the listing
    of a million files need not hold every chunk's answers at once); every chunk's file
    is checked before the first value is given, the work folder removed at the end."""
    import apache_beam as beam
    from apache_beam.io.filesystems import FileSystems
    from apache_beam.options.pipeline_options import PipelineOptions

    from audit.core.errors import PipelineError
    from audit.pipeline.beam import run_pipeline
    from audit.pipeline.beam_files import clean_up, read_pickle, stage

    if ranks is None:
        elements = list(elements)
        ranks = [e["first_rank"] for e in elements]
    if not ranks:
        return
    work = f"{base.rstrip('/')}/{task.name}-{uuid.uuid4().hex[:12]}"
    FileSystems.mkdirs(work)
    try:
        p = beam.Pipeline(options=PipelineOptions(options))
        (p | "Chunks" >> beam.Create(stage(elements, work))
         | "Reshuffle" >> beam.Reshuffle()
         | "Run" >> beam.ParDo(_run_task_fn()(task, work)))
        run_pipeline(p)
        files = [_chunk_file(work, r) for r in ranks]
        lost = [r for r, f in zip(ranks, files) if not FileSystems.exists(f)]
        if lost:
            raise PipelineError(f"the {task.name} pass on Beam returned {len(ranks) - len(lost)}"
                                f" of {len(ranks)} chunks (first items {lost[:3]} lost); "
                                "nothing was written",
                                "a worker was lost or a runner dropped work; run the audit again")
        for f in files:
            yield read_pickle(f)
    finally:
        clean_up(work)


class _Stat(NamedTuple):
    """What the re-audit cache keeps of a file's ``os.stat`` (taken on a worker)."""

    st_size: int
    st_mtime_ns: int
    st_ino: int


@dataclass
class FileFacts:
    """The listing pass's task: :func:`model.items.file_facts` of each location."""

    max_pixels: int
    with_phash: bool
    name: str = "listing"

    def setup(self) -> None:
        from concurrent.futures import ThreadPoolExecutor

        # One pool per worker, for every chunk it runs (a pool per chunk made new threads,
        # and their malloc arenas, each time).
        self.pool = ThreadPoolExecutor(max_workers=4)

    def __call__(self, element: dict) -> list:
        from model.items import file_facts

        return list(self.pool.map(lambda loc: file_facts(loc, self.max_pixels,
                                                         self.with_phash),
                                  element["locations"]))

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "pool"}


class RunnerHashes:
    """The listing's hash source on the Beam runner: what :func:`model.items._check_all`
    and :func:`model.items.perceptual_hashes` ask a re-audit cache, answered by the listing
    pass on the workers (the ``cache``, when there is one, first: a file unchanged since it
    was hashed is not read at all). ``with_phash``: the leakage search compares perceptual
    hashes, so the workers compute them in the same read."""

    def __init__(self, options: list[str], base: str, cache=None, *, with_phash: bool):
        self.options, self.base, self.cache, self.with_phash = options, base, cache, with_phash
        self.phash_of: dict[str, int] = {}  # sha256 -> pHash, from the workers
        self.n_files = 0  # hashed on the workers (results.json timings.runner_passes)

    def file_hashes(self, locations: list[str], max_pixels: int) -> dict[str, str]:
        from audit.core.imagehash import PHASH_VARIANT
        from audit.pipeline.beam import chunk_step

        known = self.cache.file_hashes(locations, max_pixels) if self.cache is not None else {}
        todo = [loc for loc in locations if loc not in known]
        step = chunk_step(len(todo), FILES_PER_CHUNK)
        elements = [{"first_rank": k, "locations": todo[k:k + step]}
                    for k in range(0, len(todo), step)]
        self.n_files += len(todo)
        fresh = {}
        keep = self.cache is not None  # the stats are for the cache only: none, none kept
        with contextlib.closing(iter_chunks(self.options, self.base, elements,
                                            FileFacts(max_pixels, self.with_phash))) as facts:
            for element, answers in zip(elements, facts):
                for loc, answer in zip(element["locations"], answers):
                    if answer is None:
                        continue  # checked again by the listing, which names the problem
                    sha, st, phash = answer
                    known[loc] = sha
                    if keep:
                        fresh[loc] = (_Stat(*st), sha)
                    if self.with_phash:
                        self.phash_of[sha] = phash
        if keep:
            self.cache.put_hashes(fresh, max_pixels)
            if self.with_phash:
                self.cache.put_phashes({s: h for s, h in self.phash_of.items() if h},
                                       PHASH_VARIANT)
        return known

    def put_hashes(self, hashed: dict, max_pixels: int) -> None:
        if self.cache is not None:
            self.cache.put_hashes(hashed, max_pixels)

    def phashes(self, sha256s: list[str], variant: str) -> dict[str, int]:
        from audit.core.imagehash import PHASH_VARIANT

        out = {s: self.phash_of[s] for s in sha256s
               if variant == PHASH_VARIANT and s in self.phash_of}
        rest = [s for s in sha256s if s not in out]
        if rest and self.cache is not None:
            out.update(self.cache.phashes(rest, variant))
        return out

    def put_phashes(self, hashed: dict[str, int], variant: str) -> None:
        if self.cache is not None:
            self.cache.put_phashes(hashed, variant)

    def release(self) -> None:
        """Forget the workers' perceptual hashes once the items are chosen (the leakage
        check holds them as one array): a dict entry per file for the rest of the audit
        otherwise. Asked again, they come from the cache or are computed afresh."""
        self.phash_of = {}


@dataclass
class ScoreCalibration:
    """The calibration pass's task: a chunk's clean forward passes (the local runner's
    stream over it, through the re-audit cache the launcher shipped with it), its scored
    batches without pixels, positions into the split."""

    shipped: object  # audit.pipeline.beam.Shipped of the WorkerSpec
    name: str = "calibration"

    @property
    def spec(self):
        return self.shipped.value

    def setup(self) -> None:
        from audit.pipeline.beam import worker_engine

        self.engine, _ = worker_engine(self.spec)

    def __call__(self, element: dict) -> dict:
        from audit.core.itemcache import CacheDisagreement
        from audit.pipeline.cached import on_worker
        from audit.pipeline.stream import stream

        data, positions = element["data"], np.asarray(element["positions"], np.int64)
        cache = on_worker(self.spec.cache, element.get("cache"))
        parts = []
        try:
            for s in stream(data, np.arange(len(data.paths)), self.spec.plan, self.engine,
                            source=self.spec.model_path, corrupt=False, cache=cache):
                # The launcher has the split's ids, paths, hashes and metadata: only the
                # outputs go back (300 bytes an item fewer to send and to hold there).
                s.pixels = np.zeros((0,), np.uint8)
                s.ids, s.paths, s.sha256, s.meta = [], [], [], {}
                s.positions = positions[s.positions]
                parts.append(s)
        except CacheDisagreement as exc:
            return {"parts": [], "fresh": {}, "counts": {}, "disagreement": exc.message}
        return {"parts": parts, "fresh": cache.store.fresh if cache else {},
                "counts": cache.store.counts() if cache else {}, "disagreement": None}

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "engine"}


def calibration_on_workers(cal_set, plan, clf, config, engine, base: str, cache=None) -> list:
    """The calibration split scored on the workers with ``engine`` (checked in the
    launcher), through the re-audit ``cache`` (an ItemCache, or None) as a local audit's
    is: the launcher reads each chunk's entries and writes the workers' fresh ones. Its
    scored batches in item order."""
    from apache_beam.io.filesystems import FileSystems

    from audit.pipeline.beam import absorb, beam_options, chunk_elements, worker_spec
    from audit.pipeline.beam_files import Shipped
    from audit.pipeline.cached import StreamCache, with_cache

    options = beam_options(config)
    spec = worker_spec(clf, config, engine, None, plan, options)
    cached = StreamCache.for_stream(cache, clf, plan, engine, corrupt=False, properties=False)
    spec.cache = cached.template() if cached is not None else None
    elements = chunk_elements(cal_set, np.arange(len(cal_set.paths)), plan.batch_size)
    if not FileSystems.exists(base):
        FileSystems.mkdirs(base)
    shipped = Shipped(spec, base)
    try:
        done = map_chunks(options, base, with_cache(cached, elements),
                          ScoreCalibration(shipped), ranks=[e["first_rank"] for e in elements])
    finally:
        shipped.remove()
    absorb(cached, [(d["fresh"], d["counts"], d["disagreement"]) for d in done])
    return [s for d in done for s in d["parts"]]
