"""The one validator every check calls first."""

from __future__ import annotations

import numpy as np

from audit.core.errors import AuditError

_LENGTH_MISMATCH = "y_true has {0} items but y_prob has {1} rows"
_LABEL_RANGE = "y_true holds class index {0}, outside [0, {1})"
_NOT_PROBA = "y_prob rows must be finite, >= 0 and sum to 1 (row {0} sums to {1:.4f})"
_EMPTY = "no items to evaluate"


def check_predictions(
    y_true, y_prob, n_classes: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate labels and probabilities; return ``(y_true, y_prob, y_pred)``.

    Parameters
    ----------
    y_true : array-like of shape (n_items,)
        True class indices.
    y_prob : array-like of shape (n_items, n_classes)
        Predicted class probabilities, rows summing to 1.
    n_classes : int, optional
        Expected number of columns.

    Returns
    -------
    y_true : ndarray of int64, shape (n_items,)
    y_prob : ndarray of float64, shape (n_items, n_classes)
    y_pred : ndarray of int64, shape (n_items,), the arg-max class.
    """
    y_true = np.asarray(y_true, dtype=np.int64).reshape(-1)
    y_prob = np.asarray(y_prob, dtype=np.float64)
    if len(y_true) == 0:
        raise AuditError(_EMPTY)
    if y_prob.ndim != 2 or y_prob.shape[0] != len(y_true):
        raise AuditError(_LENGTH_MISMATCH.format(len(y_true), y_prob.shape[0]))
    k = y_prob.shape[1] if n_classes is None else n_classes
    if y_prob.shape[1] != k:
        raise AuditError(f"y_prob has {y_prob.shape[1]} columns, expected {k}")
    if y_true.min() < 0 or y_true.max() >= k:
        bad = y_true[(y_true < 0) | (y_true >= k)][0]
        raise AuditError(_LABEL_RANGE.format(bad, k))
    sums = y_prob.sum(axis=1)
    bad_rows = ~np.isfinite(sums) | (np.abs(sums - 1) > 1e-3) | np.any(y_prob < 0, axis=1)
    if bad_rows.any():
        row = int(np.flatnonzero(bad_rows)[0])
        raise AuditError(_NOT_PROBA.format(row, sums[row]))
    return y_true, y_prob, y_prob.argmax(axis=1)


# The parameters nearly every metric takes, documented once (NumPy style, as
# scikit-learn writes them) and put into each docstring by :func:`shares_params`.
SHARED_PARAMS = {
    "y_true": "y_true : array-like of shape (n_items,)\n    True class indices in [0, n_classes).",
    "y_prob": "y_prob : array-like of shape (n_items, n_classes)\n"
              "    Predicted probabilities, rows summing to 1.",
    "n_bins": "n_bins : int, default=15\n    Equal-width confidence bins over [0, 1].",
}


def shares_params(*names: str):
    """Decorator: put the :data:`SHARED_PARAMS` entries ``names`` first in the function's
    ``Parameters`` section, so ``help()`` and the API docs show them in full."""
    unknown = set(names) - set(SHARED_PARAMS)
    if unknown:
        raise ValueError(f"no shared parameter doc for {sorted(unknown)}")

    def decorate(fn):
        import inspect

        doc = inspect.cleandoc(fn.__doc__ or "")
        head = "Parameters\n----------\n"
        if head not in doc:
            raise ValueError(f"{fn.__qualname__}: docstring has no Parameters section")
        block = "".join(SHARED_PARAMS[n] + "\n" for n in names)
        fn.__doc__ = doc.replace(head, head + block, 1)
        return fn

    return decorate
