"""A camera behind a flat port: pixels ↔ rays and points in the water.

`RefractiveCamera` joins a `CameraModel` (pinhole + OpenCV distortion, calibrated in air) and a
`FlatPort` (faces, thicknesses, indices, in the camera frame). Every quantity is in the camera
frame (m):

- `pixel_to_water_ray`: pixel → undistort → in-air ray from the optical centre → closed-form
  refraction through every face → ray in water (origin on the outer face, unit direction);
- `water_to_pixel`: point in water → exact in-air ray (`FlatPort.forward_project`) → pixel
  with distortion.

The two directions are independent code paths (a closed-form trace and a 1-D solve), so their
round trip is a real test of both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ulscal.camera.pinhole import CameraModel
from ulscal.geometry._checks import as_vectors
from ulscal.optics.flatport import FlatPort

__all__ = ["RefractiveCamera"]


@dataclass(frozen=True)
class RefractiveCamera:
    """Camera + flat port.

    Attributes
    ----------
    camera : CameraModel
        Intrinsics and distortion, calibrated in air.
    port : FlatPort
        The camera port, in the camera frame.
    """

    camera: CameraModel
    port: FlatPort

    def with_water(self, n_water: float) -> "RefractiveCamera":
        """The same camera in water of another refractive index."""
        return RefractiveCamera(self.camera, self.port.with_water(n_water))

    def pixel_to_water_ray(self, q_px):
        """Rays in water of pixels.

        Parameters
        ----------
        q_px : array_like, shape (..., 2)
            Pixels (OpenCV convention, distorted image).

        Returns
        -------
        o_water : ndarray, shape (..., 3)
            Ray origins on the outer face of the port (camera frame, m).
        d_water : ndarray, shape (..., 3)
            Unit ray directions in the water (camera frame).
        valid : ndarray of bool, shape (...)
            False where the pixel cannot be undistorted (beyond the distortion fold) or the
            ray does not leave the port; outputs there are zeros.
        """
        v_cam, ok_cam = self.camera.unproject(as_vectors(q_px, 2, "q_px"))
        v_cam = np.where(ok_cam[..., None], v_cam, np.array([0.0, 0.0, 1.0]))
        o, d, ok_port = self.port.back_project(v_cam)
        valid = ok_cam & ok_port
        vm = valid[..., None]
        return np.where(vm, o, 0.0), np.where(vm, d, 0.0), valid

    def water_to_pixel(self, p_water):
        """Pixels at which points in the water are seen.

        Parameters
        ----------
        p_water : array_like, shape (..., 3)
            Points in the water, camera frame (m).

        Returns
        -------
        q_px : ndarray, shape (..., 2)
            Pixels (not clipped to the image; test with `in_image`); zeros where invalid.
        valid : ndarray of bool, shape (...)
            False for points the port cannot image (behind it, outside its Snell window) or
            whose ray falls outside the lens model's domain.
        """
        v_cam, ok_port = self.port.forward_project(as_vectors(p_water, 3, "p_water"))
        q, ok_cam = self.camera.project(v_cam)
        valid = ok_port & ok_cam
        return np.where(valid[..., None], q, 0.0), valid

    def in_image(self, q_px, margin_px: float = 0.0) -> np.ndarray:
        """True where pixels (..., 2) lie inside the image, ``margin_px`` away from its edges."""
        q = as_vectors(q_px, 2, "q_px")
        w, h = self.camera.width_px, self.camera.height_px
        return ((q[..., 0] >= -0.5 + margin_px) & (q[..., 0] <= w - 0.5 - margin_px)
                & (q[..., 1] >= -0.5 + margin_px) & (q[..., 1] <= h - 0.5 - margin_px))
