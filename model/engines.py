"""Forward engines behind one interface: ``keras`` and ``litert``.

An engine maps raw RGB pixels (n, s, s, 3) in [0, 255] to the model's logits
(or its probabilities when it has no softmax to read under), float32, batch by
batch. ``keras`` is the model in one ``tf.function``. ``litert`` is the same
computation (preprocessing included) converted once to a float32 TFLite
flatbuffer and run by LiteRT's interpreter with XNNPACK, about 3x faster on
this kind of CPU. Each core gets its own single-threaded interpreter and a
share of every batch (:func:`litert_forward`). The flatbuffer is cached by the model's sha256
in the user's cache folder, never beside the model.

Before an audit uses ``litert``, :func:`check_agreement` compares it with
Keras on the calibration items: the same arg-max on every item and the largest
logit difference under a tolerance, else the audit falls back to Keras and
says why. Results therefore do not depend on the engine beyond that tolerance.
"""

from __future__ import annotations

import hashlib
import os
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model.logits_graph import logits_model, quietly
from model.shares import Shares, micro_batch_for

if TYPE_CHECKING:
    from model.predict import TwoOutputs

ENGINES = ("auto", "keras", "litert")
#: Largest |logit difference| between an engine and Keras that still counts as agreement.
DEFAULT_TOLERANCE = 1e-3
CONVERTER_VERSION = 3  # part of the cache key: bump when the conversion changes


@dataclass
class Engine:
    """A forward function and what is known about how it was chosen."""

    name: str
    forward: Callable
    has_logits: bool
    record: dict = field(default_factory=dict)

    @property
    def feature_dim(self) -> int:
        """Length of the penultimate features the forward's ``both`` returns (0: none)."""
        return int(getattr(self.forward, "feature_dim", 0) or 0)

    @property
    def micro_batch(self) -> int | None:
        """Images per forward call that suit this engine; None: any batch."""
        return getattr(self.forward, "micro_batch", None)

    def map_shares(self, fn: Callable[[slice, Callable], object], n: int) -> list:
        """``fn(share, forward)`` over shares of a batch of ``n`` items, on the
        engine's worker threads (:class:`Shares`), or as one share here."""
        if isinstance(self.forward, Shares):
            return self.forward.map(fn, n)
        return [fn(slice(0, n), self.forward)]


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(os.environ.get("WASTE_AUDIT_CACHE", Path(base) / "waste-audit")) / "litert"


def flatbuffer(model, preprocessing: str, image_size: int,
               representative: np.ndarray | None = None, features: bool = False) -> bytes:
    """:func:`logits_model` converted to TFLite: float32, or full integer with
    ``representative`` images (n, s, s, 3) to calibrate on (int8 weights and
    activations, uint8 pixel input, float32 logits out). ``features`` adds the
    penultimate features as a second output (the audit's cached engine; an
    exported artifact has the logits only, as a robot runs it)."""
    import tensorflow as tf

    converter = tf.lite.TFLiteConverter.from_keras_model(
        logits_model(model, preprocessing, image_size, features))
    if representative is not None:
        def samples():
            for k in range(len(representative)):
                yield [representative[k : k + 1].astype(np.float32)]

        converter.optimizations = [tf.lite.Optimize.DEFAULT]
        converter.representative_dataset = samples
        converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS_INT8]
        converter.inference_input_type = tf.uint8
        converter.inference_output_type = tf.float32
    return quietly(converter.convert)


def convert(model, preprocessing: str, image_size: int, key: str) -> tuple[Path, bytes]:
    """The cached float32 TFLite flatbuffer of :func:`logits_model` (converted on first
    use): its path and its bytes, read once.

    ``key`` names the model (its sha256 and how it is read); a cached file whose
    own sha256 no longer matches its record is converted again. The bytes returned are
    the ones every interpreter of the audit is made from: the file may change after
    this (another audit, an attacker), the audit's engine does not.
    """
    from audit.core.files import atomic_write_bytes

    path = cache_dir() / f"{key}-v{CONVERTER_VERSION}.tflite"
    digest = path.with_suffix(".sha256")
    try:
        flat, recorded = path.read_bytes(), digest.read_text().strip()
    except (OSError, UnicodeDecodeError):
        flat, recorded = b"", None
    if recorded and hashlib.sha256(flat).hexdigest() == recorded:
        return path, flat
    flat = flatbuffer(model, preprocessing, image_size, features=True)
    atomic_write_bytes(path, flat)
    atomic_write_bytes(digest, hashlib.sha256(flat).hexdigest().encode())
    return path, flat


