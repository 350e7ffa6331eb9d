"""Forward engines: LiteRT agrees with Keras or the audit falls back, and says so."""

from __future__ import annotations

import json

import numpy as np
import pytest

from audit.cli import main
from audit.core.errors import ModelError
from model.engines import cache_dir, check_agreement, choose_engine
from model.predict import compiled_logits, run_batches
from model.store import load_classifier
from tests.conftest import FAST, audit_with_config, load_with_items, make_folder


def _images(seed=3):
    from model.data import load_dataset

    return load_dataset(make_folder(_tmp() / f"imgs{seed}", per_class=4, seed=seed), 32).images


def _tmp():
    import tempfile
    from pathlib import Path

    return Path(tempfile.mkdtemp())


def test_litert_agrees_with_keras_on_a_tiny_model(tiny_model_file):
    clf = load_classifier(tiny_model_file)
    images = _images()
    engine = choose_engine(clf, "auto", images, 8)
    assert engine.name == "litert", engine.record
    rec = engine.record["agreement"]
    assert rec["agrees"] and rec["argmax_equal"] == rec["n"] == len(images)
    keras_forward, _ = compiled_logits(clf.model, clf.preprocessing)
    ref = run_batches(keras_forward, images, 5)
    out = run_batches(engine.forward, images, 5)  # batches of another size: resized
    assert np.abs(ref - out).max() < 1e-3
    assert np.array_equal(ref.argmax(1), out.argmax(1))


def test_disagreement_falls_back_to_keras_with_the_reason(tiny_model_file):
    clf = load_classifier(tiny_model_file)
    engine = choose_engine(clf, "litert", _images(), 8, tolerance=0.0)
    assert engine.name == "keras"
    assert "LiteRT disagreed with Keras" in engine.record["fallback"]
    assert engine.record["agreement"]["n"] == 12


def test_a_corrupted_cached_flatbuffer_is_converted_again(tiny_model_file, private_cache):
    clf = load_classifier(tiny_model_file)
    choose_engine(clf, "auto", _images(), 8)
    for f in cache_dir().glob(f"{clf.sha256}*.tflite"):
        f.write_bytes(b"not a flatbuffer")
    engine = choose_engine(clf, "auto", _images(), 8)
    assert engine.name == "litert" and engine.record["agreement"]["agrees"]


def test_check_agreement_counts_classes_and_difference():
    a = np.array([[1.0, 0.0], [0.0, 1.0]])
    rec = check_agreement(a, a + [[0.0, 0.5], [0.0, 0.0]], 0.1)
    assert rec == {"n": 2, "argmax_equal": 2, "max_abs_diff": 0.5, "tolerance": 0.1,
                   "agrees": False}
    assert not check_agreement(np.zeros((0, 2)), np.zeros((0, 2)), 1.0)["agrees"]


def test_audit_numbers_do_not_depend_on_the_engine(tmp_path, tiny_model_file):
    data = make_folder(tmp_path / "data", per_class=8, seed=6)
    outs = {engine: load_with_items(audit_with_config(
        tmp_path, engine, f'[run]\nengine = "{engine}"\n[robustness]\ncorruptions = '
        '["gaussian_noise", "occlusion"]\nseverities = [1, 3]\n', tiny_model_file, data))
        for engine in ("keras", "auto")}
    k, a = outs["keras"], outs["auto"]
    assert k["model"]["engine"]["name"] == "keras" and a["model"]["engine"]["name"] == "litert"
    assert a["checks"]["per_class"] == k["checks"]["per_class"]
    assert a["checks"]["robustness"]["gaussian_noise"] == k["checks"]["robustness"][
        "gaussian_noise"]
    la = np.array([i["logits"] for i in a["items"]])
    lk = np.array([i["logits"] for i in k["items"]])
    assert np.abs(la - lk).max() <= a["model"]["engine"]["agreement"]["tolerance"]


