"""Seeded image corruptions in the style of ImageNet-C, five severities each.

Each corruption maps a batch of raw pixels (n, s, s, 3) in [0, 255] to a
float32 batch in [0, 255]. They run on a worker thread beside the forward
pass, which already keeps both cores busy, so each is the cheapest exact
implementation measured here (224 px, batch 32): NumPy for the pointwise ones
and occlusion, Pillow's libjpeg-turbo for JPEG (3x TensorFlow's), a blur
matrix product for blur (as fast as TensorFlow's depthwise convolution, 5x
SciPy's). Random draws are stateless
functions of (seed, corruption, item key): an item gets the same pixels in any
batch, part or order of the stream. An item's noise pattern is drawn once and
scaled by each severity's sigma, so its severities differ only in strength
(ImageNet-C draws afresh per severity; the distribution per severity is the same).

Parameters are ImageNet-C's where it defines the corruption, scaled from its
224 px images to the image size where they are lengths in pixels.
"""

from __future__ import annotations

import io
import threading
import zlib
from functools import lru_cache

import numpy as np

from audit.core.errors import ConfigError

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
    from audit.core.accumulators import mix

    salt = zlib.crc32(name.encode()) * 16 + severity
    h = mix(np.asarray(keys, np.uint64), seed, salt)
    return np.stack([(h >> np.uint64(32)).astype(np.int64),
                     (h & np.uint64(0xFFFFFFFF)).astype(np.int64)], axis=1)


def _gaussian_kernel(sigma: float) -> np.ndarray:
    radius = max(1, int(np.ceil(3 * sigma)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-(x**2) / (2 * sigma**2))
    return (k / k.sum()).astype(np.float32)


@lru_cache(maxsize=32)
def _blur_matrix(size: int, sigma: float) -> np.ndarray:
    """(size, size) float32 matrix B with B @ column = the column blurred by a
    Gaussian of ``sigma`` pixels, reflect-padded (edge not repeated): the same
    linear map as padding with REFLECT and a valid convolution, as one GEMM."""
    k = _gaussian_kernel(sigma)
    r = len(k) // 2
    # Reflect padding needs the pad to be smaller than the side; clip it for tiny images.
    r_pad = min(r, size - 1)
    k = k[r - r_pad : r + r_pad + 1].astype(np.float64)
    k /= k.sum()
    m = np.zeros((size, size), np.float64)
    rows = np.arange(size)
    for t, w in enumerate(k):
        j = rows + t - r_pad
        j = np.where(j < 0, -j, j)
        j = np.where(j >= size, 2 * (size - 1) - j, j)
        np.add.at(m, (rows, j), w)
    out = m.astype(np.float32)
    out.setflags(write=False)
    return out


def blur(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a float batch (n, s, s, 3), sigma in pixels, reflect-padded.

    Two GEMMs per image with the blur matrix (rows, then columns) on a
    channels-first copy: as fast as a separable depthwise convolution here for
    any sigma, with no TensorFlow in the stage."""
    b = _blur_matrix(int(x.shape[1]), float(sigma))
    xc = np.ascontiguousarray(np.moveaxis(np.asarray(x, np.float32), 3, 1))
    return np.ascontiguousarray(np.moveaxis(b @ xc @ b.T, 1, 3))


_LAST_NOISE = threading.local()


def _noise_pattern(seed: int, keys: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal noise per item, shape (n, *shape), float32. The last pattern
    is kept per thread, for the severities of the same images that follow, so
    each item's pattern is drawn once."""
    tag = (seed, keys.tobytes(), shape)
    if getattr(_LAST_NOISE, "tag", None) == tag:
        return _LAST_NOISE.pattern
    seeds = _item_seeds(seed, "gaussian_noise", 0, keys)
    # numpy's SFC64 seeded per item: 5x faster here than per-item stateless TF draws.
    out = np.empty((len(keys), *shape), np.float32)
    for i, (a, b) in enumerate(seeds):
        out[i] = np.random.Generator(np.random.SFC64(int(a) << 32 | int(b))
                                     ).standard_normal(shape, dtype=np.float32)
    out.setflags(write=False)
    _LAST_NOISE.tag, _LAST_NOISE.pattern = tag, out
    return out


def _jpeg(x: np.ndarray, quality: int) -> np.ndarray:
    from PIL import Image

    out = np.empty(x.shape, np.float32)
    u8 = np.clip(np.rint(x), 0, 255).astype(np.uint8)
    for i, im in enumerate(u8):
        buf = io.BytesIO()
        Image.fromarray(im).save(buf, "JPEG", quality=quality)
        buf.seek(0)
        with Image.open(buf) as decoded:
            out[i] = np.asarray(decoded.convert("RGB"), np.float32)
    return out


def corrupt(images, name: str, severity: int, seed: int, keys=None) -> np.ndarray:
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
        Item keys (:func:`audit.core.accumulators.item_keys`); with the seed they fix
        each item's random draws (noise, occlusion position). Default: the
        positions 0 .. n-1.

    Returns
    -------
    ndarray of shape (n, s, s, 3), float32 in [0, 255].
    """
    check_corruptions([name])
    if severity not in (1, 2, 3, 4, 5):
        raise ConfigError(f"severity must be 1-5. Received `{severity=}`")
    v = PARAMETERS[name]["values"][severity - 1]
    x = np.asarray(images, np.float32)
    n, size = x.shape[0], x.shape[1]
    keys = np.arange(n, dtype=np.uint64) if keys is None else np.asarray(keys, np.uint64)
    if name == "gaussian_noise":
        x = _noise_pattern(seed, keys, x.shape[1:]) * np.float32(v * 255.0) + x
    elif name == "gaussian_blur":
        x = blur(x, v * size / 224)
    elif name == "occlusion":
        side = max(1, int(round(v * size)))
        span = size - side + 1
        seeds = _item_seeds(seed, name, severity, keys)
        x = x.copy()
        for i, (r, c) in enumerate(zip(seeds[:, 0] % span, seeds[:, 1] % span)):
            x[i, r : r + side, c : c + side] = 127.5
    elif name == "brightness":
        x = x + np.float32(v * 255.0)
    elif name == "contrast":
        mean = x.mean(axis=(1, 2, 3), keepdims=True, dtype=np.float64).astype(np.float32)
        x = (x - mean) * np.float32(v) + mean
    elif name == "jpeg":
        x = _jpeg(x, int(v))
    return np.clip(x, 0.0, 255.0, out=x if x is not images else None)