def interpreter(flat: bytes, threads: int):
    """A LiteRT interpreter over flatbuffer bytes (never a path: what it runs is what
    was read, and checked, once)."""
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ModuleNotFoundError:  # TensorFlow's own (deprecated) interpreter
        import tensorflow as tf

        Interpreter = tf.lite.Interpreter  # noqa: N806
    from audit.core.tf_quiet import quiet_call

    interp = quiet_call(Interpreter, model_content=flat, num_threads=threads)
    # Where the delegate is created. Through a weak reference: the interpreter holding a
    # closure over itself was a reference cycle, so it was freed by the cyclic collector,
    # at any moment in any thread; once that was inside Dask's worker profiler
    # (sys._current_frames, which holds CPython's thread-list lock), and the interpreter's
    # destructor, releasing the GIL there, deadlocked the worker with a thread starting.
    me, allocate = weakref.ref(interp), type(interp).allocate_tensors
    interp.allocate_tensors = lambda: quiet_call(allocate, me())
    return interp


def _outputs(interp) -> tuple[dict, dict | None]:
    """(logits output, features output or None) of an interpreter. Two outputs of
    different widths: the narrower is the logits (:func:`logits_model` builds the class
    scores beside the wider penultimate features), decided from the shapes alone, so every
    interpreter of one file (one per core) agrees; of one width: the signature's order
    (output_0 the logits), by tensor details."""
    details = interp.get_output_details()
    if len(details) == 1:
        return details[0], None
    a, b = details[:2]
    if a["shape"][-1] != b["shape"][-1]:
        # Not the signature first: getting a signature runner can fail in one thread and
        # not another, and the two rules disagreed on an int8 file (ci9 of issue 44).
        return (a, b) if a["shape"][-1] < b["shape"][-1] else (b, a)
    try:
        from audit.core.tf_quiet import quiet_call

        # A signature runner allocates its subgraph: where LiteRT may create its (chatty)
        # XNNPACK delegate.
        runner = quiet_call(interp.get_signature_runner)
        by_name = runner.get_output_details()
        ordered = [by_name[k] for k in sorted(by_name)]
        index = {d["index"]: d for d in details}
        return index[ordered[0]["index"]], index[ordered[1]["index"]]
    except (ValueError, KeyError, IndexError):  # no signature: the wider one is the features
        a, b = details[:2]
        return (a, b) if a["shape"][-1] <= b["shape"][-1] else (b, a)


