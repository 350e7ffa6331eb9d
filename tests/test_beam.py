"""The evaluation stream on Apache Beam gives the local runner's results, to the byte."""

from __future__ import annotations

import contextlib
import json
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from audit.cli import main
from audit.core.errors import ConfigError
from tests.conftest import make_folder

pytest.importorskip("apache_beam")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def dask_cluster(folder: Path, n_workers: int = 2):
    """A Dask scheduler and ``n_workers`` single-threaded workers on 127.0.0.1, each its
    own process started as `dask scheduler` / `dask worker` start them on a cluster:
    (the scheduler's HOST:PORT, the worker processes). Stopped however the test ends."""
    pytest.importorskip("distributed")
    from distributed import Client

    port = _free_port()
    address = f"127.0.0.1:{port}"

    def start(kind: str, log: str, *args: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", f"distributed.cli.dask_{kind}", *args,
                                 "--no-dashboard"], stdout=subprocess.DEVNULL,
                                stderr=(folder / log).open("w"), cwd=folder)

    procs = [start("scheduler", "scheduler.log", "--host", "127.0.0.1", "--port", str(port))]
    try:
        workers = [start("worker", f"w{k}.log", f"tcp://{address}", "--nworkers", "1",
                         "--nthreads", "1", "--name", f"w{k}") for k in range(n_workers)]
        procs += workers
        with Client(address, timeout=60) as client:
            client.wait_for_workers(n_workers, timeout=90)
        yield address, workers
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.fixture(scope="module", autouse=True)
def small_chunks():
    """Chunks of 8 batches and listing chunks of 16 files (1 024 items and 2 048 files by
    default), so this module's 30-item audits are several chunks on every pass and the
    two-level merge has groups to merge. The launcher cuts the chunks: workers need no
    patch."""
    from audit.pipeline import beam, beam_passes

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(beam, "BATCHES_PER_ELEMENT", 8)
        mp.setattr(beam_passes, "FILES_PER_CHUNK", 16)
        yield


