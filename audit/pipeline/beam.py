"""The audit's evaluation stream on Apache Beam: the same stages, the same accumulators.

The launching process prepares exactly as the local runner does (model, item list,
leakage, engine, calibration: :func:`audit.runner.prepare`), then the pipeline

    Create(batches of item records) -> Reshuffle -> ParDo(ScoreBatch) --+--> item rows
                                                                        |    -> sharded Parquet
                                                                        +--> CombineGlobally
                                                                             (AuditCombineFn)
                                                                        +--> CombineGlobally
                                                                             (SideCombineFn)

``ScoreBatch`` loads the model once per worker in ``setup()`` (only paths and the
plan are pickled) and runs :func:`audit.pipeline.stages.score_batch` on each batch into a
fresh :class:`~audit.pipeline.stages.AuditAccumulator`; ``AuditCombineFn`` merges them with
the accumulators' own ``merge``, so the aggregates equal the local runner's. The
merged accumulator and side facts leave the pipeline through files (a Beam
function's side effects never reach the launching process), the Parquet shards
are merged into items.parquet in item order, and :func:`audit.runner.finish`
writes results.json as for a local audit.

Beam is optional (``pip install waste-audit[beam]``); nothing here is imported by a
local audit.
"""

from __future__ import annotations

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
    has_logits: bool = True


def beam_options(config: Config) -> list[str]:
    """``[run] beam_options`` as ``--key=value`` arguments, the in-process runner by default."""
    opts = [o if o.startswith("--") else f"--{o}" for o in config.run.beam_options]
    if not any(o.split("=")[0] == "--runner" for o in opts):
        opts = [*DEFAULT_OPTIONS, *opts]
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


def _flatbuffer_engine(data: bytes, has_logits: bool, threads: int | None):
    """A LiteRT engine over flatbuffer bytes, kept in the worker's cache by their sha256."""
    import hashlib

    from audit.core.files import atomic_write_bytes
    from model.engines import Engine, cache_dir, litert_forward

    path = cache_dir() / f"worker-{hashlib.sha256(data).hexdigest()[:24]}.tflite"
    if not path.is_file():
        atomic_write_bytes(path, data)
    return Engine("litert", litert_forward(path, threads), has_logits)


def _flatbuffer_of(engine) -> Path | None:
    """The checked flatbuffer of a litert engine over a Keras model (None otherwise)."""
    from model.engines import cache_dir

    name = engine.record.get("flatbuffer")
    if engine.name != "litert" or not name or not (cache_dir() / name).is_file():
        return None
    return cache_dir() / name


def _on_this_machine(options: list[str]) -> bool:
    runner = next((o.split("=", 1)[1] for o in options if o.startswith("--runner=")), "")
    return runner in ("FnApiRunner", "DirectRunner", "BundleBasedDirectRunner")


def make_transforms():
    """The DoFn and CombineFns (built lazily: apache_beam is imported only here)."""
    import apache_beam as beam

    class ScoreBatch(beam.DoFn):
        def __init__(self, spec: WorkerSpec):
            self.spec = spec

        def setup(self):
            from audit.core.tf_quiet import import_tensorflow
            from model.engines import build_engine
            from model.store import load_classifier

            import_tensorflow()
            _set_threads(self.spec.threads)
            s = self.spec
            self.source = s.model_path
            if s.flatbuffer_path and Path(s.flatbuffer_path).is_file():
                from model.engines import Engine, litert_forward

                self.engine = Engine("litert", litert_forward(Path(s.flatbuffer_path),
                                                              s.threads), s.has_logits)
            elif s.flatbuffer is not None:
                self.engine = _flatbuffer_engine(s.flatbuffer, s.has_logits, s.threads)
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
            yield beam.pvalue.TaggedOutput("acc", acc)
            yield beam.pvalue.TaggedOutput("side", side)
            for r in rows:  # row ids are item ranks; renumbered when the shards are merged
                yield beam.pvalue.TaggedOutput("rows", r)

    class AuditCombineFn(beam.CombineFn):
        """Wraps :class:`~audit.pipeline.stages.AuditAccumulator`: each input is one batch's
        accumulator (the DoFn ``add``-ed the batch), merged with ``merge``."""

        def __init__(self, plan):
            self.plan = plan

        def create_accumulator(self):
            from audit.pipeline.stages import AuditAccumulator

            return AuditAccumulator(self.plan)

        def add_input(self, accumulator, part):
            return accumulator.merge(part)

        def merge_accumulators(self, accumulators):
            accumulators = list(accumulators)
            first = accumulators[0]
            for other in accumulators[1:]:
                first.merge(other)
            return first

        def extract_output(self, accumulator):
            return accumulator

    class SideCombineFn(beam.CombineFn):
        """Per-item side facts of all chunks (:class:`~audit.runner.StreamSide` parts)."""

        def create_accumulator(self):
            return []

        def add_input(self, accumulator, part):
            accumulator.append(part)
            return accumulator

        def merge_accumulators(self, accumulators):
            return [p for acc in accumulators for p in acc]

        def extract_output(self, accumulator):
            return accumulator

    return ScoreBatch, AuditCombineFn, SideCombineFn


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


