"""Building, training, saving, loading and predicting with small real Keras models."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from audit.core.errors import ConfigError, ModelError
from model.data import load_dataset
from model.predict import check_probabilities, predict_proba
from model.recipes import get_recipe
from model.store import load_classifier, metadata_path, save_classifier


def test_sidecar_records_what_reproduces_the_model(tiny_model_file):
    meta = json.loads(metadata_path(tiny_model_file).read_text())
    assert meta["classes"] == ["glass", "metal", "paper"]
    assert meta["image_size"] == 32 and meta["preprocessing"] == "mobilenet"
    assert meta["recipe"]["name"] == "tiny" and meta["seed"] == 0
    assert len(meta["data"]["fingerprint"]) == 64
    assert sum(meta["data"]["split"]["counts"].values()) == 30
    assert set(meta["data"]["split"]["paths"]) == {"train", "val", "test"}
    assert [h["epoch"] for h in meta["history"]] == [1, 2, 3]
    assert {"loss", "accuracy", "val_loss", "val_accuracy"} <= set(meta["history"][0])
    assert meta["libraries"]["tensorflow"]
    assert 0 <= meta["metrics"]["val"]["accuracy"] <= 1


def test_save_load_gives_identical_predictions(tiny_model_file, image_folder):
    clf = load_classifier(tiny_model_file)
    data = load_dataset(image_folder, clf.image_size, classes=clf.classes)
    forward = clf.forward()
    p1 = predict_proba(forward, data.images)
    reloaded = load_classifier(tiny_model_file)
    p2 = predict_proba(reloaded.forward(), data.images)
    assert p1.shape == (24, 3) and p1.dtype == np.float32
    np.testing.assert_array_equal(p1, p2)
    # The compiled pass agrees with Keras' own predict on the same preprocessing.
    ref = clf.model.predict(data.images.astype("float32") / 127.5 - 1.0, verbose=0)
    np.testing.assert_allclose(p1, ref, atol=1e-5)


def test_training_is_deterministic(tmp_path, image_folder):
    from model.training import train_and_save
    from tests.conftest import tiny_recipe

    a = train_and_save(image_folder, tiny_recipe(), tmp_path / "a.keras", weights="none")
    b = train_and_save(image_folder, tiny_recipe(), tmp_path / "b.keras", weights="none")
    assert a["history"] == b["history"]
    data = load_dataset(image_folder, 32)
    pa = predict_proba(load_classifier(tmp_path / "a.keras").forward(), data.images)
    pb = predict_proba(load_classifier(tmp_path / "b.keras").forward(), data.images)
    np.testing.assert_array_equal(pa, pb)


def _lambda_model():
    import keras

    inp = keras.Input((32, 32, 3))
    x = keras.layers.Lambda(lambda t: t * 2.0)(inp)
    x = keras.layers.GlobalAveragePooling2D()(x)
    out = keras.layers.Dense(3, activation="softmax")(x)
    return keras.Model(inp, out)


@pytest.mark.parametrize("suffix", [".keras", ".h5"])
def test_lambda_layer_is_refused_unless_unsafe(tmp_path, suffix):
    path = tmp_path / f"evil{suffix}"
    _lambda_model().save(path)
    with pytest.raises(ModelError, match="Lambda layer") as info:
        load_classifier(path, classes=["a", "b", "c"])
    assert "--unsafe" in str(info.value)
    clf = load_classifier(path, classes=["a", "b", "c"], unsafe=True)
    assert clf.classes == ["a", "b", "c"]


def test_legacy_h5_without_sidecar_records_assumptions(tmp_path):
    import keras

    inp = keras.Input((32, 32, 3))
    out = keras.layers.Dense(3, activation="softmax")(keras.layers.GlobalAveragePooling2D()(inp))
    path = tmp_path / "seed.h5"
    keras.Model(inp, out).save(path)
    clf = load_classifier(path, classes=["glass", "metal", "paper"])
    assert clf.preprocessing == "unit" and clf.image_size == 32
    assert any("sorted order" in a for a in clf.assumptions)
    with pytest.raises(ModelError, match="3 outputs but 2 classes"):
        load_classifier(path, classes=["glass", "metal"])
    with pytest.raises(ModelError, match="no metadata sidecar"):
        load_classifier(path)


def test_missing_and_junk_model_files(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        load_classifier(tmp_path / "nope.keras")
    junk = tmp_path / "junk.keras"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ModelError, match="junk.keras: not a loadable Keras model"):
        load_classifier(junk, classes=["a", "b"])
    txt = tmp_path / "model.txt"
    txt.write_text("x")
    with pytest.raises(ModelError, match="unknown model format .txt"):
        load_classifier(txt)


def test_replaced_model_file_does_not_match_sidecar(tmp_path, tiny_model_file):
    import shutil

    copy = tmp_path / "m.keras"
    shutil.copy(tiny_model_file, copy)
    shutil.copy(metadata_path(tiny_model_file), metadata_path(copy))
    load_classifier(copy)
    with open(copy, "ab") as fh:
        fh.write(b"\0")
    with pytest.raises(ModelError, match="sha256 differs"):
        load_classifier(copy)


def test_save_rejects_bad_suffix(tmp_path):
    with pytest.raises(ModelError, match="must end in .keras"):
        save_classifier(object(), {}, tmp_path / "m.pt")


def test_probability_checks():
    good = np.array([[0.2, 0.8], [0.5, 0.5]], np.float32)
    assert check_probabilities(good, "m") is good
    with pytest.raises(ModelError, match="NaN or infinite values \\(first at item 1\\)"):
        check_probabilities(np.array([[0.5, 0.5], [np.nan, 1.0]]), "m")
    with pytest.raises(ModelError, match="not probabilities \\(row 0 sums to 2.0000\\)"):
        check_probabilities(np.array([[1.0, 1.0], [0.5, 0.5]]), "m")


def test_recipe_validation():
    with pytest.raises(ConfigError, match=re.escape("Received `recipe='fast'`")):
        get_recipe("fast")
    from model.classifier import build_backbone

    with pytest.raises(ConfigError, match=re.escape("Received `alpha=0.3`")):
        build_backbone("mobilenet_v2", 96, 0.3, None)
    with pytest.raises(ConfigError, match=re.escape("Received `image_size=16`")):
        build_backbone("mobilenet_v2", 16, 1.0, None)


def test_paper_recipe_is_the_seed_recipe():
    r = get_recipe("paper")
    assert (r.image_size, r.alpha, r.preprocessing, r.split) == (128, 1.0, "unit", (0.8, 0.2, 0.0))
    assert (r.dropout, r.dense_units, r.epochs, r.batch_size) == (0.3, 128, 30, 32)
    assert r.finetune_from is None and r.augment_views == 0 and not r.class_weight


def test_finetuned_top_with_pooled_levels_is_the_saved_model(tmp_path, image_folder):
    """The top trained on cached features is part of the saved model: the full
    model reloaded from disk scores the held-out images exactly as training did."""
    from model.training import train_and_save
    from tests.conftest import tiny_recipe

    recipe = tiny_recipe().with_overrides(
        finetune_from="block_15_add", pool_layers=("block_12_add", "block_13_expand_relu"))
    meta = train_and_save(image_folder, recipe, tmp_path / "m.keras", weights="none")
    assert meta["recipe"]["pool_layers"] == ["block_12_add", "block_13_expand_relu"]
    clf = load_classifier(tmp_path / "m.keras")
    data = load_dataset(image_folder, 32)
    val = [data.paths.index(p) for p in meta["data"]["split"]["paths"]["val"]]
    proba = predict_proba(clf.forward(), data.images[val])
    acc = float(np.mean(proba.argmax(1) == data.labels[val]))
    assert acc == pytest.approx(meta["metrics"]["val"]["accuracy"])
    norm = clf.model.get_layer("pool_levels_norm")
    assert not np.allclose(np.asarray(norm.mean), 0.0)  # adapted on the training features


def test_pooled_layers_must_lie_in_the_frozen_part():
    from model.classifier import build_network
    from tests.conftest import tiny_recipe

    late = tiny_recipe().with_overrides(finetune_from="block_12_add",
                                        pool_layers=("block_14_add",))
    with pytest.raises(ConfigError, match=re.escape("Received `pool_layers=['block_14_add']`")):
        build_network(late, 3, weights=None)
    with pytest.raises(ConfigError, match=re.escape("Received `pool_layers='block_99'`")):
        build_network(tiny_recipe().with_overrides(pool_layers=("block_99",)), 3, weights=None)


def test_augmentation_is_seeded_and_sensor_views_add_noise():
    from model.augment import augment_batch

    rng = np.random.default_rng(0)
    flat = np.full((8, 32, 32, 3), 128, np.uint8)  # a flat grey: geometry cannot change it
    images = rng.integers(0, 256, (8, 32, 32, 3), dtype=np.uint8)
    a = augment_batch(images, 0, 1, 0)
    np.testing.assert_array_equal(a, augment_batch(images, 0, 1, 0))
    assert not np.array_equal(a, augment_batch(images, 0, 2, 0))  # another view differs
    plain = augment_batch(flat, 0, 1, 0)
    noisy = augment_batch(flat, 0, 1, 0, sensor=True)
    # Colour jitter keeps a flat image flat; sensor noise does not.
    assert plain.std(axis=(1, 2, 3)).max() < 1e-3
    assert noisy.std(axis=(1, 2, 3)).max() > 1.0
    assert noisy.min() >= 0.0 and noisy.max() <= 255.0
    np.testing.assert_array_equal(noisy, augment_batch(flat, 0, 1, 0, sensor=True))


def test_view_rows_take_every_image_and_distinct_views_each_epoch():
    from model.classifier import view_rows

    n, views, per = 7, 5, 2
    rows = view_rows(n, views, per, seed=0, epoch=0)
    assert rows.shape == (n * (per + 1),) and len(set(rows)) == len(rows)
    item, view = rows % n, rows // n
    assert sorted(item[view == 0]) == list(range(n))  # every image once, as it is
    assert np.bincount(item, minlength=n).tolist() == [per + 1] * n
    assert view.max() <= views
    np.testing.assert_array_equal(rows, view_rows(n, views, per, seed=0, epoch=0))
    later = view_rows(n, views, per, seed=0, epoch=1)
    assert set(rows) != set(later)  # another epoch, other views
    with pytest.raises(ConfigError, match=re.escape("Received `views_per_epoch=3`")):
        get_recipe("tiny").with_overrides(augment_views=2, views_per_epoch=3)


def test_training_on_a_draw_of_views_is_deterministic(tmp_path, image_folder):
    from model.training import train_and_save
    from tests.conftest import tiny_recipe

    # Fine-tuned with pooled levels: the top has two inputs.
    recipe = tiny_recipe().with_overrides(augment_views=3, views_per_epoch=1,
                                          finetune_from="block_15_add",
                                          pool_layers=("block_12_add", "block_14_add"))
    a = train_and_save(image_folder, recipe, tmp_path / "a.keras", weights="none")
    b = train_and_save(image_folder, recipe, tmp_path / "b.keras", weights="none")
    assert a["history"] == b["history"] and a["recipe"]["views_per_epoch"] == 1
    full = train_and_save(image_folder, recipe.with_overrides(views_per_epoch=3),
                          tmp_path / "c.keras", weights="none")
    assert full["history"] != a["history"]  # the draw changed what was trained on
    mixed = train_and_save(image_folder, recipe.with_overrides(mixup=0.4),
                           tmp_path / "d.keras", weights="none")
    assert mixed["history"] != a["history"] and mixed["recipe"]["mixup"] == 0.4
    every_view_mixed = train_and_save(image_folder, recipe.with_overrides(
        views_per_epoch=3, mixup=0.4), tmp_path / "e.keras", weights="none")
    assert every_view_mixed["history"] != full["history"]  # mixed with every view drawn too


def test_mixup_blends_each_row_and_its_label_with_one_partner_and_weight():
    from model.classifier import _mixup

    rng = np.random.default_rng(3)
    maps, pooled, y = rng.random((6, 2, 2, 3)), rng.random((6, 4)), np.eye(6)
    (m, p), ym = _mixup((maps, pooled), y, 0.4, [0, 1, 2])
    np.testing.assert_allclose(ym.sum(axis=1), 1.0, rtol=1e-6)
    for i in range(6):
        partner = [k for k in np.flatnonzero(ym[i] > 0) if k != i] or [i]
        lam = ym[i, i]
        np.testing.assert_allclose(m[i], lam * maps[i] + (1 - lam) * maps[partner[0]], rtol=1e-5)
        np.testing.assert_allclose(p[i], lam * pooled[i] + (1 - lam) * pooled[partner[0]],
                                   rtol=1e-5)
    again = _mixup((maps, pooled), y, 0.4, [0, 1, 2])
    np.testing.assert_array_equal(again[1], ym)
    assert not np.array_equal(_mixup((maps, pooled), y, 0.4, [0, 1, 3])[1], ym)
    bad = "Received `mixup=0.2`, `views_per_epoch=None`"
    with pytest.raises(ConfigError, match=re.escape(bad)):
        get_recipe("tiny").with_overrides(mixup=0.2)


def test_weight_averaging_changes_what_is_kept_not_how_it_trains(tmp_path, image_folder):
    import keras

    from model.training import train_and_save
    from tests.conftest import tiny_recipe

    recipe = tiny_recipe().with_overrides(early_stopping_patience=0)  # every epoch, no restore
    raw = train_and_save(image_folder, recipe, tmp_path / "raw.keras", weights="none")
    ema = train_and_save(image_folder, recipe.with_overrides(ema_momentum=0.5),
                         tmp_path / "ema.keras", weights="none")
    # The trained trajectory is the same; validation reads the averaged weights.
    assert [h["loss"] for h in raw["history"]] == [h["loss"] for h in ema["history"]]
    assert [h["val_loss"] for h in raw["history"]] != [h["val_loss"] for h in ema["history"]]
    kept = [keras.saving.load_model(tmp_path / f, compile=False).get_layer("predictions")
            .get_weights()[0] for f in ("raw.keras", "ema.keras")]
    assert not np.allclose(*kept)  # the average was saved, not the last step's weights
    with pytest.raises(ConfigError, match=re.escape("Received `ema_momentum=1.0`")):
        recipe.with_overrides(ema_momentum=1.0)


def _tiny_top_recipe():
    from tests.conftest import tiny_recipe

    return tiny_recipe().with_overrides(finetune_from="block_15_add",
                                        pool_layers=("block_12_add", "block_14_add"))


def test_an_ensemble_is_one_model_with_the_mean_of_its_members_logits(tmp_path):
    import keras

    from audit.checks.saliency import target_layer
    from model.classifier import build_network
    from model.ensemble import assemble
    from model.predict import feature_layer

    recipe = _tiny_top_recipe()
    members = [build_network(recipe, 3, weights=None) for _ in range(3)]
    x = np.random.default_rng(0).uniform(0, 255, (4, 32, 32, 3)).astype(np.float32)
    levels = keras.Model(members[0].input, members[0].get_layer("pool_levels").output)(x)
    for m in members:  # as fit_cached does: every member adapts on the first's features
        m.get_layer("pool_levels_norm").adapt(levels)

    def logits(m, frozen):
        """m's logits on the features of ``frozen``'s frozen part."""
        cut = recipe.finetune_from
        top = keras.Model([m.get_layer(cut).output, m.get_layer("pool_levels").output],
                          m.get_layer("predictions").input)
        f = keras.Model(frozen.input, [frozen.get_layer(cut).output,
                                       frozen.get_layer("pool_levels").output])(x)
        last = m.get_layer("predictions")
        return top(f).numpy() @ last.kernel.numpy() + last.bias.numpy()

    joined = assemble(members, recipe)
    mean = np.mean([logits(m, members[0]) for m in members], axis=0)
    np.testing.assert_allclose(logits(joined, joined), mean, atol=1e-5)
    assert np.abs(mean - logits(members[0], members[0])).max() > 1e-3  # members differ
    joined.save(tmp_path / "e.keras")
    again = keras.saving.load_model(tmp_path / "e.keras", compile=False)
    np.testing.assert_allclose(again(x).numpy(), joined(x).numpy(), atol=1e-6)
    assert target_layer(again).name == "member_maps"  # Grad-CAM sees every member
    assert feature_layer(again).input.shape[-1] == 3 * recipe.dense_units
    with pytest.raises(ConfigError, match=re.escape("Received `members=2`")):
        get_recipe("tiny").with_overrides(members=2)  # a head-only recipe
    with pytest.raises(ConfigError, match=re.escape("Received `members=0`")):
        recipe.with_overrides(members=0)


def test_training_members_keeps_the_first_as_trained_alone(tmp_path, image_folder):
    import keras

    from model.training import train_and_save

    recipe = _tiny_top_recipe()
    one = train_and_save(image_folder, recipe, tmp_path / "one.keras", weights="none")
    two = train_and_save(image_folder, recipe.with_overrides(members=2), tmp_path / "two.keras",
                         weights="none")
    n = len(one["history"])
    assert [h["stage"] for h in two["history"]] == ["member 0"] * n + ["member 1"] * n
    assert [h["loss"] for h in two["history"][:n]] == [h["loss"] for h in one["history"]]
    alone = keras.saving.load_model(tmp_path / "one.keras", compile=False)
    joined = keras.saving.load_model(tmp_path / "two.keras", compile=False)
    for layer in joined.get_layer("member_0").layers[1:]:
        for a, b in zip(layer.get_weights(), alone.get_layer(layer.name).get_weights()):
            np.testing.assert_array_equal(a, b)
    assert two["metrics"]["test"]["accuracy"] is not None


def test_a_cosine_schedule_runs_the_learning_rate_down_to_zero_over_the_recipe_s_epochs():
    from model.classifier import _optimizer_and_loss
    from tests.conftest import tiny_recipe

    recipe = tiny_recipe().with_overrides(lr_schedule="cosine", epochs=3)
    opt, _ = _optimizer_and_loss(recipe, steps_per_epoch=10)
    at = {}
    for step in (0, 15, 30):
        opt.iterations.assign(step)
        at[step] = float(opt.learning_rate)
    assert at == pytest.approx({0: recipe.learning_rate, 15: recipe.learning_rate / 2, 30: 0.0})
    constant, _ = _optimizer_and_loss(recipe.with_overrides(lr_schedule="constant"), 10)
    constant.iterations.assign(30)
    assert float(constant.learning_rate) == pytest.approx(recipe.learning_rate)
    with pytest.raises(ConfigError, match=re.escape("Received `lr_schedule='step'`")):
        recipe.with_overrides(lr_schedule="step")
