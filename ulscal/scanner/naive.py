r"""The naive triangulation: pinhole camera, dry laser plane, no ports, no refraction.

What a scanner calibrated in air computes if it ignores the water: the pixel is undistorted
with the in-air intrinsics, its ray leaves the optical centre straight, and meets the laser's
dry fan plane (the laser frame's x–z plane) straight:

.. math:: p_{cam} = \frac{d}{n \cdot v}\, v, \qquad v = K^{-1}\text{-undistorted ray of } q_{px}

with ``n`` the fan plane's unit normal and ``d`` its offset in the camera frame. Underwater it is
wrong by roughly the water's index (a flat port shrinks every ray angle, so ranges come out
≈ n_water times too short) — it is the baseline that the refraction-aware model
(`ulscal.scanner.triangulation`) is compared against, and, being the least work a line
scanner can do per point, the floor of the triangulation benchmark.
"""

from __future__ import annotations

import numpy as np

from ulscal.errors import DegenerateGeometryError
from ulscal.geometry._checks import as_vectors

__all__ = ["pinhole_plane_triangulate", "naive_triangulate"]


def pinhole_plane_triangulate(camera, normal_cam, offset_m: float, q_px):
    """Pixels → points on the plane ``normal_cam · p = offset_m`` along straight in-air rays.

    Parameters
    ----------
    camera : ulscal.camera.pinhole.CameraModel
        Intrinsics and distortion (the pixels are undistorted with them).
    normal_cam : array_like, shape (3,)
        Plane normal, camera frame (any non-zero length).
    offset_m : float
        The plane is ``normal_cam · p = offset_m`` (m times the normal's length).
    q_px : array_like, shape (..., 2)
        Pixels (distorted image).

    Returns
    -------
    p_cam : ndarray, shape (..., 3)
        Points, camera frame (m); zeros where not valid.
    valid : ndarray of bool, shape (...)
        False where the pixel cannot be undistorted, or its ray is parallel to the plane or
        meets it behind the camera.
    """
    n = as_vectors(normal_cam, 3, "normal_cam")
    norm = float(np.linalg.norm(n))
    if n.shape != (3,) or not norm > 0:
        raise DegenerateGeometryError(f"normal_cam must be a non-zero 3-vector; got {normal_cam!r}")
    n = n / norm
    d = float(offset_m) / norm        # the same plane with the unit normal
    v, ok = camera.unproject(as_vectors(q_px, 2, "q_px"))
    den = v @ n
    good = ok & (np.abs(den) > 1e-12)
    t = np.where(good, d / np.where(good, den, 1.0), 0.0)
    good &= t > 0
    return np.where(good[..., None], v * t[..., None], 0.0), good


def naive_triangulate(model, q_px):
    """The naive model of a `ScannerModel`: its in-air intrinsics and its laser's dry fan plane.

    Parameters
    ----------
    model : ulscal.scanner.assemble.ScannerModel
        Only ``model.camera.camera`` (the in-air `CameraModel`) and ``model.fan.T_cam_laser``
        are used: no port, no window, no water.
    q_px : array_like, shape (..., 2)

    Returns
    -------
    p_cam, valid : as `pinhole_plane_triangulate` (camera frame, m).
    """
    T = np.asarray(model.fan.T_cam_laser, dtype=float)
    n = T[:3, 1]                      # the fan is the laser frame's x–z plane: normal = laser y
    return pinhole_plane_triangulate(model.camera.camera, n, float(n @ T[:3, 3]), q_px)
