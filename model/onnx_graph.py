"""ONNX models: the sidecar that says how to feed a graph, the checks a graph passes
before any audit work, and ONNX Runtime (CPU execution provider) as a forward engine.

An ONNX file does not say how its pixels were prepared, so a ``.onnx`` model needs its
sidecar ``X.onnx.json`` (written by ``audit export --onnx`` or by hand)::

    {"format_version": 1, "format": "onnx", "classes": [...], "image_size": 224,
     "preprocessing": "unit",
     "onnx": {"layout": "NCHW", "mean": [0.485, 0.456, 0.406],
              "std": [0.229, 0.224, 0.225], "output": "logits", "features": "auto"}}

Pixels in [0, 255] are scaled by ``preprocessing`` (:data:`model.preprocess.SCALING`),
then normalised per channel, ``(x - mean) / std``, then laid out as ``layout``.
``output`` says whether the graph's first output is logits or probabilities.
``features`` names the tensor of penultimate activations that the feature-space checks
read ("auto": the first input of the graph's last ``Gemm`` or ``MatMul`` node; null:
none); it is added to the graph as an extra output, as the LiteRT engine's flatbuffer
has one. Nothing is guessed: a graph whose input or output does not fit the sidecar is
refused before the audit starts.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from audit.core.errors import ModelError

LAYOUTS = ("NCHW", "NHWC")
OUTPUT_KINDS = ("logits", "probabilities")
#: Operator domains ONNX Runtime's CPU provider implements; any other is a custom op.
KNOWN_DOMAINS = frozenset({"", "ai.onnx", "ai.onnx.ml", "com.microsoft"})
_PIP_HINT = "pip install 'waste-audit[onnx]' (onnx and onnxruntime)"
#: ONNX element type 1 is float32.
_FLOAT = 1


@dataclass(frozen=True)
class OnnxSpec:
    """How to feed a graph, read from the sidecar's ``onnx`` table."""

    layout: str = "NHWC"
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    output: str = "logits"
    features: str | None = "auto"


@dataclass
class Graph:
    """A checked graph, ready for ONNX Runtime.

    ``model_bytes`` is the serialised graph with the features tensor added as an output
    (external data inlined); ``batch`` the fixed batch size of the input, or None."""

    model_bytes: bytes
    input_name: str
    output_name: str
    features_name: str | None
    feature_dim: int
    n_outputs: int
    batch: int | None
    side: int  # the square input's side, pixels
    spec: OnnxSpec
    features_note: str  # how the features tensor was found, or why there is none


def _need(module: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise ModelError(f"auditing an ONNX model needs the {module} package",
                         _PIP_HINT) from None


def read_spec(meta: dict, side: Path) -> OnnxSpec:
    """The sidecar's ``onnx`` table, checked (ModelError repeating the bad value)."""
    table = meta.get("onnx")
    if not isinstance(table, dict):
        raise ModelError(f"{side}: an ONNX model's sidecar needs an 'onnx' table (layout "
                         "NCHW/NHWC, mean, std, output logits/probabilities)",
                         "see README, 'Bring your own model', for a torchvision/timm sidecar")
    unknown = sorted(set(table) - {"layout", "mean", "std", "output", "features", "input",
                                    "source_model", "source_sha256", "exported_at", "opset",
                                    "converter", "agreement"})
    if unknown:
        raise ModelError(f"{side}: unknown key(s) in the 'onnx' table: {', '.join(unknown)}",
                         "expected layout, mean, std, output, features")
    layout = table.get("layout")
    if layout not in LAYOUTS:
        raise ModelError(f"{side}: 'onnx.layout' must be one of {LAYOUTS}. "
                         f"Received `layout={layout!r}`",
                         "NCHW for PyTorch exports, NHWC for TensorFlow ones")
    output = table.get("output", "logits")
    if output not in OUTPUT_KINDS:
        raise ModelError(f"{side}: 'onnx.output' must be one of {OUTPUT_KINDS}. "
                         f"Received `output={output!r}`", "say what the graph's output is")
    vectors = {}
    for key, default, positive in (("mean", (0.0,) * 3, False), ("std", (1.0,) * 3, True)):
        value = table.get(key, list(default))
        ok = isinstance(value, list) and len(value) == 3 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
            and (v > 0 or not positive) for v in value)
        if not ok:
            raise ModelError(f"{side}: 'onnx.{key}' must be 3 finite numbers (one per RGB "
                             f"channel{', each > 0' if positive else ''}). "
                             f"Received `{key}={str(value)[:60]}`",
                             "ImageNet's are mean [0.485, 0.456, 0.406], "
                             "std [0.229, 0.224, 0.225]")
        vectors[key] = tuple(float(v) for v in value)
    features = table.get("features", "auto")
    if features is not None and not (isinstance(features, str) and features):
        raise ModelError(f"{side}: 'onnx.features' must be a tensor name, \"auto\" or null. "
                         f"Received `features={features!r}`", "name the penultimate tensor")
    return OnnxSpec(layout, vectors["mean"], vectors["std"], output, features)


