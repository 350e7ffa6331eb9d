"""The 64-bit perceptual hash of an image file, and Hamming distances between hashes.

Training (model/) records the hash of every image of its splits; the leakage check
(audit.checks.leakage) matches audited items against them: one definition for both,
computed where the file is decoded (model.data.decode_image), never on the model's input.
"""

from __future__ import annotations

import numpy as np

HASH_BITS = 64
_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


#: Which pHash the hashes are: recorded in model sidecars and results.json, so hashes of
#: another variant are never compared with these.
PHASH_VARIANT = "phash-file/2"
PHASH_DESCRIPTION = ("pHash 64-bit of the file as decoded (EXIF orientation applied), not of "
                     "the model's input: grey, 32 x 32 Lanczos, 8 x 8 DCT-II block against its "
                     "median, bits in imagehash.phash's order")


def phash_of(image) -> int:
    """The 64-bit pHash of a PIL image, as ``int(str(imagehash.phash(image)), 16)``.

    It is the variant of the imagehash package (Lanczos to 32 x 32 grey, an unnormalised
    2-D DCT-II, the 8 x 8 low-frequency block thresholded at its median, the first
    coefficient the highest bit), computed on the file's own decode rather than on the
    model's input: two models of different input size then find the same near-duplicates,
    and the hashes agree with imagehash, imagededup-style tools and other audits.

    Parameters
    ----------
    image : PIL.Image.Image
        Any mode; converted to grey ("L").
    """
    from PIL import Image
    from scipy.fft import dct

    grey = np.asarray(image.convert("L").resize((32, 32), Image.LANCZOS), dtype=np.float64)
    block = dct(dct(grey, axis=0), axis=1)[:8, :8].reshape(-1)
    bits = block > np.median(block)
    return int(np.bitwise_or.reduce(bits.astype(np.uint64) << _BIT_SHIFTS))


_BIT_SHIFTS = np.arange(HASH_BITS - 1, -1, -1, dtype=np.uint64)  # first coefficient: MSB


def perceptual_hash(images: np.ndarray) -> np.ndarray:
    """:func:`phash_of` each image of an array, shape (n,), uint64.

    Parameters
    ----------
    images : ndarray of shape (n, h, w, 3), uint8
        RGB pixels in [0, 255] (the audit hashes files at decode time; this is for
        pixels already in memory).
    """
    from PIL import Image

    return np.array([phash_of(Image.fromarray(np.asarray(px, dtype=np.uint8)))
                     for px in np.asarray(images)], dtype=np.uint64)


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
