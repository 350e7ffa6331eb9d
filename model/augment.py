"""Seeded training augmentation of raw pixels.

Every random draw is a stateless function of (seed, view), so the same seed
always gives the same augmented views: training is reproducible.
"""

from __future__ import annotations

import numpy as np

#: Largest training noise sigma (share of 255) and the blur sigma (pixels at 224 px) of
#: ``sensor=True`` views: milder than the audit's weakest corruption (noise 0.08, blur 1.0
#: at full strength), so the audit still measures strengths the model never saw.
SENSOR_NOISE_MAX = 0.05
SENSOR_BLUR_SIGMA = 1.0


def augment_batch(images: np.ndarray, seed: int, view: int, batch: int, *,
                  sensor: bool = False, background: float = 0.0,
                  masks: tuple | None = None) -> np.ndarray:
    """Randomly crop, flip, rotate and colour-jitter a batch of images.

    Parameters
    ----------
    images : ndarray of shape (n, s, s, 3), uint8
        Raw RGB pixels.
    seed, view, batch : int
        Together they fix every random draw.
    sensor : bool, default=False
        Also imitate another camera: Gaussian noise with a sigma drawn up to
        :data:`SENSOR_NOISE_MAX` of 255, and a blur of :data:`SENSOR_BLUR_SIGMA`
        blended in at a random strength.
    background : float, default=0.0
        Probability that an image's object is first moved onto another surface under
        another light (:func:`model.backgrounds.train_views`).
    masks : tuple, optional
        :func:`model.backgrounds.object_alpha` of ``images``, when already computed.

    Returns
    -------
    ndarray of shape (n, s, s, 3), float32 in [0, 255]
        Each image: a random square crop of 60-100 % of the side, resized back;
        horizontal and vertical flips; a random multiple of 90 degrees; brightness
        +-20 %, contrast and saturation x0.7-1.3. Waste lies in any orientation
        and under any light, so none of these changes the class.
    """
    import tensorflow as tf

    from audit.core.corruptions import blur

    n, size = images.shape[0], images.shape[1]
    base = tf.constant([seed, view * 100_003 + batch], dtype=tf.int64)

    def key(k: int):
        return base + [0, k * 7919]

    def draw(k: int, shape, lo: float, hi: float):
        return tf.random.stateless_uniform(shape, key(k), lo, hi)

    if background:
        from model.backgrounds import train_views

        images = train_views(images, seed, view, batch, background, masks)
    x = tf.cast(images, tf.float32)
    side = draw(1, [n], 0.6, 1.0)
    y0 = draw(2, [n], 0.0, 1.0) * (1.0 - side)
    x0 = draw(3, [n], 0.0, 1.0) * (1.0 - side)
    boxes = tf.stack([y0, x0, y0 + side, x0 + side], axis=1)
    x = tf.image.crop_and_resize(x, boxes, tf.range(n), [size, size])
    flip_lr = draw(4, [n, 1, 1, 1], 0.0, 1.0) < 0.5
    x = tf.where(flip_lr, tf.reverse(x, axis=[2]), x)
    flip_ud = draw(5, [n, 1, 1, 1], 0.0, 1.0) < 0.5
    x = tf.where(flip_ud, tf.reverse(x, axis=[1]), x)
    transpose = draw(6, [n, 1, 1, 1], 0.0, 1.0) < 0.5
    x = tf.where(transpose, tf.transpose(x, [0, 2, 1, 3]), x)
    x = x * draw(7, [n, 1, 1, 1], 0.8, 1.2)
    mean = tf.reduce_mean(x, axis=[1, 2, 3], keepdims=True)
    x = mean + (x - mean) * draw(8, [n, 1, 1, 1], 0.7, 1.3)
    gray = tf.reduce_mean(x, axis=3, keepdims=True)
    x = gray + (x - gray) * draw(9, [n, 1, 1, 1], 0.7, 1.3)
    if sensor:
        mix = draw(10, [n, 1, 1, 1], 0.0, 1.0)
        x = x + mix * (blur(x, SENSOR_BLUR_SIGMA * size / 224) - x)
        sigma = draw(11, [n, 1, 1, 1], 0.0, SENSOR_NOISE_MAX * 255.0)
        x = x + sigma * tf.random.stateless_normal(x.shape, key(12))
    return tf.clip_by_value(x, 0.0, 255.0).numpy()
