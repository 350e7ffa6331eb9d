"""Several trained tops on one frozen backbone, as one ordinary classifier.

Tops trained from different seeds on the same cached features err on different items;
the mean of their logits is more accurate than any one of them. :func:`assemble` joins
``k`` networks of one recipe (the same frozen part, each with its own trained top) into
a single Keras model that the rest of the tool reads like any other:

    frozen part (shared) -> k copies of the fine-tuned block -> concatenated maps
    -> GlobalAveragePooling ("pool") [+ pooled levels] -> Dense "fc" (block-diagonal:
    member j's units read member j's pooled map and the levels only)
    -> Dense(softmax) "predictions" (the members' kernels stacked, divided by k)

so its logits are exactly the mean of the members' logits, its last 4-D layer (the
concatenated maps, Grad-CAM's) and its penultimate features (the members' ``fc`` units
side by side) exist, and the forward pass runs the frozen part once. Each member's block
is a nested model (``member_0`` ...); each extra member costs one fine-tuned block in the
forward pass.
"""

from __future__ import annotations

import numpy as np

from model.recipes import Recipe


def assemble(members: list, recipe: Recipe):
    """One model whose logits are the mean of ``members``' logits.

    Parameters
    ----------
    members : list of keras.Model
        Networks of :func:`model.classifier.build_network` for ``recipe`` whose tops were
        all trained on the features of the first member's frozen part
        (:func:`model.classifier.fit_cached` on one ``cached_features``). Only the first
        member's frozen part is used.
    recipe : Recipe
        With ``finetune_from`` set, which :class:`~model.recipes.Recipe` requires of a
        recipe with several members.

    Returns
    -------
    keras.Model
        Raw-or-preprocessed pixels as the members take them -> (n, n_classes) softmax.
    """
    import keras

    first, k = members[0], len(members)
    cut = first.get_layer(recipe.finetune_from).output
    # Each member's block as a model of its own, called on the shared cut: the members
    # are separate networks, so their layers are distinct and keep their weights.
    maps = [keras.Model(m.get_layer(recipe.finetune_from).output, m.get_layer("pool").input,
                        name=f"member_{j}")(cut) for j, m in enumerate(members)]
    x = keras.layers.Concatenate(name="member_maps")(maps)
    x = keras.layers.GlobalAveragePooling2D(name="pool")(x)
    width = int(maps[0].shape[-1])
    if recipe.pool_layers:
        x = keras.layers.Concatenate(name="pool_all")(
            [x, first.get_layer("pool_levels_norm").output])
    fcs = [m.get_layer("fc") for m in members]
    units = fcs[0].units
    fc = keras.layers.Dense(units * k, activation="relu", name="fc")
    last = [m.get_layer("predictions") for m in members]
    head = keras.layers.Dense(last[0].units, activation="softmax", name="predictions")
    out = head(fc(x))
    kernel = np.zeros(fc.kernel.shape, np.float32)
    for j, layer in enumerate(fcs):
        w = layer.kernel.numpy()
        cols = slice(j * units, (j + 1) * units)
        kernel[j * width:(j + 1) * width, cols] = w[:width]  # member j's own map
        kernel[k * width:, cols] = w[width:]  # the shared levels (none without pooling)
    fc.set_weights([kernel, np.concatenate([layer.bias.numpy() for layer in fcs])])
    head.set_weights([np.concatenate([layer.kernel.numpy() for layer in last]) / k,
                      np.mean([layer.bias.numpy() for layer in last], axis=0)])
    return keras.Model(first.input, out, name=f"{first.name}_x{k}")
