r"""Vector form of Snell's law at an interface.

For a unit incident direction ``d``, a unit interface normal ``n`` oriented along the
propagation (``d · n > 0``, pointing into the second medium) and indices ``n1 → n2``:

.. math::
    μ = n_1/n_2,\quad c_1 = d·n,\quad s_2^2 = μ^2 (1 - c_1^2),\quad
    t = μ d + \left(\sqrt{1 - s_2^2} - μ c_1\right) n

so that ``n1 |d × n| = n2 |t × n|`` and ``d``, ``n``, ``t`` are coplanar. Where ``s_2^2 > 1`` the
ray is totally internally reflected: `refract` then returns the mirror direction
``d - 2 c_1 n`` with ``ok = False`` (finite, never NaN); `refract_strict` raises.
"""

from __future__ import annotations

import numpy as np

from ulscal.errors import DegenerateGeometryError, TotalInternalReflectionError
from ulscal.geometry._checks import as_vectors

__all__ = ["refract", "refract_strict", "reflect"]


def reflect(d, n) -> np.ndarray:
    """Mirror directions ``d`` (..., 3) about planes with unit normals ``n`` (..., 3)."""
    d = as_vectors(d, 3, "d")
    n = as_vectors(n, 3, "n")
    return d - 2.0 * np.sum(d * n, axis=-1, keepdims=True) * n


def refract(d, n, n1, n2):
    """Refract unit directions at an interface (vector Snell's law).

    Parameters
    ----------
    d : array_like, shape (..., 3)
        Unit incident directions (any frame).
    n : array_like, shape (..., 3)
        Unit interface normals in the same frame. Either orientation is accepted: it is flipped
        where needed so that it points into the second medium.
    n1, n2 : float or array_like, shape (...)
        Refractive indices of the incident and the transmitting medium.

    Returns
    -------
    t : ndarray, shape (..., 3)
        Unit refracted directions; the reflected direction where ``ok`` is False.
    ok : ndarray of bool, shape (...)
        False where the ray is totally internally reflected.
    """
    d = as_vectors(d, 3, "d")
    n = as_vectors(n, 3, "n")
    n1 = np.asarray(n1, dtype=np.float64)
    n2 = np.asarray(n2, dtype=np.float64)
    if np.any(n1 <= 0) or np.any(n2 <= 0):
        raise DegenerateGeometryError(f"refractive indices must be positive; got n1={n1}, n2={n2}")
    c1 = np.sum(d * n, axis=-1)
    sign = np.where(c1 < 0, -1.0, 1.0)
    n = n * sign[..., None]
    c1 = np.abs(c1)
    mu = n1 / n2
    sin2_t = mu * mu * np.maximum(0.0, 1.0 - c1 * c1)
    ok = sin2_t <= 1.0
    c2 = np.sqrt(np.where(ok, 1.0 - sin2_t, 0.0))
    t = mu[..., None] * d + (c2 - mu * c1)[..., None] * n
    t = np.where(ok[..., None], t, d - 2.0 * c1[..., None] * n)
    t = t / np.linalg.norm(t, axis=-1, keepdims=True)
    return t, ok


def refract_strict(d, n, n1, n2) -> np.ndarray:
    """As `refract`, but raise `TotalInternalReflectionError` if any ray is totally reflected."""
    t, ok = refract(d, n, n1, n2)
    if not np.all(ok):
        bad = int(np.size(ok) - np.count_nonzero(ok))
        raise TotalInternalReflectionError(
            f"{bad} ray(s) totally internally reflected going from n={np.max(n1)} to n={np.min(n2)}"
        )
    return t
