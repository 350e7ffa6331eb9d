"""Forward throughput: one compiled tf.function vs model.predict, same model and images."""

from __future__ import annotations

import argparse
import time

import _common  # noqa: F401  (sets KERAS_HOME)
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--batch", type=int, default=64)
    args = ap.parse_args()
    from model.classifier import build_network
    from model.predict import compiled_forward, predict_proba
    from model.recipes import get_recipe

    recipe = get_recipe("strong").with_overrides(image_size=args.size)
    model = build_network(recipe, 6, "imagenet")
    images = np.random.default_rng(0).integers(0, 256, (args.n, args.size, args.size, 3),
                                               dtype=np.uint8)
    forward = compiled_forward(model, recipe.preprocessing)
    predict_proba(forward, images[: args.batch])  # trace
    t = time.perf_counter()
    a = predict_proba(forward, images, batch_size=args.batch)
    t_fn = time.perf_counter() - t
    x = images.astype(np.float32) / 127.5 - 1
    model.predict(x[: args.batch], verbose=0)
    t = time.perf_counter()
    b = model.predict(x, batch_size=args.batch, verbose=0)
    t_pred = time.perf_counter() - t
    print(f"{args.n} images at {args.size} px, batch {args.batch}")
    print(f"tf.function     : {args.n / t_fn:7.1f} img/s")
    print(f"model.predict   : {args.n / t_pred:7.1f} img/s")
    print(f"speed-up        : {t_pred / t_fn:.2f}x; max |diff| {np.abs(a - b).max():.2e}")


if __name__ == "__main__":
    main()
