"""Seeded image corruptions in the style of ImageNet-C, five severities each.

Each corruption maps a batch of raw pixels (n, s, s, 3) in [0, 255] to a
float32 batch in [0, 255], with TensorFlow ops (vectorised over the batch,
multi-threaded) so corrupting costs little next to the forward pass. Random
draws are stateless functions of (seed, corruption, severity, item key): an
item gets the same pixels in any batch, part or order of the stream.

Parameters are ImageNet-C's where it defines the corruption, scaled from its
224 px images to the image size where they are lengths in pixels.
"""

from __future__ import annotations

import zlib

import numpy as np

from audit.errors import ConfigError

#: Per-severity parameter of each corruption (severity 1 .. 5).
PARAMETERS: dict[str, dict] = {
    "gaussian_noise": {"param": "sigma (share of 255)", "values": [0.08, 0.12, 0.18, 0.26, 0.38]},
    "gaussian_blur": {"param": "sigma (pixels at 224 px)", "values": [1.0, 2.0, 3.0, 4.0, 6.0]},
    "occlusion": {"param": "square side (share of image side)",
                  "values": [0.2, 0.3, 0.4, 0.5, 0.6]},
    "brightness": {"param": "added brightness (share of 255)",
                   "values": [0.1, 0.2, 0.3, 0.4, 0.5]},
    "contrast": {"param": "contrast factor", "values": [0.4, 0.3, 0.2, 0.1, 0.05]},
    "jpeg": {"param": "JPEG quality", "values": [25, 18, 15, 10, 7]},
}
CORRUPTIONS = tuple(PARAMETERS)
REQUIRED = ("gaussian_noise", "gaussian_blur", "occlusion")


def check_corruptions(names) -> list[str]:
    """Return ``names`` as a list if all are known; ConfigError naming the bad one."""
    names = list(names)
    for name in names:
        if name not in PARAMETERS:
            raise ConfigError(f"unknown corruption; expected some of {list(CORRUPTIONS)}. "
                              f"Received `corruption={name!r}`")
    return names


def describe(names, image_size: int) -> dict:
    """The parameters actually used at ``image_size``, for results.json."""
    out = {}
    for name in check_corruptions(names):
        spec = PARAMETERS[name]
        entry = {"parameter": spec["param"], "values": list(spec["values"])}
        if name == "gaussian_blur":
            entry["sigma_pixels"] = [v * image_size / 224 for v in spec["values"]]
        out[name] = entry
    return out


def _item_seeds(seed: int, name: str, severity: int, keys: np.ndarray) -> np.ndarray:
    """One stateless seed pair per item, shape (n, 2), int64."""
    from audit.accumulators import mix

    salt = zlib.crc32(name.encode()) * 16 + severity
    h = mix(np.asarray(keys, np.uint64), seed, salt)
    return np.stack([(h >> np.uint64(32)).astype(np.int64),
                     (h & np.uint64(0xFFFFFFFF)).astype(np.int64)], axis=1)


def _gaussian_kernel(sigma: float) -> np.ndarray:
    radius = max(1, int(np.ceil(3 * sigma)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-(x**2) / (2 * sigma**2))
    return (k / k.sum()).astype(np.float32)


def blur(x, sigma: float):
    """Gaussian blur of a float batch (n, s, s, 3), sigma in pixels, reflect-padded."""
    import tensorflow as tf

    k = _gaussian_kernel(sigma)
    r = len(k) // 2
    size = int(x.shape[1])
    # Reflect padding needs the pad to be smaller than the side; clip it for tiny images.
    r_pad = min(r, size - 1)
    k = k[r - r_pad : r + r_pad + 1]
    k = k / k.sum()
    x = tf.pad(x, [[0, 0], [r_pad, r_pad], [r_pad, r_pad], [0, 0]], mode="REFLECT")
    kx = tf.constant(np.tile(k[None, :, None, None], (1, 1, 3, 1)))
    ky = tf.constant(np.tile(k[:, None, None, None], (1, 1, 3, 1)))
    x = tf.nn.depthwise_conv2d(x, kx, [1, 1, 1, 1], "VALID")
    return tf.nn.depthwise_conv2d(x, ky, [1, 1, 1, 1], "VALID")


def corrupt(images, name: str, severity: int, seed: int, keys=None, *,
            as_numpy: bool = True):
    """Apply corruption ``name`` at ``severity`` (1-5) to a batch.

    Parameters
    ----------
    images : ndarray of shape (n, s, s, 3)
        Raw RGB pixels in [0, 255].
    name : str
        One of :data:`CORRUPTIONS`.
    severity : int in [1, 5]
    seed : int
    keys : ndarray of shape (n,), uint64, optional
        Item keys (:func:`audit.accumulators.item_keys`); with the seed they fix
        each item's random draws (noise, occlusion position). Default: the
        positions 0 .. n-1.
    as_numpy : bool, default=True
        False returns the TensorFlow tensor, which a compiled forward pass takes
        without a round trip through host memory.

    Returns
    -------
    ndarray (or tensor) of shape (n, s, s, 3), float32 in [0, 255].
    """
    import tensorflow as tf

    check_corruptions([name])
    if severity not in (1, 2, 3, 4, 5):
        raise ConfigError(f"severity must be 1-5. Received `{severity=}`")
    v = PARAMETERS[name]["values"][severity - 1]
    x = tf.cast(images, tf.float32)
    n, size = int(x.shape[0]), int(x.shape[1])
    if keys is None:
        keys = np.arange(n, dtype=np.uint64)
    seeds = _item_seeds(seed, name, severity, keys)
    if name == "gaussian_noise":
        # numpy's SFC64 seeded per item: 5x faster here than per-item stateless TF draws.
        shape = tuple(int(d) for d in x.shape[1:])
        noise = np.stack([np.random.Generator(np.random.SFC64(int(a) << 32 | int(b)))
                          .standard_normal(shape, dtype=np.float32) for a, b in seeds]) \
            if n else np.zeros((0, *shape), np.float32)
        x = x + tf.constant(noise * np.float32(v * 255.0))
    elif name == "gaussian_blur":
        x = blur(x, v * size / 224)
    elif name == "occlusion":
        side = max(1, int(round(v * size)))
        span = size - side + 1
        corner = tf.constant(np.stack([seeds[:, 0] % span, seeds[:, 1] % span], 1), tf.int32)
        r = tf.range(size)
        rows = (r[None, :] >= corner[:, :1]) & (r[None, :] < corner[:, :1] + side)
        cols = (r[None, :] >= corner[:, 1:]) & (r[None, :] < corner[:, 1:] + side)
        mask = tf.cast(rows[:, :, None] & cols[:, None, :], tf.float32)[..., None]
        x = x * (1 - mask) + 127.5 * mask
    elif name == "brightness":
        x = x + v * 255.0
    elif name == "contrast":
        mean = tf.reduce_mean(x, axis=[1, 2, 3], keepdims=True)
        x = (x - mean) * v + mean
    elif name == "jpeg":
        u8 = tf.cast(tf.clip_by_value(tf.round(x), 0, 255), tf.uint8)
        x = tf.cast(tf.map_fn(lambda im: tf.image.adjust_jpeg_quality(im, int(v)), u8),
                    tf.float32)
    x = tf.clip_by_value(x, 0.0, 255.0)
    return x.numpy() if as_numpy else x
