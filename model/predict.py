"""Batched, compiled forward passes.

One ``tf.function`` per (model, preprocessing) runs every batch, which is about
twice as fast on a 2-core CPU as repeated ``model.predict`` calls, and keeps the
outputs in data order.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from audit.core.errors import ModelError
from model.preprocess import check_mode, preprocess_input

#: Rows of a probability matrix must sum to 1 within this tolerance.
PROBABILITY_TOLERANCE = 1e-3


def compiled_forward(model, preprocessing: str) -> Callable:
    """A ``tf.function`` mapping raw pixels (n, h, w, 3) to the model's output."""
    import tensorflow as tf

    check_mode(preprocessing)

    @tf.function(reduce_retracing=True)
    def forward(pixels):
        return model(preprocess_input(pixels, preprocessing), training=False)

    return forward


def softmax_head(model):
    """How a model ends: ``("dense", layer)`` for ``Dense(softmax)``, ``("softmax", layer)``
    for a separate softmax layer, ``(None, None)`` when no logits can be read before it."""
    import keras

    last = model.layers[-1]
    activation = getattr(getattr(last, "activation", None), "__name__", None)
    if isinstance(last, keras.layers.Dense) and activation == "softmax":
        return "dense", last
    if isinstance(last, keras.layers.Softmax) or (
            isinstance(last, keras.layers.Activation) and activation == "softmax"):
        return "softmax", last
    return None, None


def compiled_logits(model, preprocessing: str) -> tuple[Callable, bool]:
    """A compiled forward function mapping raw pixels to pre-softmax logits (n, k).

    For a model ending in ``Dense(softmax)`` (or a softmax layer) the logits are
    read before the softmax, which energy scores and temperature scaling need.
    Otherwise the model's output is returned as it is and the flag is False.
    (:func:`compiled_logits_features`, whose ``both`` also gives the features.)

    Returns
    -------
    forward : callable
    has_logits : bool
    """
    return compiled_logits_features(model, preprocessing)


def feature_layer(model):
    """The model's last ``Dense`` layer: its input is the penultimate feature vector
    the feature-space checks read (None when the model has no Dense layer)."""
    import keras

    return next((layer for layer in reversed(model.layers)
                 if isinstance(layer, keras.layers.Dense)), None)


class TwoOutputs:
    """A forward function over ``fn(pixels) -> (outputs, features or None)``: called, it
    returns the outputs (logits) only; :meth:`both` returns both, from the same pass."""

    def __init__(self, fn: Callable, feature_dim: int):
        self._fn = fn
        self.feature_dim = feature_dim  # 0: the model gives no features

    def __call__(self, pixels) -> np.ndarray:
        return self._fn(pixels)[0]

    def both(self, pixels) -> tuple[np.ndarray, np.ndarray | None]:
        return self._fn(pixels)


def compiled_logits_features(model, preprocessing: str) -> tuple[TwoOutputs, bool]:
    """:func:`compiled_logits` that also returns the penultimate features (the input of
    the last ``Dense`` layer, (n, d) float32) from the same ``tf.function`` call.

    Returns
    -------
    forward : TwoOutputs
        ``forward(pixels)`` the logits (n, k); ``forward.both(pixels)`` (logits,
        features or None); ``forward.feature_dim`` 0 when there is no Dense layer.
    has_logits : bool
    """
    import keras
    import tensorflow as tf

    check_mode(preprocessing)
    kind, last = softmax_head(model)
    dense = feature_layer(model)
    if kind == "dense":
        hidden = keras.Model(model.input, last.input)
        kernel, bias = last.kernel, last.bias

        @tf.function(reduce_retracing=True)
        def dense_both(pixels):
            h = hidden(preprocess_input(pixels, preprocessing), training=False)
            z = tf.matmul(h, kernel)
            return (z + bias if bias is not None else z), h

        fn, has_logits, dim = dense_both, True, int(last.input.shape[-1])
    else:
        head = keras.Model(model.input, last.input) if kind == "softmax" else model
        if dense is not None:
            head = keras.Model(model.input, [head.output, dense.input])
        compiled = compiled_forward(head, preprocessing)

        def fn(pixels):
            out = compiled(pixels)
            return (out[0], out[1]) if dense is not None else (out, None)

        has_logits = kind == "softmax"
        dim = int(dense.input.shape[-1]) if dense is not None else 0

    def numpy_both(pixels):
        z, h = fn(np.asarray(pixels, np.float32))
        return np.asarray(z, np.float32), None if h is None else np.asarray(h, np.float32)

    return TwoOutputs(numpy_both, dim), has_logits


