"""EfficientNet-Lite0 and Lite1 without their top, built to load the shared ImageNet files.

EfficientNet-Lite is Google's edge variant of EfficientNet (tensorflow/tpu,
``models/official/efficientnet/lite``): no squeeze-and-excitation, ReLU6 everywhere,
stem (32 filters) and head (1280) not scaled with width, and the first and last block
groups not repeated more when depth is scaled. It is not a ``keras.applications``
model, so there is no ``weights="imagenet"`` download: the weights are the files
``efficientnet-lite{0,1}_notop.h5`` in Keras' cache (``$KERAS_HOME/models``), legacy
Keras h5 loaded by layer order, so the network below keeps Keras' EfficientNet layer
names and order exactly (``stem_conv`` ... ``block7a_project_bn``, ``top_conv``,
``top_bn``, ``top_activation``).

The network takes raw RGB in [0, 255]: its first layers, ``Rescaling(1/255)`` and a
``Normalization`` whose statistics come with the file, compute (x - 127) / 128.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from audit.core.errors import ConfigError, ModelError
from model.recipes import check_image_size

#: variant -> (width, depth, native resolution, dropout of the original top).
VARIANTS = {"efficientnet_lite0": (1.0, 1.0, 224), "efficientnet_lite1": (1.0, 1.1, 240)}

#: (kernel, repeats, filters in, filters out, expand ratio, strides) per block group: the
#: EfficientNet-B0 block arguments, without squeeze-and-excitation.
BLOCKS = ((3, 1, 32, 16, 1, 1), (3, 2, 16, 24, 6, 2), (5, 2, 24, 40, 6, 2),
          (3, 3, 40, 80, 6, 2), (5, 3, 80, 112, 6, 1), (5, 4, 112, 192, 6, 2),
          (3, 1, 192, 320, 6, 1))

#: Drop-connect rate of the residual branches, scaled linearly with block depth.
DROP_CONNECT = 0.2


def weights_file(variant: str) -> str:
    """The no-top file name of ``variant`` in Keras' cache."""
    return f"{variant.replace('_', '-')}_notop.h5"


def _keras_home() -> Path:
    from keras.src.backend.config import keras_home

    return Path(keras_home())


def cached_weights(variant: str) -> Path:
    """The path of ``variant``'s ImageNet file in Keras' cache; ModelError naming the file
    and ``KERAS_HOME`` when it is not there (there is no download for these)."""
    path = _keras_home() / "models" / weights_file(variant)
    if not path.is_file():
        raise ModelError(
            f"{path}: the ImageNet weights of {variant} are not in Keras' cache "
            f"(KERAS_HOME={os.environ.get('KERAS_HOME', '(unset: ~/.keras)')})",
            f"set KERAS_HOME to a cache holding models/{weights_file(variant)} (the project's "
            "../shared/keras has it), or pass --weights PATH, or --weights none")
    return path


