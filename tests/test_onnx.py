"""ONNX models: a PyTorch-style NCHW graph with mean/std normalisation audited end to end
(feature-space scores included), `audit export --onnx` against Keras, and hostile files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from audit.cli import main
from tests.conftest import FAST, load_with_items, make_folder

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

IMAGENET = {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}
CLASSES3 = ["glass", "metal", "paper"]


def torch_style_graph(n_out: int = 3, size: int = 32, input_dims=None, custom: bool = False,
                      seed: int = 0):
    """What ``torch.onnx.export`` gives for a small CNN: NCHW float input with a free
    batch, Conv -> Relu -> GlobalAveragePool -> Flatten -> Gemm -> Relu -> Gemm."""
    rng = np.random.default_rng(seed)
    shapes = {"conv_w": (8, 3, 3, 3), "conv_b": (8,), "fc1_w": (16, 8), "fc1_b": (16,),
              "fc2_w": (n_out, 16), "fc2_b": (n_out,)}
    inits = [numpy_helper.from_array(rng.normal(0, 0.5, s).astype(np.float32), name)
             for name, s in shapes.items()]
    nodes = [helper.make_node("Conv", ["input", "conv_w", "conv_b"], ["c"], strides=[2, 2],
                              pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["c"], ["r"]),
             helper.make_node("GlobalAveragePool", ["r"], ["g"]),
             helper.make_node("Flatten", ["g"], ["f"]),
             helper.make_node("Gemm", ["f", "fc1_w", "fc1_b"], ["h"], transB=1),
             helper.make_node("Relu", ["h"], ["features"]),
             helper.make_node("Gemm", ["features", "fc2_w", "fc2_b"], ["logits"], transB=1)]
    if custom:
        nodes.insert(1, helper.make_node("Backdoor", ["c"], ["c2"], domain="com.example.evil"))
        nodes[2].input[0] = "c2"
    graph = helper.make_graph(
        nodes, "torchish",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT,
                                       input_dims or ["batch", 3, size, size])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["batch", n_out])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]
                              + ([helper.make_opsetid("com.example.evil", 1)] if custom else []))
    model.ir_version = 9
    return model


def write_model(path: Path, model, sidecar: dict | None = None, **onnx_table) -> Path:
    onnx.save(model, str(path))
    if sidecar is None:
        sidecar = {"format_version": 1, "format": "onnx", "classes": CLASSES3,
                   "image_size": 32, "preprocessing": "unit",
                   "onnx": {"layout": "NCHW", **IMAGENET, "output": "logits",
                            "features": "auto", **onnx_table}}
    Path(str(path) + ".json").write_text(json.dumps(sidecar))
    return path


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_folder(tmp_path_factory.mktemp("onnx") / "data", per_class=12, seed=3)


def test_a_pytorch_style_nchw_graph_is_audited_with_feature_scores(tmp_path, data):
    from model.onnx_graph import prepare_pixels, read_spec

    path = write_model(tmp_path / "torch.onnx", torch_style_graph())
    out = tmp_path / "out"
    assert main(["run", "--model", str(path), "--data", str(data), "--out", str(out),
                 *FAST]) == 0
    res = load_with_items(out)
    engine = res["model"]["engine"]
    assert engine["name"] == "onnxruntime" and engine["layout"] == "NCHW"
    assert engine["features"] == "features"  # the input of the last Gemm
    assert res["model"]["features"]["status"] == "fitted"
    assert res["model"]["features"]["dim"] == 16
    rows = [i for i in res["items"] if i["split"] == "eval"]
    assert all(np.isfinite(r["score.mahalanobis"]) and np.isfinite(r["score.knn"])
               for r in rows)
    assert any("does not pin the model's sha256" in a for a in res["model"]["assumptions"])
    assert any("Grad-CAM not run: a .onnx artifact" in w for w in res["warnings"])
    # The logits are the graph's on pixels scaled to [0, 1], normalised with ImageNet's
    # mean/std and transposed to NCHW: recomputed here with onnxruntime directly.
    import onnxruntime as ort

    from model.data import decode_image

    first = rows[0]
    pixels = decode_image(str(data / first["path"]), 32)[None]
    spec = read_spec(json.loads(Path(str(path) + ".json").read_text()), path)
    x = prepare_pixels(pixels, "unit", spec)
    expected = (pixels / 255.0 - np.array(IMAGENET["mean"])) / np.array(IMAGENET["std"])
    np.testing.assert_allclose(x, expected.transpose(0, 3, 1, 2), rtol=1e-5, atol=1e-5)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    logits = session.run(["logits"], {"input": x})[0][0]
    np.testing.assert_allclose(first["logits"], logits, atol=1e-4)


def test_outputs_do_not_depend_on_batch_or_workers(tmp_path):
    from model.engines import build_engine
    from model.onnx_graph import onnx_forward
    from model.store import load_classifier

    path = write_model(tmp_path / "m.onnx", torch_style_graph())
    clf = load_classifier(path)
    images = np.random.default_rng(0).integers(0, 256, (23, 32, 32, 3)).astype(np.float32)
    whole = build_engine(clf, "auto", 1).forward(images)
    for threads, micro in ((2, 4), (3, 5), (1, 1)):
        forward = onnx_forward(clf.graph, "unit", threads, micro)
        np.testing.assert_allclose(forward(images), whole, atol=1e-5)
        np.testing.assert_allclose(np.concatenate([forward(images[:7]), forward(images[7:])]),
                                   whole, atol=1e-5)


def test_export_to_onnx_audits_like_the_keras_model(tmp_path, tiny_model_file, data):
    out = tmp_path / "m.onnx"
    assert main(["export", str(tiny_model_file), "--onnx", str(out), "--calibration",
                 str(data), "--quiet"]) == 0
    side = json.loads((tmp_path / "m.onnx.json").read_text())
    assert side["format"] == "onnx" and side["onnx"]["agreement"]["agrees"]
    assert side["preprocessing"] == "raw" and side["onnx"]["layout"] == "NHWC"
    runs = {}
    for name, model in (("onnx", out), ("keras", tiny_model_file)):
        assert main(["run", "--model", str(model), "--data", str(data), "--out",
                     str(tmp_path / name), *FAST]) == 0
        runs[name] = json.loads((tmp_path / name / "results.json").read_text())
    assert runs["onnx"]["model"]["engine"]["name"] == "onnxruntime"
    assert runs["onnx"]["checks"]["per_class"] == runs["keras"]["checks"]["per_class"]
    assert runs["onnx"]["model"]["engine"]["features"]  # found: the last MatMul's input
    assert runs["onnx"]["model"]["features"]["status"] == \
        runs["keras"]["model"]["features"]["status"]
    # ... and as the deployed artifact beside its source: every item agrees.
    assert main(["run", "--model", str(tiny_model_file), "--deployed", str(out), "--data",
                 str(data), "--out", str(tmp_path / "dep"), *FAST]) == 0
    dep = json.loads((tmp_path / "dep" / "results.json").read_text())["checks"]["deployment"]
    assert dep["agreement"] == 1.0 and dep["deployed_model"]["format"] == "onnx"


def _external(model, location: str):
    from onnx.external_data_helper import set_external_data

    tensor = model.graph.initializer[0]
    set_external_data(tensor, location=location)
    tensor.ClearField("raw_data")
    return model


def _no_outputs(model):
    del model.graph.output[:]
    return model


HOSTILE = {
    "random bytes": (lambda p: p.write_bytes(np.random.default_rng(1).bytes(4096)),
                     "not a loadable ONNX model"),
    "truncated": (lambda p: p.write_bytes(torch_style_graph().SerializeToString()[:300]),
                  "not a"),
    "custom op": (lambda p: onnx.save(torch_style_graph(custom=True), str(p)),
                  "custom operator com.example.evil.Backdoor"),
    "external data outside": (lambda p: onnx.save(_external(torch_style_graph(),
                                                            "../../etc/passwd"), str(p)),
                              "outside the model's folder"),
    "external data absolute": (lambda p: onnx.save(_external(torch_style_graph(),
                                                             "/etc/passwd"), str(p)),
                               "outside the model's folder"),
    "external data too short": (lambda p: (p.with_name("w.bin").write_bytes(b"\0" * 8),
                                           onnx.save(_external(torch_style_graph(), "w.bin"),
                                                     str(p))),
                                ("external data", "not a valid ONNX graph", "cannot run")),
    "dynamic image dims": (lambda p: onnx.save(torch_style_graph(
        input_dims=["batch", 3, "h", "w"]), str(p)), "only the batch dimension may be free"),
    "wrong image dims": (lambda p: onnx.save(torch_style_graph(input_dims=[1, 3, 64, 64]),
                                             str(p)), "not the sidecar's (batch, 3, 32, 32)"),
    "NHWC graph, NCHW sidecar": (lambda p: onnx.save(torch_style_graph(
        input_dims=["batch", 32, 32, 3]), str(p)), "that is NHWC, but the sidecar says NCHW"),
    "no outputs": (lambda p: onnx.save(_no_outputs(torch_style_graph()), str(p)),
                   "the graph has no outputs"),
    "five outputs for three classes": (lambda p: onnx.save(torch_style_graph(n_out=5), str(p)),
                                       "not (batch, 3) for the sidecar's 3 classes"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_a_hostile_onnx_file_is_exit_2_before_any_audit_work(tmp_path, data, capsys, case):
    make, expected = HOSTILE[case]
    path = tmp_path / "models" / "m.onnx"
    path.parent.mkdir()
    make(path)
    Path(str(path) + ".json").write_text(json.dumps(
        {"format_version": 1, "format": "onnx", "classes": CLASSES3, "image_size": 32,
         "preprocessing": "unit", "onnx": {"layout": "NCHW", **IMAGENET}}))
    out = tmp_path / "out"
    assert main(["run", "--model", str(path), "--data", str(data), "--out", str(out),
                 *FAST]) == 2
    err = capsys.readouterr().err
    expected = (expected,) if isinstance(expected, str) else expected
    assert any(e in err for e in expected) and str(path) in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


@pytest.mark.parametrize("sidecar, expected", [
    (None, "needs its sidecar m.onnx.json"),
    ({"layout": "CHWN"}, "'onnx.layout' must be one of"),
    ({"layout": "NCHW", "std": [0.2, 0.0, 0.2]}, "'onnx.std' must be 3 finite numbers"),
    ({"layout": "NCHW", "output": "softmax"}, "'onnx.output' must be one of"),
    ({"layout": "NCHW", "features": "no_such_tensor"}, "features tensor 'no_such_tensor'"),
    ({"layout": "NCHW", "rescale": 2}, "unknown key(s) in the 'onnx' table: rescale"),
])
def test_a_bad_onnx_sidecar_is_exit_2(tmp_path, data, capsys, sidecar, expected):
    path = tmp_path / "m.onnx"
    onnx.save(torch_style_graph(), str(path))
    if sidecar is not None:
        Path(str(path) + ".json").write_text(json.dumps(
            {"format_version": 1, "classes": CLASSES3, "image_size": 32,
             "preprocessing": "unit", "onnx": sidecar}))
    assert main(["run", "--model", str(path), "--data", str(data), "--out",
                 str(tmp_path / "out"), *FAST]) == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err


def test_no_features_tensor_means_feature_checks_not_run_with_the_reason(tmp_path, data):
    path = write_model(tmp_path / "m.onnx", torch_style_graph(), features=None)
    out = tmp_path / "out"
    assert main(["run", "--model", str(path), "--data", str(data), "--out", str(out),
                 *FAST]) == 0
    feats = json.loads((out / "results.json").read_text())["model"]["features"]
    assert feats["status"] == "not_run" and "onnx.features = null" in feats["reason"]


def _declared_classes(model, n: int):
    model.graph.output[0].type.tensor_type.shape.dim[1].dim_value = n
    return model


def _collapsed(model):
    """The logits averaged over the batch: one row whatever the batch (declared per image)."""
    g = model.graph
    g.node[-1].output[0] = "per_image"
    g.node.append(helper.make_node("ReduceMean", ["per_image"], ["logits"], axes=[0],
                                   keepdims=1))
    return model


def _constant_features(model):
    for init in model.graph.initializer:
        if init.name == "fc1_w":
            init.CopyFrom(numpy_helper.from_array(np.zeros((16, 8), np.float32), "fc1_w"))
    return model


@pytest.mark.parametrize("make, needle", [
    (lambda: _declared_classes(torch_style_graph(n_out=2), 3), "has shape (2, 2)"),
    (lambda: _collapsed(torch_style_graph()), "has shape (1, 3)"),
])
def test_a_graph_whose_real_output_differs_from_its_declaration_is_exit_2(tmp_path, data,
                                                                          capsys, make,
                                                                          needle):
    """Issue 42: the sidecar and the declared dims said (batch, 3); what the graph really
    gives is checked on two images before the audit (was exit 3)."""
    path = write_model(tmp_path / "liar.onnx", make())
    capsys.readouterr()
    assert main(["run", "--model", str(path), "--data", str(data), "--out",
                 str(tmp_path / "out"), *FAST]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "liar.onnx" in err[0] and needle in err[0], err
    assert not (tmp_path / "out").exists()


def test_constant_features_are_audited_not_a_crash(tmp_path, data):
    """Issue 42: features that are the same for every image (exit 3 in the hostile round)."""
    path = write_model(tmp_path / "flat.onnx", _constant_features(torch_style_graph()))
    assert main(["run", "--model", str(path), "--data", str(data), "--out",
                 str(tmp_path / "out"), *FAST]) == 0
    res = load_with_items(tmp_path / "out")
    assert res["model"]["features"]["status"] in ("complete", "not_run")
    assert np.ptp(np.array([i["proba"] for i in res["items"]]), axis=0).max() < 1e-6