def _tensors(graph) -> Iterator:
    """Every tensor a graph holds: initializers and attribute tensors, subgraphs too."""
    yield from graph.initializer
    for sparse in graph.sparse_initializer:
        yield sparse.values
        yield sparse.indices
    for node in graph.node:
        for attr in node.attribute:
            if attr.HasField("t"):
                yield attr.t
            yield from attr.tensors
            if attr.HasField("g"):
                yield from _tensors(attr.g)
            for g in attr.graphs:
                yield from _tensors(g)


def _check_external_data(model, path: Path) -> bool:
    """External data files must lie inside the model's folder (no absolute path, no
    ``..``, no link out of it) and exist; True when there are any."""
    folder = path.resolve().parent
    found = False
    for tensor in _tensors(model.graph):
        if tensor.data_location != 1:  # TensorProto.EXTERNAL
            continue
        found = True
        location = next((e.value for e in tensor.external_data if e.key == "location"), "")
        target = (folder / location).resolve()
        if not location or Path(location).is_absolute() or not target.is_relative_to(folder):
            raise ModelError(f"{path}: tensor {tensor.name!r} reads external data from "
                             f"{location!r}, outside the model's folder",
                             "refused: an ONNX file may only read data files beside it")
        if not target.is_file():
            raise ModelError(f"{path}: tensor {tensor.name!r} needs its external data file "
                             f"{location!r}, which does not exist",
                             "copy the data file beside the model")
    return found


def _check_domains(model, path: Path) -> None:
    local = {f.domain for f in model.functions}

    def nodes(graph):
        for node in graph.node:
            yield node
            for attr in node.attribute:
                if attr.HasField("g"):
                    yield from nodes(attr.g)
                for g in attr.graphs:
                    yield from nodes(g)

    for node in nodes(model.graph):
        if node.domain not in KNOWN_DOMAINS and node.domain not in local:
            raise ModelError(f"{path}: node {node.name or node.op_type!r} is the custom "
                             f"operator {node.domain}.{node.op_type}, which ONNX Runtime's "
                             "CPU provider does not have",
                             "export the model with standard ONNX operators only")


def _dims(value_info) -> list[int | str | None]:
    """A value's shape: an int per fixed dimension, the symbol (or None) per free one."""
    tensor = value_info.type.tensor_type
    if not tensor.HasField("shape"):
        return []
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or None)
            for d in tensor.shape.dim]


def _check_input(value_info, spec: OnnxSpec, size: int, path: Path) -> int | None:
    """The input's fixed batch size (None: free); ModelError unless it is a float32
    (batch, 3, size, size) or (batch, size, size, 3) tensor as the sidecar says."""
    if value_info.type.tensor_type.elem_type != _FLOAT:
        raise ModelError(f"{path}: input {value_info.name!r} is not float32",
                         "export the model with a float32 image input")
    dims = _dims(value_info)
    want = [3, size, size] if spec.layout == "NCHW" else [size, size, 3]
    shown = "(" + ", ".join(str(d) for d in dims) + ")"
    if len(dims) != 4 or dims[1:] != want:
        other = [size, size, 3] if spec.layout == "NCHW" else [3, size, size]
        why = (f"; that is {'NHWC' if spec.layout == 'NCHW' else 'NCHW'}, "
               f"but the sidecar says {spec.layout}") if dims[1:] == other else ""
        free = any(not isinstance(d, int) for d in dims[1:])
        raise ModelError(
            f"{path}: input {value_info.name!r} has dims {shown}, not the sidecar's "
            f"(batch, {', '.join(map(str, want))}){why}"
            + ("; only the batch dimension may be free" if free else ""),
            "fix the sidecar's layout/image_size, or export with fixed image dims")
    batch = dims[0]
    return batch if isinstance(batch, int) and batch > 0 else None


