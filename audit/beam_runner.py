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
plan are pickled) and runs :func:`audit.stages.score_batch` on each batch into a
fresh :class:`~audit.stages.AuditAccumulator`; ``AuditCombineFn`` merges them with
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

import numpy as np

#: What the launching process passes when no runner is named: the in-process runner
#: (recent Beam otherwise tries to download its Prism runner first).
DEFAULT_OPTIONS = ("--runner=FnApiRunner",)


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
    plan: object  # audit.stages.Plan
    threads: int | None


def beam_options(config: dict) -> list[str]:
    """``[run] beam_options`` as ``--key=value`` arguments, the in-process runner by default."""
    opts = [o if o.startswith("--") else f"--{o}" for o in config["run"]["beam_options"]]
    if not any(o.split("=")[0] == "--runner" for o in opts):
        opts = [*DEFAULT_OPTIONS, *opts]
    return opts


def _workers(options: list[str]) -> int:
    for o in options:
        if o.startswith("--direct_num_workers="):
            return max(1, int(o.split("=", 1)[1]))
    return 1


def _elements(prep, batch_size: int) -> list[dict]:
    """Batches of item records: everything a worker needs about its items (no pixels)."""
    data = prep.data
    out = []
    for b, start in enumerate(range(0, len(prep.eval_idx), batch_size)):
        pos = prep.eval_idx[start:start + batch_size]
        out.append({"batch": b, "first_rank": start, "positions": pos.tolist(),
                    "paths": [data.paths[i] for i in pos],
                    "locations": [data.location(int(i)) for i in pos],
                    "labels": data.labels[pos].tolist(),
                    "sha256": [data.sha256[i] for i in pos],
                    "meta": {c: [v[i] for i in pos] for c, v in data.meta.items()}})
    return out


def _batch_dataset(element: dict, classes: list[str]):
    from model.data import Dataset

    n = len(element["paths"])
    return Dataset(root="", classes=classes, paths=element["paths"],
                   labels=np.array(element["labels"], np.int64), images=None,
                   fingerprint="", sha256=element["sha256"], locations=element["locations"],
                   meta=element["meta"]), np.arange(n)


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


def make_transforms():
    """The DoFn and CombineFns (built lazily: apache_beam is imported only here)."""
    import apache_beam as beam

    class ScoreBatch(beam.DoFn):
        def __init__(self, spec: WorkerSpec):
            self.spec = spec

        def setup(self):
            from audit.tf_quiet import import_tensorflow
            from model.engines import build_engine
            from model.store import load_classifier

            import_tensorflow()
            _set_threads(self.spec.threads)
            s = self.spec
            self.clf = load_classifier(s.model_path, unsafe=s.unsafe, classes=s.classes,
                                       preprocessing=s.preprocessing)
            self.engine = build_engine(self.clf, s.engine, s.threads)
            self.deployed = None
            if s.deployed_path:
                dep = load_classifier(s.deployed_path, unsafe=s.unsafe, classes=s.classes)
                self.deployed = (dep, build_engine(dep, s.deployed_engine, s.threads))
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(max_workers=1)
            self.decode_pool = ThreadPoolExecutor(max_workers=4)

        def teardown(self):
            self.pool.shutdown()
            self.decode_pool.shutdown()

        def process(self, element):
            from audit.stages import AuditAccumulator, predict_logits, records, score_batch

            plan = self.spec.plan
            data, positions = _batch_dataset(element, plan.classes)
            deployed = None
            if self.deployed is not None:
                dep, engine = self.deployed

                def deployed(pixels):
                    return predict_logits(engine.forward, engine.has_logits, pixels,
                                          dep.path)[1]
            s = score_batch(data, positions, plan, self.engine.forward,
                            self.engine.has_logits, source=self.clf.path, corrupt=True,
                            pool=self.pool, decode_pool=self.decode_pool, deployed=deployed)
            acc = AuditAccumulator(plan).add(s)
            ranks = [element["first_rank"] + int(k) for k in s.positions]
            side = {"ranks": ranks, "positions": [element["positions"][k] for k in s.positions],
                    "phash": s.phash.tolist(), "labels": s.labels.tolist(), "ids": s.ids,
                    "bad": s.bad, "source_proba": s.proba if s.deployed is not None else None,
                    "deployed_proba": s.deployed,
                    "first": (ranks[0], s.pixels[0], int(s.keys[0])) if len(ranks) else None}
            rows = records(s, plan, "eval", 0, sorted(data.meta))
            rows["id"] = ranks  # renumbered in item order when the shards are merged
            yield beam.pvalue.TaggedOutput("acc", acc)
            yield beam.pvalue.TaggedOutput("side", side)
            yield beam.pvalue.TaggedOutput("rows", rows)

    class AuditCombineFn(beam.CombineFn):
        """Wraps :class:`~audit.stages.AuditAccumulator`: each input is one batch's
        accumulator (the DoFn ``add``-ed the batch), merged with ``merge``."""

        def __init__(self, plan):
            self.plan = plan

        def create_accumulator(self):
            from audit.stages import AuditAccumulator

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
        """Per-item side facts of all batches (hashes, labels, ids), as lists."""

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
    with open(path, "wb") as fh:
        pickle.dump(value, fh)
    return path