def _rows_to_records(rows: dict) -> list[dict]:
    names = list(rows)
    return [dict(zip(names, values)) for values in zip(*(rows[c] for c in names))]


def stream_on_beam(prep, out_dir: Path, options: list[str]):
    """Run the evaluation stream of ``prep`` on Beam; (accumulator, side, shard paths,
    the work location to delete)."""
    import apache_beam as beam
    from apache_beam.io.filesystems import FileSystems
    from apache_beam.options.pipeline_options import PipelineOptions

    from audit.core.itemtable import arrow_schema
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
    if flat is not None and _on_this_machine(options):
        spec.flatbuffer_path = str(flat)
    elif flat is not None:
        spec.flatbuffer = flat.read_bytes()
    ScoreBatch, AuditCombineFn, SideCombineFn = make_transforms()
    fields = table_fields(plan, sorted(prep.data.meta), deployed is not None)
    with beam.Pipeline(options=PipelineOptions(options)) as p:
        scored = (p | "Batches" >> beam.Create(_elements(prep, plan.batch_size))
                  | "Reshuffle" >> beam.Reshuffle()
                  | "Score" >> beam.ParDo(ScoreBatch(spec)).with_outputs("acc", "side",
                                                                         "rows"))
        (scored.acc | "Merge" >> beam.CombineGlobally(AuditCombineFn(plan))
         | "SaveAcc" >> beam.Map(_write_pickle, f"{work}/acc.pkl"))
        (scored.side | "Gather" >> beam.CombineGlobally(SideCombineFn())
         | "SaveSide" >> beam.Map(_write_pickle, f"{work}/side.pkl"))
        (scored.rows | "Rows" >> beam.FlatMap(_rows_to_records)
         | "Table" >> beam.io.WriteToParquet(f"{work}/items", arrow_schema(fields),
                                             file_name_suffix=".parquet"))
    acc, parts = _read_pickle(f"{work}/acc.pkl"), _read_pickle(f"{work}/side.pkl")
    matched = FileSystems.match([f"{work}/items*.parquet"])[0].metadata_list
    shards = sorted(m.path for m in matched)
    from audit.pipeline.stream import StreamSide

    return acc, StreamSide.concatenate(parts), shards, work


def clean_up(work: str) -> None:
    from apache_beam.io.filesystems import FileSystems

    if FileSystems.exists(work):
        FileSystems.delete([work])


def merge_shards(shards: list[str], writer) -> int:
    """Append the Parquet shards to the item table in item order, ids renumbered."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from apache_beam.io.filesystems import FileSystems

    def read(path: str):
        with FileSystems.open(path) as fh:
            return pq.read_table(pa.BufferReader(fh.read()))

    tables = [read(s) for s in shards]
    table = pa.concat_tables(tables) if tables else None
    if table is None or not table.num_rows:
        return 0
    table = table.sort_by("id")
    columns = table.to_pydict()
    columns["id"] = list(range(table.num_rows))
    writer.write(columns)
    return table.num_rows
