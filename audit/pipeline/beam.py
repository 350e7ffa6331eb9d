"""The audit's evaluation stream on Apache Beam: the same stages, the same accumulators.

The launching process prepares and calibrates exactly as the local runner does (model,
item list, leakage: :func:`audit.pipeline.prepare.prepare`; engine, calibration:
:func:`audit.pipeline.calibrate.calibrate`), then the pipeline

    Create(chunks of item records) -> Reshuffle -> ParDo(ScoreChunk)
        -> CombinePerKey(ChunkCombineFn) over sqrt(chunks) groups
        -> CombineGlobally(ChunkCombineFn) -> one file for the launching process

``ScoreChunk`` loads the model once per worker in ``setup()`` (only paths and the
plan are pickled), streams its chunk through :func:`audit.pipeline.stages.score_batch`
into a fresh :class:`~audit.pipeline.stages.AuditAccumulator`, writes the chunk's item
rows as one Parquet shard named by the chunk's first item (a retried chunk rewrites the
same shard), and yields one record: the accumulator, the side facts, the shard and its
row count. ``ChunkCombineFn`` merges the accumulators with their own ``merge``, so the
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
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from audit.config import Config

#: What the launching process passes when no runner is named: the in-process runner
#: (recent Beam otherwise tries to download its Prism runner first).
DEFAULT_OPTIONS = ("--runner=FnApiRunner",)
#: Batches per pipeline element: a worker streams them with the local decode-ahead.
BATCHES_PER_ELEMENT = 8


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


def _elements(prep, batch_size: int) -> list[dict]:
    """Chunks of items, each its own pixel-less Dataset (no pixels, no file lists)."""
    import dataclasses

    step = batch_size * BATCHES_PER_ELEMENT
    return [{"first_rank": start, "positions": pos.tolist(),
             "data": dataclasses.replace(prep.data.subset(pos), bad=[], ignored=[], links=[])}
            for start in range(0, len(prep.eval_idx), step)
            for pos in [prep.eval_idx[start:start + step]]]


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
        def __init__(self, spec: WorkerSpec, fields: dict[str, str], work: str):
            self.spec, self.fields, self.work = spec, fields, work

        def setup(self):
            from audit.core.tf_quiet import import_tensorflow
            from model.engines import build_engine
            from model.store import load_classifier

            import_tensorflow()
            _set_threads(self.spec.threads)
            s = self.spec
            self.source = s.model_path
            if s.flatbuffer_path or s.flatbuffer is not None:
                from model.engines import Engine, litert_forward

                flat = s.flatbuffer if s.flatbuffer is not None else _read(s.flatbuffer_path)
                self.engine = Engine("litert", litert_forward(flat, s.threads,
                                                              sha256=s.flatbuffer_sha256),
                                     s.has_logits)
            else:
                clf = load_classifier(s.model_path, unsafe=s.unsafe, classes=s.classes,
                                      preprocessing=s.preprocessing)
                self.engine = build_engine(clf, s.engine, s.threads)
            self.deployed = None
            if s.deployed_path:
                dep = load_classifier(s.deployed_path, unsafe=s.unsafe, classes=s.classes)
                self.deployed = (dep, build_engine(dep, s.deployed_engine, s.threads))

        def process(self, element):
            from audit.pipeline.stream import accumulate_stream, deployed_forward

            plan = self.spec.plan
            data = element["data"]
            positions = np.arange(len(data.paths))
            deployed = deployed_forward(*self.deployed) if self.deployed is not None else None
            rows: list[dict] = []
            # The local runner's stream over this chunk: decode-ahead, the same stages.
            acc, side = accumulate_stream(data, positions, plan, self.engine,
                                          source=self.source, deployed=deployed,
                                          sink=rows.append, first_row=element["first_rank"])
            side.positions = [element["positions"][k] for k in side.positions]
            side.row_of = {}
            # Row ids are item ranks; renumbered when the shards are merged.
            shard = f"{self.work}/items-{element['first_rank']:012d}.parquet"
            n_rows = _write_shard(rows, self.fields, shard)
            yield {"first_rank": element["first_rank"], "n_items": len(element["positions"]),
                   "acc": acc, "side": side, "shard": shard if n_rows else None,
                   "n_rows": n_rows}

    class ChunkCombineFn(beam.CombineFn):
        """Every chunk's record merged: one accumulator (the accumulators' own ``merge``),
        and the chunks' side facts, shards and counts listed."""

        def __init__(self, plan):
            self.plan = plan

        def create_accumulator(self):
            from audit.pipeline.stages import AuditAccumulator

            return {"acc": AuditAccumulator(self.plan), "chunks": []}

        def add_input(self, merged, chunk):
            # A chunk's record, or a group's merged record (the second level).
            merged["acc"].merge(chunk["acc"])
            if "chunks" in chunk:
                merged["chunks"] += chunk["chunks"]
            else:
                merged["chunks"].append({k: v for k, v in chunk.items() if k != "acc"})
            return merged

        def merge_accumulators(self, accumulators):
            accumulators = list(accumulators)
            first = accumulators[0]
            for other in accumulators[1:]:
                first["acc"].merge(other["acc"])
                first["chunks"] += other["chunks"]
            return first

        def extract_output(self, merged):
            return merged

    return ScoreChunk, ChunkCombineFn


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
                   or c["n_rows"] != len(c["side"].ids)
                   or len(c["side"].ids) + len(c["side"].bad) != c["n_items"])
    if lost or twice or short:
        what = (f"{len(lost)} chunk(s) lost (first items {lost[:3]})" if lost else
                f"{len(twice)} chunk(s) counted twice (first items {twice[:3]})" if twice else
                f"{len(short)} chunk(s) with items missing (first items {short[:3]})")
        raise PipelineError(
            f"the Beam pipeline ({runner}) returned {sum(seen.values())} of {len(want)} "
            f"chunks: {what}; nothing was written",
            "a worker was lost or a runner repeated work; run the audit again")


