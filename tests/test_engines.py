"""Forward engines: LiteRT agrees with Keras or the audit falls back, and says so."""

from __future__ import annotations

import json

import numpy as np

from audit.cli import main
from model.engines import cache_dir, check_agreement, choose_engine
from model.predict import compiled_logits, run_batches
from model.store import load_classifier
from tests.conftest import make_folder

FAST = ["--quiet", "--no-sim", "--no-report"]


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


def test_a_corrupted_cached_flatbuffer_is_converted_again(tiny_model_file):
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
    outs = {}
    for engine in ("keras", "auto"):
        cfg = tmp_path / f"{engine}.toml"
        cfg.write_text(f'[run]\nengine = "{engine}"\n[robustness]\ncorruptions = '
                       '["gaussian_noise", "occlusion"]\nseverities = [1, 3]\n')
        assert main(["run", "--config", str(cfg), "--model", str(tiny_model_file), "--data",
                     str(data), "--out", str(tmp_path / engine), *FAST]) == 0
        outs[engine] = json.loads((tmp_path / engine / "results.json").read_text())
    k, a = outs["keras"], outs["auto"]
    assert k["model"]["engine"]["name"] == "keras" and a["model"]["engine"]["name"] == "litert"
    assert a["checks"]["per_class"] == k["checks"]["per_class"]
    assert a["checks"]["robustness"]["gaussian_noise"] == k["checks"]["robustness"][
        "gaussian_noise"]
    la = np.array([i["logits"] for i in a["items"]])
    lk = np.array([i["logits"] for i in k["items"]])
    assert np.abs(la - lk).max() <= a["model"]["engine"]["agreement"]["tolerance"]
