"""Pose of a known object (rig, board) from its corners in one image, with its covariance."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ulscal.calib.errors import CalibrationError
from ulscal.geometry.transforms import R_from_rotvec, invert, make_transform, rotvec_from_R

__all__ = ["PoseEstimate", "estimate_pose", "sample_poses"]


@dataclass(frozen=True)
class PoseEstimate:
    """``T_cam_obj`` with the covariance of its 6 parameters.

    Attributes
    ----------
    T_cam_obj : ndarray, shape (4, 4)
    cov6 : ndarray, shape (6, 6)
        Covariance of (rvec (rad), t (m)), first order, from the reprojection residuals.
    rms_px : float
        True RMS of the reprojection residuals.
    n_points : int
    """

    T_cam_obj: np.ndarray
    cov6: np.ndarray
    rms_px: float
    n_points: int

    @property
    def T_obj_cam(self) -> np.ndarray:
        return invert(self.T_cam_obj)


def estimate_pose(object_points, image_points, camera, *, what: str = "object") -> PoseEstimate:
    """Pose of an object from 2-D/3-D correspondences (pinhole + distortion, in air).

    Parameters
    ----------
    object_points : array_like, shape (N, 3)
        Points in the object frame (m); coplanar or not.
    image_points : array_like, shape (N, 2)
        Their pixels.
    camera : ulscal.camera.pinhole.CameraModel
        Calibrated intrinsics.

    Raises
    ------
    CalibrationError
        Fewer than 6 points, or no solution.
    """
    X = np.asarray(object_points, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(image_points, dtype=np.float64).reshape(-1, 2)
    if X.shape[0] != q.shape[0] or X.shape[0] < 6:
        raise CalibrationError(f"{what}: need ≥ 6 matching 3-D/2-D points for a pose; got {X.shape[0]}/{q.shape[0]}")
    K, dist = camera.to_opencv()
    ok, rvec, tvec = cv2.solvePnP(X, q, K, dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise CalibrationError(f"{what}: no pose found from {X.shape[0]} points (check the corner order)")
    rvec, tvec = cv2.solvePnPRefineLM(X, q, K, dist, rvec, tvec,
                                      criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15))
    proj, J = cv2.projectPoints(X, rvec, tvec, K, dist)
    r = (proj.reshape(-1, 2) - q).ravel()
    n = X.shape[0]
    J6 = J[:, :6]
    dof = max(2 * n - 6, 1)
    sigma2 = float(r @ r) / dof
    try:
        cov = sigma2 * np.linalg.inv(J6.T @ J6)
    except np.linalg.LinAlgError:
        raise CalibrationError(f"{what}: degenerate geometry, the pose is not determined (collinear points?)") from None
    T = make_transform(R_from_rotvec(rvec.ravel()), tvec.ravel())
    return PoseEstimate(T, cov, float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2)), n)


def sample_poses(est: PoseEstimate, n: int, rng: np.random.Generator) -> np.ndarray:
    """Draw ``n`` poses (n, 4, 4) from the first-order distribution of an estimate."""
    r0 = rotvec_from_R(est.T_cam_obj[:3, :3])
    t0 = est.T_cam_obj[:3, 3]
    L = np.linalg.cholesky(est.cov6 + 1e-30 * np.eye(6))
    d = rng.standard_normal((n, 6)) @ L.T
    return make_transform(R_from_rotvec(r0 + d[:, :3]), t0 + d[:, 3:])