def test_an_audit_whose_litert_disagrees_is_rescored_on_keras(tmp_path, tiny_model_file):
    """LiteRT scores the calibration split first; when the check on it fails, the split is
    scored again on Keras, so nothing LiteRT computed reaches the results."""
    data = make_folder(tmp_path / "data", per_class=6, seed=8)
    outs = {name: load_with_items(audit_with_config(
        tmp_path, name, run + '[robustness]\ncorruptions = ["occlusion"]\nseverities = [2]\n',
        tiny_model_file, data))
        for name, run in (("strict", '[run]\nengine = "auto"\nengine_tolerance = 0.0\n'),
                          ("keras", '[run]\nengine = "keras"\n'))}
    strict, keras = outs["strict"], outs["keras"]
    assert strict["model"]["engine"]["name"] == "keras"
    assert "LiteRT disagreed with Keras" in strict["model"]["engine"]["fallback"]
    assert any("forward engine: LiteRT disagreed" in w for w in strict["warnings"])
    for key in ("temperature", "reject_threshold"):
        assert strict["checks"]["calibration"][key] == keras["checks"]["calibration"][key]
    cal = [i["logits"] for i in strict["items"] if i["split"] == "calibration"]
    assert cal == [i["logits"] for i in keras["items"] if i["split"] == "calibration"]


def test_shares_cut_a_batch_without_changing_any_item(tiny_model_file):
    """An item's outputs do not depend on the share, the micro-batch or the batch it is in."""
    from model.engines import litert_forward

    clf = load_classifier(str(tiny_model_file))
    engine = choose_engine(clf, "litert", _images(), 8)
    path = cache_dir() / engine.record["flatbuffer"]
    images = np.concatenate([_images(4), _images(5)])[:23]  # not a multiple of anything
    whole = litert_forward(path, 1, 1)(images)
    for threads, micro in ((2, 4), (3, 5), (2, 1)):
        forward = litert_forward(path, threads, micro)
        assert forward.shares(23)[-1].stop == 23
        np.testing.assert_allclose(forward(images), whole, atol=1e-5)
        np.testing.assert_allclose(np.concatenate([forward(images[:7]), forward(images[7:])]),
                                   whole, atol=1e-5)
    assert litert_forward(path, 2)(images[:0]).shape == (0, whole.shape[1])


def test_a_cache_file_changed_after_the_check_changes_no_output(tiny_model_file, private_cache):
    """Each worker thread makes its interpreter when it first gets a share: from the bytes
    read (and checked) once, never from the cache file as it is by then."""
    from model.engines import litert_forward

    clf = load_classifier(str(tiny_model_file))
    engine = choose_engine(clf, "litert", _images(), 8)
    path = cache_dir() / engine.record["flatbuffer"]
    images = np.concatenate([_images(4), _images(5)])[:23]
    forward = litert_forward(path, 3, 4)
    first = forward(images[:4])  # one share: one thread has its interpreter
    path.write_bytes(b"not a flatbuffer")  # what another process (or an attacker) may do
    np.testing.assert_array_equal(forward(images)[:4], first)
    # A worker told what the checked file's sha256 was refuses the file as it is now.
    with pytest.raises(ModelError, match="changed after it was checked"):
        litert_forward(path, 1, sha256=engine.forward.sha256)


def test_export_then_audit_the_tflite_and_the_int8_artifact(tmp_path, tiny_model_file):
    from bs4 import BeautifulSoup

    from audit.gate import evaluate, load_rules

    data = make_folder(tmp_path / "data", per_class=8, seed=6)
    f32, int8 = tmp_path / "m.tflite", tmp_path / "m_int8.tflite"
    assert main(["export", str(tiny_model_file), "--tflite", str(f32)]) == 0
    assert main(["export", str(tiny_model_file), "--tflite", str(int8), "--int8",
                 "--calibration", str(data)]) == 0
    side = json.loads((tmp_path / "m_int8.tflite.json").read_text())
    assert side["tflite"]["quantization"] == "int8" and side["classes"] == ["glass", "metal",
                                                                            "paper"]
    # The float artifact audited directly gives the source model's numbers.
    assert main(["run", "--model", str(f32), "--data", str(data), "--out", str(tmp_path / "t"),
                 *FAST]) == 0
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(tmp_path / "k"), *FAST]) == 0
    t = json.loads((tmp_path / "t" / "results.json").read_text())
    k = json.loads((tmp_path / "k" / "results.json").read_text())
    assert t["model"]["engine"]["artifact"] == "tflite"
    assert t["checks"]["per_class"] == k["checks"]["per_class"]
    # Source vs deployed int8, on the same items, with gate paths.
    out = tmp_path / "d"
    assert main(["run", "--model", str(tiny_model_file), "--deployed", str(int8), "--data",
                 str(data), "--out", str(out), "--quiet", "--no-sim"]) == 0
    res = json.loads((out / "results.json").read_text())
    dep = res["checks"]["deployment"]
    assert 0 <= dep["agreement"] <= 1 and dep["n_items"] == res["checks"]["performance"][
        "n_items"]
    assert set(dep["per_class"]) == {"glass", "metal", "paper"}
    assert dep["deployed_model"]["quantization"] == "int8"
    assert dep["n_flips"] == round((1 - dep["agreement"]) * dep["n_items"])
    rules = tmp_path / "r.toml"
    rules.write_text('[[rule]]\nmetric = "deployment.agreement"\nop = ">="\nvalue = 0.0\n'
                     '[[rule]]\nmetric = "deployment.per_class.*.recall_drop"\nop = "<="\n'
                     'value = 1.0\n')
    outcome = evaluate(res, load_rules(rules)[0])
    assert outcome["counts"]["pass"] == 4 and outcome["status"] == "pass"
    html = BeautifulSoup((out / "report.html").read_text(), "html.parser")
    assert html.select_one("#deployment") is not None


