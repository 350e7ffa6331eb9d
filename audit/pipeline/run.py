"""``run_audit``: prepare -> calibrate -> stream (local or Beam) -> item table -> assemble."""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from audit.core.heap import StageUse
from audit.core.progress import bar, say
from audit.pipeline.assemble import finish
from audit.pipeline.calibrate import Calibrated, calibrate
from audit.pipeline.items import Listed
from audit.pipeline.prepare import prepare
from audit.pipeline.stream import accumulate, calibration_rows, reference_rows, stream_ood

if TYPE_CHECKING:
    from audit.config import Config


def run_audit(config: Config, out_dir: str | Path, *, quiet: bool = False,
              listed: Listed | None = None) -> dict:
    """Run every check; write items.parquet and thumbnails into ``out_dir``; return the
    results dict (not yet written).

    Parameters
    ----------
    config : dict
        From :func:`audit.config.load_config` and ``apply_overrides``.
    out_dir : path
        Where items.parquet, thumbnails (``assets/``) and a model trained from
        ``[model].recipe`` are written.
    quiet : bool
        No progress bars or messages.
    """
    from audit.config import validate_config

    config = validate_config(config)  # a Config, or nested dicts (the Python API)
    from audit.core.itemcache import CacheDisagreement

    try:
        return _run_audit(config, Path(out_dir), quiet=quiet, listed=listed)
    except CacheDisagreement as exc:
        # Whatever was built from the cache is dropped: the cache is set aside and the
        # whole audit runs again from the files, so no cached number survives.
        from audit.core.itemcache import ItemCache

        store = ItemCache(config.run.cache)
        store.set_aside(exc.message)
        say(f"warning: {exc.message}; {exc.hint}", quiet)
        for stale in ("items.parquet", "items", "assets"):
            target = Path(out_dir) / stale
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
        # Listed again without it too: the file hashes it answered are not trusted either.
        results = _run_audit(config.replace(run__cache=None), Path(out_dir), quiet=quiet,
                             listed=None)
        results["warnings"].append(f"re-audit cache distrusted: {exc.message}; "
                                   f"{store.stats.notes[-1]}")
        return results


def _run_audit(config: Config, out_dir: Path, *, quiet: bool, listed: Listed | None) -> dict:
    from audit.core.itemtable import TABLE_FILE, ItemTableWriter
    from audit.core.progress import working
    from audit.core.provenance import utc_now
    from audit.core.tf_quiet import import_tensorflow
    from audit.pipeline.stages import table_fields

    started, t0 = utc_now(), time.perf_counter()
    with working("starting TensorFlow", quiet):
        import_tensorflow()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    severities = config.robustness.severities
    use = StageUse()  # each stage's peak and CPU; what it freed handed back after it
    prep = prepare(config, out_dir, quiet=quiet, listed=listed)
    use.done("prepare")
    prep = calibrate(prep, quiet=quiet)
    use.done("calibrate")
    n_eval = len(prep.eval_idx)
    n_ood = len(prep.ood_data.paths) if prep.ood_data else 0
    # The plan's corruptions: none in a label-free audit (its bar must reach 100 %).
    total = n_eval * (1 + len(prep.plan.corruptions) * len(severities)) + n_ood
    fields = table_fields(prep.plan, sorted(prep.data.meta), prep.deployed is not None)
    writer = ItemTableWriter(out_dir / TABLE_FILE, fields, config.run.table_shard_rows)
    t1 = time.perf_counter()
    runner = config.run.runner
    stream_timings: dict[str, float] = {}  # the runner's own, handed on (prep is read-only)
    with bar(total, "forward passes", quiet or runner == "beam") as advance:
        if runner == "beam":
            acc, side = beam_stream(prep, out_dir, writer, quiet, stream_timings)
        else:
            acc, side = accumulate(prep, prep.eval_idx, sink=writer.write, advance=advance)
        check_counts(prep, side, runner)
        row = len(side.ids)
        writer.write(calibration_rows(prep, row))
        row += len(prep.cal_set.paths)
        if prep.ood_data is not None:
            row = stream_ood(prep, acc, writer, row, advance)
        if prep.reference is not None:
            writer.write(reference_rows(prep, row, fields))
    stream_timings["forward_s"] = time.perf_counter() - t1
    table = writer.close()
    use.done("stream")
    with working("checks after the stream (leakage, drift, thumbnails, Grad-CAM)", quiet):
        results = finish(prep, acc, side, out_dir, table, started=started, t0=t0,
                         n_forward=total + len(prep.cal_set.paths),
                         stream_timings=stream_timings)
    use.done("finish")
    results["timings"].update(use.record())
    return results


def check_counts(prep: Calibrated, side, runner: str) -> None:
    """Every listed evaluation item came out of the stream exactly once, scored or as a
    bad file (on every runner): a mismatch fails the audit before anything is written."""
    from audit.core.errors import PipelineError

    listed = len(prep.eval_idx)
    positions = np.asarray(side.positions, np.int64)
    scored, bad, distinct = len(positions), len(side.bad), len(np.unique(positions))
    if scored + bad != listed or distinct != scored or len(side.ids) != scored:
        raise PipelineError(f"the {runner} stream returned {scored} scored and {bad} bad "
                            f"items for {listed} listed ({scored - distinct} "
                            "twice); nothing was written",
                            "run the audit again; report it if it repeats")


def beam_stream(prep: Calibrated, out_dir: Path, writer, quiet: bool,
                timings: dict[str, float]):
    """The evaluation stream on Apache Beam (``[run] runner = "beam"``); its time in
    ``timings["beam_s"]``."""
    from audit.pipeline.beam import beam_options, merge_shards, stream_on_beam
    from audit.pipeline.beam_files import clean_up

    options = beam_options(prep.config)
    say(f"streaming {len(prep.eval_idx)} items on Apache Beam ({' '.join(options)})", quiet)
    t = time.perf_counter()
    acc, side, shards, work = stream_on_beam(prep, out_dir, options)
    merge_shards(shards, writer)
    clean_up(work)
    timings["beam_s"] = time.perf_counter() - t
    return acc, side

