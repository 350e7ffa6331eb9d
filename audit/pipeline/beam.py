"""The audit's evaluation stream on Apache Beam: the same stages, the same accumulators.

The launching process prepares and calibrates exactly as the local runner does (model,
item list, leakage: :func:`audit.pipeline.prepare.prepare`; engine, calibration:
:func:`audit.pipeline.calibrate.calibrate`), then the pipeline

    Create(chunks of item records) -> Reshuffle -> ParDo(ScoreChunk)
        -> CombinePerKey(ChunkCombineFn) over sqrt(chunks) groups
        -> CombineGlobally(ChunkCombineFn) -> one file for the launching process

``ScoreChunk`` builds the engine once per worker process (:func:`worker_engine`, from
``setup()``, which Beam's Dask runner calls for every chunk; the transforms carry paths,
the worker spec with the fitted plan is one file: :class:`Shipped`), streams its chunk
through :func:`audit.pipeline.stages.score_batch` into a fresh
:class:`~audit.pipeline.stages.AuditAccumulator`, writes the chunk's item rows as one
Parquet shard named by the chunk's first item (a retried chunk rewrites the same shard),
and yields one record: the files of its accumulator and side facts, the shard and its row
count. ``ChunkCombineFn`` merges the accumulators with their own ``merge``, so the
aggregates equal the local runner's. One output per chunk, not tagged outputs: Beam's
Dask runner sends every tagged output down every branch. The merged record leaves the
pipeline through a file (a Beam function's side effects never reach the launching
process); the launcher checks that every chunk came back exactly once with every item
(:func:`check_chunks`), appends the shards to the item table in item order (one at
a time, so its memory does not grow with the items), and :func:`audit.pipeline.assemble.finish`
writes results.json as for a local audit.

Beam is optional (``pip install waste-audit[beam]``); nothing here is imported by a
local audit.
"""

from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from audit.core.heap import bound_arenas, release_memory
from audit.pipeline.beam_files import (
    Shipped,
    clean_up,
    read_pickle,
    stage,
    work_location,
    write_pickle,
)

if TYPE_CHECKING:
    from audit.config import Config

#: What the launching process passes when no runner is named: the in-process runner
#: (recent Beam otherwise tries to download its Prism runner first).
DEFAULT_OPTIONS = ("--runner=FnApiRunner",)
#: Batches per pipeline element (1 024 items at the default batch size): a worker streams
#: them with the local decode-ahead. Each element is a Dask task, and a worker's memory and
#: the launcher's CPU grow with the tasks: at 8 batches a 100 000-row audit's workers grew by
#: 3.7-4.0 MB and the launcher spent 0.18 s per 1 000 rows, at 32 by 0.9-1.0 MB and 0.14 s.
BATCHES_PER_ELEMENT = 32
#: At most about this many chunks per pass: past MAX_CHUNKS times the smallest chunk a
#: chunk grows instead, so the tasks of a 10 M-row audit (each costs the launcher's Dask
#: client about 10 ms of CPU and a worker about 1 MB of bookkeeping) stay a few hundred.
MAX_CHUNKS = 512
#: At least about this many chunks per pass while a chunk would be smaller than the
#: smallest: a 1 000-row audit's stream was one chunk, scored by one worker while the
#: others waited (and their memory then said nothing of the items').
MIN_CHUNKS = 8


