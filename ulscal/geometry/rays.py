r"""Rays, planes and their intersections.

A ray is an origin ``o`` (..., 3) and a direction ``d`` (..., 3), points ``o + t d`` with
``t ≥ 0``; functions normalise ``d`` where they need a unit vector. A plane is a unit normal
``n`` (..., 3) and an offset ``offset_m`` (...) such that points ``x`` on it satisfy
``n · x = offset_m``.

Where an answer does not exist (ray parallel to the plane, parallel rays) the functions return a
boolean ``valid`` mask beside finite placeholder values (zeros), never NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ulscal.errors import DegenerateGeometryError
from ulscal.geometry._checks import as_vectors

__all__ = [
    "normalize",
    "Plane",
    "plane_from_points",
    "signed_distance_to_plane",
    "project_onto_plane",
    "intersect_ray_plane",
    "closest_points_of_rays",
    "distance_point_to_line",
]


def normalize(v, name: str = "v") -> np.ndarray:
    """Unit vectors along ``v`` (..., n); raises `DegenerateGeometryError` on zero vectors."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(n == 0) or not np.all(np.isfinite(n)):
        raise DegenerateGeometryError(f"{name} holds zero-length or non-finite vectors")
    return v / n


@dataclass(frozen=True)
class Plane:
    """A plane ``normal · x = offset_m`` (normal unit, stored normalised; frame by context)."""

    normal: np.ndarray
    offset_m: float

    def __post_init__(self):
        n = as_vectors(self.normal, 3, "normal")
        norm = np.linalg.norm(n)
        if n.shape != (3,) or not norm > 0:
            raise DegenerateGeometryError(f"plane normal must be a non-zero 3-vector; got {n}")
        object.__setattr__(self, "normal", n / norm)
        object.__setattr__(self, "offset_m", float(self.offset_m) / norm)

    @classmethod
    def from_point_normal(cls, point, normal) -> "Plane":
        n = normalize(as_vectors(normal, 3, "normal"), "normal")
        return cls(n, float(np.dot(n, as_vectors(point, 3, "point"))))

    def signed_distance(self, p) -> np.ndarray:
        """Signed distance (m) of points (..., 3), positive on the side the normal points to."""
        return signed_distance_to_plane(p, self.normal, self.offset_m)

    def intersect(self, o, d):
        """Intersect rays with this plane; see `intersect_ray_plane`."""
        return intersect_ray_plane(o, d, self.normal, self.offset_m)


def plane_from_points(p0, p1, p2):
    """Plane through three points (each (..., 3)); returns ``(normal, offset_m, valid)``.

    ``valid`` is False where the points are (numerically) collinear.
    """
    p0, p1, p2 = (as_vectors(p, 3, nm) for p, nm in ((p0, "p0"), (p1, "p1"), (p2, "p2")))
    c = np.cross(p1 - p0, p2 - p0)
    nc = np.linalg.norm(c, axis=-1)
    scale = np.maximum(np.linalg.norm(p1 - p0, axis=-1) * np.linalg.norm(p2 - p0, axis=-1), 1e-300)
    valid = nc > 1e-12 * scale
    n = np.where(valid[..., None], c / np.where(valid, nc, 1.0)[..., None], 0.0)
    return n, np.sum(n * p0, axis=-1), valid


def signed_distance_to_plane(p, normal, offset_m) -> np.ndarray:
    """``n · p - offset`` for points (..., 3) and unit normals (..., 3); shape (...)."""
    p = as_vectors(p, 3, "p")
    n = as_vectors(normal, 3, "normal")
    return np.sum(p * n, axis=-1) - np.asarray(offset_m, dtype=np.float64)


def project_onto_plane(p, normal, offset_m) -> np.ndarray:
    """Orthogonal projection of points (..., 3) onto planes with unit normals."""
    n = as_vectors(normal, 3, "normal")
    return as_vectors(p, 3, "p") - signed_distance_to_plane(p, n, offset_m)[..., None] * n


def intersect_ray_plane(o, d, normal, offset_m, *, eps: float = 1e-12):
    """Intersect rays ``o + t d`` with planes ``n · x = offset``.

    Parameters
    ----------
    o, d : array_like, shape (..., 3)
        Ray origins (m) and directions (any length; ``t`` is in units of ``|d|``).
    normal : array_like, shape (..., 3)
        Unit plane normals.
    offset_m : array_like, shape (...)

    Returns
    -------
    t : ndarray, shape (...)
        Ray parameter of the hit (0 where invalid). May be negative (plane behind the origin):
        test ``t >= 0`` if only forward hits count.
    p : ndarray, shape (..., 3)
        Hit points (m); the origin where invalid.
    valid : ndarray of bool, shape (...)
        False where the ray is parallel to the plane (``|n·d| ≤ eps |d|``).
    """
    o = as_vectors(o, 3, "o")
    d = as_vectors(d, 3, "d")
    n = as_vectors(normal, 3, "normal")
    den = np.sum(n * d, axis=-1)
    valid = np.abs(den) > eps * np.linalg.norm(d, axis=-1)
    num = np.asarray(offset_m, dtype=np.float64) - np.sum(n * o, axis=-1)
    t = np.where(valid, num / np.where(valid, den, 1.0), 0.0)
    return t, o + t[..., None] * d, valid


def closest_points_of_rays(o1, d1, o2, d2, *, eps: float = 1e-12):
    """Closest points of two lines ``o1 + s d1`` and ``o2 + t d2`` (the "mid-point" problem).

    Returns
    -------
    p1, p2 : ndarray, shape (..., 3)
        Closest points on line 1 and line 2 (m).
    s, t : ndarray, shape (...)
        Their parameters.
    distance_m : ndarray, shape (...)
        ``|p1 - p2|``.
    valid : ndarray of bool, shape (...)
        False where the lines are parallel (then ``s = 0`` and ``t`` is the foot of ``o1``).
    """
    o1, d1, o2, d2 = (as_vectors(x, 3, nm) for x, nm in ((o1, "o1"), (d1, "d1"), (o2, "o2"), (d2, "d2")))
    w = o1 - o2
    a = np.sum(d1 * d1, -1)
    b = np.sum(d1 * d2, -1)
    c = np.sum(d2 * d2, -1)
    dd = np.sum(d1 * w, -1)
    e = np.sum(d2 * w, -1)
    den = a * c - b * b
    valid = den > eps * a * c
    dsafe = np.where(valid, den, 1.0)
    s = np.where(valid, (b * e - c * dd) / dsafe, 0.0)
    t = np.where(valid, (a * e - b * dd) / dsafe, e / np.where(c > 0, c, 1.0))
    p1 = o1 + s[..., None] * d1
    p2 = o2 + t[..., None] * d2
    return p1, p2, s, t, np.linalg.norm(p1 - p2, axis=-1), valid


def distance_point_to_line(p, o, d) -> np.ndarray:
    """Distance (m) of points (..., 3) to lines through ``o`` along ``d`` (any non-zero length)."""
    p = as_vectors(p, 3, "p")
    u = normalize(as_vectors(d, 3, "d"), "d")
    w = p - as_vectors(o, 3, "o")
    return np.linalg.norm(w - np.sum(w * u, -1)[..., None] * u, axis=-1)
