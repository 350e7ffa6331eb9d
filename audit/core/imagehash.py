"""The 64-bit perceptual hash of an image, and Hamming distances between hashes.

Training (model/) records the hash of every image of its splits; the leakage check
(audit.checks.leakage) matches audited items against them: one definition for both.
"""

from __future__ import annotations

import numpy as np

HASH_BITS = 64
_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def perceptual_hash(images: np.ndarray) -> np.ndarray:
    """pHash of each image.

    Parameters
    ----------
    images : ndarray of shape (n, h, w, 3), uint8
        RGB pixels in [0, 255].

    Returns
    -------
    ndarray of shape (n,), uint64
        Bit ``k`` is set when DCT coefficient ``k`` of the 8 x 8 low-frequency
        block is above the block's median. JPEG re-encoding and resizing move
        few bits; different photos differ in about half of them.
    """
    from PIL import Image
    from scipy.fft import dctn

    images = np.asarray(images)
    out = np.zeros(len(images), dtype=np.uint64)
    weights = (np.uint64(1) << np.arange(HASH_BITS, dtype=np.uint64))
    for k, pixels in enumerate(images):
        grey = Image.fromarray(np.asarray(pixels, dtype=np.uint8)).convert("L")
        small = np.asarray(grey.resize((32, 32), Image.BILINEAR), dtype=np.float64)
        block = dctn(small, norm="ortho")[:8, :8].reshape(-1)
        bits = (block > np.median(block)).astype(np.uint64)
        out[k] = np.bitwise_or.reduce(bits * weights)
    return out


def hash_to_hex(hashes: np.ndarray) -> list[str]:
    return [f"{int(h):016x}" for h in np.asarray(hashes, dtype=np.uint64)]


def hex_to_hash(values: list[str]) -> np.ndarray:
    return np.array([int(v, 16) for v in values], dtype=np.uint64)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise Hamming distances, shape (len(a), len(b)), of uint64 hashes."""
    x = np.bitwise_xor(np.asarray(a, np.uint64)[:, None], np.asarray(b, np.uint64)[None, :])
    return _POPCOUNT[x.view(np.uint8).reshape(*x.shape, 8)].sum(axis=-1, dtype=np.int64)


def pair_hamming(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Hamming distance of x[k] and y[k], shape (n,)."""
    z = np.bitwise_xor(x, y)
    return _POPCOUNT[z.view(np.uint8).reshape(-1, 8)].sum(axis=1, dtype=np.int64)
