"""Polar ↔ Cartesian conversions (sonar beams, stripe profiles).

Angles in rad, measured from +x towards +y (counter-clockwise in a right-handed x-y plane).
"""

from __future__ import annotations

import numpy as np

from ulscal.geometry._checks import as_vectors

__all__ = ["cartesian_from_polar", "polar_from_cartesian", "polar_jacobian"]


def cartesian_from_polar(range_m, bearing_rad) -> np.ndarray:
    """Points (..., 2) in m from ranges (...) in m and bearings (...) in rad (broadcast)."""
    r = np.asarray(range_m, dtype=np.float64)
    a = np.asarray(bearing_rad, dtype=np.float64)
    return np.stack(np.broadcast_arrays(r * np.cos(a), r * np.sin(a)), axis=-1)


def polar_from_cartesian(p):
    """Ranges (m) and bearings (rad, in (-π, π]) of points (..., 2). The origin gives (0, 0)."""
    p = as_vectors(p, 2, "p")
    return np.hypot(p[..., 0], p[..., 1]), np.arctan2(p[..., 1], p[..., 0])


def polar_jacobian(range_m, bearing_rad) -> np.ndarray:
    """Jacobian ∂(x, y)/∂(r, α), shape (..., 2, 2): propagates (σ_r, σ_α) to a point covariance."""
    r = np.asarray(range_m, dtype=np.float64)
    a = np.asarray(bearing_rad, dtype=np.float64)
    r, a = np.broadcast_arrays(r, a)
    c, s = np.cos(a), np.sin(a)
    J = np.empty(r.shape + (2, 2))
    J[..., 0, 0], J[..., 0, 1] = c, -r * s
    J[..., 1, 0], J[..., 1, 1] = s, r * c
    return J