def _write_pickle(value, path: str) -> str:
    # Beam's FileSystems: a local path in process, gs://, s3://, hdfs:// on a cluster.
    from apache_beam.io.filesystems import FileSystems

    with FileSystems.create(path) as fh:
        fh.write(pickle.dumps(value))
    return path


def _read_pickle(path: str):
    from apache_beam.io.filesystems import FileSystems

    with FileSystems.open(path) as fh:
        return pickle.loads(fh.read())


def work_location(options: list[str], out_dir: Path) -> str:
    """Where the pipeline leaves its outputs for the launching process: under
    ``temp_location`` when given (a bucket every worker can write), else beside the
    audit (in-process and local worker processes)."""
    import uuid

    for o in options:
        if o.startswith("--temp_location="):
            return f"{o.split('=', 1)[1].rstrip('/')}/waste-audit-{uuid.uuid4().hex[:12]}"
    return str(out_dir / ".beam")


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
    workers = _workers(options)
    threads = max(1, (os.cpu_count() or 1) // workers) if workers > 1 else None
    plan = prep.plan
    deployed = prep.deployed
    spec = WorkerSpec(model_path=prep.clf.path, unsafe=prep.config.model.unsafe,
                      preprocessing=prep.clf.preprocessing, classes=prep.clf.classes,
                      engine=prep.engine.name,
                      deployed_path=deployed[0].path if deployed else None,
                      deployed_engine=deployed[1].name if deployed else None,
                      plan=plan, threads=threads, has_logits=prep.engine.has_logits)
    flat = _flatbuffer_of(prep.engine)
    if flat is not None:
        path, data, spec.flatbuffer_sha256 = flat
        if _on_this_machine(options) and path.is_file():
            spec.flatbuffer_path = str(path)
        else:
            spec.flatbuffer = data
    ScoreChunk, ChunkCombineFn = make_transforms()
    fields = table_fields(plan, sorted(prep.data.meta), deployed is not None)
    elements = _elements(prep, plan.batch_size)
    p = beam.Pipeline(options=PipelineOptions(options))
    # Merged in two levels, about sqrt(chunks) groups of about sqrt(chunks): a runner
    # that gathers every value of a key on one worker (Beam on Dask) then holds that many
    # accumulators at once, not all of them. (CombineGlobally's own with_fanout fails on
    # Beam's Dask runner.)
    groups = math.isqrt(max(0, len(elements) - 1)) + 1
    step = plan.batch_size * BATCHES_PER_ELEMENT
    (p | "Chunks" >> beam.Create(elements)
     | "Reshuffle" >> beam.Reshuffle()
     | "Score" >> beam.ParDo(ScoreChunk(spec, fields, work))
     | "Group" >> beam.Map(lambda r: ((r["first_rank"] // step) % groups, r))
     | "MergeGroups" >> beam.CombinePerKey(ChunkCombineFn(plan))
     | "Merged" >> beam.Values()
     | "Merge" >> beam.CombineGlobally(ChunkCombineFn(plan))
     | "Save" >> beam.Map(_write_pickle, f"{work}/merged.pkl"))
    result = p.run()
    try:
        result.wait_until_finish()
    finally:
        # The Dask runner's client: closed now, or it keeps reconnecting to a cluster
        # that may go away before this process ends.
        client = getattr(result, "client", None)
        if client is not None:
            client.close()
    merged = _read_pickle(f"{work}/merged.pkl")
    chunks = sorted(merged["chunks"], key=lambda c: c["first_rank"])
    check_chunks(chunks, elements, options)
    from audit.pipeline.stream import StreamSide

    return (merged["acc"], StreamSide.concatenate([c["side"] for c in chunks]),
            [c["shard"] for c in chunks if c["shard"]], work)


def clean_up(work: str) -> None:
    from apache_beam.io.filesystems import FileSystems

    if FileSystems.exists(work):
        FileSystems.delete([work])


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
        columns = table.to_pydict()
        columns["id"] = list(range(n, n + table.num_rows))
        writer.write(columns)
        n += table.num_rows
    return n
