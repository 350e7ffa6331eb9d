"""EfficientNet-Lite backbones, recipes on other backbones, and the background shift."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from audit.core.errors import ConfigError, ModelError
from tests.conftest import COLOURS, KERAS_CACHE, needs_shared


def board_with_object(colour, size=64, seed=0, radius=0.25):
    """A TrashNet-like photo: a light board whose light falls off to one side, and a
    coloured disc (the object) somewhere on it; and the disc's true mask."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    board = 235 - 30 * xx[..., None] + rng.normal(0, 3, (size, size, 3))
    cy, cx = rng.uniform(0.35, 0.65, 2)
    disc = (yy - cy) ** 2 + (xx - cx) ** 2 < radius ** 2
    img = np.where(disc[..., None], np.array(colour, float) + rng.normal(0, 6, (size, size, 3)),
                   board)
    return np.clip(img, 0, 255).astype(np.uint8), disc


def object_folder(root: Path, classes=("glass", "metal", "paper"), per_class=10, size=64):
    from PIL import Image

    for k, c in enumerate(classes):
        for i in range(per_class):
            img, _ = board_with_object(COLOURS[c] if c != "paper" else (200, 60, 40), size,
                                       seed=100 * k + i)
            path = root / c / f"{c}_{i}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(img).save(path)
    return root


def test_lite_networks_have_the_layers_the_shared_files_need():
    from model import efficientnet_lite
    from model.recipes import BACKBONE_LAYERS

    for variant, (n_layers, n_weighted) in {"efficientnet_lite0": (157, 99),
                                            "efficientnet_lite1": (207, 129)}.items():
        net = efficientnet_lite.build(variant, 64, weights="none")
        assert (len(net.layers), sum(1 for layer in net.layers if layer.weights)) == \
            (n_layers, n_weighted)
        names = {layer.name for layer in net.layers}
        assert not any("_se_" in n for n in names)
        layers = BACKBONE_LAYERS[variant]
        assert {layers["finetune_from"], *layers["pool_layers"]} <= names
        assert net.output.shape[-1] == 1280


def test_a_missing_lite_weights_file_names_the_file_and_keras_home(tmp_path, monkeypatch):
    from model import efficientnet_lite

    monkeypatch.setattr(efficientnet_lite, "_keras_home", lambda: tmp_path)
    with pytest.raises(ModelError, match="efficientnet-lite0_notop.h5.*KERAS_HOME"):
        efficientnet_lite.build("efficientnet_lite0", 64)
    with pytest.raises(ConfigError, match="variant"):
        efficientnet_lite.build("efficientnet_lite9", 64, weights="none")
    (tmp_path / "junk.h5").write_bytes(b"not an h5 file")
    with pytest.raises(ModelError, match="not efficientnet_lite0 no-top weights"):
        efficientnet_lite.build("efficientnet_lite0", 64, weights=str(tmp_path / "junk.h5"))


@needs_shared
def test_the_shared_lite_weights_load_tensor_for_tensor():
    import h5py

    from model import efficientnet_lite

    net = efficientnet_lite.build("efficientnet_lite0", 96)
    with h5py.File(KERAS_CACHE / "models" / "efficientnet-lite0_notop.h5", "r") as f:
        group = f["top_conv"] if "top_conv" in f else f["model_weights"]["top_conv"]
        stored = [np.asarray(group[n]) for n in group.attrs["weight_names"]]
    np.testing.assert_array_equal(net.get_layer("top_conv").get_weights()[0], stored[0])
    mean, var = net.get_layer("normalization").get_weights()[:2]
    np.testing.assert_allclose(mean, 127 / 255, atol=1e-6)
    np.testing.assert_allclose(var, (128 / 255) ** 2, atol=1e-6)


