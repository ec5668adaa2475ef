"""Vectorised bracketed 1-D root finding: the Illinois (modified regula falsi) method.

Each element keeps a bracket ``[a, b]`` with ``f(a)`` and ``f(b)`` of opposite signs. The
next point is the secant through the bracket ends (`illinois_point`); after evaluating it, the
end with the same sign is replaced, and if the same end was replaced twice in a row the other
end's function value is halved (`illinois_update`), which keeps the convergence superlinear.
The evaluation loop stays with the caller, who may need extra outputs or fallbacks per step.
"""

from __future__ import annotations

import numpy as np

__all__ = ["illinois_point", "illinois_update"]


def illinois_point(a: np.ndarray, b: np.ndarray, fa: np.ndarray, fb: np.ndarray) -> np.ndarray:
    """Secant point of each bracket (arrays broadcast); the midpoint where ``fa == fb``."""
    den = fb - fa
    ok = np.abs(den) > 0
    return np.where(ok, (a * fb - b * fa) / np.where(ok, den, 1.0), 0.5 * (a + b))


def illinois_update(a: np.ndarray, b: np.ndarray, fa: np.ndarray, fb: np.ndarray, x: np.ndarray, fx: np.ndarray,
                    side: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """New brackets after evaluating ``f(x) = fx``; returns ``(a, b, fa, fb, side)``.

    ``side`` (start with zeros) records which end was replaced last: −1 for ``a``, +1 for ``b``.
    """
    same_a = np.sign(fx) == np.sign(fa)
    fb = np.where(same_a & (side == -1), 0.5 * fb, fb)
    fa = np.where(~same_a & (side == 1), 0.5 * fa, fa)
    a, fa = np.where(same_a, x, a), np.where(same_a, fx, fa)
    b, fb = np.where(same_a, b, x), np.where(same_a, fb, fx)
    return a, b, fa, fb, np.where(same_a, -1, 1)
