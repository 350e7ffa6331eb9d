"""The one pixel preprocessing that training, prediction and the audit share.

Models in this project take raw RGB pixels (float or uint8 in [0, 255]) and the
recipe's metadata names how they are scaled before the network:

- ``"mobilenet"``: to [-1, 1], what Keras' MobileNetV2 ImageNet weights expect
  (``keras.applications.mobilenet_v2.preprocess_input``, mode "tf").
- ``"unit"``: to [0, 1], what the seed paper's text says it did.
- ``"raw"``: unchanged [0, 255], for networks that scale their input themselves
  (EfficientNet-Lite's first layers compute (x - 127) / 128; Keras' EfficientNet,
  ConvNeXt and RegNet rescale inside too).
"""

from __future__ import annotations

from audit.core.errors import ConfigError

PREPROCESSING_MODES = ("mobilenet", "unit", "raw")
#: x -> x / divisor + offset, per mode (also the Rescaling layer of exported flatbuffers).
SCALING = {"mobilenet": (127.5, -1.0), "unit": (255.0, 0.0), "raw": (1.0, 0.0)}


def check_mode(mode: str) -> str:
    """Return ``mode`` if known, else raise ConfigError repeating it."""
    if mode not in PREPROCESSING_MODES:
        raise ConfigError(
            f"unknown preprocessing; expected one of {PREPROCESSING_MODES}. Received `{mode=}`"
        )
    return mode


def preprocess_input(pixels, mode: str):
    """Scale RGB pixels in [0, 255] for the network.

    Parameters
    ----------
    pixels : tensor or ndarray of shape (n, h, w, 3)
        Raw pixels, any numeric dtype.
    mode : {"mobilenet", "unit", "raw"}
        ``"mobilenet"`` maps to [-1, 1]; ``"unit"`` to [0, 1]; ``"raw"`` keeps [0, 255].

    Returns
    -------
    float32 tensor of the same shape.
    """
    import tensorflow as tf

    divisor, offset = SCALING[check_mode(mode)]
    x = tf.cast(pixels, tf.float32)
    if divisor == 1.0:
        return x
    x = x / divisor
    return x + offset if offset else x