def _round_filters(filters: int, width: float, divisor: int = 8) -> int:
    filters *= width
    new = max(divisor, int(filters + divisor / 2) // divisor * divisor)
    if new < 0.9 * filters:  # never round down by more than 10 %
        new += divisor
    return int(new)


def _repeats(group: int, repeats: int, depth: float) -> int:
    """Lite keeps the first and last block groups at one block whatever the depth."""
    if group in (0, len(BLOCKS) - 1):
        return repeats
    return int(math.ceil(depth * repeats))


def _block(x, name: str, kernel: int, f_in: int, f_out: int, expand: int, strides: int,
           drop: float):
    """Keras' EfficientNet inverted-residual block, with ReLU6 and no squeeze-excite."""
    import keras
    from keras.src.applications.imagenet_utils import correct_pad

    layers = keras.layers
    inputs = x
    if expand != 1:
        x = layers.Conv2D(f_in * expand, 1, padding="same", use_bias=False,
                          name=f"{name}expand_conv")(x)
        x = layers.BatchNormalization(axis=3, name=f"{name}expand_bn")(x)
        x = layers.Activation("relu6", name=f"{name}expand_activation")(x)
    if strides == 2:
        x = layers.ZeroPadding2D(padding=correct_pad(x, kernel), name=f"{name}dwconv_pad")(x)
    x = layers.DepthwiseConv2D(kernel, strides=strides,
                               padding="valid" if strides == 2 else "same", use_bias=False,
                               name=f"{name}dwconv")(x)
    x = layers.BatchNormalization(axis=3, name=f"{name}bn")(x)
    x = layers.Activation("relu6", name=f"{name}activation")(x)
    x = layers.Conv2D(f_out, 1, padding="same", use_bias=False, name=f"{name}project_conv")(x)
    x = layers.BatchNormalization(axis=3, name=f"{name}project_bn")(x)
    if strides == 1 and f_in == f_out:
        if drop > 0:
            x = layers.Dropout(drop, noise_shape=(None, 1, 1, 1), name=f"{name}drop")(x)
        x = layers.add([x, inputs], name=f"{name}add")
    return x


def build(variant: str, image_size: int, weights: str | None = "imagenet"):
    """EfficientNet-Lite ``variant`` without its top, at any square ``image_size``.

    Parameters
    ----------
    variant : {"efficientnet_lite0", "efficientnet_lite1"}
    image_size : int
        Input side in pixels (>= 32); the files' convolutions work at any size.
    weights : {"imagenet", "none", None} or path
        ``"imagenet"`` reads the file from Keras' cache (:func:`cached_weights`).

    Returns
    -------
    keras.Model from raw RGB (n, image_size, image_size, 3) in [0, 255] to the
    ``top_activation`` map (n, h, w, 1280).
    """
    import keras
    from keras.src.applications.imagenet_utils import correct_pad

    if variant not in VARIANTS:
        raise ConfigError(f"unknown EfficientNet-Lite variant; expected one of "
                          f"{sorted(VARIANTS)}. Received `{variant=}`")
    check_image_size(image_size)
    path = None
    if weights == "imagenet":
        path = cached_weights(variant)
    elif weights not in (None, "none"):
        path = Path(weights)
        if not path.is_file():
            raise ConfigError(f"weights file {weights} does not exist",
                              f"pass --weights imagenet, none, or a {weights_file(variant)}")
    width, depth, _ = VARIANTS[variant]
    layers = keras.layers
    inp = keras.Input((image_size, image_size, 3))
    x = layers.Rescaling(1.0 / 255.0)(inp)
    # Adaptable, so that its statistics are weights: the file stores them.
    norm = layers.Normalization(axis=-1, name="normalization")
    x = norm(x)
    x = layers.ZeroPadding2D(padding=correct_pad(x, 3), name="stem_conv_pad")(x)
    x = layers.Conv2D(32, 3, strides=2, padding="valid", use_bias=False, name="stem_conv")(x)
    x = layers.BatchNormalization(axis=3, name="stem_bn")(x)
    x = layers.Activation("relu6", name="stem_activation")(x)
    total = sum(_repeats(g, r, depth) for g, (_, r, *_rest) in enumerate(BLOCKS))
    b = 0
    for g, (kernel, repeats, f_in, f_out, expand, strides) in enumerate(BLOCKS):
        f_in, f_out = _round_filters(f_in, width), _round_filters(f_out, width)
        for j in range(_repeats(g, repeats, depth)):
            x = _block(x, f"block{g + 1}{chr(97 + j)}_", kernel, f_in if j == 0 else f_out,
                       f_out, expand, strides if j == 0 else 1, DROP_CONNECT * b / total)
            b += 1
    x = layers.Conv2D(1280, 1, padding="same", use_bias=False, name="top_conv")(x)
    x = layers.BatchNormalization(axis=3, name="top_bn")(x)
    x = layers.Activation("relu6", name="top_activation")(x)
    model = keras.Model(inp, x, name=variant)
    norm.set_weights([np.full(3, 127 / 255, np.float32), np.full(3, (128 / 255) ** 2, np.float32),
                      np.array(1, np.int64)])
    if path is not None:
        try:
            model.load_weights(str(path))
        except Exception as exc:  # h5py and Keras raise many types for a foreign file
            raise ModelError(f"{path}: not {variant} no-top weights "
                             f"({type(exc).__name__}: {str(exc)[:160]})",
                             f"pass the {weights_file(variant)} file") from None
    return model