def _rows_to_records(rows: dict) -> list[dict]:
    names = list(rows)
    return [dict(zip(names, values)) for values in zip(*(rows[c] for c in names))]


def stream_on_beam(prep, out_dir: Path, options: list[str]):
    """Run the evaluation stream of ``prep`` on Beam; (accumulator, side, shard paths)."""
    import apache_beam as beam
    from apache_beam.options.pipeline_options import PipelineOptions

    from audit.itemtable import arrow_schema
    from audit.stages import table_fields

    work = out_dir / ".beam"
    work.mkdir(parents=True, exist_ok=True)
    workers = _workers(options)
    threads = max(1, (os.cpu_count() or 1) // workers) if workers > 1 else None
    plan = prep.plan
    deployed = prep.deployed
    spec = WorkerSpec(model_path=prep.clf.path, unsafe=prep.config["model"]["unsafe"],
                      preprocessing=prep.clf.preprocessing, classes=prep.clf.classes,
                      engine=prep.engine.name,
                      deployed_path=deployed[0].path if deployed else None,
                      deployed_engine=deployed[1].name if deployed else None,
                      plan=plan, threads=threads)
    ScoreBatch, AuditCombineFn, SideCombineFn = make_transforms()
    fields = table_fields(plan, sorted(prep.data.meta), deployed is not None)
    with beam.Pipeline(options=PipelineOptions(options)) as p:
        scored = (p | "Batches" >> beam.Create(_elements(prep, plan.batch_size))
                  | "Reshuffle" >> beam.Reshuffle()
                  | "Score" >> beam.ParDo(ScoreBatch(spec)).with_outputs("acc", "side",
                                                                         "rows"))
        (scored.acc | "Merge" >> beam.CombineGlobally(AuditCombineFn(plan))
         | "SaveAcc" >> beam.Map(_write_pickle, str(work / "acc.pkl")))
        (scored.side | "Gather" >> beam.CombineGlobally(SideCombineFn())
         | "SaveSide" >> beam.Map(_write_pickle, str(work / "side.pkl")))
        (scored.rows | "Rows" >> beam.FlatMap(_rows_to_records)
         | "Table" >> beam.io.WriteToParquet(str(work / "items"), arrow_schema(fields),
                                             file_name_suffix=".parquet"))
    with open(work / "acc.pkl", "rb") as fh:
        acc = pickle.load(fh)
    with open(work / "side.pkl", "rb") as fh:
        parts = pickle.load(fh)
    return acc, _side_of(parts), sorted(str(p) for p in work.glob("items*.parquet"))


def _side_of(parts: list[dict]):
    """The local runner's StreamSide from the batches' side facts, in item order."""
    from audit.runner import StreamSide

    parts = sorted(parts, key=lambda p: p["ranks"][0] if p["ranks"] else 1 << 62)
    side = StreamSide()
    for p in parts:
        side.positions += p["positions"]
        side.phash += p["phash"]
        side.labels += p["labels"]
        side.ids += p["ids"]
        side.bad += p["bad"]
        if p["deployed_proba"] is not None:
            side.source_proba.append(p["source_proba"])
            side.deployed_proba.append(p["deployed_proba"])
        if side.first is None and p["first"] is not None:
            _, side.first, side.first_key = p["first"]
    side.row_of = {i: k for k, i in enumerate(side.ids)}
    return side


def merge_shards(shards: list[str], writer) -> int:
    """Append the Parquet shards to the item table in item order, ids renumbered."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tables = [pq.read_table(s) for s in shards]
    table = pa.concat_tables(tables) if tables else None
    if table is None or not table.num_rows:
        return 0
    table = table.sort_by("id")
    columns = table.to_pydict()
    columns["id"] = list(range(table.num_rows))
    writer.write(columns)
    return table.num_rows