def chunk_step(n_items: int, smallest: int, unit: int = 1) -> int:
    """Items per chunk of a pass over ``n_items``: ``smallest``; less (whole ``unit``s: a
    batch) to make at least :data:`MIN_CHUNKS` chunks of a small pass; more to keep a large
    one within :data:`MAX_CHUNKS` chunks. Any chunking gives the same results."""
    if not n_items:
        return smallest
    spread = -(-n_items // MIN_CHUNKS)
    spread = -(-spread // unit) * unit
    return max(min(smallest, spread), -(-n_items // MAX_CHUNKS))


@dataclass
class WorkerSpec:
    """What a worker needs to rebuild the scoring: paths and settings, never a model."""

    model_path: str
    unsafe: bool
    preprocessing: str | None
    classes: list[str]
    engine: str
    deployed_path: str | None
    deployed_engine: str | None
    plan: object  # audit.pipeline.stages.Plan
    threads: int | None
    #: The checked LiteRT flatbuffer when the engine is litert: a worker then needs
    #: neither the Keras model nor a conversion (1.4 s of start-up per worker). Its path
    #: on this machine's runners; its bytes for a cluster's workers.
    flatbuffer_path: str | None = None
    flatbuffer: bytes | None = None
    #: What the file at ``flatbuffer_path`` must still hold (a cache file can change).
    flatbuffer_sha256: str | None = None
    has_logits: bool = True
    model_sha256: str = ""  # of the model the launcher loaded: part of the engine's key
    #: The stream's re-audit cache view without its store (audit.pipeline.cached): the
    #: launcher ships each chunk's entries with it and writes what the workers scored.
    cache: object | None = None


#: Short runner names Beam itself does not know, by their full class path.
RUNNER_NAMES = {"dask": "apache_beam.runners.dask.dask_runner.DaskRunner"}


def beam_options(config: Config) -> list[str]:
    """``[run] beam_options`` as ``--key=value`` arguments, the in-process runner by default
    (``runner=dask`` is Beam's Dask runner, which Beam knows by its full name only)."""
    opts = [o if o.startswith("--") else f"--{o}" for o in config.run.beam_options]
    opts = [f"--runner={RUNNER_NAMES[o.split('=', 1)[1].lower()]}"
            if o.startswith("--runner=") and o.split("=", 1)[1].lower() in RUNNER_NAMES
            else o for o in opts]
    if not any(o.split("=")[0] == "--runner" for o in opts):
        opts = [*DEFAULT_OPTIONS, *opts]
    # Beam's Dask runner packs 128 elements into one Dask partition by default, and a
    # partition runs on one worker: an audit of fewer than 128 chunks would use one worker.
    if f"--runner={RUNNER_NAMES['dask']}" in opts and not any(
            o.startswith(("--dask_npartitions=", "--dask_partition_size=")) for o in opts):
        opts.append("--dask_partition_size=1")
    return opts


def _workers(options: list[str]) -> int:
    for o in options:
        if o.startswith("--direct_num_workers="):
            return max(1, int(o.split("=", 1)[1]))
    return 1


def chunk_elements(data, positions: np.ndarray, batch_size: int) -> list[dict]:
    """Chunks of the items of ``data`` at ``positions``, each its own pixel-less Dataset
    (no pixels, no file lists)."""
    import dataclasses

    step = chunk_step(len(positions), batch_size * BATCHES_PER_ELEMENT, batch_size)
    return [{"first_rank": start, "positions": pos.tolist(),
             "data": dataclasses.replace(data.subset(pos), bad=[], ignored=[], links=[])}
            for start in range(0, len(positions), step)
            for pos in [positions[start:start + step]]]


def _set_threads(threads: int | None) -> None:
    """TensorFlow's thread pools, in a fresh worker process only (in the launching
    process TensorFlow is initialised already and refuses)."""
    if not threads:
        return
    import tensorflow as tf

    try:
        tf.config.threading.set_intra_op_parallelism_threads(threads)
        tf.config.threading.set_inter_op_parallelism_threads(threads)
    except RuntimeError:
        pass


def _flatbuffer_of(engine) -> tuple[Path, bytes, str] | None:
    """(cached path or None, bytes, sha256) of the checked flatbuffer of a litert engine
    over a Keras model; None for any other engine. The bytes are the ones the engine
    was checked with, not what the cache file holds now."""
    from model.engines import cache_dir

    name = engine.record.get("flatbuffer")
    flat = getattr(engine.forward, "flatbuffer", None)
    if engine.name != "litert" or not name or flat is None:
        return None
    return cache_dir() / name, flat, engine.forward.sha256


def _read(path: str) -> Path:
    """The checked flatbuffer's cache path for a worker; ModelError once it is gone."""
    from audit.core.errors import ModelError

    if not Path(path).is_file():
        raise ModelError(f"{path}: the checked LiteRT flatbuffer was removed during the audit",
                         "something else cleans the cache; run the audit again")
    return Path(path)


#: Engines this process built, by what they were built from (at most two: the
#: calibration pass's and the stream's are one). Beam's Dask runner calls a DoFn's
#: ``setup()`` for every partition, and a partition is one chunk: a worker loaded the model
#: again for every chunk, and its RSS grew by about 8 MB per chunk.
_ENGINES: dict[tuple, tuple] = {}
_ENGINES_LOCK = threading.Lock()


def worker_engine(spec: WorkerSpec):
    """(engine, (deployed classifier, its engine) or None) for a worker, built once per
    process from ``spec`` (:func:`build_worker_engine`) and reused by every chunk."""
    key = (spec.model_path, spec.model_sha256, spec.unsafe, spec.preprocessing,
           tuple(spec.classes), spec.engine, spec.deployed_path, spec.deployed_engine,
           spec.threads, spec.flatbuffer_path, spec.flatbuffer_sha256, spec.has_logits)
    with _ENGINES_LOCK:
        if key not in _ENGINES:
            while len(_ENGINES) >= 2:
                _ENGINES.pop(next(iter(_ENGINES)))
            _ENGINES[key] = build_worker_engine(spec)
        return _ENGINES[key]


def build_worker_engine(spec: WorkerSpec):
    """(engine, (deployed classifier, its engine) or None) rebuilt in a worker from
    ``spec``: the checked flatbuffer when the engine is LiteRT, else the model file."""
    from audit.core.tf_quiet import import_tensorflow
    from model.engines import build_engine
    from model.store import load_classifier

    import_tensorflow()
    _set_threads(spec.threads)
    bound_arenas()
    if spec.flatbuffer_path or spec.flatbuffer is not None:
        from model.engines import Engine, litert_forward

        flat = spec.flatbuffer if spec.flatbuffer is not None else _read(spec.flatbuffer_path)
        engine = Engine("litert", litert_forward(flat, spec.threads,
                                                 sha256=spec.flatbuffer_sha256),
                        spec.has_logits)
    else:
        clf = load_classifier(spec.model_path, unsafe=spec.unsafe, classes=spec.classes,
                              preprocessing=spec.preprocessing)
        engine = build_engine(clf, spec.engine, spec.threads)
    deployed = None
    if spec.deployed_path:
        dep = load_classifier(spec.deployed_path, unsafe=spec.unsafe, classes=spec.classes)
        deployed = (dep, build_engine(dep, spec.deployed_engine, spec.threads))
    return engine, deployed


def worker_spec(clf, config, engine, deployed, plan, options: list[str]) -> WorkerSpec:
    """What the workers rebuild the scoring from (:func:`worker_engine`): paths and the
    plan; the checked flatbuffer's path on this machine's runners, its bytes for a
    cluster's workers."""
    workers = _workers(options)
    spec = WorkerSpec(model_path=clf.path, unsafe=config.model.unsafe,
                      preprocessing=clf.preprocessing, classes=clf.classes,
                      engine=engine.name,
                      deployed_path=deployed[0].path if deployed else None,
                      deployed_engine=deployed[1].name if deployed else None,
                      plan=plan, threads=max(1, (os.cpu_count() or 1) // workers)
                      if workers > 1 else None, has_logits=engine.has_logits,
                      model_sha256=clf.sha256)
    flat = _flatbuffer_of(engine)
    if flat is not None:
        path, data, spec.flatbuffer_sha256 = flat
        if _on_this_machine(options) and path.is_file():
            spec.flatbuffer_path = str(path)
        else:
            spec.flatbuffer = data
    return spec


def run_pipeline(p) -> None:
    """Run a built pipeline to the end (the Dask runner's client closed after)."""
    result = p.run()
    try:
        result.wait_until_finish()
    finally:
        # The Dask runner's client: closed now, or it keeps reconnecting to a cluster
        # that may go away before this process ends.
        client = getattr(result, "client", None)
        if client is not None:
            client.close()


def _on_this_machine(options: list[str]) -> bool:
    runner = next((o.split("=", 1)[1] for o in options if o.startswith("--runner=")), "")
    return runner in ("FnApiRunner", "DirectRunner", "BundleBasedDirectRunner")


def _write_shard(rows: list[dict], fields: dict[str, str], path: str) -> int:
    """A chunk's item rows as one Parquet shard at ``path`` (any Beam filesystem); the
    number of rows (0: a chunk of bad files only, and no shard)."""
    import tempfile

    from apache_beam.io.filesystems import FileSystems

    from audit.core.itemtable import ItemTableWriter

    if not any(len(next(iter(r.values()), [])) for r in rows):
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        writer = ItemTableWriter(Path(tmp) / "shard.parquet", fields)
        for r in rows:
            writer.write(r)
        n = writer.close()["rows"]
        with FileSystems.create(path) as fh:
            fh.write((Path(tmp) / "shard.parquet").read_bytes())
    return n


def make_transforms():
    """The DoFn and CombineFn (built lazily: apache_beam is imported only here)."""
    import apache_beam as beam

    class ScoreChunk(beam.DoFn):
        def __init__(self, shipped: Shipped, fields: dict[str, str], work: str):
            self.shipped, self.fields, self.work = shipped, fields, work

        @property
        def spec(self) -> WorkerSpec:
            return self.shipped.value

        def setup(self):
            self.source = self.spec.model_path
            self.engine, self.deployed = worker_engine(self.spec)

        def process(self, staged):
            from audit.core.itemcache import CacheDisagreement
            from audit.pipeline.cached import on_worker
            from audit.pipeline.stages import AuditAccumulator
            from audit.pipeline.stream import StreamSide, accumulate_stream, deployed_forward

            element = read_pickle(staged["file"])
            plan = self.spec.plan
            data = element["data"]
            rank = element["first_rank"]
            positions = np.arange(len(data.paths))
            deployed = deployed_forward(*self.deployed) if self.deployed is not None else None
            cache = on_worker(self.spec.cache, element.get("cache"))
            rows: list[dict] = []
            disagreement = None
            try:
                # The local runner's stream over this chunk: decode-ahead, the same stages.
                acc, side = accumulate_stream(data, positions, plan, self.engine,
                                              source=self.source, deployed=deployed,
                                              sink=rows.append, first_row=rank, cache=cache)
            except CacheDisagreement as exc:
                # Handed to the launcher, which sets the cache aside and audits again.
                acc, side, rows, disagreement = AuditAccumulator(plan), \
                    StreamSide(first_row=rank), [], exc.message
            side.positions = [element["positions"][k] for k in side.positions]
            n_ids, n_bad = len(side.ids), len(side.bad)
            # Row ids are item ranks; renumbered when the shards are merged.
            shard = f"{self.work}/items-{rank:012d}.parquet"
            n_rows = _write_shard(rows, self.fields, shard)
            # The accumulator and the side facts leave through files, and the record
            # that Dask keeps until the merge is a few hundred bytes: a worker's memory
            # does not grow with the chunks it scored (it held ~1.6 MB per chunk).
            files = {name: write_pickle(value, f"{self.work}/{name}-{rank:012d}.pkl")
                     for name, value in (("acc", acc), ("side", side),
                                         ("fresh", cache and cache.store.fresh))
                     if value is not None}
            del acc, side, rows
            release_memory()
            yield {"first_rank": rank, "n_items": len(element["positions"]),
                   "acc_file": files["acc"], "side_file": files["side"],
                   "fresh_file": files.get("fresh"), "disagreement": disagreement,
                   "cache_counts": cache.store.counts() if cache else None,
                   "n_ids": n_ids, "n_bad": n_bad,
                   "shard": shard if n_rows else None, "n_rows": n_rows}

    class ChunkCombineFn(beam.CombineFn):
        """Every chunk's record merged: one accumulator (the accumulators' own ``merge``,
        each read from its file as it arrives, so a merging worker holds one at a time),
        and the chunks' records listed. ``level`` 1 merges a group's chunks and leaves
        its accumulator in a file; level 2 merges the groups' and keeps it."""

        def __init__(self, shipped: Shipped, work: str = "", level: int = 2):
            self.shipped, self.work, self.level = shipped, work, level

        @property
        def plan(self):
            return self.shipped.value.plan

        def create_accumulator(self):
            from audit.pipeline.stages import AuditAccumulator

            return {"acc": AuditAccumulator(self.plan), "chunks": []}

        def add_input(self, merged, record):
            # A chunk's record, or a group's merged record (the second level).
            merged["acc"].merge(read_pickle(record["acc_file"]))
            if "chunks" in record:
                merged["chunks"] += record["chunks"]
            else:
                merged["chunks"].append({k: v for k, v in record.items() if k != "acc_file"})
            return merged

        def merge_accumulators(self, accumulators):
            accumulators = list(accumulators)
            first = accumulators[0]
            for other in accumulators[1:]:
                first["acc"].merge(other["acc"])
                first["chunks"] += other["chunks"]
            return first

        def extract_output(self, merged):
            if self.level == 2 or not merged["chunks"]:
                return merged
            # Named by the group's first chunk: a retried group rewrites the same file.
            first = min(c["first_rank"] for c in merged["chunks"])
            path = f"{self.work}/group-{first:012d}.pkl"
            write_pickle(merged["acc"], path)
            return {"acc_file": path, "chunks": merged["chunks"]}

    return ScoreChunk, ChunkCombineFn


def absorb(cache, chunks: list[tuple]) -> None:
    """The workers' use of the re-audit cache (``cache``: a StreamCache, or None), one
    (fresh entries or the file a chunk left them in, counts, disagreement or None) per
    chunk: a disagreement anywhere raises :class:`~audit.core.itemcache.CacheDisagreement`
    (the audit runs again without the cache); else the fresh entries are signed and
    written here, the one writer, and the counts added to the audit's."""
    if cache is None:
        return
    from audit.core.itemcache import CacheDisagreement

    for _, _, disagreement in chunks:
        if disagreement:
            raise CacheDisagreement(disagreement, "the cache was set aside; the audit runs "
                                    "again without it")
    for fresh, counts, _ in chunks:
        cache.absorb(fresh if isinstance(fresh, dict) else read_pickle(fresh) if fresh else {},
                     counts or {})


def check_chunks(chunks: list[dict], elements: list[dict], options: list[str]) -> None:
    """Fail closed unless every chunk the pipeline was given came back exactly once with
    a row per item: a lost or twice-counted chunk (a worker that died while its result
    was being merged, a runner that ran an element twice) must never reach results.json."""
    from audit.core.errors import PipelineError

    runner = next((o.split("=", 1)[1] for o in options if o.startswith("--runner=")), "?")
    want = {e["first_rank"]: len(e["positions"]) for e in elements}
    seen: dict[int, int] = {}
    for c in chunks:
        seen[c["first_rank"]] = seen.get(c["first_rank"], 0) + 1
    lost = sorted(set(want) - set(seen))
    twice = sorted(r for r, k in seen.items() if k > 1)
    # Each item is a row, or a bad file the chunk listed (skipped with --skip-bad).
    short = sorted(c["first_rank"] for c in chunks
                   if c["n_items"] != want.get(c["first_rank"])
                   or c["n_rows"] != c["n_ids"]
                   or c["n_ids"] + c["n_bad"] != c["n_items"])
    if lost or twice or short:
        what = (f"{len(lost)} chunk(s) lost (first items {lost[:3]})" if lost else
                f"{len(twice)} chunk(s) counted twice (first items {twice[:3]})" if twice else
                f"{len(short)} chunk(s) with items missing (first items {short[:3]})")
        raise PipelineError(
            f"the Beam pipeline ({runner}) returned {sum(seen.values())} of {len(want)} "
            f"chunks: {what}; nothing was written",
            "a worker was lost or a runner repeated work; run the audit again")


def stream_on_beam(prep, out_dir: Path, options: list[str]):
    """Run the evaluation stream of ``prep`` on Beam; (accumulator, side, shard paths,
    the work location to delete)."""
    import apache_beam as beam
    from apache_beam.io.filesystems import FileSystems
    from apache_beam.options.pipeline_options import PipelineOptions

    from audit.pipeline.stages import table_fields

    work = work_location(options, out_dir)
    if not FileSystems.exists(work):
        FileSystems.mkdirs(work)
    plan = prep.plan
    deployed = prep.deployed
    spec = worker_spec(prep.clf, prep.config, prep.engine, deployed, plan, options)
    from audit.pipeline.cached import StreamCache, with_cache

    cache = StreamCache.for_stream(prep.cache, prep.clf, plan, prep.engine, corrupt=True,
                                   properties=True, deployed=deployed)
    spec.cache = cache.template() if cache is not None else None
    shipped = Shipped(spec, work)  # removed with the work location
    ScoreChunk, ChunkCombineFn = make_transforms()
    fields = table_fields(plan, sorted(prep.data.meta), deployed is not None)
    elements = chunk_elements(prep.data, prep.eval_idx, plan.batch_size)
    p = beam.Pipeline(options=PipelineOptions(options))
    # Merged in two levels, about sqrt(chunks) groups of about sqrt(chunks): a runner
    # that gathers every value of a key on one worker (Beam on Dask) then holds that many
    # accumulators at once, not all of them. (CombineGlobally's own with_fanout fails on
    # Beam's Dask runner.)
    groups = math.isqrt(max(0, len(elements) - 1)) + 1
    step = chunk_step(len(prep.eval_idx), plan.batch_size * BATCHES_PER_ELEMENT,
                      plan.batch_size)
    (p | "Chunks" >> beam.Create(stage(with_cache(cache, elements), work))
     | "Reshuffle" >> beam.Reshuffle()
     | "Score" >> beam.ParDo(ScoreChunk(shipped, fields, work))
     | "Group" >> beam.Map(lambda r: ((r["first_rank"] // step) % groups, r))
     | "MergeGroups" >> beam.CombinePerKey(ChunkCombineFn(shipped, work, level=1))
     | "Merged" >> beam.Values()
     | "Merge" >> beam.CombineGlobally(ChunkCombineFn(shipped))
     | "Save" >> beam.Map(write_pickle, f"{work}/merged.pkl"))
    run_pipeline(p)
    merged = read_pickle(f"{work}/merged.pkl")
    chunks = sorted(merged["chunks"], key=lambda c: c["first_rank"])
    try:
        absorb(cache, [(c["fresh_file"], c["cache_counts"], c["disagreement"])
                       for c in chunks])
    except Exception:
        clean_up(work)  # the audit runs again (without the cache) or fails: nothing kept
        raise
    check_chunks(chunks, elements, options)
    from audit.pipeline.stream import StreamSide

    # The side facts, chunk by chunk (the launcher holds them, the workers never do).
    side = StreamSide.concatenate(own_ids(read_pickle(c["side_file"]), prep.data.paths)
                                  for c in chunks)
    return merged["acc"], side, [c["shard"] for c in chunks if c["shard"]], work


def own_ids(part, paths: list[str]):
    """A chunk's side facts with its item ids the launcher's own strings (``paths``, by
    position), once they are checked equal: the unpickled copies would otherwise be a
    second string per item for the rest of the audit (about 90 MB at a million rows)."""
    from audit.core.errors import PipelineError

    ids = [paths[p] for p in part.positions]
    if ids != part.ids:
        raise PipelineError(f"the Beam pipeline returned a chunk (first row {part.first_row}) "
                            "whose item ids are not the listed items'; nothing was written",
                            "a worker read another audit's chunk; run the audit again")
    part.ids = ids
    return part


def merge_shards(shards: list[str], writer) -> int:
    """Append the workers' Parquet shards (in chunk order) to the item table, ids
    renumbered: one shard in memory at a time, so the launching process stays flat however
    many items there are; the writer re-cuts them into its own row groups and shards."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from apache_beam.io.filesystems import FileSystems

    n = 0
    for path in shards:
        with FileSystems.open(path) as fh:
            # Within a chunk rows are in stream order; by rank, as the chunks are.
            table = pq.read_table(pa.BufferReader(fh.read())).sort_by("id")
        at = table.schema.get_field_index("id")
        # Appended as Arrow columns: a million rows' cells never become Python objects.
        writer.write(table.set_column(at, table.schema.field(at),
                                      pa.array(np.arange(n, n + table.num_rows, dtype=np.int64),
                                               table.schema.field(at).type)))
        n += table.num_rows
    return n
