"""Work over shares of a batch, one share per worker thread, each thread with its own
forward function (a LiteRT interpreter, an ONNX Runtime session, the Keras function)."""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np


def micro_batch_for(side: int) -> int:
    """Images per interpreter call for ``side`` x ``side`` inputs.

    Measured here (2 cores, the corruptions made in the same threads): MobileNetV2
    at 224 px runs fastest one image per call (~15 % over 32: its activations stay
    in the core's cache); at 128 px four per call; the 96 px tiny model sixteen
    (below that size the per-call overhead dominates)."""
    if side >= 192:
        return 1
    return 4 if side >= 112 else 16


class Shares:
    """Work over contiguous shares of a batch, one share per worker thread, each
    thread with its own forward function; called on a whole batch it is a
    forward function itself.

    Measured here, one single-threaded LiteRT interpreter per core, each given a
    share of the batch, beats one interpreter with an XNNPACK pool of the same
    size as soon as other work shares the cores: a pool waits for its slowest
    thread at every layer, a share only once per batch. :meth:`map` lets that
    other work (corrupting the share's images) run in the same thread, right
    before its forward pass, on images still in the core's cache.
    """

    def __init__(self, make_forward: Callable[[], Callable], workers: int,
                 micro_batch: int | None, feature_dim: int = 0):
        self.workers = max(1, int(workers))
        self.feature_dim = feature_dim  # of the forward's ``both`` (0: no features)
        self.micro_batch = micro_batch  # images per forward call; None: a whole share
        self._make = make_forward
        self._local = threading.local()
        self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="forward")
        # The interpreters live in the pool's threads: end them with this object.
        weakref.finalize(self, self._pool.shutdown, wait=False)

    def _forward(self) -> Callable:
        if not hasattr(self._local, "forward"):
            self._local.forward = self._make()
        return self._local.forward

    def shares(self, n: int) -> list[slice]:
        """Contiguous slices of ``range(n)``, one per worker, each a whole number of
        micro-batches (but the last)."""
        per = -(-n // self.workers)
        if self.micro_batch:
            per = max(self.micro_batch, -(-per // self.micro_batch) * self.micro_batch)
        return [slice(i, min(i + per, n)) for i in range(0, n, max(per, 1))]

    def map(self, fn: Callable[[slice, Callable], object], n: int) -> list:
        """``fn(share, forward)`` for each share of ``n`` items, in share order."""
        shares = self.shares(n)
        return list(self._pool.map(lambda sl: fn(sl, self._forward()), shares))

    def __call__(self, pixels) -> np.ndarray:
        x = np.asarray(pixels)
        parts = self.map(lambda sl, forward: forward(x[sl]), len(x))
        return np.concatenate(parts) if parts else self._forward()(x)
