"""Shape and value checks used at the door of every geometry function."""

from __future__ import annotations

import numpy as np

from ulscal.errors import ShapeError

__all__ = ["as_vectors", "as_matrices", "check_finite"]


def as_vectors(x, n: int, name: str, dtype=np.float64) -> np.ndarray:
    """Return ``x`` as a float array of shape ``(..., n)``, or raise `ShapeError`.

    Parameters
    ----------
    x : array_like, shape (..., n)
    n : int
        Required size of the last axis.
    name : str
        Name of the argument, used in the error message.
    """
    a = np.asarray(x, dtype=dtype)
    if a.ndim < 1 or a.shape[-1] != n:
        raise ShapeError(f"{name} must have shape (..., {n}); got {a.shape}")
    return a


def as_matrices(x, rows: int, cols: int, name: str, dtype=np.float64) -> np.ndarray:
    """Return ``x`` as a float array of shape ``(..., rows, cols)``, or raise `ShapeError`."""
    a = np.asarray(x, dtype=dtype)
    if a.ndim < 2 or a.shape[-2:] != (rows, cols):
        raise ShapeError(f"{name} must have shape (..., {rows}, {cols}); got {a.shape}")
    return a


def check_finite(a: np.ndarray, name: str) -> np.ndarray:
    """Raise `ValueError` naming ``name`` if ``a`` holds NaN or infinity."""
    if not np.all(np.isfinite(a)):
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise ValueError(f"{name} holds {bad} non-finite value(s)")
    return a