def test_a_corrupt_tflite_is_exit_2(tmp_path, tiny_model_file, capsys):
    bad = tmp_path / "bad.tflite"
    assert main(["export", str(tiny_model_file), "--tflite", str(bad)]) == 0
    bad.write_bytes(b"\x00" * 64)
    side = json.loads((tmp_path / "bad.tflite.json").read_text())
    import hashlib

    side["model_sha256"] = hashlib.sha256(bad.read_bytes()).hexdigest()
    (tmp_path / "bad.tflite.json").write_text(json.dumps(side))
    data = make_folder(tmp_path / "data", per_class=4, seed=6)
    capsys.readouterr()
    assert main(["run", "--model", str(bad), "--data", str(data), "--out", str(tmp_path / "o"),
                 *FAST]) == 2
    err = capsys.readouterr().err
    assert "not a loadable TFLite flatbuffer" in err and err.count("\n") == 1
    bare = tmp_path / "bare.tflite"
    bare.write_bytes(b"\x00" * 64)
    assert main(["run", "--model", str(bare), "--data", str(data), "--out", str(tmp_path / "o"),
                 *FAST]) == 2
    assert "not a loadable TFLite flatbuffer" in capsys.readouterr().err  # before its sidecar


def test_an_engine_batch_of_another_width_is_a_model_error_naming_the_file():
    """A batch whose outputs are not (n, classes) is exit 2 naming the model (ci9 of issue
    44 ended in exit 3 when two interpreters read one file's outputs differently)."""
    from audit.core.errors import ModelError
    from audit.pipeline.stages import as_logits

    good = np.zeros((4, 3), np.float32)
    assert as_logits(good, True, "m.tflite", 3)[0].shape == (4, 3)
    with pytest.raises(ModelError, match=r"m.tflite: a batch of its outputs has shape \(4, 6\)"):
        as_logits(np.zeros((4, 6), np.float32), True, "m.tflite", 3)


def test_interpreters_are_freed_when_their_engine_goes_not_by_the_collector(tiny_model_file):
    """No LiteRT interpreter in a reference cycle: the cyclic collector would free it at any
    moment in any thread, and once it did so inside a Dask worker's profiler (which holds
    CPython's thread-list lock) the interpreter's destructor deadlocked the worker."""
    import gc
    import time

    from ai_edge_litert.interpreter import Interpreter

    from model.engines import interpreter, litert_forward

    clf = load_classifier(str(tiny_model_file))
    path = cache_dir() / choose_engine(clf, "litert", _images(), 8).record["flatbuffer"]

    def alive() -> int:
        return sum(isinstance(o, Interpreter) for o in gc.get_objects())

    gc.collect()
    gc.disable()
    try:
        before = alive()
        one = interpreter(path.read_bytes(), 1)
        one.allocate_tensors()  # the wrapped call still works
        forward = litert_forward(path, 2, 1)
        forward(_images()[:6])  # each forward thread makes its own interpreter
        assert alive() >= before + 2
        del one, forward
        for _ in range(50):  # the pool's threads end on their own
            if alive() == before:
                break
            time.sleep(0.05)
        assert alive() == before
    finally:
        gc.enable()