def run_batches(
    forward: Callable,
    images: np.ndarray,
    batch_size: int = 64,
    progress: Callable[[int], None] | None = None,
) -> np.ndarray:
    """Apply ``forward`` to ``images`` batch by batch and stack the outputs.

    Parameters
    ----------
    forward : callable
        From :func:`compiled_forward`.
    images : ndarray of shape (n, h, w, 3)
        Or a tuple of arrays of n items each, for a model with several inputs.
    batch_size : int, default=64
    progress : callable, optional
        Called with the number of items done after each batch.

    Returns
    -------
    ndarray of shape (n, ...), float32, in the order of ``images``; a tuple of
    such arrays when ``forward`` returns a list or tuple of outputs.
    """
    several_inputs = isinstance(images, tuple)
    n = len(images[0]) if several_inputs else len(images)
    outputs = []
    for start in range(0, n, batch_size):
        stop = start + batch_size
        batch = tuple(a[start:stop] for a in images) if several_inputs else images[start:stop]
        out = forward(batch)
        several = isinstance(out, (list, tuple))
        outputs.append(tuple(np.asarray(o, np.float32) for o in (out if several else [out])))
        if progress is not None:
            progress(min(stop, n) - start)
    if not outputs:
        return np.zeros((0,), np.float32)
    return concat_items(outputs)


def concat_items(parts: list) -> np.ndarray | tuple[np.ndarray, ...]:
    """Concatenate batch outputs along items.

    ``parts`` holds arrays, or tuples of arrays (one per model output); the
    result is one array, or a tuple with one array per output.
    """
    per_output = zip(*(p if isinstance(p, tuple) else (p,) for p in parts))
    stacked = tuple(np.concatenate(list(arrays), axis=0) for arrays in per_output)
    return stacked if len(stacked) > 1 else stacked[0]


def check_probabilities(proba: np.ndarray, source: str) -> np.ndarray:
    """Raise ModelError unless ``proba`` is a finite, row-normalised (n, k) matrix."""
    if proba.ndim != 2:
        raise ModelError(
            f"{source}: model output has shape {proba.shape}, expected (n_items, n_classes)",
            "the model must end in a softmax over the classes",
        )
    if not np.all(np.isfinite(proba)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(proba), axis=1))[0])
        raise ModelError(
            f"{source}: model output holds NaN or infinite values (first at item {bad})",
            "the model file is broken; retrain or re-export it",
        )
    sums = proba.sum(axis=1)
    if np.any(proba < -PROBABILITY_TOLERANCE) or np.any(np.abs(sums - 1) > PROBABILITY_TOLERANCE):
        worst = int(np.argmax(np.abs(sums - 1)))
        raise ModelError(
            f"{source}: model outputs are not probabilities (row {worst} sums to "
            f"{sums[worst]:.4f})",
            "the model must end in a softmax layer",
        )
    return proba


def predict_proba(
    forward: Callable,
    images: np.ndarray,
    *,
    source: str = "model",
    batch_size: int = 64,
    progress: Callable[[int], None] | None = None,
) -> np.ndarray:
    """Class probabilities of shape (n, k), float32, checked and in data order."""
    proba = run_batches(forward, images, batch_size, progress)
    if len(images) == 0:
        return proba.reshape(0, 0)
    return check_probabilities(proba, source)