def test_recipes_move_to_another_backbone():
    from model.recipes import for_backbone, get_recipe

    lite = for_backbone(get_recipe("strong"), "efficientnet_lite1")
    assert (lite.backbone, lite.preprocessing, lite.finetune_from) == \
        ("efficientnet_lite1", "raw", "block6e_add")
    assert for_backbone(get_recipe("paper"), None) == get_recipe("paper")
    app = for_backbone(get_recipe("tiny"), "EfficientNetB0")
    assert (app.backbone, app.preprocessing, app.finetune_from) == ("EfficientNetB0", "raw", None)
    with pytest.raises(ConfigError, match="fine-tunes and pools named layers"):
        for_backbone(get_recipe("strong"), "ConvNeXtTiny")
    from model.classifier import build_backbone

    with pytest.raises(ConfigError, match="unknown backbone.*Received `backbone='resnet'`"):
        build_backbone("resnet", 64, 1.0, "none")


def test_object_masks_find_the_object_on_an_unevenly_lit_board():
    from model.backgrounds import object_alpha

    imgs, truth = zip(*(board_with_object((40, 60, 200), 96, seed=s) for s in range(4)))
    alpha, ok = object_alpha(np.stack(imgs + (np.full((96, 96, 3), 230, np.uint8),)))
    assert ok.tolist() == [True] * 4 + [False]  # a bare board has no object to move
    for a, t in zip(alpha, truth):
        m = a > 0.5
        assert (m & t).sum() / (m | t).sum() > 0.9


def test_background_views_move_the_object_and_repeat_with_the_seed():
    from model.backgrounds import object_alpha, shifted_copy, train_views

    imgs = np.stack([board_with_object((40, 60, 200), 96, seed=s)[0] for s in range(3)])
    a = train_views(imgs, seed=0, view=1, batch=0, p=1.0)
    np.testing.assert_array_equal(a, train_views(imgs, seed=0, view=1, batch=0, p=1.0))
    assert not np.allclose(a, train_views(imgs, seed=0, view=2, batch=0, p=1.0))
    alpha, _ = object_alpha(imgs)
    inside, outside = alpha > 0.99, alpha < 0.01
    # The board is gone; the object stays (up to the light change: at most +-50 %).
    assert np.abs(a - imgs)[outside].mean() > 30
    ratio = (a[inside].mean(axis=-1) + 1) / (imgs[inside].mean(axis=-1) + 1)
    assert 0.4 < np.median(ratio) < 1.6
    np.testing.assert_array_equal(train_views(imgs, 0, 1, 0, p=0.0), imgs.astype(np.float32))
    # The shifted test set depends on each item's key, not on its batch.
    keys = np.array([11, 22, 33], np.uint64)
    whole, _ = shifted_copy(imgs, keys, 0)
    alone, _ = shifted_copy(imgs[1:2], keys[1:2], 0)
    np.testing.assert_array_equal(whole[1], alone[0])


@pytest.fixture(scope="module")
def lite_model(tmp_path_factory):
    """A tiny EfficientNet-Lite0 classifier (random backbone, 32 px) on object photos."""
    from model.recipes import for_backbone
    from model.training import train_and_save
    from tests.conftest import tiny_recipe

    tmp = tmp_path_factory.mktemp("lite")
    data = object_folder(tmp / "data", per_class=14, size=64)
    out = tmp / "lite.keras"
    recipe = for_backbone(tiny_recipe(), "efficientnet_lite0").with_overrides(
        augment_background=0.5)
    train_and_save(data, recipe, out, seed=0, weights="none")
    return tmp, data, out