def _find_features(model, spec: OnnxSpec, path: Path) -> tuple[str | None, str]:
    if spec.features is None:
        return None, "the sidecar names no features tensor (onnx.features = null)"
    names = {o for node in model.graph.node for o in node.output}
    names |= {i.name for i in model.graph.input}
    if spec.features != "auto":
        if spec.features not in names:
            raise ModelError(f"{path}: the sidecar's features tensor {spec.features!r} is "
                             "not in the graph",
                             "name a node output, or set onnx.features to \"auto\" or null")
        return spec.features, f"the sidecar's tensor {spec.features!r}"
    last = [n for n in model.graph.node if n.op_type in ("Gemm", "MatMul")]
    if not last:
        return None, "the graph has no Gemm or MatMul node to read features before"
    node = last[-1]
    return node.input[0], (f"the input of the last {node.op_type} node "
                           f"({node.name or node.output[0]!r})")


def check_graph(path: Path, meta: dict, side: Path) -> Graph:
    """Parse and check ``path`` against its sidecar ``meta`` and make it ready to run.

    Raises
    ------
    ModelError
        Not an ONNX file; custom operators; external data outside the model's folder;
        an input that is not one float32 image tensor of the sidecar's layout and size;
        a first output that is not (batch, n_classes); a graph ONNX Runtime refuses.
    """
    onnx = _need("onnx")
    spec = read_spec(meta, side)
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # protobuf raises DecodeError, RuntimeError, ValueError
        first = (str(exc).splitlines() or [type(exc).__name__])[0][:120]
        raise ModelError(f"{path}: not a loadable ONNX model ({first})",
                         "export it again (torch.onnx.export, tf2onnx or `audit export`)"
                         ) from None
    if not model.graph.node or not model.opset_import:
        raise ModelError(f"{path}: not a loadable ONNX model (no graph or no opset)",
                         "export it again (torch.onnx.export, tf2onnx or `audit export`)")
    _check_domains(model, path)
    if _check_external_data(model, path):
        from onnx.external_data_helper import load_external_data_for_model

        try:
            load_external_data_for_model(model, str(path.resolve().parent))
        except Exception as exc:  # a short file, a bad offset: onnx raises several types
            first = (str(exc).splitlines() or [type(exc).__name__])[0][:120]
            raise ModelError(f"{path}: its external data cannot be read ({first})",
                             "copy the model's data files beside it again") from None
    try:
        onnx.checker.check_model(model)
    except Exception as exc:  # ValidationError, or a C++ error for a broken proto
        first = (str(exc).splitlines() or [type(exc).__name__])[0][:160]
        raise ModelError(f"{path}: not a valid ONNX graph ({first})",
                         "export it again with a current exporter") from None
    initializers = {t.name for t in model.graph.initializer}
    inputs = [i for i in model.graph.input if i.name not in initializers]
    if len(inputs) != 1:
        raise ModelError(f"{path}: the graph has {len(inputs)} inputs "
                         f"({', '.join(i.name for i in inputs)[:80]}), not one image tensor",
                         "export the classifier with a single image input")
    batch = _check_input(inputs[0], spec, int(meta["image_size"]), path)
    n_classes = len(meta["classes"])
    if not model.graph.output:
        raise ModelError(f"{path}: the graph has no outputs",
                         "audit a classifier with one logit/probability vector output")
    out = model.graph.output[0]
    dims = _dims(out)
    if len(dims) != 2 or dims[1] != n_classes:
        raise ModelError(f"{path}: output {out.name!r} has dims "
                         f"({', '.join(str(d) for d in dims)}), not (batch, {n_classes}) "
                         f"for the sidecar's {n_classes} classes",
                         "audit a classifier with one logit/probability vector output")
    features, note = _find_features(model, spec, path)
    if features is not None and features not in {o.name for o in model.graph.output}:
        model.graph.output.append(onnx.helper.make_tensor_value_info(features, _FLOAT, None))
    graph = Graph(model.SerializeToString(), inputs[0].name, out.name, features, 0,
                  n_classes, batch, int(meta["image_size"]), spec, note)
    # One forward pass of two different images now: a graph ONNX Runtime cannot run, whose
    # output is not (2, n_classes) whatever it declares, or whose features are not one
    # vector per image, is refused (or its features left out) before any audit work.
    try:
        size = graph.side
        probe = np.stack([np.zeros((size, size, 3), np.float32),
                          np.random.default_rng(0).uniform(0, 255, (size, size, 3))])
        _, feats = session_forward(graph, 2).both(probe.astype(np.float32))
    except ModelError as exc:
        raise ModelError(f"{path}: {exc.message}", exc.hint) from None
    except Exception as exc:  # onnxruntime raises its own many exception types
        first = (str(exc).splitlines() or [type(exc).__name__])[0][:160]
        raise ModelError(f"{path}: ONNX Runtime cannot run this graph ({first})",
                         "check it opens in onnxruntime on the CPU provider") from None
    if feats is not None:
        if feats.ndim != 2 or feats.shape[0] != 2:
            graph.features_name, graph.features_note = None, (
                f"{note} is not one vector per image (shape {tuple(feats.shape)})")
        else:
            graph.feature_dim = int(feats.shape[1])
    return graph


