"""Building and training the classifier (MobileNetV2 or EfficientNet-Lite backbone).

Training never runs the frozen part of the network more than once per image
view: its output is cached in one forward pass and only the trainable top
(the head, plus the last backbone blocks when a recipe fine-tunes them) is
fitted on the cache for N epochs. The top model shares its layers with the
full model, so training it trains the full model that is saved.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from audit.core.errors import ConfigError, ModelError
from model.data import Dataset, stratified_split
from model.predict import compiled_forward, concat_items, run_batches
from model.recipes import Recipe, check_image_size

_ALPHAS = (0.35, 0.5, 0.75, 1.0, 1.3, 1.4)
_WEIGHTS_FILE = "mobilenet_v2_weights_tf_dim_ordering_tf_kernels_{alpha}_224_no_top.h5"
#: The file name first: a long message is cut at its end, never before the name.
_WEIGHTS_HINT = ("offline: put it in $KERAS_HOME/models/ (default ~/.keras/models/), or "
                 "connect once; `audit train` also takes --weights PATH")


def _check_build_args(image_size: int, alpha: float, weights: str | None) -> None:
    check_image_size(image_size)
    if alpha not in _ALPHAS:
        raise ConfigError(f"alpha must be one of {_ALPHAS}. Received `{alpha=}`")
    if weights not in (None, "none", "imagenet"):
        import os

        if not os.path.isfile(weights):
            raise ConfigError(
                f"weights file {weights} does not exist",
                "pass --weights imagenet, none, or the path of a MobileNetV2 no-top .h5 file",
            )


def _mobilenet_v2(image_size: int, alpha: float, weights: str | None):
    """MobileNetV2 without its top, at any square input size.

    ``weights="imagenet"`` goes through Keras' standard loading path (download,
    or the Keras cache under ``KERAS_HOME``) for the 224 px checkpoint, which is
    then reused at other sizes: convolution weights do not depend on input size.
    """
    import keras

    _check_build_args(image_size, alpha, weights)
    shape = (image_size, image_size, 3)
    app = keras.applications.MobileNetV2
    if weights in (None, "none"):
        return app(input_shape=shape, alpha=alpha, include_top=False, weights=None)
    if weights == "imagenet":
        try:
            ref = app(input_shape=(224, 224, 3), alpha=alpha, include_top=False, weights="imagenet")
        except Exception as exc:  # Keras raises bare Exception on a failed download.
            raise ModelError(
                f"ImageNet weights {_WEIGHTS_FILE.format(alpha=alpha)} (MobileNetV2 alpha "
                f"{alpha}) could not be loaded "
                f"({str(exc).splitlines()[0][:80] if str(exc) else type(exc).__name__})",
                _WEIGHTS_HINT,
            ) from None
        if image_size == 224:
            return ref
        net = app(input_shape=shape, alpha=alpha, include_top=False, weights=None)
        net.set_weights(ref.get_weights())
        return net
    try:
        return app(input_shape=shape, alpha=alpha, include_top=False, weights=weights)
    except (ValueError, OSError) as exc:
        raise ModelError(
            f"{weights}: not MobileNetV2 alpha {alpha} no-top weights ({exc})",
            "pass the .h5 file matching the recipe's alpha",
        ) from None


#: Backbones with their own builder; any other name is a ``keras.applications`` model.
BACKBONES = ("mobilenet_v2", "efficientnet_lite0", "efficientnet_lite1")


def build_backbone(backbone: str, image_size: int, alpha: float, weights: str | None):
    """The recipe's backbone without its top, at any square input size.

    ``"mobilenet_v2"`` (width ``alpha``) and ``"efficientnet_lite0"`` / ``"_lite1"``
    (:mod:`model.efficientnet_lite`, from the files in Keras' cache) have their own
    builders; any other name is looked up in ``keras.applications`` (e.g.
    ``"EfficientNetB0"``, ``"ConvNeXtTiny"``) and loaded through Keras' normal
    ``weights="imagenet"`` path (a download, for users with internet)."""
    if backbone == "mobilenet_v2":
        return _mobilenet_v2(image_size, alpha, weights)
    if backbone.startswith("efficientnet_lite"):
        from model import efficientnet_lite

        return efficientnet_lite.build(backbone, image_size, weights)
    return _keras_application(backbone, image_size, weights)


def _keras_application(name: str, image_size: int, weights: str | None):
    import keras

    app = getattr(keras.applications, name, None)
    if not callable(app) or name.startswith("_") or name[0].islower():
        raise ConfigError(f"unknown backbone; expected one of {BACKBONES} or a "
                          f"keras.applications model name such as 'EfficientNetB0'. "
                          f"Received `backbone={name!r}`")
    check_image_size(image_size)
    try:
        return app(input_shape=(image_size, image_size, 3), include_top=False,
                   weights=None if weights == "none" else weights)
    except Exception as exc:  # Keras raises bare Exception on a failed download
        raise ModelError(f"could not build {name} with weights={weights!r} "
                         f"({str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__})",
                         "connect to the internet once (Keras caches the file under "
                         "$KERAS_HOME/models), or pass --weights PATH or none") from None


def build_network(recipe: Recipe, n_classes: int, weights: str | None = "imagenet"):
    """Backbone + GlobalAveragePooling -> Dropout -> Dense ReLU -> Dense softmax.

    With ``recipe.pool_layers`` the pooled outputs of those earlier layers are
    concatenated, standardised (a ``Normalization`` layer, adapted on the
    training features) and joined to the final pooled features before the head.
    The backbone is frozen up to ``recipe.finetune_from`` (all of it when None);
    batch-norm layers stay frozen everywhere.
    """
    import keras

    if n_classes < 2:
        raise ConfigError(f"need at least 2 classes to train. Received `{n_classes=}`")
    base = build_backbone(recipe.backbone, recipe.image_size, recipe.alpha, weights)
    names = [layer.name for layer in base.layers]
    _check_layers(recipe, names)
    x = keras.layers.GlobalAveragePooling2D(name="pool")(base.output)
    if recipe.pool_layers:
        levels = [keras.layers.GlobalAveragePooling2D(name=f"pool_{n}")(base.get_layer(n).output)
                  for n in recipe.pool_layers]
        if len(levels) > 1:
            levels = [keras.layers.Concatenate(name="pool_levels")(levels)]
        scaled = keras.layers.Normalization(name="pool_levels_norm")(levels[0])
        x = keras.layers.Concatenate(name="pool_all")([x, scaled])
    x = keras.layers.Dropout(recipe.dropout, name="dropout")(x)
    x = keras.layers.Dense(recipe.dense_units, activation="relu", name="fc")(x)
    out = keras.layers.Dense(n_classes, activation="softmax", name="predictions")(x)
    model = keras.Model(base.input, out, name=f"waste_{recipe.name}")
    first = names.index(recipe.finetune_from) + 1 if recipe.finetune_from else len(names)
    for i, layer in enumerate(base.layers):
        layer.trainable = i >= first and not isinstance(layer, keras.layers.BatchNormalization)
    return model


def _check_layers(recipe: Recipe, names: list[str]) -> None:
    """The recipe's layer names exist, and pooled layers lie in the frozen part."""
    for field_name, layer in [("finetune_from", recipe.finetune_from)] + [
            ("pool_layers", n) for n in recipe.pool_layers]:
        if layer is not None and layer not in names:
            raise ConfigError(
                f"layer {layer!r} is not in {recipe.backbone}. "
                f"Received `{field_name}={layer!r}`")
    cut = names.index(recipe.finetune_from) if recipe.finetune_from else len(names)
    late = [n for n in recipe.pool_layers if names.index(n) > cut]
    if late:
        raise ConfigError(
            f"pooled layers must come before finetune_from={recipe.finetune_from!r}, "
            f"so that their features can be cached. Received `pool_layers={late}`")


def _cut(model, recipe: Recipe):
    """(extractor, top): the frozen part and the trainable part of ``model``.

    The extractor's outputs are the top's inputs: the cut layer's output, plus
    the concatenated pooled features when the recipe pools earlier layers.
    """
    import keras

    cut = [model.get_layer(recipe.finetune_from or "pool").output]
    if recipe.pool_layers:
        levels = "pool_levels" if len(recipe.pool_layers) > 1 else f"pool_{recipe.pool_layers[0]}"
        cut.append(model.get_layer(levels).output)
    cut = cut if len(cut) > 1 else cut[0]
    return keras.Model(model.input, cut), keras.Model(cut, model.output)


def _inputs(x):
    """Keras reads several inputs from a list, not a tuple."""
    return list(x) if isinstance(x, tuple) else x


def _head(x, n: int):
    """The first ``n`` items of one array or of each array of a tuple."""
    return tuple(a[:n] for a in x) if isinstance(x, tuple) else x[:n]


@dataclass
class TrainResult:
    """A trained model and what to record about it."""

    model: object
    history: list[dict]
    split: dict[str, list[str]]
    metrics: dict
    timings: dict = field(default_factory=dict)


def _epoch_callback(report: Callable[[int, dict], None]):
    """A Keras callback calling ``report(epoch, logs)`` after each epoch (1-based)."""
    import keras

    return keras.callbacks.LambdaCallback(
        on_epoch_end=lambda epoch, logs: report(epoch + 1, dict(logs or {})))


def _features(forward, images, seed, views, progress, sensor=False, background=0.0):
    """Frozen-part outputs of the images (view 0) and ``views`` augmented copies, stacked."""
    from model.augment import augment_batch
    from model.backgrounds import object_alpha

    # An image's object mask is the same in every view: found once, before the views.
    masks = [object_alpha(images[s : s + 64]) for s in range(0, len(images), 64)] \
        if background and views else None
    jobs = [(view, b, start) for view in range(1, views + 1)
            for b, start in enumerate(range(0, len(images), 64))]

    def augmented(job):
        view, b, start = job
        return augment_batch(images[start : start + 64], seed, view, b, sensor=sensor,
                             background=background, masks=masks[b] if masks else None)

    out = [run_batches(forward, images, 64, progress)]
    # The next batch is augmented (much of it single-threaded numpy) while this one runs
    # through the network; every draw is keyed by (seed, view, batch), so the order of
    # work cannot change a view.
    with ThreadPoolExecutor(1) as pool:
        pending = pool.submit(augmented, jobs[0]) if jobs else None
        for k in range(len(jobs)):
            batch = pending.result()
            if k + 1 < len(jobs):
                pending = pool.submit(augmented, jobs[k + 1])
            out.append(run_batches(forward, batch, 64, progress))
    return concat_items(out)


def _accuracy_report(proba: np.ndarray, labels: np.ndarray, classes: list[str]) -> dict:
    pred = proba.argmax(axis=1)
    recall = {
        c: (float(np.mean(pred[labels == k] == k)) if np.any(labels == k) else None)
        for k, c in enumerate(classes)
    }
    return {"n": int(len(labels)), "accuracy": float(np.mean(pred == labels)), "recall": recall}


def _history(fit, stage: str) -> list[dict]:
    n = len(fit.history.get("loss", []))
    return [{"epoch": e + 1, "stage": stage,
             **{k: float(v[e]) for k, v in fit.history.items()}} for e in range(n)]


def _optimizer_and_loss(recipe: Recipe, steps_per_epoch: int):
    import keras

    ema = {"use_ema": True, "ema_momentum": recipe.ema_momentum} \
        if recipe.ema_momentum is not None else {}
    lr = recipe.learning_rate
    if recipe.lr_schedule == "cosine":
        lr = keras.optimizers.schedules.CosineDecay(lr, recipe.epochs * steps_per_epoch)
    if recipe.weight_decay:
        opt = keras.optimizers.AdamW(lr, weight_decay=recipe.weight_decay, **ema)
    else:
        opt = keras.optimizers.Adam(lr, **ema)
    return opt, keras.losses.CategoricalCrossentropy(label_smoothing=recipe.label_smoothing)


def _class_weight(recipe: Recipe, y_train: np.ndarray) -> dict[int, float] | None:
    from sklearn.utils.class_weight import compute_class_weight

    if not recipe.class_weight:
        return None
    present = np.unique(y_train)
    w = compute_class_weight("balanced", classes=present, y=y_train)
    return {int(c): float(v) for c, v in zip(present, w)}


def _callbacks(recipe: Recipe, has_val: bool, on_epoch) -> list:
    import keras

    callbacks = [_epoch_callback(on_epoch)] if on_epoch is not None else []
    if recipe.ema_momentum is not None:
        # First, so that validation and early stopping's snapshot of the best epoch
        # (taken in on_epoch_end, after this swap) see the averaged weights.
        callbacks.insert(0, keras.callbacks.SwapEMAWeights(swap_on_epoch=True))
    if recipe.early_stopping_patience and has_val:
        callbacks.append(keras.callbacks.EarlyStopping(
            monitor="val_loss", patience=recipe.early_stopping_patience,
            restore_best_weights=True))
    return callbacks


def cached_features(model, recipe: Recipe, images: np.ndarray, idx: dict[str, np.ndarray],
                    seed: int, on_items=None) -> dict:
    """The frozen part's outputs per split (``idx``: split -> indices into ``images``):
    the training split with ``recipe.augment_views`` augmented views after the images
    themselves; what :func:`fit_cached` trains the top on. Any model built from the same
    recipe and weights gives the same features, so a search over the top's
    hyper-parameters reuses them."""
    extractor, _ = _cut(model, recipe)
    frozen = compiled_forward(extractor, recipe.preprocessing)
    return {k: _features(frozen, images[v], seed, recipe.augment_views if k == "train" else 0,
                         on_items, recipe.augment_sensor, recipe.augment_background)
            for k, v in idx.items() if len(v)}


def view_rows(n_items: int, views: int, per_epoch: int, seed: int, epoch: int) -> np.ndarray:
    """Rows of the cached training features one epoch trains on, in training order.

    The cache holds view 0 (the images) and then each augmented view, every view over
    all ``n_items`` items (row ``view * n_items + item``). An epoch takes every item's
    view 0 and ``per_epoch`` of its ``views`` augmented views, drawn without
    replacement, shuffled; a pure function of (seed, epoch).

    Returns
    -------
    ndarray of shape (n_items * (per_epoch + 1),), int64
    """
    rng = np.random.default_rng([seed, epoch, 0x5EED])
    chosen = np.argsort(rng.random((n_items, views)), axis=1)[:, :per_epoch] + 1
    rows = np.concatenate([np.arange(n_items), (chosen * n_items + np.arange(n_items)[:, None])
                           .ravel()])
    return rows[rng.permutation(len(rows))]


def _mixup(xs: tuple, y: np.ndarray, alpha: float, key: list[int]) -> tuple[tuple, np.ndarray]:
    """Each row of every array in ``xs`` and of ``y`` blended with a partner row of the
    batch, weights ~ Beta(alpha, alpha), drawn from ``key``; float32."""
    rng = np.random.default_rng(key)
    lam = rng.beta(alpha, alpha, len(y)).astype(np.float32)
    partner = rng.permutation(len(y))

    def blend(a):
        w = lam.reshape((-1,) + (1,) * (a.ndim - 1))
        return w * a + (1 - w) * a[partner]

    return tuple(blend(a) for a in xs), blend(y)


def _view_epochs(x, y: np.ndarray, n_items: int, recipe: Recipe, seed: int):
    """A ``keras.utils.PyDataset`` of :func:`view_rows` batches, a fresh draw each epoch."""
    import keras

    class ViewEpochs(keras.utils.PyDataset):
        def __init__(self):
            super().__init__()
            self.epoch = 0
            self.rows = view_rows(n_items, recipe.augment_views, recipe.views_per_epoch,
                                  seed, 0)

        @property
        def num_batches(self) -> int:
            return -(-len(self.rows) // recipe.batch_size)

        def on_epoch_begin(self) -> None:
            # Keras calls this before it starts reading the epoch's batches.
            self.rows = view_rows(n_items, recipe.augment_views, recipe.views_per_epoch,
                                  seed, self.epoch)
            self.epoch += 1

        def __getitem__(self, i: int):
            rows = np.sort(self.rows[i * recipe.batch_size:(i + 1) * recipe.batch_size])
            xs, ys = tuple(a[rows] for a in x) if isinstance(x, tuple) else (x[rows],), y[rows]
            if recipe.mixup:
                xs, ys = _mixup(xs, ys, recipe.mixup, [seed, self.epoch, i, 0x313])
            # Several inputs as a tuple: tf.data, which carries the batches, takes no lists.
            return (xs if isinstance(x, tuple) else xs[0]), ys

    return ViewEpochs()


def fit_cached(model, recipe: Recipe, feats: dict, y: dict[str, np.ndarray], n_classes: int,
               on_epoch=None, seed: int = 0):
    """Train ``model``'s top on :func:`cached_features` ``feats`` (labels ``y`` per split):
    the Keras fit history, and each split's probabilities of its clean items. ``seed``
    fixes which views an epoch trains on when ``recipe.views_per_epoch`` is set (the
    initialisation and shuffling come from Keras' global seed)."""

    _, top = _cut(model, recipe)
    if recipe.pool_layers:
        # Standardise with the statistics of the training features, as the
        # cached pooled levels are (views included).
        model.get_layer("pool_levels_norm").adapt(feats["train"][1])
    onehot = np.eye(n_classes, dtype=np.float32)
    has_val = "val" in feats
    y_train = np.tile(y["train"], recipe.augment_views + 1)
    if recipe.mixup or (recipe.views_per_epoch is not None
                        and recipe.views_per_epoch < recipe.augment_views):
        # The draw of views (all of them when views_per_epoch = augment_views) and mixup
        # happen per batch.
        epochs = _view_epochs(feats["train"], onehot[y_train], len(y["train"]), recipe, seed)
        data, steps = {"x": epochs}, epochs.num_batches
    else:
        data = {"x": _inputs(feats["train"]), "y": onehot[y_train],
                "batch_size": recipe.batch_size, "shuffle": True}
        steps = -(-len(y_train) // recipe.batch_size)
    opt, loss = _optimizer_and_loss(recipe, steps)
    # Many small steps per compiled call: on cached features Keras' per-step Python
    # overhead, not arithmetic, is what costs.
    top.compile(optimizer=opt, loss=loss, metrics=["accuracy"], steps_per_execution=16)
    fit = top.fit(
        **data,
        validation_data=(_inputs(feats["val"]), onehot[y["val"]]) if has_val else None,
        epochs=recipe.epochs, class_weight=_class_weight(recipe, y["train"]),
        callbacks=_callbacks(recipe, has_val, on_epoch), verbose=0,
    )
    return fit, _clean_probabilities(top, feats, y)


def _clean_probabilities(top, feats: dict, y: dict[str, np.ndarray]) -> dict:
    """Each split's probabilities of its clean items (the rows before the views), by
    ``top`` (a model of the cached features) in inference mode."""
    import tensorflow as tf

    clean = {k: _head(f, len(y[k])) for k, f in feats.items()}
    top_fwd = tf.function(lambda f: top(_inputs(f), training=False), reduce_retracing=True)
    return {k: run_batches(top_fwd, f, 256) for k, f in clean.items()}


def _fit_members(model, recipe: Recipe, feats: dict, y: dict[str, np.ndarray],
                 n_classes: int, on_epoch, seed: int, weights):
    """:func:`fit_cached` once per ``recipe.members`` (member ``j`` from seed ``seed + j``;
    member 0 is ``model``, as trained without members), then :func:`model.ensemble.assemble`:
    the model, the members' histories in order (stage ``cached``, or ``member j``) and
    each split's probabilities."""
    import keras

    if recipe.members == 1:
        fit, proba = fit_cached(model, recipe, feats, y, n_classes, on_epoch, seed)
        return model, _history(fit, "cached"), proba
    from model.ensemble import assemble

    members, history = [], []
    for j in range(recipe.members):
        if j:
            keras.utils.set_random_seed(seed + j)
            model = build_network(recipe, n_classes, weights)
        report = None if on_epoch is None else (
            lambda epoch, logs, j=j: on_epoch(epoch, {**logs, "member": j + 1}))
        fit, _ = fit_cached(model, recipe, feats, y, n_classes, report, seed + j)
        members.append(model)
        history += _history(fit, f"member {j}")
    joined = assemble(members, recipe)
    return joined, history, _clean_probabilities(_cut(joined, recipe)[1], feats, y)


def train(
    data: Dataset,
    recipe: Recipe,
    *,
    seed: int = 0,
    weights: str | None = "imagenet",
    cached: bool = True,
    on_items: Callable[[int], None] | None = None,
    on_epoch: Callable[[int, dict], None] | None = None,
) -> TrainResult:
    """Train ``recipe`` on ``data``'s training split.

    Parameters
    ----------
    data : Dataset
        Decoded at ``recipe.image_size``.
    recipe : Recipe
    seed : int
        Fixes the split, the augmentation, initialisation and shuffling.
    weights : {"imagenet", "none"} or path
    cached : bool, default=True
        Train the top on cached features (fast). ``False`` runs plain
        ``model.fit`` over images (kept for the benchmark; no augmentation).
    on_items, on_epoch : callable, optional
        Progress: items forwarded, and (epoch, logs) after each epoch (with
        ``logs["member"]``, 1-based, when the recipe has several members).

    Returns
    -------
    TrainResult
        ``metrics`` holds accuracy and per-class recall on each split, computed
        in inference mode.
    """
    import keras
    import tensorflow as tf

    if data.images.shape[1] != recipe.image_size:
        raise ConfigError(
            f"data decoded at {data.images.shape[1]} px but recipe {recipe.name!r} "
            f"needs {recipe.image_size} px"
        )
    if not cached and (recipe.augment_views or recipe.pool_layers or recipe.members > 1):
        raise ConfigError(
            "plain fit supports recipes without augmentation, pooled levels or members only")
    keras.utils.set_random_seed(seed)
    tf.config.experimental.enable_op_determinism()
    n_classes = len(data.classes)
    idx = split_indices(data, recipe, seed)
    model = build_network(recipe, n_classes, weights)
    y = {k: data.labels[v] for k, v in idx.items()}
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if cached:
        feats = cached_features(model, recipe, data.images, idx, seed, on_items)
        timings["features_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        model, history, proba = _fit_members(model, recipe, feats, y, n_classes, on_epoch,
                                             seed, weights)
        timings["fit_s"] = time.perf_counter() - t1
    else:
        forward = compiled_forward(model, recipe.preprocessing)

        def pixels(k):
            # The preprocessing must match the cached path exactly.
            from model.preprocess import preprocess_input

            return preprocess_input(data.images[idx[k]], recipe.preprocessing).numpy()

        onehot = np.eye(n_classes, dtype=np.float32)
        has_val = len(idx["val"]) > 0
        opt, loss = _optimizer_and_loss(recipe, -(-len(idx["train"]) // recipe.batch_size))
        model.compile(optimizer=opt, loss=loss, metrics=["accuracy"])
        fit = model.fit(
            pixels("train"), onehot[y["train"]],
            validation_data=(pixels("val"), onehot[y["val"]]) if has_val else None,
            epochs=recipe.epochs, batch_size=recipe.batch_size, shuffle=True,
            class_weight=_class_weight(recipe, y["train"]),
            callbacks=_callbacks(recipe, has_val, on_epoch), verbose=0,
        )
        timings["fit_s"] = time.perf_counter() - t0
        proba = {k: run_batches(forward, data.images[v], 64) for k, v in idx.items() if len(v)}
        history = _history(fit, "plain")
    timings["total_s"] = time.perf_counter() - t0

    metrics = {k: _accuracy_report(p, y[k], data.classes) for k, p in proba.items()}
    if "train" in metrics and "val" in metrics:
        metrics["train_val_gap"] = metrics["train"]["accuracy"] - metrics["val"]["accuracy"]
    split = {k: [data.paths[i] for i in v] for k, v in idx.items()}
    return TrainResult(model=model, history=history, split=split, metrics=metrics, timings=timings)


def split_indices(data: Dataset, recipe: Recipe, seed: int) -> dict[str, np.ndarray]:
    """train / val / test indices of ``data`` under the recipe's stratified split."""
    idx = dict(zip(("train", "val", "test"), stratified_split(data.labels, recipe.split, seed)))
    if len(idx["train"]) == 0:
        raise ConfigError(f"the training split is empty. Received `split={recipe.split}`")
    return idx
