"""Small statistics every layer reads the same way: confidence bins and the class
imbalance ratio."""

from __future__ import annotations

import numpy as np


def bin_edges(n_bins: int) -> np.ndarray:
    """Edges of ``n_bins`` equal-width confidence bins over [0, 1], shape (n_bins + 1,)."""
    return np.linspace(0.0, 1.0, n_bins + 1)


def confidence_bin(conf: np.ndarray, n_bins: int) -> np.ndarray:
    """The equal-width bin of each confidence, shape (n,): right-closed, 0 in the first."""
    return np.clip(np.ceil(conf * n_bins).astype(int) - 1, 0, n_bins - 1)


def imbalance_ratio(counts: dict[str, int]) -> float | None:
    """Largest / smallest class count among classes present (None if none)."""
    present = [n for n in counts.values() if n > 0]
    return max(present) / min(present) if present else None