def make_session(model_bytes: bytes, threads: int = 1):
    """An ONNX Runtime session on the CPU execution provider with ``threads`` intra-op
    threads (one per worker: :class:`model.shares.Shares` runs a share per core)."""
    ort = _need("onnxruntime")
    options = ort.SessionOptions()
    options.intra_op_num_threads = max(1, int(threads))
    options.inter_op_num_threads = 1
    options.log_severity_level = 3  # errors only: its warnings are not the user's to act on
    return ort.InferenceSession(model_bytes, options, providers=["CPUExecutionProvider"])


def prepare_pixels(pixels: np.ndarray, preprocessing: str, spec: OnnxSpec) -> np.ndarray:
    """Raw RGB pixels (n, s, s, 3) in [0, 255] -> the graph's float32 input: scaled by
    ``preprocessing``, normalised per channel, in ``spec.layout``."""
    from model.preprocess import SCALING

    divisor, offset = SCALING[preprocessing]
    x = np.asarray(pixels, np.float32)
    if divisor != 1.0 or offset:
        x = x / np.float32(divisor) + np.float32(offset)
    if spec.mean != (0.0, 0.0, 0.0) or spec.std != (1.0, 1.0, 1.0):
        x = (x - np.asarray(spec.mean, np.float32)) / np.asarray(spec.std, np.float32)
    if spec.layout == "NCHW":
        x = x.transpose(0, 3, 1, 2)
    return np.ascontiguousarray(x, np.float32)


def session_forward(graph: Graph, micro_batch: int, preprocessing: str = "raw"):
    """A forward function over ``graph`` (thread-safe: ONNX Runtime's ``run`` is): any
    batch of raw pixels in, run ``micro_batch`` images per call (the last call
    zero-padded) so that an item's outputs do not depend on the batch it falls in.
    Called, it gives the first output; ``.both`` gives (it, features or None)."""
    from model.predict import TwoOutputs

    session = make_session(graph.model_bytes)
    step = graph.batch or micro_batch
    names = [graph.output_name] + ([graph.features_name] if graph.features_name else [])

    def both(pixels) -> tuple[np.ndarray, np.ndarray | None]:
        x = prepare_pixels(pixels, preprocessing, graph.spec)
        n = len(x)
        if not n:
            return (np.zeros((0, graph.n_outputs), np.float32),
                    np.zeros((0, graph.feature_dim), np.float32) if graph.features_name
                    else None)
        if n % step:
            x = np.concatenate([x, np.zeros((step - n % step, *x.shape[1:]), np.float32)])
        parts = [session.run(names, {graph.input_name: x[i : i + step]})
                 for i in range(0, len(x), step)]
        for part in parts:  # what the graph produced, not what it declared
            got = tuple(np.shape(part[0]))
            if got != (step, graph.n_outputs):
                raise ModelError(f"the graph's output {graph.output_name!r} has shape {got} "
                                 f"for a batch of {step}, not ({step}, {graph.n_outputs}) "
                                 f"as its sidecar's {graph.n_outputs} classes need",
                                 "export the classifier with one row of class scores per "
                                 "image")
        out = np.concatenate([p[0] for p in parts])[:n].astype(np.float32)
        feats = np.concatenate([p[1] for p in parts])[:n].astype(np.float32) \
            if graph.features_name else None
        return out, feats

    return TwoOutputs(both, graph.feature_dim)


