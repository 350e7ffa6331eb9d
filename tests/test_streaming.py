"""The streaming audit: manifests, the item table, mergeable metrics, group fairness."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from audit.config import DEFAULTS
from audit.core.errors import DataError
from audit.core.itemtable import load_matrix, load_table
from audit.core.results import to_jsonable
from audit.pipeline.calibrate import calibrate
from audit.pipeline.prepare import prepare
from audit.pipeline.run import run_audit
from audit.pipeline.stream import accumulate
from tests.conftest import make_folder

SITES = ("north", "south", "east")


def _config(**data) -> dict:
    config = copy.deepcopy(DEFAULTS)
    config["robustness"]["corruptions"] = ["gaussian_noise"]
    config["robustness"]["severities"] = [1]
    config["fairness"]["bootstrap"] = 200
    config["sim"]["enabled"] = False
    config["report"]["enabled"] = False
    config["data"].update(data)
    return config


def _grouped_config(folder, model) -> dict:
    """A manifest audit with groups by site, minimums small enough for the tiny set."""
    cfg = _config(manifest=_manifest(folder))
    cfg["model"]["path"] = str(model)
    cfg["fairness"].update(groups=["site"], min_group_items=3, min_cell_items=2)
    return cfg


def _canonical(results: dict) -> str:
    return json.dumps(to_jsonable(results["checks"]), sort_keys=True)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return make_folder(tmp_path_factory.mktemp("stream") / "data", per_class=14, seed=3)


def _manifest(folder, name="items.csv", site=True) -> str:
    rows = sorted(p.relative_to(folder).as_posix() for p in folder.glob("*/*"))
    frame = pd.DataFrame({"path": rows, "label": [r.split("/")[0] for r in rows]})
    if site:
        frame["site"] = [SITES[k % 3] for k in range(len(rows))]
    path = folder / name
    if name.endswith(".csv"):
        frame.to_csv(path, index=False)
    elif name.endswith(".jsonl"):
        frame.to_json(path, orient="records", lines=True)
    else:
        frame.to_parquet(path)
    return str(path)


def test_folder_and_manifest_give_the_same_aggregates(folder, tiny_model_file, tmp_path):
    a = run_audit(_config(eval=str(folder)) | {"model": {**DEFAULTS["model"],
                                                          "path": str(tiny_model_file)}},
                  tmp_path / "a", quiet=True)
    for name in ("items.csv", "items.jsonl", "items.parquet"):
        cfg = _config(manifest=_manifest(folder, name, site=False))
        cfg["model"]["path"] = str(tiny_model_file)
        b = run_audit(cfg, tmp_path / name, quiet=True)
        assert _canonical(a) == _canonical(b), name


def test_batch_size_does_not_change_results_or_table(folder, tiny_model_file, tmp_path):
    out = {}
    for bs in (16, 64):
        cfg = _config(eval=str(folder))
        cfg["model"]["path"] = str(tiny_model_file)
        cfg["batch_size"] = bs
        out[bs] = run_audit(cfg, tmp_path / str(bs), quiet=True)
    assert _canonical(out[16]) == _canonical(out[64])
    assert out[16]["items_table"]["sha256"] == out[64]["items_table"]["sha256"]


def test_parts_merged_equal_one_stream(folder, tiny_model_file, tmp_path):
    cfg = _grouped_config(folder, tiny_model_file)
    prep = calibrate(prepare(cfg, tmp_path, quiet=True), quiet=True)
    whole, _ = accumulate(prep, prep.eval_idx)
    # Parts in another order and of uneven sizes, as workers of a distributed runner get them.
    idx = prep.eval_idx
    parts = [idx[5:17], idx[:5], idx[17:]]
    merged, _ = accumulate(prep, parts[0])
    for part in parts[1:]:
        merged.merge(accumulate(prep, part)[0])
    assert json.dumps(to_jsonable(whole.result(prep.config)), sort_keys=True) == \
        json.dumps(to_jsonable(merged.result(prep.config)), sort_keys=True)


def test_every_number_recomputes_from_the_item_table(folder, tiny_model_file, tmp_path):
    from audit.checks.confidence import calibration_metrics, softmax
    from audit.checks.groups import GroupCounts, groups_report
    from audit.checks.slices import slice_report

    cfg = _grouped_config(folder, tiny_model_file)
    res = run_audit(cfg, tmp_path, quiet=True)
    table = load_table(to_jsonable(res), tmp_path)
    classes = res["model"]["classes"]
    ev = table[table.split == "eval"]
    y = ev["true"].map(classes.index).to_numpy()
    pred = ev["pred"].map(classes.index).to_numpy()
    checks = res["checks"]
    assert checks["performance"]["n_items"] == len(ev) == res["data"]["eval"]["n_eval"]
    assert checks["performance"]["accuracy"] == np.mean(y == pred)
    cm = np.zeros((3, 3), int)
    np.add.at(cm, (y, pred), 1)
    assert checks["performance"]["confusion_matrix"]["counts"] == cm.tolist()
    for j, c in enumerate(classes):
        assert checks["per_class"][c]["recall"] == np.mean(pred[y == j] == j)
    noisy = ev["corrupted.gaussian_noise.1"].map(classes.index).to_numpy()
    rob = checks["robustness"]["gaussian_noise"]["severity_1"]
    assert rob["accuracy"] == np.mean(noisy == y) and rob["flip_rate"] == np.mean(noisy != pred)
    logits = np.stack(ev["logits"].to_numpy()).astype(np.float64)
    cal = checks["calibration"]
    assert cal["ece"] == calibration_metrics(y, softmax(logits), 15)["ece"]
    assert cal["ece_after"] == calibration_metrics(y, softmax(logits, cal["temperature"]),
                                                   15)["ece"]
    props = {p[5:]: ev[p].to_numpy() for p in ev.columns if p.startswith("prop.")}
    assert slice_report(props, pred == y)["slices"] == checks["slices"]["slices"]
    counts = GroupCounts(["site"], 3, 200, 0)
    from audit.core.accumulators import content_keys

    counts.add({"site": ev["meta.site"].tolist()}, y, pred,
               content_keys(ev["sha256"].tolist(), ev["item_id"].tolist()))
    assert to_jsonable(groups_report(counts, classes, min_items=3, min_cell_items=2)) == \
        to_jsonable(checks["groups"])
    site = checks["groups"]["site"]
    for g in SITES:
        m = (ev["meta.site"] == g).to_numpy()
        assert site[g]["accuracy"] == np.mean(pred[m] == y[m])
    assert len(table[table.split == "calibration"]) == res["data"]["eval"]["n_calibration"]
    # The probabilities label issues read, as one array: the frame's, row for row.
    proba = load_matrix(to_jsonable(res), tmp_path, "proba")
    assert np.array_equal(proba, np.stack(table["proba"].to_numpy()).astype(np.float64))
    peaks = res["timings"]["peak_rss_mb"]
    assert list(peaks) == ["started", "prepare", "calibrate", "stream", "finish"]
    assert 0 < peaks["started"] <= peaks["prepare"] <= peaks["finish"]
    assert list(res["timings"]["stage_cpu_s"]) == list(peaks)[1:]
    assert all(v >= 0 for v in res["timings"]["stage_cpu_s"].values())


def test_a_ragged_probability_column_is_refused(folder, tiny_model_file, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from audit.core.errors import ResultsError

    cfg = _config(manifest=_manifest(folder))
    cfg["model"]["path"] = str(tiny_model_file)
    res = to_jsonable(run_audit(cfg, tmp_path, quiet=True))
    path = tmp_path / res["items_table"]["file"]
    table = pq.read_table(path)
    rows = table.column("proba").to_pylist()
    rows[3] = rows[3][:-1]  # one row a class short
    at = table.schema.get_field_index("proba")
    pq.write_table(table.set_column(at, table.schema.field(at), pa.array(
        rows, table.schema.field(at).type)), path)
    with pytest.raises(ResultsError, match="different lengths"):
        load_matrix(res, tmp_path, "proba", verify=False)
    with pytest.raises(ResultsError, match="sha256"):  # and verified, it is refused earlier
        load_matrix(res, tmp_path, "proba")


def test_small_groups_are_too_small_not_zero(folder, tiny_model_file, tmp_path):
    path = _manifest(folder)
    frame = pd.read_csv(path)
    frame.loc[0, "site"] = "tiny"  # one item: far below min_group_items
    frame.to_csv(path, index=False)
    cfg = _config(manifest=path)
    cfg["model"]["path"] = str(tiny_model_file)
    cfg["fairness"]["groups"] = ["site"]
    cfg["fairness"]["min_group_items"] = 3
    res = run_audit(cfg, tmp_path, quiet=True)
    site = res["checks"]["groups"]["site"]
    if "tiny" in site:  # the item may have gone to the calibration split
        assert site["tiny"]["accuracy"] is None and site["tiny"]["too_small"]
        assert "tiny" in site["too_small"]
    assert site["worst_group"] in SITES


@pytest.mark.parametrize("edit, message", [
    (lambda f: f.assign(path=f.path.where(f.index != 2, "glass/nope.jpg")), "row 3"),
    (lambda f: f.assign(label=f.label.where(f.index != 1, "wood")), "label 'wood'"),
    (lambda f: pd.concat([f, f.iloc[[0]]]), "duplicate of row 1"),
    (lambda f: f.drop(columns=["path"]), "no 'path' column"),
])
def test_bad_manifest_rows_are_named(folder, edit, message, tmp_path):
    from model.items import read_manifest

    path = folder / f"m_{abs(hash(message)) % 1000}.csv"  # beside the images: relative paths
    edit(pd.read_csv(_manifest(folder))).to_csv(path, index=False)
    with pytest.raises(DataError, match=message):
        read_manifest(path, classes=["glass", "metal", "paper"])


def test_skip_bad_records_bad_rows(folder, tmp_path):
    from model.items import read_manifest

    frame = pd.read_csv(_manifest(folder))
    frame.loc[2, "path"] = "glass/nope.jpg"
    target = folder / "m_bad.csv"
    frame.to_csv(target, index=False)
    data = read_manifest(target, classes=["glass", "metal", "paper"], skip_bad=True)
    assert len(data.paths) == len(frame) - 1
    assert "row 3" in data.bad[0].path and "does not exist" in data.bad[0].reason
    assert data.meta["site"][0] == "north"


def test_unknown_manifest_format_and_missing_group_column(folder, tiny_model_file, tmp_path):
    from model.items import read_manifest

    with pytest.raises(DataError, match="unknown format"):
        read_manifest(tmp_path / "m.xlsx")
    cfg = _config(manifest=_manifest(folder, site=False))
    cfg["model"]["path"] = str(tiny_model_file)
    cfg["fairness"]["groups"] = ["site"]
    with pytest.raises(DataError, match="no column for"):
        prepare(cfg, tmp_path, quiet=True)


def test_poisson_weights_do_not_depend_on_the_batch():
    from audit.core.accumulators import item_keys, poisson_weights

    keys = item_keys([f"glass/{k}.jpg" for k in range(300)])
    whole = poisson_weights(keys, 7, 50)
    parts = np.concatenate([poisson_weights(keys[:17], 7, 50), poisson_weights(keys[17:], 7, 50)])
    assert np.array_equal(whole, parts)
    assert abs(whole.mean() - 1) < 0.05 and abs(whole.var() - 1) < 0.1  # Poisson(1)
    assert not np.array_equal(whole, poisson_weights(keys, 8, 50))


def test_manifest_paths_may_be_uris(folder, tmp_path):
    fsspec = pytest.importorskip("fsspec")
    from model.items import decode_batch, read_manifest

    fs = fsspec.filesystem("memory")
    rows = sorted(p.relative_to(folder).as_posix() for p in folder.glob("*/*"))[:6]
    for rel in rows:
        fs.pipe(f"/bucket/{rel}", (folder / rel).read_bytes())
    frame = pd.DataFrame({"path": [f"memory://bucket/{r}" for r in rows],
                          "label": [r.split("/")[0] for r in rows]})
    frame.to_csv(tmp_path / "uris.csv", index=False)
    data = read_manifest(tmp_path / "uris.csv", classes=["glass", "metal", "paper"])
    local = read_manifest(_manifest(folder, "local.csv", site=False),
                          classes=["glass", "metal", "paper"])
    assert data.sha256 == [local.sha256[local.paths.index(r)] for r in rows]
    pixels, ok, _ = decode_batch(data, np.arange(6), 32, skip_bad=False)
    assert ok.all() and pixels.shape == (6, 32, 32, 3)
    frame.loc[0, "path"] = "memory://bucket/glass/missing.jpg"
    frame.to_csv(tmp_path / "uris.csv", index=False)
    with pytest.raises(DataError, match="row 1"):
        read_manifest(tmp_path / "uris.csv", classes=["glass", "metal", "paper"])


def test_devices_folders_and_unreadable_tables_are_bad_input(folder, tmp_path):
    from model.items import read_manifest

    (tmp_path / "dev.csv").write_text(f"path,label\n/dev/zero,glass\n{tmp_path},glass\n")
    with pytest.raises(DataError, match="row 1 .*not a regular file"):
        read_manifest(tmp_path / "dev.csv", classes=["glass"])
    data = None
    with pytest.raises(DataError, match="none of its 2 rows"):
        data = read_manifest(tmp_path / "dev.csv", classes=["glass"], skip_bad=True)
    assert data is None
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(DataError, match="not a readable csv table"):
        read_manifest(tmp_path / "bin.csv")
    (tmp_path / "bad.parquet").write_bytes(b"not parquet")
    with pytest.raises(DataError, match="not a readable parquet table"):
        read_manifest(tmp_path / "bad.parquet")


def test_unlabelled_rows_are_predicted_counted_and_replayed(folder, tiny_model_file, tmp_path):
    from audit.config import sim_settings
    from audit.core.itemtable import attach_items
    from sim.section import simulate

    path = _manifest(folder, "unl.csv")
    frame = pd.read_csv(path, keep_default_na=False)
    frame.loc[frame.index % 5 == 0, "label"] = ""
    frame.to_csv(path, index=False)
    cfg = _config(manifest=path)
    cfg["model"]["path"] = str(tiny_model_file)
    res = to_jsonable(run_audit(cfg, tmp_path, quiet=True))
    ev = res["data"]["eval"]
    assert ev["n_unlabelled_eval"] == int((frame.label == "").sum())
    assert sum(ev["unlabelled_predicted"].values()) == ev["n_unlabelled_eval"]
    assert res["checks"]["performance"]["n_items"] == ev["n_eval"]
    with_items = attach_items(res, tmp_path)
    assert any(i["true"] is None for i in with_items["items"])
    sim = simulate(with_items, sim_settings(optimise_layout=False, mode="distinct"))
    assert sim["summary"]["items"] == ev["n_eval"] + ev["n_unlabelled_eval"]
    assert sim["per_class"]["(unlabelled)"]["misrouted"] == 0


@pytest.mark.parametrize("groups, ok", [
    (["site", ["site", "camera"]], True),
    ([["site"]], False),  # an intersection needs two columns
    ([["site", "site"]], False),
    (["si.te"], False),
    (["site", "site"], False),
    ([["site", 3]], False),
])
def test_intersection_groups_are_validated(groups, ok):
    from audit.config import validate_config
    from audit.core.errors import ConfigError

    cfg = _config(manifest="items.csv")
    cfg["fairness"]["groups"] = groups
    if ok:
        assert validate_config(cfg).to_dict()["fairness"]["groups"] == groups
    else:
        with pytest.raises(ConfigError, match="fairness.groups"):
            validate_config(cfg)


@pytest.mark.parametrize("name", ["items.csv", "items.jsonl", "items.parquet"])
def test_a_metadata_column_holds_each_value_once(folder, name):
    """A million rows of a few sites are a few strings, not a million (the launcher keeps
    the metadata for the whole audit); the values are the manifest's, row for row."""
    from model.items import read_manifest

    data = read_manifest(_manifest(folder, name), classes=["glass", "metal", "paper"])
    rows = sorted(p.relative_to(folder).as_posix() for p in folder.glob("*/*"))
    assert data.meta["site"] == [SITES[rows.index(p) % 3] for p in data.paths]
    assert len({id(v) for v in data.meta["site"]}) == len(SITES)


def test_locations_derived_from_ids_are_not_kept_twice(folder):
    """A manifest of plain paths keeps no second string per item for where it is read
    from: each location is the manifest's folder joined with the id, as listed. With an id
    column (or a URI, or a file:// row) the locations are kept as written."""
    from model.items import local_path, read_manifest

    path = _manifest(folder, "plain.csv")
    data = read_manifest(path, classes=["glass", "metal", "paper"])
    assert data.locations == []
    assert [data.location(k) for k in range(len(data.paths))] == \
        [local_path(p, Path(path).parent) for p in data.paths]
    frame = pd.read_csv(path)
    frame["id"] = [f"item-{k}" for k in range(len(frame))]
    frame.loc[0, "path"] = (folder / frame.loc[0, "path"]).as_uri()  # a file:// row
    frame.to_csv(folder / "ids.csv", index=False)
    named = read_manifest(folder / "ids.csv", classes=["glass", "metal", "paper"])
    assert named.paths[1] == "item-1" and len(named.locations) == len(named.paths)
    assert [named.location(k) for k in range(1, len(named.paths))] == \
        [local_path(p, folder) for p in frame["path"][1:]]
    assert named.sha256 == data.sha256
