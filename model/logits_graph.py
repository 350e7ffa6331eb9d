"""The computation every converted engine runs, as one Keras model: raw pixels in
[0, 255] to the logits the Keras engine computes (and the penultimate features). The
TFLite flatbuffer (:mod:`model.engines`) and the ONNX graph (:mod:`model.onnx_graph`) are
both converted from it."""

from __future__ import annotations


def logits_model(model, preprocessing: str, image_size: int, features: bool = False):
    """A Keras model of raw pixels -> the logits the Keras engine computes (and, with
    ``features``, a second output: the penultimate features, the input of the last
    ``Dense`` layer, when there is one).

    Preprocessing becomes a ``Rescaling`` layer and a final ``Dense(softmax)``
    becomes the same ``Dense`` without its activation (weights copied), so the
    flatbuffer holds the whole computation. (Converting the engine's
    ``tf.function`` directly gave NaN outputs here: its captured variables were
    not frozen.)
    """
    import keras

    from model.predict import feature_layer, softmax_head
    from model.preprocess import SCALING

    kind, last = softmax_head(model)
    dense = feature_layer(model) if features else None
    pixels = keras.Input((image_size, image_size, 3), name="pixels")
    divisor, offset = SCALING[preprocessing]
    x = keras.layers.Rescaling(1 / divisor, offset=offset)(pixels)
    feats = None
    if kind == "dense":
        z = keras.Model(model.input, last.input)(x)
        layer = keras.layers.Dense(last.units, use_bias=last.use_bias)
        out = layer(z)
        layer.set_weights(last.get_weights())
        feats = z if features else None
    else:
        head = keras.Model(model.input, last.input) if kind == "softmax" else model
        if dense is not None:
            out, feats = keras.Model(model.input, [head.output, dense.input])(x)
        else:
            out = head(x)
    return keras.Model(pixels, [out, feats] if feats is not None else out)


def quietly(fn):
    """Run ``fn`` without the converter's listing of every captured tensor on stdout."""
    import contextlib
    import io
    import warnings

    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return fn()
