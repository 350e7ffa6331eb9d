"""What the model looks at: Grad-CAM (Selvaraju et al., 2017) on the last convolutional
layer, and how much of it falls on the background.

Grad-CAM weighs each channel of the last 4-D layer by the mean gradient of the class
score (the logit, read before the softmax) and keeps the positive part: an (h, w) map
upsampled to the image. The **background share** of an item is the share of that map's
mass outside the object, the object being :func:`audit.checks.slices.object_mask` (the
pixels that differ from the border colour). A model that sorts by the white board of
TrashNet, not by the object, shows a high share: a shortcut learner. Its limits are the
mask's (an object touching the border, a textured background).
"""

from __future__ import annotations

import numpy as np

from audit.core.check import Check, fragment, register
from audit.core.text import pct, share
from audit.core.units import metric as _m


def target_layer(model):
    """The last layer with a 4-D output (n, h, w, c): Grad-CAM's layer, or None.

    Parameters
    ----------
    model : keras.Model
    """
    for layer in reversed(model.layers):
        shape = getattr(getattr(layer, "output", None), "shape", None)
        if shape is not None and len(shape) == 4:
            return layer
    return None


def gradcam(model, preprocessing: str, images: np.ndarray, classes: np.ndarray,
            batch_size: int = 16) -> np.ndarray:
    """Grad-CAM maps of ``images`` (n, s, s, 3, raw pixels) for ``classes`` (n,), as
    (n, s, s) float32 in [0, 1] (each map divided by its maximum; 0 where it is all 0).

    Raises ValueError when the model has no 4-D layer.

    Parameters
    ----------
    model : keras.Model
    preprocessing : str
        The model's pixel scaling (mobilenet, unit, raw).
    images : ndarray of shape (n, s, s, 3), uint8
        Raw pixels in [0, 255].
    classes : ndarray of shape (n,)
        The class whose score each map explains.
    batch_size : int, default=16
    """
    import keras
    import tensorflow as tf

    from model.predict import softmax_head
    from model.preprocess import preprocess_input

    layer = target_layer(model)
    if layer is None:
        raise ValueError("the model has no convolutional (4-D) layer for Grad-CAM")
    kind, last = softmax_head(model)
    head = last.input if kind in ("dense", "softmax") else model.output
    probe = keras.Model(model.inputs, [layer.output, head])
    out = []
    for start in range(0, len(images), batch_size):
        x = tf.constant(np.asarray(images[start:start + batch_size], np.float32))
        c = tf.constant(np.asarray(classes[start:start + batch_size], np.int32))
        with tf.GradientTape() as tape:
            conv, h = probe(preprocess_input(x, preprocessing), training=False)
            tape.watch(conv)
            z = tf.matmul(h, last.kernel) + (last.bias if last.bias is not None else 0) \
                if kind == "dense" else h
            score = tf.gather(z, c, axis=1, batch_dims=1)
        grads = tape.gradient(score, conv)
        weights = tf.reduce_mean(grads, axis=(1, 2), keepdims=True)
        cam = tf.nn.relu(tf.reduce_sum(weights * conv, axis=-1))[..., None]
        cam = tf.image.resize(cam, x.shape[1:3], method="bilinear")[..., 0].numpy()
        peak = cam.reshape(len(cam), -1).max(axis=1)[:, None, None]
        out.append(np.where(peak > 0, cam / np.where(peak > 0, peak, 1), 0.0))
    size = images.shape[1:3] if len(images) else (0, 0)
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, *size), np.float32)


def background_share(cams: np.ndarray, images: np.ndarray) -> np.ndarray:
    """Share of each Grad-CAM map's mass outside the object mask, (n,); NaN where a map
    is empty or the mask covers the whole image or none of it (nothing to compare).

    Parameters
    ----------
    cams : ndarray of shape (n, s, s)
        Maps in [0, 1].
    images : ndarray of shape (n, s, s, 3), uint8
    """
    from audit.checks.slices import grey_levels, object_mask

    mask = object_mask(grey_levels(images))
    total = cams.sum(axis=(1, 2))
    outside = (cams * ~mask).sum(axis=(1, 2))
    covered = mask.mean(axis=(1, 2))
    ok = (total > 0) & (covered > 0) & (covered < 1)
    return np.where(ok, outside / np.where(total > 0, total, 1), np.nan)


def overlay(image: np.ndarray, cam: np.ndarray, alpha: float = 0.45) -> np.ndarray:
    """The image with its map blended in (red = where the class score's gradient points),
    uint8 (s, s, 3).

    Parameters
    ----------
    image : ndarray of shape (s, s, 3), uint8
    cam : ndarray of shape (s, s)
        Map in [0, 1].
    alpha : float, default=0.45
        Weight of the map.
    """
    import matplotlib

    colours = matplotlib.colormaps["jet"](cam)[..., :3] * 255
    return np.clip((1 - alpha) * np.asarray(image, np.float32) + alpha * colours, 0, 255
                   ).astype(np.uint8)


# -- the verdict, the terminal and the report ---------------------------------------
def _findings(results: dict, add) -> None:
    sal = results["checks"].get("saliency")
    if not sal or sal.get("background_share") is None:
        return
    worst_cls = max(((k, v["background_share"]) for k, v in sal["per_class"].items()
                     if v["background_share"] is not None), key=lambda kv: kv[1], default=None)
    add(f"Grad-CAM: {share(sal['background_share'])} of the model's attention falls on the "
        f"background over the {sal['n_items']} items shown"
        + (f" ({worst_cls[0]}: {share(worst_cls[1])})" if worst_cls else "") + ".",
        "saliency", "warn" if sal["background_share"] > 0.5 else "good")


def _context(results: dict, asset) -> dict | None:
    """Grad-CAM overlays and the background share per class."""
    sal = results["checks"].get("saliency")
    if not sal:
        return None
    return {"layer": sal["layer"], "mask": sal["object_mask"], "overall": pct(
        sal["background_share"]),
        "rows": [{"cls": c, "n": v["n"], "share": pct(v["background_share"])}
                 for c, v in sal["per_class"].items()],
        "items": [{"src": asset(i["file"]), "path": i["item_id"], "true": i["true"],
                   "pred": i["pred"], "kind": i["kind"], "share": pct(i["background_share"])}
                  for i in sal["items"]]}



# -- declaration (audit.core.registry) --------------------------------------------------
_SALIENCY_METRICS = (
    _m("saliency.background_share", "Grad-CAM mass on the background (items shown)",
       direction="lower", compare=True),
    _m("saliency.per_class.<class>.background_share",
       "Grad-CAM mass on the background, <class>", direction="lower"),
    _m("saliency.per_class.<class>.n", "items with Grad-CAM, <class>", "count", "none"),
    _m("saliency.n_items", "items with Grad-CAM", "count", "none"),
)
register(Check(
    section="saliency", title="Grad-CAM", order=90,
    schema=fragment(__file__, "saliency"),
    absent="Grad-CAM did not run (a .tflite or .onnx model, or no convolutional layer)",
    metrics=_SALIENCY_METRICS,
    findings=_findings, hidden_when_absent=True, partial="saliency.html.jinja2", context=_context,
    lead="A model that sorts by the board an item lies on, not by the item, fails the day "
         "the board changes: this is where it looks.",
))