def onnx_forward(graph: Graph, preprocessing: str, threads: int | None = None,
                 micro_batch: int | None = None):
    """:class:`model.shares.Shares` of one single-threaded session per worker thread
    (default: one per core), ``micro_batch`` images per call (default: as LiteRT)."""
    from model.shares import Shares, micro_batch_for

    step = micro_batch or micro_batch_for(graph.side)
    return Shares(lambda: session_forward(graph, step, preprocessing=preprocessing),
                  threads or os.cpu_count() or 1, graph.batch or step, graph.feature_dim)


def exported_graph(model_bytes: bytes, has_logits: bool, n_classes: int, side: int) -> Graph:
    """What :func:`export_onnx` wrote, as a :class:`Graph` to run (raw NHWC pixels in, no
    features output) before it is saved and checked like any other ONNX model."""
    import onnx

    graph = onnx.load_from_string(model_bytes).graph
    spec = OnnxSpec(layout="NHWC", output="logits" if has_logits else "probabilities",
                    features=None)
    return Graph(model_bytes, graph.input[0].name, graph.output[0].name, None, 0, n_classes,
                 None, side, spec, "")


def export_onnx(clf, opset: int = 17) -> tuple[bytes, bool]:
    """The ONNX graph of a Keras classifier as a robot would run it: raw RGB pixels
    (n, s, s, 3) in [0, 255] in (preprocessing inside), logits out (or the model's own
    probabilities when there is no softmax to read under), converted by tf2onnx; and
    whether its outputs are logits.

    The ``tf.function`` is frozen first (its variables made constants): tf2onnx left a
    ``Normalization`` layer's statistics as graph inputs otherwise.

    Raises
    ------
    ModelError
        tf2onnx missing, or the conversion failed (the converter's reason).
    """
    import logging

    import tensorflow as tf

    from model.logits_graph import logits_model, quietly
    from model.predict import softmax_head

    try:
        import tf2onnx
    except ImportError:
        raise ModelError("`audit export --onnx` needs the tf2onnx package",
                         "pip install 'waste-audit[onnx]'") from None
    from tensorflow.python.framework.convert_to_constants import (
        convert_variables_to_constants_v2,
    )

    for name in ("tf2onnx", "tensorflow"):
        logging.getLogger(name).setLevel(logging.ERROR)
    size = clf.image_size
    keras_model = logits_model(clf.model, clf.preprocessing, size)
    spec = (tf.TensorSpec((None, size, size, 3), tf.float32, name="pixels"),)

    @tf.function(input_signature=spec)
    def logits(pixels):
        return keras_model(pixels, training=False)

    def convert():
        frozen = convert_variables_to_constants_v2(logits.get_concrete_function())
        proto, _ = tf2onnx.convert.from_graph_def(
            frozen.graph.as_graph_def(), input_names=[t.name for t in frozen.inputs],
            output_names=[t.name for t in frozen.outputs], opset=opset)
        return proto

    try:
        proto = quietly(convert)
    except Exception as exc:  # the converter raises many unrelated types
        first = (str(exc).splitlines() or [type(exc).__name__])[0][:160]
        raise ModelError(f"{clf.path}: tf2onnx could not convert the model ({first})",
                         "export to .tflite instead, or report the converter's failure"
                         ) from None
    return proto.SerializeToString(), softmax_head(clf.model)[0] is not None
