"""Grad-CAM looks where the label is, and the background share measures a shortcut."""

from __future__ import annotations

import numpy as np

from audit.checks import saliency


def _corner_model(seed: int = 0):
    """A small CNN trained on noise images whose class is a colour patch in the top-left
    corner: the only place that tells the classes apart."""
    import keras

    rng = np.random.default_rng(seed)
    n, side = 160, 32
    x = rng.integers(96, 160, (n, side, side, 3)).astype(np.float32)
    y = np.arange(n) % 2
    x[y == 0, :8, :8] = [255, 0, 0]
    x[y == 1, :8, :8] = [0, 0, 255]
    keras.utils.set_random_seed(seed)
    inp = keras.Input((side, side, 3))
    h = keras.layers.Conv2D(8, 3, padding="same", activation="relu")(inp)
    h = keras.layers.Conv2D(8, 3, padding="same", activation="relu", name="last_conv")(h)
    h = keras.layers.GlobalAveragePooling2D()(h)
    out = keras.layers.Dense(2, activation="softmax")(h)
    model = keras.Model(inp, out)
    model.compile("adam", "sparse_categorical_crossentropy", metrics=["accuracy"])
    model.fit(x / 255.0, y, epochs=25, batch_size=32, verbose=0)
    return model, x, y


def test_gradcam_puts_its_mass_on_the_painted_corner():
    model, x, y = _corner_model()
    assert saliency.target_layer(model).name == "last_conv"
    assert np.mean(model.predict(x / 255.0, verbose=0).argmax(1) == y) > 0.95
    cams = saliency.gradcam(model, "unit", x[:20], y[:20])
    assert cams.shape == (20, 32, 32) and cams.min() >= 0 and cams.max() <= 1
    corner = cams[:, :16, :16].sum(axis=(1, 2)) / cams.sum(axis=(1, 2))
    assert np.median(corner) > 0.5, corner  # the top-left quarter of the image
    peak = np.array([np.unravel_index(c.argmax(), c.shape) for c in cams])
    assert np.mean((peak[:, 0] < 12) & (peak[:, 1] < 12)) > 0.8


def test_background_share_reads_the_object_mask():
    images = np.full((2, 20, 20, 3), 250, np.float32)  # a white board
    images[:, 5:15, 5:15] = 30  # a dark object in the middle
    cams = np.zeros((2, 20, 20), np.float32)
    cams[0, 5:15, 5:15] = 1  # on the object
    cams[1, :3, :] = 1  # on the board
    share = saliency.background_share(cams, images)
    assert share[0] == 0 and share[1] == 1
    assert np.isnan(saliency.background_share(np.zeros((1, 20, 20)), images[:1]))[0]


def test_the_audit_shows_grad_cam_for_errors_and_correct_items(tmp_path):
    """The shipped model on the embedded images: overlays for the worst errors and four
    correct items per class, each with its background share, and a report section."""
    import json

    from audit.cli import main

    out = tmp_path / "o"
    assert main(["run", "--out", str(out), "--quiet", "--no-sim"]) == 0
    results = json.loads((out / "results.json").read_text())
    sal = results["checks"]["saliency"]
    kinds = [i["kind"] for i in sal["items"]]
    assert kinds.count("correct") == 4 * 6 and 0 < kinds.count("error") <= 8
    assert sal["layer"] == "out_relu" and sal["n_items"] == len(sal["items"])
    shares = [i["background_share"] for i in sal["items"] if i["background_share"] is not None]
    assert shares and all(0 <= s <= 1 for s in shares)
    assert sal["background_share"] == np.mean(shares)
    for item in sal["items"]:
        assert (out / item["file"]).read_bytes()[:2] == b"\xff\xd8"  # a JPEG
    html = (out / "report.html").read_text(encoding="utf-8")
    assert 'id="saliency"' in html and html.count('alt="Grad-CAM of ') == len(sal["items"])