def test_a_lite_model_trains_with_background_views_and_is_audited(lite_model):
    from audit.cli import main

    tmp, data, model = lite_model
    meta = json.loads(model.with_suffix(".keras.json").read_text())
    assert (meta["preprocessing"], meta["recipe"]["backbone"],
            meta["recipe"]["augment_background"]) == ("raw", "efficientnet_lite0", 0.5)
    out = tmp / "audit"
    assert main(["run", "--model", str(model), "--data", str(data), "--out", str(out),
                 "--quiet", "--no-sim", "--no-report"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["model"]["preprocessing"] == "raw"
    assert results["model"]["engine"]["name"] == "litert"  # agreed with Keras


def test_the_shift_command_writes_a_class_folder_of_held_out_items(lite_model, capsys):
    from audit.cli import main

    tmp, data, model = lite_model
    shifted = tmp / "shifted"
    assert main(["shift", "--data", str(data), "--model", str(model), "--out",
                 str(shifted), "--quiet"]) == 0
    record = json.loads((shifted / "shift.json").read_text())
    meta = json.loads(model.with_suffix(".keras.json").read_text())
    held = meta["data"]["split"]["paths"]["test"]
    files = sorted(p.relative_to(shifted).with_suffix("").as_posix()
                   for p in shifted.glob("*/*.jpg"))
    assert files == sorted(Path(p).with_suffix("").as_posix() for p in held
                           if p not in record["left_out"])
    assert record["items_from"] == "the model's held-out test split" and record["written"]
    out = tmp / "shift_audit"
    assert main(["run", "--model", str(model), "--data", str(shifted), "--out", str(out),
                 "--quiet", "--no-sim", "--no-report"]) == 0
    assert main(["shift", "--data", str(data), "--out", str(data), "--quiet"]) == 2
    assert "is the --data folder" in capsys.readouterr().err
    # Run again into the same folder: replaced. Into a folder of something else: refused.
    assert main(["shift", "--data", str(data), "--model", str(model), "--out",
                 str(shifted), "--quiet"]) == 0
    precious = tmp / "precious.txt"
    precious.write_text("keep me")
    assert main(["shift", "--data", str(data), "--out", str(precious), "--quiet"]) == 2
    assert precious.read_text() == "keep me" and "is a file" in capsys.readouterr().err
    # A shifted set holding a user's file beside its shift.json is not replaced either.
    (shifted / "thesis.txt").write_text("mine")
    assert main(["shift", "--data", str(data), "--model", str(model), "--out",
                 str(shifted), "--quiet"]) == 2
    assert "'thesis.txt', which no shifted set wrote" in capsys.readouterr().err
    assert (shifted / "thesis.txt").read_text() == "mine"


def test_a_model_saved_before_backbones_existed_still_loads():
    """The embedded default model's sidecar predates the backbone and background fields."""
    from audit.config import DEFAULT_MODEL
    from model.store import load_classifier

    meta = json.loads(Path(str(DEFAULT_MODEL) + ".json").read_text())
    assert "backbone" not in meta["recipe"] and "augment_background" not in meta["recipe"]
    clf = load_classifier(DEFAULT_MODEL)
    assert clf.preprocessing == meta["preprocessing"] and clf.model is not None


def test_train_refuses_a_bad_background_or_backbone_before_any_work(tmp_path, capsys):
    from audit.cli import main

    data = object_folder(tmp_path / "data", per_class=2)
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "m.keras"),
                 "--background", "1.5"]) == 2
    assert "--background must be in [0, 1]" in capsys.readouterr().err
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "m.keras"),
                 "--backbone", "ConvNeXtTiny"]) == 2
    assert "fine-tunes and pools named layers" in capsys.readouterr().err
    assert not (tmp_path / "m.keras").exists()


def test_every_background_family_is_a_repeatable_surface_and_training_never_sees_the_shift():
    from model.backgrounds import SHIFT_FAMILIES, TRAIN_FAMILIES, surface

    assert not set(TRAIN_FAMILIES) & set(SHIFT_FAMILIES)
    for family in TRAIN_FAMILIES + SHIFT_FAMILIES:
        x = surface(family, np.random.default_rng(4), 48)
        assert x.shape == (48, 48, 3) and np.issubdtype(x.dtype, np.floating), family
        assert x.min() >= 0.0 and x.max() <= 255.0, family
        np.testing.assert_array_equal(x, surface(family, np.random.default_rng(4), 48))
        if family != "solid":
            assert x.std() > 1.0, family  # a pattern, not one colour
    with pytest.raises(ValueError, match="'carpet'"):
        surface("carpet", np.random.default_rng(0), 8)
