"""End-to-end `audit run` on a tiny synthetic set with a real (tiny) Keras model."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from audit import status_codes
from audit.checks.confidence import expected_calibration_error, softmax
from audit.cli import main
from audit.core.results import load_results, validate
from tests.conftest import WITH_REPORT as FAST
from tests.conftest import load_with_items, make_folder


@pytest.fixture(scope="module")
def audited(tmp_path_factory, tiny_model_file):
    tmp = tmp_path_factory.mktemp("run")
    data = make_folder(tmp / "eval", per_class=12, seed=5)
    ood = make_folder(tmp / "ood", classes=("plastic", "trash"), per_class=4, seed=9)
    out = tmp / "out"
    rc = main(["run", "--model", str(tiny_model_file), "--data", str(data), "--ood", str(ood),
               "--out", str(out), *FAST])
    assert rc == 0
    return tmp, load_with_items(out)


def test_results_validate_and_hold_every_section(audited):
    _, res = audited
    validate(res)
    assert res["model"]["classes"] == ["glass", "metal", "paper"]
    assert set(res["checks"]) >= {"performance", "fairness", "robustness", "calibration", "ood"}
    evals = [i for i in res["items"] if i["split"] == "eval"]
    cals = [i for i in res["items"] if i["split"] == "calibration"]
    assert len(evals) + len(cals) == 36 and len(cals) >= 9
    assert set(evals[0]["corrupted"]) == set(res["config"]["robustness"]["corruptions"])
    assert len(evals[0]["corrupted"]["occlusion"]) == 5
    assert res["checks"]["ood"]["n_ood"] == 8 and len(res["ood_items"]) == 8
    assert res["checks"]["robustness"]["parameters"]["gaussian_blur"]["values"][0] == 1.0


def test_numbers_recompute_exactly_from_items(audited):
    _, res = audited
    classes = res["model"]["classes"]
    ev = [i for i in res["items"] if i["split"] == "eval"]
    y = np.array([classes.index(i["true"]) for i in ev])
    pred = np.array([classes.index(i["pred"]) for i in ev])
    proba = np.array([i["proba"] for i in ev])
    perf = res["checks"]["performance"]
    assert perf["accuracy"] == np.mean(y == pred)
    for j, c in enumerate(classes):
        assert res["checks"]["per_class"][c]["recall"] == np.mean(pred[y == j] == j)
    cm = np.zeros((3, 3), int)
    np.add.at(cm, (y, pred), 1)
    assert perf["confusion_matrix"]["counts"] == cm.tolist()
    cal = res["checks"]["calibration"]
    assert cal["ece"] == expected_calibration_error(y, proba, 15)
    logits = np.array([i["logits"] for i in ev])
    after = softmax(logits, cal["temperature"])
    assert cal["ece_after"] == expected_calibration_error(y, after, 15)
    rob = res["checks"]["robustness"]["gaussian_noise"]["severity_3"]
    noisy = np.array([classes.index(i["corrupted"]["gaussian_noise"][2]) for i in ev])
    assert rob["accuracy"] == np.mean(noisy == y)
    assert rob["flip_rate"] == np.mean(noisy != pred)


def test_same_seed_same_results(audited, tiny_model_file):
    tmp, res = audited
    out2 = tmp / "out2"
    assert main(["run", "--model", str(tiny_model_file), "--data", str(tmp / "eval"),
                 "--ood", str(tmp / "ood"), "--out", str(out2), *FAST]) == 0
    res2 = load_with_items(out2)
    assert res["items_table"]["sha256"] == res2["items_table"]["sha256"]
    for key in ("checks", "items", "ood_items", "data"):
        assert res[key] == res2[key], key


def test_nan_model_is_one_line_error(tmp_path, tiny_model_file, capsys):
    from model.store import load_classifier, save_classifier

    clf = load_classifier(tiny_model_file)
    weights = clf.model.get_layer("predictions").get_weights()
    weights[0][:] = np.nan
    clf.model.get_layer("predictions").set_weights(weights)
    meta = {k: v for k, v in clf.meta.items() if k not in ("model_file", "model_sha256")}
    save_classifier(clf.model, meta, tmp_path / "nan.keras")
    data = make_folder(tmp_path / "eval", per_class=4, seed=3)
    rc = main(["run", "--model", str(tmp_path / "nan.keras"), "--data", str(data),
               "--out", str(tmp_path / "o"), *FAST])
    err = capsys.readouterr().err
    assert rc == status_codes.INPUT_ERROR
    assert "NaN or infinite" in err and "nan.keras" in err
    assert not (tmp_path / "o" / "results.json").exists()


def test_data_classes_the_model_does_not_know(tmp_path, tiny_model_file, capsys):
    data = make_folder(tmp_path / "eval", classes=("glass", "metal", "plastic"), per_class=3)
    rc = main(["run", "--model", str(tiny_model_file), "--data", str(data),
               "--out", str(tmp_path / "o"), *FAST])
    assert rc == status_codes.INPUT_ERROR
    assert "classes the model does not know: ['plastic']" in capsys.readouterr().err


def test_bad_image_fails_then_skip_bad_records_it(tmp_path, tiny_model_file, capsys):
    data = make_folder(tmp_path / "eval", per_class=6, seed=7)  # not the model's training images
    (data / "metal" / "broken.jpg").write_bytes(b"\xff\xd8\xff garbage")
    args = ["run", "--model", str(tiny_model_file), "--data", str(data),
            "--out", str(tmp_path / "o"), *FAST]
    assert main(args) == status_codes.INPUT_ERROR
    assert "broken.jpg" in capsys.readouterr().err
    assert main([*args, "--skip-bad"]) == 0
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert [b["path"] for b in res["data"]["eval"]["bad_files"]] == ["metal/broken.jpg"]
    assert any("broken.jpg" in w for w in res["warnings"])


def test_small_calibration_split_is_warned(audited):
    _, res = audited
    assert any("calibration split has only" in w for w in res["warnings"])


def test_other_schema_version_is_refused(tmp_path, audited):
    _, res = audited
    bad = {k: v for k, v in res.items() if k not in ("items", "ood_items")}
    bad["schema_version"] = "3.0"
    (tmp_path / "r.json").write_text(json.dumps(bad))
    from audit.core.errors import ResultsError

    with pytest.raises(ResultsError, match=r"schema_version '3.0' is not one this version "
                       r"reads \(1.x, 2.x\)"):
        load_results(tmp_path / "r.json")


def test_config_file_and_unknown_setting(tmp_path, tiny_model_file, capsys):
    make_folder(tmp_path / "eval", per_class=6, seed=7)
    shutil.copy(tiny_model_file, tmp_path / "m.keras")
    shutil.copy(str(tiny_model_file) + ".json", tmp_path / "m.keras.json")
    cfg = tmp_path / "audit.toml"
    cfg.write_text('[model]\npath = "m.keras"\n[data]\neval = "eval"\n'
                   '[robustness]\ncorruptions = ["occlusion"]\nseverities = [1, 3]\n')
    assert main(["run", "--config", str(cfg), "--out", str(tmp_path / "o"), *FAST]) == 0
    res = load_results(tmp_path / "o")
    assert res["checks"]["robustness"]["corruption_names"] == ["occlusion"]
    assert res["checks"]["robustness"]["severities"] == [1, 3]
    assert set(res["checks"]["robustness"]["occlusion"]) >= {"severity_1", "severity_3"}
    assert "severity_2" not in res["checks"]["robustness"]["occlusion"]
    cfg.write_text('[model]\npaht = "m.keras"\n')
    assert main(["run", "--config", str(cfg), *FAST]) == status_codes.INPUT_ERROR
    assert "unknown setting 'paht'" in capsys.readouterr().err


def test_baseline_gives_corruption_error(audited, tiny_model_file):
    tmp, res = audited
    out = tmp / "with-baseline"
    assert main(["run", "--model", str(tiny_model_file), "--data", str(tmp / "eval"),
                 "--out", str(out), "--baseline", str(tmp / "out" / "results.json"),
                 *FAST]) == 0
    rob = load_results(out)["checks"]["robustness"]
    # Same model, same data, same seed: every corruption error equals the baseline's.
    for name in rob["corruption_names"]:
        assert rob[name]["ce"] == pytest.approx(1.0)
    assert rob["mce"] == pytest.approx(1.0)


def test_same_names_other_pixels_are_not_leakage(audited):
    # The fixture's evaluation images reuse the training set's file names (other pixels):
    # matched by content, they are not training images.
    _, res = audited
    leak = res["checks"]["leakage"]
    assert leak["status"] == "complete"
    assert leak["counts"]["exact_train"] == 0 and leak["counts"]["path_matches"] == 0


def test_a_run_without_gate_still_has_a_verdict(audited):
    from bs4 import BeautifulSoup

    tmp, res = audited
    gate = res["gate"]
    assert gate["enforced"] is False and gate["status"] in ("pass", "warn", "fail")
    assert gate["rules_file"].endswith("default.toml")
    html = (tmp / "out" / "report.html").read_text()
    banner = BeautifulSoup(html, "html.parser").select_one("#verdict .banner").get_text()
    assert "not gated: would" in banner and "not enforced" in banner
    assert f"would {gate['status'].upper()}" in banner
    assert isinstance(res["flags"], list)


def test_an_ensemble_model_is_audited_like_any_other(tmp_path):
    from model.training import train_and_save
    from tests.conftest import tiny_recipe

    recipe = tiny_recipe().with_overrides(finetune_from="block_15_add", members=2,
                                          pool_layers=("block_12_add", "block_14_add"))
    train_and_save(make_folder(tmp_path / "train", per_class=10), recipe,
                   tmp_path / "e.keras", weights="none")
    data = make_folder(tmp_path / "eval", per_class=12, seed=5)
    assert main(["run", "--model", str(tmp_path / "e.keras"), "--data", str(data),
                 "--out", str(tmp_path / "out"), *FAST]) == 0
    res = load_with_items(tmp_path / "out")
    engine = res["model"]["engine"]
    assert engine["name"] == "litert" and engine["agreement"]["agrees"]
    assert res["checks"]["saliency"]["layer"] == "member_maps"
    assert res["model"]["recipe"]["members"] == 2


@pytest.mark.parametrize("held", [("test", "val"), ("test",), ("val",)])
def test_a_model_s_one_held_out_split_is_divided_into_calibration_and_evaluation(held):
    from types import SimpleNamespace

    from audit.pipeline.items import choose_items

    labels = np.repeat(np.arange(3), 20)
    paths = [f"c{k}/{i}.png" for i, k in enumerate(labels)]
    data = SimpleNamespace(paths=paths, labels=labels, fingerprint="f", manifest=None)
    parts = {"train": paths[0::3], "val": paths[1::3], "test": paths[2::3]}
    if held == ("test",):  # trained on its validation split too
        parts = {"train": parts["train"] + parts["val"], "val": [], "test": parts["test"]}
    elif held == ("val",):
        parts = {"train": parts["train"] + parts["test"], "val": parts["val"], "test": []}
    meta = {"data": {"fingerprint": "f", "split": {"paths": parts}}}
    ev, cal, source = choose_items(data, meta, 0.5, seed=0)
    chosen = {paths[i] for i in np.concatenate([ev, cal])}
    assert not chosen & set(parts["train"])  # never a training image
    if len(held) == 2:
        # Evaluation items in stream order; calibration items in content-key order.
        assert [paths[i] for i in ev] == parts["test"]
        assert sorted(paths[i] for i in cal) == sorted(parts["val"])
    else:
        name = {"test": "test", "val": "validation"}[held[0]]
        assert chosen == set(parts[held[0]]) and min(len(ev), len(cal)) >= 9
        assert not set(ev) & set(cal) and source.startswith(f"held-out {name} split")


def test_a_large_calibration_split_is_capped_stratified_and_said_so():
    """[data] max_calibration: a share that would give more items is lowered to fit (each
    class keeps its share), nothing changes under the cap, and the source says it."""
    from types import SimpleNamespace

    from audit.pipeline.items import choose_items

    labels = np.repeat(np.arange(3), [600, 300, 100])
    paths = [f"c{k}/{i}.png" for i, k in enumerate(labels)]
    data = SimpleNamespace(paths=paths, labels=labels, fingerprint="f", manifest="m.csv",
                           sha256=[f"{i:064x}" for i in range(len(paths))])
    ev, cal, source = choose_items(data, {}, 0.3, seed=0)
    assert len(cal) == 300 and "max_calibration" not in source
    assert np.array_equal(np.sort(cal), np.sort(choose_items(data, {}, 0.3, seed=0,
                                                             max_calibration=300)[1]))
    ev, cal, source = choose_items(data, {}, 0.3, seed=0, max_calibration=100)
    assert len(cal) <= 100 and len(ev) + len(cal) == len(paths)
    assert np.bincount(labels[cal]).tolist() == [58, 29, 10]  # 9.7 % of each class
    assert "calibration 97 items, 9.7% instead of 30%: [data] max_calibration" in source
    # A prefix of each class's seeded key order: the capped split is inside the full one.
    assert set(cal) <= set(choose_items(data, {}, 0.3, seed=0)[1])


def test_the_train_validation_gap_of_several_members_averages_each_member_s_last_epoch():
    from audit.pipeline.assemble import add_history

    def epochs(stage, accs, vals):
        return [{"epoch": e + 1, "stage": stage, "accuracy": a, "val_accuracy": v}
                for e, (a, v) in enumerate(zip(accs, vals))]

    perf: dict = {}
    add_history(perf, {"history": epochs("member 0", [0.5, 0.9], [0.5, 0.8])
                        + epochs("member 1", [0.6, 1.0], [0.6, 0.7])})
    assert perf["train_accuracy_history"] == pytest.approx(0.95)
    assert perf["val_accuracy_history"] == pytest.approx(0.75)
    assert perf["train_val_gap"] == pytest.approx(0.2)
    add_history(perf, {"history": epochs("cached", [0.5, 0.9], [0.5, 0.8])})
    assert perf["train_val_gap"] == pytest.approx(0.1)
    for hostile in ([{"epoch": 1, "stage": "cached", "accuracy": 0.9}], {"accuracy": 1},
                    "history", [{"accuracy": "0.9", "val_accuracy": 0.8}, 3, None]):
        perf = {}
        add_history(perf, {"history": hostile})
        assert perf == {"train_val_gap": None}, hostile