def interpreter_forward(flat: bytes, threads: int = 1, micro_batch: int = 1) -> TwoOutputs:
    """One interpreter over TFLite flatbuffer bytes as a forward function (not thread-safe):
    any batch size in, run in calls of ``micro_batch`` images (the last one
    zero-padded, so the interpreter stays allocated for one shape). Called, it gives
    the logits; ``.both`` gives (logits, penultimate features or None) from the same
    invocation, the features when the flatbuffer has them (the audit's cached
    conversion does; an exported artifact does not).

    Raw pixels in [0, 255] go in; a uint8 or int8 input (a full-integer model) gets
    them rounded and quantised with the input's own scale and zero point, and an
    integer output is dequantised, so every flatbuffer returns float32 logits.
    """
    from model.predict import TwoOutputs

    interp = interpreter(flat, threads)
    inp = interp.get_input_details()[0]
    out, feat = _outputs(interp)
    state = {"shape": None}

    def dequantised(details, y: np.ndarray) -> np.ndarray:
        if details["dtype"] != np.float32:
            scale, zero = details["quantization"]
            y = (y.astype(np.float32) - zero) * scale
        return y.astype(np.float32)

    def call(x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        first = state["shape"] != x.shape
        if first:
            interp.resize_tensor_input(inp["index"], x.shape, strict=False)
            interp.allocate_tensors()
            state["shape"] = x.shape
        interp.set_tensor(inp["index"], x)
        if first:  # LiteRT may apply its (chatty) XNNPACK delegate lazily, at this invoke
            from audit.core.tf_quiet import quiet_call

            quiet_call(interp.invoke)
        else:
            interp.invoke()
        return (interp.get_tensor(out["index"]).copy(),
                interp.get_tensor(feat["index"]).copy() if feat is not None else None)

    def both(pixels) -> tuple[np.ndarray, np.ndarray | None]:
        x = np.asarray(pixels, dtype=np.float32)
        if inp["dtype"] != np.float32:
            scale, zero = inp["quantization"]
            info = np.iinfo(inp["dtype"])
            q = np.rint(x / (scale or 1.0) + zero)
            x = np.clip(q, info.min, info.max).astype(inp["dtype"])
        n = len(x)
        if not n:
            return (np.zeros((0, int(out["shape"][-1])), np.float32),
                    None if feat is None else np.zeros((0, int(feat["shape"][-1])), np.float32))
        if n % micro_batch:
            pad = np.zeros((micro_batch - n % micro_batch, *x.shape[1:]), x.dtype)
            x = np.concatenate([x, pad])
        parts = [call(x[i : i + micro_batch]) for i in range(0, len(x), micro_batch)]
        logits = dequantised(out, np.concatenate([p[0] for p in parts])[:n])
        feats = None if feat is None else \
            dequantised(feat, np.concatenate([p[1] for p in parts])[:n])
        return logits, feats

    return TwoOutputs(both, 0 if feat is None else int(feat["shape"][-1]))


def keras_forward(forward) -> Shares:
    """The compiled Keras forward function (:func:`model.predict.compiled_logits_features`)
    as :class:`Shares` of two halves (or one, on one core). TensorFlow already
    spreads each call over the cores; two threads let one half's corruptions run
    during the other's forward pass."""
    return Shares(lambda: forward, min(2, os.cpu_count() or 1), None,
                  getattr(forward, "feature_dim", 0))


def litert_forward(flat: Path | bytes, threads: int | None = None,
                   micro_batch: int | None = None, sha256: str | None = None) -> Shares:
    """A forward function over a TFLite flatbuffer (a file, read once, or its bytes) on
    ``threads`` cores (default all): :class:`Shares` of single-threaded interpreters,
    all made from the same bytes, called ``micro_batch`` images at a time (default:
    :func:`micro_batch_for` the input's side). An item's outputs do not depend on the
    share or the batch it falls in. ``sha256``: the digest the bytes must have (a file
    checked earlier, e.g. by a launching process); ModelError when they do not. The
    result's ``flatbuffer`` holds the bytes, ``sha256`` their digest."""
    from audit.core.errors import ModelError

    where = str(flat) if isinstance(flat, Path) else "the flatbuffer"
    if isinstance(flat, Path):
        flat = flat.read_bytes()
    digest = hashlib.sha256(flat).hexdigest()
    if sha256 is not None and digest != sha256:
        raise ModelError(f"{where} changed after it was checked (sha256 {digest[:12]}, "
                         f"expected {sha256[:12]})",
                         "something else writes to it; run the audit again")
    probe = interpreter(flat, 1)
    if micro_batch is None:
        shape = probe.get_input_details()[0]["shape"]
        micro_batch = micro_batch_for(int(shape[1]) if len(shape) == 4 else 224)
    feat = _outputs(probe)[1]
    shares = Shares(lambda: interpreter_forward(flat, 1, micro_batch),
                    threads or os.cpu_count() or 1, micro_batch,
                    0 if feat is None else int(feat["shape"][-1]))
    shares.flatbuffer, shares.sha256 = flat, digest
    return shares


def export_tflite(clf, representative: np.ndarray | None = None) -> tuple[bytes, bool]:
    """The flatbuffer a robot would run (raw pixels in, logits out) and whether its
    outputs are logits (False: the model's own probabilities)."""
    from model.predict import softmax_head

    flat = flatbuffer(clf.model, clf.preprocessing, clf.image_size, representative)
    return flat, softmax_head(clf.model)[0] is not None


def check_agreement(reference: np.ndarray, candidate: np.ndarray, tolerance: float) -> dict:
    """Compare an engine's outputs with Keras' on the same items.

    Parameters
    ----------
    reference, candidate : ndarray of shape (n, k)
        Keras' and the engine's logits (or probabilities).
    tolerance : float
        Largest allowed absolute difference.

    Returns
    -------
    dict: ``n``, ``argmax_equal`` (items with the same predicted class),
    ``max_abs_diff``, ``tolerance`` and ``agrees``.
    """
    reference = np.asarray(reference, np.float64)
    candidate = np.asarray(candidate, np.float64)
    if reference.shape != candidate.shape:  # another model's flatbuffer (a poisoned cache)
        return {"n": int(len(reference)), "argmax_equal": 0, "max_abs_diff": float("inf"),
                "tolerance": tolerance, "agrees": False,
                "shape": [list(reference.shape), list(candidate.shape)]}
    same = int(np.sum(reference.argmax(1) == candidate.argmax(1))) if len(reference) else 0
    diff = float(np.max(np.abs(reference - candidate))) if len(reference) else 0.0
    return {"n": int(len(reference)), "argmax_equal": same, "max_abs_diff": diff,
            "tolerance": tolerance,
            "agrees": bool(len(reference) and same == len(reference) and diff <= tolerance)}


def _converted(clf, has_logits: bool) -> tuple[Path, bytes]:
    key = f"{clf.sha256}-{clf.preprocessing}-{clf.image_size}-{int(has_logits)}"
    return convert(clf.model, clf.preprocessing, clf.image_size, key)


def _artifact_engine(clf, threads: int | None = None) -> Engine:
    """The engine of a ``.tflite`` artifact (LiteRT) or an ``.onnx`` one (ONNX Runtime):
    the only one it has, nothing to compare it with."""
    graph = clf.graph
    if graph is not None:
        from model.onnx_graph import onnx_forward

        return Engine("onnxruntime", onnx_forward(graph, clf.preprocessing, threads),
                      graph.spec.output == "logits",
                      {"name": "onnxruntime", "artifact": "onnx",
                       "provider": "CPUExecutionProvider", "layout": graph.spec.layout,
                       "features": graph.features_name, "features_from": graph.features_note,
                       "threads": threads or os.cpu_count() or 1})
    info = clf.meta.get("tflite") or {}
    # The bytes whose sha256 the load checked (and the audit records), not the file now.
    return Engine("litert", litert_forward(Path(clf.path), threads, sha256=clf.sha256),
                  info.get("output") == "logits",
                  {"name": "litert", "artifact": "tflite",
                   "quantization": info.get("quantization"),
                   "threads": threads or os.cpu_count() or 1})


def build_engine(clf, name: str, threads: int | None = None) -> Engine:
    """Engine ``name`` ("keras" or "litert") of ``clf``, not checked again: for a worker
    rebuilding the engine that the launching process chose with :func:`choose_engine`."""
    from model.predict import compiled_logits_features

    if clf.model is None:
        return _artifact_engine(clf, threads)
    forward, has_logits = compiled_logits_features(clf.model, clf.preprocessing)
    if name == "keras":
        return Engine("keras", keras_forward(forward), has_logits)
    return Engine("litert", litert_forward(_converted(clf, has_logits)[1], threads), has_logits)


def engine_candidates(clf, requested: str) -> tuple[Engine, Engine | None]:
    """(the engine to fall back on, the LiteRT engine still to be checked or None).

    A ``.tflite`` artifact has only LiteRT and nothing to compare with; ``keras``
    asked, or a conversion that failed (the reason in the first engine's
    ``record["fallback"]``), leaves nothing to check."""
    from model.predict import compiled_logits_features

    if clf.model is None:
        engine = _artifact_engine(clf)
        engine.record.update(requested=requested)
        return engine, None
    forward, has_logits = compiled_logits_features(clf.model, clf.preprocessing)
    keras_engine = Engine("keras", keras_forward(forward), has_logits,
                          {"requested": requested, "name": "keras"})
    if requested == "keras":
        return keras_engine, None
    try:
        path, flat = _converted(clf, has_logits)
        lite = litert_forward(flat)
    except Exception as exc:  # the converter and interpreter raise many unrelated types
        keras_engine.record["fallback"] = (f"conversion to LiteRT failed "
                                           f"({type(exc).__name__}: {str(exc)[:120]})")
        return keras_engine, None
    return keras_engine, Engine("litert", lite, has_logits, {
        "requested": requested, "name": "litert", "flatbuffer": path.name,
        "threads": os.cpu_count() or 1})


def confirm_engine(keras_engine: Engine, lite: Engine, check_images: np.ndarray,
                   lite_outputs: np.ndarray, batch_size: int,
                   tolerance: float = DEFAULT_TOLERANCE) -> Engine:
    """``lite`` if its outputs on ``check_images`` (n, s, s, 3) agree with Keras'
    (:func:`check_agreement`), else ``keras_engine`` with the reason in
    ``record["fallback"]``. ``lite_outputs`` (n, k) are what ``lite.forward``
    returned for them, e.g. while it scored the calibration split."""
    from model.predict import run_batches

    reference = run_batches(keras_engine.forward, check_images, batch_size)
    agreement = check_agreement(reference, lite_outputs, tolerance)
    if not agreement["agrees"]:
        keras_engine.record.update(agreement=agreement, fallback=(
            f"LiteRT disagreed with Keras on the calibration items ({agreement['argmax_equal']}"
            f" of {agreement['n']} same class, largest difference "
            f"{agreement['max_abs_diff']:.2g} > {tolerance:g})" + discard_cached(lite)))
        return keras_engine
    lite.record["agreement"] = agreement
    return lite


def discard_cached(lite: Engine) -> str:
    """Remove the cached flatbuffer of an engine that failed its check (a damaged or
    substituted cache file must not be used again, nor block the next conversion);
    what was done, for the fallback message."""
    name = lite.record.get("flatbuffer")
    if not name:
        return ""
    path = cache_dir() / name
    for p in (path, path.with_suffix(".sha256")):
        p.unlink(missing_ok=True)
    return f"; its cached flatbuffer {path} was removed (converted afresh next time)"


def lite_failed(keras_engine: Engine, exc: Exception, lite: Engine | None = None) -> Engine:
    """``keras_engine``, recording that LiteRT raised ``exc`` on the check items."""
    keras_engine.record["fallback"] = (f"LiteRT failed on the calibration items "
                                       f"({type(exc).__name__}: {str(exc)[:120]})"
                                       + (discard_cached(lite) if lite is not None else ""))
    return keras_engine


def choose_engine(clf, requested: str, check_images: np.ndarray, batch_size: int,
                  tolerance: float = DEFAULT_TOLERANCE) -> Engine:
    """The engine an audit runs on: ``litert`` when asked (or ``auto``) and it agrees
    with Keras on ``check_images`` (:func:`confirm_engine`); any failure falls back to
    Keras with the reason recorded in ``Engine.record["fallback"]``."""
    from model.predict import run_batches

    primary, lite = engine_candidates(clf, requested)
    if lite is None:
        return primary
    try:
        candidate = run_batches(lite.forward, check_images, batch_size)
    except Exception as exc:  # the interpreter raises many unrelated types
        return lite_failed(primary, exc, lite)
    return confirm_engine(primary, lite, check_images, candidate, batch_size, tolerance)
