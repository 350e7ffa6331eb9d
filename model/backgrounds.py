"""Background shift: the object cut out and pasted on another surface, under other light.

TrashNet photographs every object on the same white poster board, so a model can
learn the board; at another site (conveyor belt, floor, other light) it fails. Two
disjoint sets of procedural surfaces attack and measure this:

- :data:`TRAIN_FAMILIES` (solid colours, two-colour gradients, smooth cloudy
  noise, stripes) are what training views are pasted on;
- :data:`SHIFT_FAMILIES` (marble veins, gravel, a dark belt with cleats, tiles
  with grout) are never used in training: the synthetic shifted test set
  (:func:`shifted_copy`) uses them, with stronger light changes, so its accuracy
  measures transfer to surfaces the model never saw.

The object is estimated from the border colour, as the slice check does, then
closed to its convex hull and feathered (:func:`object_alpha`). Its limits: an object
filling the frame or touching the border, or of the board's colour all over (white
paper), is cut badly, and the hull of a concave object keeps a little board; an item
whose mask covers under 2 % or over 90 % of the image keeps its own background.

Every draw is a stateless function of (seed, view, batch, item): the same seed gives
the same images.
"""

from __future__ import annotations

import numpy as np

TRAIN_FAMILIES = ("solid", "gradient", "clouds", "stripes")
SHIFT_FAMILIES = ("marble", "gravel", "belt", "tiles")
#: An object mask covering less or more of the image than this is not trusted.
MASK_AREA = (0.02, 0.90)


#: Colour distance (max over RGB, levels) from the board's estimated colour that marks
#: the object.
OBJECT_CONTRAST = 35


def _hull(mask: np.ndarray) -> np.ndarray:
    """The filled convex hull of a mask's pixels (h, w) bool."""
    from PIL import Image, ImageDraw
    from scipy.spatial import ConvexHull, QhullError

    ys, xs = np.nonzero(mask)
    if len(ys) < 3:
        return mask
    try:
        hull = ConvexHull(np.column_stack([xs, ys]).astype(np.float64))
    except QhullError:  # all points on a line
        return mask
    canvas = Image.new("1", (mask.shape[1], mask.shape[0]), 0)
    ImageDraw.Draw(canvas).polygon([(float(x), float(y)) for x, y in hull.points[hull.vertices]],
                                   fill=1, outline=1)
    return np.asarray(canvas, bool)


def _board(x: np.ndarray) -> np.ndarray:
    """The board under each image (n, s, s, 3): a quadratic surface per channel fitted to
    the border pixels by least squares (the light falls off across a TrashNet board)."""
    n, size = x.shape[0], x.shape[1]
    t = np.linspace(-1, 1, size, dtype=np.float32)
    yy, xx = np.meshgrid(t, t, indexing="ij")
    basis = np.stack([np.ones_like(xx), xx, yy, xx * yy, xx ** 2, yy ** 2], -1)  # (s, s, 6)
    edge = np.zeros((size, size), bool)
    edge[[0, 1, -2, -1], :] = True
    edge[:, [0, 1, -2, -1]] = True
    coef, *_ = np.linalg.lstsq(basis[edge], x[:, edge].transpose(1, 0, 2).reshape(
        edge.sum(), -1), rcond=None)  # (6, n * 3)
    return (basis @ coef).reshape(size, size, n, 3).transpose(2, 0, 1, 3)