@pytest.fixture(scope="module")
def manifest_and_config(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("beam")
    data = make_folder(tmp / "data", per_class=10, seed=8)
    rows = sorted(p.relative_to(data).as_posix() for p in data.glob("*/*"))
    manifest = data / "items.csv"
    manifest.write_text("path,label,site\n" + "".join(
        f"{r},{r.split('/')[0]},{('north', 'south')[k % 2]}\n" for k, r in enumerate(rows)))
    cfg = tmp / "c.toml"
    # Two items per batch: a chunk is 16 items (small_chunks), so the 30 items are two
    # chunks. Item tables of more than 8 rows are sharded: every runner writes the same
    # shards.
    settings = ('batch_size = 2\n[robustness]\ncorruptions = ["gaussian_noise", '
                '"occlusion"]\nseverities = [1, 4]\n[fairness]\ngroups = ["site"]\n'
                'min_group_items = 5\nmin_cell_items = 2\n')
    cfg.write_text(settings + "[run]\ntable_shard_rows = 8\n")
    (tmp / "one-file.toml").write_text(settings)
    return tmp, manifest, cfg


def _audit(tmp, manifest, cfg, model, name, *extra):
    assert main(["run", "--config", str(cfg), "--model", str(model),
                 "--manifest", str(manifest), "--out", str(tmp / name), "--quiet",
                 "--no-sim", "--no-report", *extra]) == 0
    return json.loads((tmp / name / "results.json").read_text())


@pytest.fixture(scope="module")
def runs(manifest_and_config, tiny_model_file):
    tmp, manifest, cfg = manifest_and_config
    out = {}
    for name, extra in (("local", []), ("beam", ["--runner", "beam"]),
                        ("beam2", ["--runner", "beam", "--beam-option", "direct_num_workers=2",
                                   "--beam-option", "direct_running_mode=multi_processing"])):
        out[name] = _audit(tmp, manifest, cfg, tiny_model_file, name, *extra)
    with dask_cluster(tmp) as (address, _):
        out["dask"] = _audit(tmp, manifest, cfg, tiny_model_file, "dask", "--runner", "beam",
                             "--beam-option", "runner=dask", "--beam-option",
                             f"dask_client_address={address}")
    return out


@pytest.fixture(scope="module")
def one_file(manifest_and_config, tiny_model_file):
    """The local audit with its item table as one file (no table_shard_rows)."""
    tmp, manifest, _ = manifest_and_config
    return _audit(tmp, manifest, tmp / "one-file.toml", tiny_model_file, "one-file")


@pytest.mark.parametrize("name", ["beam", "beam2", "dask"])
def test_beam_gives_the_local_aggregates_and_item_table(runs, name):
    local, beam = runs["local"], runs[name]
    assert json.dumps(beam["checks"], sort_keys=True) == json.dumps(local["checks"],
                                                                     sort_keys=True)
    assert beam["items_table"] == local["items_table"]  # the same rows, the same bytes
    assert beam["assets"] == local["assets"]
    assert beam["config"]["run"]["runner"] == "beam"
    assert beam["checks"]["groups"]["site"]["north"]["accuracy"] is not None


def test_chunks_grow_past_max_chunks_with_the_same_results(runs, manifest_and_config,
                                                           tiny_model_file, monkeypatch):
    """A pass of more than MAX_CHUNKS smallest chunks gets larger chunks, not more of
    them (a 10 M-row audit's tasks stay a few hundred), a small pass at least MIN_CHUNKS
    (of whole batches: every worker gets some); the results do not change."""
    from audit.pipeline import beam

    assert beam.chunk_step(10 ** 5, 1024, 32) == 1024
    assert beam.chunk_step(10 ** 7, 1024, 32) == 19532
    assert beam.chunk_step(700, 1024, 32) == 96 and beam.chunk_step(100, 16) == 13
    assert beam.chunk_step(5, 1024, 32) == 32  # one batch is the least
    monkeypatch.setattr(beam, "MAX_CHUNKS", 1)  # every pass one chunk
    assert beam.chunk_step(100, 16) == 100 and beam.chunk_step(0, 16) == 16
    tmp, manifest, cfg = manifest_and_config
    one = _audit(tmp, manifest, cfg, tiny_model_file, "one-chunk", "--runner", "beam")
    local = runs["local"]
    assert json.dumps(one["checks"], sort_keys=True) == json.dumps(local["checks"],
                                                                    sort_keys=True)
    assert one["items_table"] == local["items_table"]
    assert one["timings"]["runner_passes"] == runs["beam"]["timings"]["runner_passes"]


def test_bad_beam_option_is_a_config_error():
    from audit.config import Config, apply_overrides

    with pytest.raises(ConfigError, match="KEY=VALUE"):
        apply_overrides(Config(), runner="beam", beam_option=["not an option"])


def test_a_lost_or_repeated_chunk_fails_closed():
    from audit.core.errors import PipelineError
    from audit.pipeline.beam import check_chunks

    elements = [{"first_rank": 0, "positions": [0, 1]}, {"first_rank": 2, "positions": [2]}]

    def chunk(rank, n, rows=None):
        return {"first_rank": rank, "n_items": n, "n_rows": n if rows is None else rows,
                "n_ids": n if rows is None else rows, "n_bad": 0}

    check_chunks([chunk(0, 2), chunk(2, 1)], elements, ["--runner=X"])
    for chunks, what in (([chunk(0, 2)], r"1 chunk\(s\) lost"),
                         ([chunk(0, 2), chunk(2, 1), chunk(2, 1)], "counted twice"),
                         ([chunk(0, 2, rows=1), chunk(2, 1)], "items missing")):
        with pytest.raises(PipelineError, match=what):
            check_chunks(chunks, elements, ["--runner=X"])


def test_a_worker_killed_mid_audit_never_leaves_wrong_counts(manifest_and_config,
                                                             tiny_model_file, runs):
    """Kill one of two Dask workers once the first chunk's shard is written: the audit
    either completes with the local aggregates (Dask ran the lost work again) or fails
    with a one-line error; never a results.json with items missing or counted twice."""
    import time

    tmp, manifest, cfg = manifest_and_config
    out = tmp / "killed"
    with dask_cluster(tmp) as (address, workers):
        audit = subprocess.Popen(
            [sys.executable, "-m", "audit", "run", "--config", str(cfg), "--model",
             str(tiny_model_file), "--manifest", str(manifest), "--out", str(out), "--quiet",
             "--no-sim", "--no-report", "--runner", "beam", "--beam-option", "runner=dask",
             "--beam-option", f"dask_client_address={address}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline, killed = time.monotonic() + 240, False
        while audit.poll() is None and time.monotonic() < deadline:
            if any(tmp.glob(".killed*/.beam/items-*.parquet")):
                workers[0].kill()
                killed = True
                break
            time.sleep(0.1)
        _, err = audit.communicate(timeout=300)
    print(f"worker killed mid-audit: {killed}; audit exit {audit.returncode}")
    if audit.returncode == 0:
        res = json.loads((out / "results.json").read_text())
        assert json.dumps(res["checks"], sort_keys=True) == json.dumps(
            runs["local"]["checks"], sort_keys=True)
        assert res["items_table"] == runs["local"]["items_table"]
    else:
        assert audit.returncode == 2 and "Traceback" not in err, err[-2000:]
        assert not (out / "results.json").exists()


def test_a_sharded_table_is_the_one_file_table_cut_in_row_order(manifest_and_config, runs,
                                                               one_file):
    from audit.core.itemtable import load_table

    tmp = manifest_and_config[0]
    table, single = runs["local"]["items_table"], one_file["items_table"]
    assert single["format"] == "parquet" and table["format"] == "parquet-dataset"
    assert table["rows"] == single["rows"] > 16 and table["columns"] == single["columns"]
    rows = [s["rows"] for s in table["shards"]]
    assert rows[:-1] == [8] * (len(rows) - 1) and sum(rows) == table["rows"]
    assert sorted(p.name for p in (tmp / "local" / "items").iterdir()) == \
        [f"part-{k:05d}.parquet" for k in range(len(rows))]
    assert not (tmp / "local" / "items.parquet").exists()
    a, b = load_table(runs["local"], tmp / "local"), load_table(one_file, tmp / "one-file")
    assert a.equals(b)
    assert load_table(runs["local"], tmp / "local", columns=["pred"]).columns.tolist() == \
        ["id", "item_id", "split", "true", "pred"]
    assert json.dumps(runs["local"]["checks"], sort_keys=True) == json.dumps(
        one_file["checks"], sort_keys=True)
    # The audit's marker lists the shards: a later audit may replace the folder.
    from audit.core.outdir import check_replaceable

    check_replaceable(tmp / "local")


def test_report_compare_reference_and_archive_read_the_shards(manifest_and_config, runs,
                                                             tiny_model_file, tmp_path):
    from audit.core.itemtable import load_table
    from reports.archive import Archive

    tmp, manifest, cfg = manifest_and_config
    local = tmp / "local"
    assert main(["report", str(local / "results.json"), "--out", str(tmp_path / "r.html")]) \
        == 0
    html = (tmp_path / "r.html").read_text()
    assert "item table unavailable" not in html
    assert main(["compare", str(local / "results.json"), str(tmp / "dask" / "results.json"),
                 "--html", str(tmp_path / "c.html")]) == 0
    # A sharded earlier audit as the drift reference.
    ref = _audit(tmp, manifest, cfg, tiny_model_file, "with-reference", "--reference",
                 str(local / "results.json"))
    drift = ref["checks"]["drift"]
    assert drift["reference_kind"] == "audit" and drift["n_reference"] == 21, drift
    folder = Archive(tmp_path / "arch").add(local, runs["local"])
    assert load_table(runs["local"], folder).equals(load_table(runs["local"], local))
    assert main(["archive", "verify", str(tmp_path / "arch")]) == 0


@pytest.mark.parametrize("edit, message", [
    ("byte", "sha256"), ("delete", "missing"), ("outside", "not a part-NNNNN.parquet"),
    ("drop", "shard list")])
def test_an_altered_shard_is_named_never_read(runs, manifest_and_config, tmp_path, edit,
                                              message):
    from audit.core.errors import ResultsError
    from audit.core.itemtable import load_table

    folder = tmp_path / "a"
    shutil.copytree(manifest_and_config[0] / "local", folder)
    results = json.loads(json.dumps(runs["local"]))
    shards = results["items_table"]["shards"]
    if edit == "byte":
        path = folder / shards[1]["file"]
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 1
        path.write_bytes(bytes(data))
    elif edit == "delete":
        (folder / shards[-1]["file"]).unlink()
    elif edit == "outside":
        shards[0]["file"] = "items/../../part-00000.parquet"
    else:
        shards.pop()
    with pytest.raises(ResultsError, match=message):
        load_table(results, folder)


@pytest.mark.parametrize("name", ["beam", "dask"])
def test_the_listing_and_the_calibration_split_ran_on_the_workers(runs, name):
    """The launcher read no image for the listing or the leakage search and scored no
    calibration item beyond the engine's check: the workers' passes did, and the results
    are the local ones (test_beam_gives_the_local_aggregates_and_item_table)."""
    passes = runs[name]["timings"]["runner_passes"]
    data = runs[name]["data"]["eval"]
    assert passes["listing_files"] == data["accounting"]["listed"] == 30
    assert passes["perceptual_hashes"] is True  # the tiny model records its training files
    assert passes["calibration_items"] == data["n_calibration"] > 0
    assert "runner_passes" not in runs["local"]["timings"]


def test_the_listing_pass_answers_as_the_local_listing(tmp_path):
    """Every file's sha256 and perceptual hash from the workers equal the local listing's;
    a file that fails there is named as the local listing names it; with a re-audit cache,
    the answers are kept in it and a second listing reads no file on the workers."""
    from audit.config import Config, apply_overrides
    from audit.core.itemcache import ItemCache
    from audit.pipeline.beam import beam_options
    from audit.pipeline.beam_passes import RunnerHashes
    from model.items import perceptual_hashes, scan_items

    data = make_folder(tmp_path / "d", per_class=3, seed=4)
    (data / "glass" / "broken.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    options = beam_options(apply_overrides(Config(), runner="beam"))
    local = scan_items(data, skip_bad=True)
    cache = ItemCache(tmp_path / "cache")
    hashes = RunnerHashes(options, str(tmp_path / "work"), cache, with_phash=True)
    remote = scan_items(data, skip_bad=True, hash_cache=hashes)
    assert remote.paths == local.paths and remote.sha256 == local.sha256
    assert [(b.path, b.reason) for b in remote.bad] == [(b.path, b.reason) for b in local.bad]
    assert len(remote.bad) == 1 and hashes.n_files == len(local.paths) + 1
    assert perceptual_hashes(remote, cache=hashes).tolist() == \
        perceptual_hashes(local).tolist()
    hashes.release()  # once the items are chosen: asked again, the cache answers
    assert not hashes.phash_of
    assert perceptual_hashes(remote, cache=hashes).tolist() == \
        perceptual_hashes(local).tolist()
    assert not (tmp_path / "work").exists() or not any((tmp_path / "work").iterdir())
    again = RunnerHashes(options, str(tmp_path / "work"), ItemCache(tmp_path / "cache"),
                         with_phash=True)
    assert scan_items(data, skip_bad=True, hash_cache=again).sha256 == local.sha256
    assert again.n_files == 1  # only the broken file, which is never remembered
    assert perceptual_hashes(remote, cache=again).tolist() == perceptual_hashes(local).tolist()


def test_the_workers_use_the_re_audit_cache_through_the_launcher(manifest_and_config,
                                                                 tiny_model_file, runs):
    """Issue 46: on Beam the launcher reads each chunk's cache entries and writes what the
    workers scored (the one reader and writer; no worker opens the database): the counts
    are a local cached audit's, a re-audit scores nothing afresh, every result is the
    local one, and entries that lie (rewritten with the key) are caught on a worker, the
    cache set aside and the audit run again without it."""
    from tests.test_cache import _rewrite_entries

    tmp, manifest, cfg = manifest_and_config
    local, cache_l, cache_b = runs["local"], tmp / "cache-local", tmp / "cache-beam"
    first_local = _audit(tmp, manifest, cfg, tiny_model_file, "c-local", "--cache",
                         str(cache_l))
    first = _audit(tmp, manifest, cfg, tiny_model_file, "c-beam", "--runner", "beam",
                   "--cache", str(cache_b))
    again = _audit(tmp, manifest, cfg, tiny_model_file, "c-beam-2", "--runner", "beam",
                   "--cache", str(cache_b))
    n = first["data"]["eval"]["accounting"]["listed"]
    assert first["timings"]["cache"] == first_local["timings"]["cache"]
    assert first["timings"]["cache"]["written"] == n
    counts = again["timings"]["cache"]
    assert counts["hits"] == n and counts["misses"] == counts["written"] == 0
    assert counts["hash_hits"] == n and counts["verified"] >= 1
    assert again["timings"]["runner_passes"]["listing_files"] == 0  # no file read again
    for run in (first, again):
        assert json.dumps(run["checks"], sort_keys=True) == json.dumps(local["checks"],
                                                                       sort_keys=True)
        assert run["items_table"] == local["items_table"]

    def always_glass(e):
        raw = np.full_like(e.raw, -20.0)
        raw[0] = 20.0
        return type(e)(raw=raw, phash=e.phash, features=e.features, corrupted=e.corrupted,
                       properties=e.properties, deployed=e.deployed)

    assert _rewrite_entries(cache_b, always_glass) == n
    lied = _audit(tmp, manifest, cfg, tiny_model_file, "c-beam-3", "--runner", "beam",
                  "--cache", str(cache_b))
    assert any("re-audit cache distrusted" in w for w in lied["warnings"])
    assert json.dumps(lied["checks"], sort_keys=True) == json.dumps(local["checks"],
                                                                    sort_keys=True)
    assert lied["items_table"] == local["items_table"]


def test_a_worker_builds_its_engine_once_for_every_chunk(tiny_model_file):
    """Beam's Dask runner calls a DoFn's setup() for every partition (every chunk): the
    engine is the process's, built once per model and settings, not once per chunk."""
    from audit.config import Config, apply_overrides
    from audit.pipeline import beam
    from audit.pipeline.stages import Plan
    from model.engines import build_engine
    from model.store import load_classifier

    clf = load_classifier(tiny_model_file)
    config = apply_overrides(Config(), runner="beam")
    engine = build_engine(clf, "keras")
    plan = Plan(classes=clf.classes, image_size=clf.image_size, corruptions=[],
                severities=[], seed=0, batch_size=2, n_resamples=0, calibration={})
    spec = beam.worker_spec(clf, config, engine, None, plan, beam.beam_options(config))
    first = beam.worker_engine(spec)
    assert beam.worker_engine(spec) is first  # a second chunk's setup()
    other = beam.worker_spec(clf, config, engine, None, plan, beam.beam_options(config))
    other.model_sha256 = "0" * 64  # another model at the same path: built anew
    assert beam.worker_engine(other) is not first
    assert len(beam._ENGINES) <= 2


def test_a_shipped_value_travels_by_path_and_is_never_an_earlier_audits(tmp_path):
    """The worker spec reaches the transforms as a file (Beam pickles and compresses every
    transform several times); a process reads each file once, and a second value shipped to
    the same folder (a second audit into the same output) gets a path of its own, so the
    process never answers with the first one from its cache."""
    import pickle

    from audit.pipeline.beam_files import Shipped

    first = Shipped({"plan": np.arange(50_000)}, str(tmp_path))
    travelled = pickle.dumps(first)
    assert len(travelled) < 500  # the path, not the value
    assert pickle.loads(travelled).value["plan"].sum() == np.arange(50_000).sum()
    second = Shipped({"plan": np.zeros(3)}, str(tmp_path))
    assert second.path != first.path
    assert pickle.loads(pickle.dumps(second)).value["plan"].tolist() == [0, 0, 0]
    second.remove()
    assert not Path(second.path).exists() and Path(first.path).exists()


def test_the_side_facts_keep_the_launchers_id_strings_and_refuse_foreign_ones():
    """A chunk's item ids come back from a worker as new strings: the launcher keeps its own
    (one string per item for the audit, not two), and a chunk whose ids are not the listed
    items' at its positions fails the audit."""
    from audit.core.errors import PipelineError
    from audit.pipeline.beam import own_ids
    from audit.pipeline.stream import StreamSide

    paths = [f"glass/{k}.jpg" for k in range(6)]
    back = StreamSide(positions=[4, 1], ids=["glass/4.jpg", "glass/1.jpg"], first_row=3)
    part = own_ids(back, paths)
    assert part.ids == ["glass/4.jpg", "glass/1.jpg"]
    assert part.ids[0] is paths[4] and part.ids[1] is paths[1]
    with pytest.raises(PipelineError, match="first row 3"):
        own_ids(StreamSide(positions=[4, 1], ids=["glass/4.jpg", "glass/2.jpg"],
                           first_row=3), paths)