def object_alpha(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Soft object masks (n, s, s) float32 in [0, 1] and whether each is usable (n,).

    Pixels whose colour differs from the board's (:func:`_board`, fitted to the border)
    by more than :data:`OBJECT_CONTRAST` levels in some channel, specks removed by an
    opening, components under a tenth of the largest dropped, then the convex hull (a
    bottle's clear body or a white label inside its outline belongs to it), feathered
    with a Gaussian of 1.5 px (at 224 px). The slice check's grey-level mask
    (:func:`audit.checks.slices.object_mask`) misses exactly those parts."""
    from scipy import ndimage

    n, size = images.shape[0], images.shape[1]
    x = np.asarray(images, np.float32)
    far = np.abs(x - _board(x)).max(axis=3) > OBJECT_CONTRAST
    radius = max(1, round(2 * size / 224))
    structure = np.ones((2 * radius + 1, 2 * radius + 1), bool)
    alpha = np.zeros((n, size, size), np.float32)
    ok = np.zeros(n, bool)
    for i in range(n):
        m = ndimage.binary_opening(far[i], structure)
        parts, count = ndimage.label(m)
        if count:
            sizes = np.bincount(parts.ravel())[1:]
            m = _hull(np.isin(parts, 1 + np.flatnonzero(sizes >= 0.1 * sizes.max())))
        area = m.mean()
        ok[i] = MASK_AREA[0] <= area <= MASK_AREA[1]
        alpha[i] = ndimage.gaussian_filter(m.astype(np.float32), 1.5 * size / 224)
    return alpha, ok


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Value noise (size, size) in [0, 1]: a cells x cells grid, bicubically upsampled."""
    from scipy import ndimage

    grid = rng.random((cells + 3, cells + 3))
    out = ndimage.zoom(grid, size / cells, order=3)[:size, :size]
    lo, hi = out.min(), out.max()
    return (out - lo) / (hi - lo + 1e-6)


def _colour(rng: np.random.Generator, lo: float = 0.0, hi: float = 255.0) -> np.ndarray:
    return rng.uniform(lo, hi, 3).astype(np.float32)


def surface(family: str, rng: np.random.Generator, size: int) -> np.ndarray:
    """One procedural background (size, size, 3), floats in [0, 255]."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    angle = rng.uniform(0, np.pi)
    along = np.cos(angle) * xx + np.sin(angle) * yy
    a, b = _colour(rng), _colour(rng)
    if family == "solid":
        return np.broadcast_to(a, (size, size, 3)).copy()
    if family == "gradient":
        t = (along - along.min()) / (np.ptp(along) + 1e-6)
        return a + t[..., None] * (b - a)
    if family == "clouds":
        t = _smooth_noise(rng, size, int(rng.integers(3, 9)))
        return a + t[..., None] * (b - a)
    if family == "stripes":
        period = rng.uniform(0.04, 0.2)
        t = (np.sin(2 * np.pi * along / period) > rng.uniform(-0.5, 0.5)).astype(np.float32)
        return a + t[..., None] * (b - a)
    if family == "marble":
        veins = np.abs(np.sin(2 * np.pi * (along * rng.uniform(2, 6)
                                           + 2.5 * _smooth_noise(rng, size, 4))))
        return a + (veins ** 0.3)[..., None] * (b - a)
    if family == "gravel":
        base = _colour(rng, 60, 200)
        grains = _smooth_noise(rng, size, max(8, size // 6)) - 0.5
        tint = rng.uniform(0.6, 1.4, 3).astype(np.float32)
        return np.clip(base + 140 * grains[..., None] * tint, 0, 255)
    if family == "belt":
        rubber = _colour(rng, 20, 70)
        cleat = (np.mod(along, rng.uniform(0.15, 0.35)) < 0.03).astype(np.float32)
        grain = 12 * (_smooth_noise(rng, size, max(8, size // 4)) - 0.5)
        return rubber + (40 * cleat + grain)[..., None]
    if family == "tiles":
        tile, grout = _colour(rng, 80, 255), _colour(rng, 0, 120)
        step = rng.uniform(0.12, 0.3)
        line = (np.mod(xx, step) < 0.012) | (np.mod(yy, step) < 0.012)
        return np.where(line[..., None], grout, tile)
    raise ValueError(f"unknown background family {family!r}")


def relight(x: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """Another light: a colour tint (each channel x 1 +- strength/2) and a brightness
    ramp across the image (+- strength)."""
    size = x.shape[0]
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size - 0.5
    angle = rng.uniform(0, 2 * np.pi)
    ramp = 1 + strength * rng.uniform(-1, 1) * (np.cos(angle) * xx + np.sin(angle) * yy) * 2
    tint = 1 + rng.uniform(-strength / 2, strength / 2, 3).astype(np.float32)
    return x * ramp[..., None] * tint


def paste(images: np.ndarray, rngs: list[np.random.Generator], families: tuple[str, ...],
          light: float, p: float = 1.0, masks: tuple | None = None) -> np.ndarray:
    """Each image's object on a surface of a random family (with probability ``p``;
    usable masks only), relit; float32 (n, s, s, 3) in [0, 255]. ``masks`` is
    :func:`object_alpha` of ``images`` when already computed."""
    alpha, ok = masks if masks is not None else object_alpha(images)
    out = np.asarray(images, np.float32).copy()
    size = images.shape[1]
    for i, rng in enumerate(rngs):
        if not ok[i] or rng.random() >= p:
            continue
        bg = surface(families[int(rng.integers(len(families)))], rng, size)
        a = alpha[i][..., None]
        out[i] = relight(a * out[i] + (1 - a) * bg, rng, light)
    return np.clip(out, 0, 255)


def item_rngs(seed: int, view: int, batch: int, n: int) -> list[np.random.Generator]:
    """One generator per item of a batch, a function of (seed, view, batch, item) only."""
    return [np.random.default_rng([seed, view, batch, i, 0xB6]) for i in range(n)]


def train_views(images: np.ndarray, seed: int, view: int, batch: int,
                p: float, masks: tuple | None = None) -> np.ndarray:
    """Training views: objects moved onto :data:`TRAIN_FAMILIES` surfaces with probability
    ``p``, light changed by up to 30 %. ``masks``: :func:`object_alpha` of ``images``
    (the same for every view of an image, so computed once)."""
    return paste(images, item_rngs(seed, view, batch, len(images)), TRAIN_FAMILIES, 0.3, p,
                 masks)


def shifted_copy(images: np.ndarray, keys: np.ndarray, seed: int) -> tuple[np.ndarray,
                                                                          np.ndarray]:
    """The synthetic shifted test set: each image's object on a :data:`SHIFT_FAMILIES`
    surface (never used in training), light changed by up to 50 %; and which images were
    shifted (those with a usable mask; the others are returned unchanged).

    ``keys`` (n,) uint64 fix each item's draw (the audit's item keys), so an item looks
    the same whatever batch it comes in."""
    rngs = [np.random.default_rng([seed, int(k), 0x5F]) for k in keys]
    _, ok = object_alpha(images)
    return paste(images, rngs, SHIFT_FAMILIES, 0.5), ok
