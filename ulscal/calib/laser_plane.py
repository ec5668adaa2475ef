r"""The laser plane from factory rig images (thesis §3.6; DESIGN §6).

In air, at the factory, the fan leaves the laser without a window: it is a plane. Its line on
the rig's pattern plates (whose planes are known from the rig model and the camera's pose in
the rig) gives 3-D points on two non-parallel planes, hence the laser plane:

1. laser-on − laser-off → sub-pixel stripe per image row (`ulscal.laser.peaks`, centre of
   gravity);
2. undistort → rays from the optical centre (`CameraModel.unproject`);
3. intersect each ray with the plate planes (camera frame, from ``T_cam_rig``); keep the hit
   that lies on a plate's printed area, nearest first;
4. RANSAC + least-squares plane (`ulscal.geometry.fit`), consensus threshold 3× the expected
   point noise;
5. uncertainty = the fit's own covariance (point noise) + the effect of the rig-pose
   uncertainty, propagated by refitting with poses drawn from its covariance (Monte Carlo),
   because a pose error moves all points of a plate together and the residuals cannot see it.

The plane is ``n · p = offset_m`` in the camera frame, with ``n`` oriented toward +x of the
camera (the laser's side in both reference devices); it is also given in the head frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ulscal.calib.errors import CalibrationError
from ulscal.calib.extrinsics import PoseEstimate, sample_poses
from ulscal.geometry.fit import fit_plane, fit_plane_ransac
from ulscal.geometry.transforms import apply_points, invert
from ulscal.laser.peaks import detect_stripe

__all__ = ["LaserPlane", "stripe_points_on_plates", "calibrate_laser_plane", "plane_in_frame"]


@dataclass(frozen=True)
class LaserPlane:
    """A calibrated laser plane.

    Attributes
    ----------
    normal_cam : ndarray, shape (3,)
        Unit normal, camera frame.
    offset_cam_m : float
        ``normal_cam · p = offset_cam_m`` for points on the plane (camera frame, m).
    normal_sigma_rad : float
        1-σ total angular uncertainty of the normal.
    offset_sigma_m : float
    rms_m : float
        RMS distance of the inlier points from the plane.
    n_points : int
        Inliers used.
    points_per_plate : dict
        Inliers on each plate.
    n_rejected : int
        Stripe points rejected by RANSAC.
    normal_cov : ndarray, shape (3, 3)
    """

    normal_cam: np.ndarray
    offset_cam_m: float
    normal_sigma_rad: float
    offset_sigma_m: float
    rms_m: float
    n_points: int
    points_per_plate: dict
    n_rejected: int
    normal_cov: np.ndarray = field(repr=False)
    points_cam: np.ndarray = field(default=None, repr=False)      # (M, 3) inliers, camera frame
    residuals_m: np.ndarray = field(default=None, repr=False)     # (M,) signed distances to the plane
    rows_px: np.ndarray = field(default=None, repr=False)         # (M,) image row of each point
    plate_index: np.ndarray = field(default=None, repr=False)     # (M,) index into the placements

    def in_frame(self, T_dst_cam) -> tuple[np.ndarray, float]:
        """``(normal, offset_m)`` of the plane in another frame (``T_dst_cam`` maps cam → dst)."""
        return plane_in_frame(self.normal_cam, self.offset_cam_m, T_dst_cam)

    def to_dict(self, T_head_cam=None) -> dict:
        d = {"normal_cam": self.normal_cam.tolist(), "offset_cam_m": self.offset_cam_m,
             "normal_sigma_deg": float(np.degrees(self.normal_sigma_rad)), "offset_sigma_m": self.offset_sigma_m,
             "rms_m": self.rms_m, "n_points": self.n_points, "points_per_plate": self.points_per_plate,
             "n_rejected": self.n_rejected}
        if T_head_cam is not None:
            n, off = self.in_frame(T_head_cam)
            d["normal_head"], d["offset_head_m"] = n.tolist(), off
        return d


def plane_in_frame(normal, offset_m, T_dst_src):
    """Transform the plane ``n · p = d`` from frame src to frame dst."""
    T = np.asarray(T_dst_src, dtype=np.float64)
    n2 = T[:3, :3] @ np.asarray(normal, dtype=np.float64)
    return n2, float(offset_m + n2 @ T[:3, 3])


def stripe_points_on_plates(q_px, camera, T_cam_rig, placements, *, margin_m: float = 0.0):
    """3-D points of stripe pixels on the rig's target plates.

    Parameters
    ----------
    q_px : ndarray, shape (N, 2)
        Stripe pixels.
    camera : CameraModel
    T_cam_rig : ndarray, shape (4, 4)
    placements : sequence of TargetPlacement
        ``.name``, ``.target`` (``extent_m()``), ``.T_rig_board``.

    Returns
    -------
    p_cam : ndarray, shape (M, 3)
        Points on the plates (camera frame, m).
    plate : ndarray of int, shape (M,)
        Index into ``placements``.
    index : ndarray of int, shape (M,)
        Index into ``q_px``.
    """
    v, ok = camera.unproject(q_px)
    best_t = np.full(len(v), np.inf)
    best_k = np.full(len(v), -1)
    for k, tp in enumerate(placements):
        T_cam_board = T_cam_rig @ np.asarray(tp.T_rig_board)
        n = T_cam_board[:3, 2]
        off = float(n @ T_cam_board[:3, 3])
        den = v @ n
        t = np.where(np.abs(den) > 1e-9, off / np.where(np.abs(den) > 1e-9, den, 1.0), np.inf)
        p_board = apply_points(invert(T_cam_board), v * np.where(np.isfinite(t), t, 0.0)[:, None])
        x0, y0, x1, y1 = tp.target.extent_m()
        inside = ((p_board[:, 0] >= x0 + margin_m) & (p_board[:, 0] <= x1 - margin_m)
                  & (p_board[:, 1] >= y0 + margin_m) & (p_board[:, 1] <= y1 - margin_m))
        better = ok & inside & (t > 0) & (t < best_t)
        best_t = np.where(better, t, best_t)
        best_k = np.where(better, k, best_k)
    sel = np.flatnonzero(best_k >= 0)
    return v[sel] * best_t[sel, None], best_k[sel], sel


def calibrate_laser_plane(laser_on, laser_off, camera, rig_pose: PoseEstimate, placements, *,
                          threshold_dn: float = 12.0, point_sigma_m: float | None = None,
                          min_points_per_plate: int = 30, n_monte_carlo: int = 100,
                          rng: np.random.Generator | None = None, names=("laser_on", "laser_off")) -> LaserPlane:
    """Fit the laser plane from a laser-on / laser-off image pair of the rig (see module doc).

    Parameters
    ----------
    laser_on, laser_off : ndarray, shape (H, W)
    camera : CameraModel
        Calibrated intrinsics.
    rig_pose : PoseEstimate
        ``T_cam_rig`` and its covariance (from the rig's corners in the laser-off image).
    placements : sequence of TargetPlacement
    threshold_dn : float
        Minimum stripe peak over the laser-off image; raised to 8× the robust noise of the
        difference image where that is larger.
    point_sigma_m : float, optional
        Expected point noise for the RANSAC threshold (default: from 0.15 px at the mean range).

    Raises
    ------
    CalibrationError
        No laser line, or the line is not seen on two plates (the plane is then not determined).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    on = np.asarray(laser_on)
    off = np.asarray(laser_off)
    if on.shape != off.shape:
        raise CalibrationError(f"{names[0]} and {names[1]} differ in size: {on.shape} vs {off.shape}")
    sat = 255 if on.dtype == np.uint8 else int(max(on.max(), off.max()))
    # The threshold follows the noise of the difference image (robust σ from the MAD): a fixed
    # DN threshold means nothing across 8- and 12-bit sensors.
    diff = on.astype(np.float32) - off.astype(np.float32)
    sigma_dn = 1.4826 * float(np.median(np.abs(diff - np.median(diff))))
    threshold_dn = max(threshold_dn, 8.0 * sigma_dn)
    prof = detect_stripe(on, off, method="cog", threshold_dn=threshold_dn, half_window_px=5, saturation_dn=sat)
    rows = np.flatnonzero(prof.valid & ~prof.saturated)
    if rows.size < 2 * min_points_per_plate:
        raise CalibrationError(
            f"{names[0]}: no laser line found ({rows.size} rows with a stripe above {threshold_dn} DN over "
            f"{names[1]}); check that the laser was on and not blocked, and the exposure")
    q = np.column_stack([prof.u_px[rows], rows.astype(float)])
    T_cam_rig = rig_pose.T_cam_obj
    p, plate, idx = stripe_points_on_plates(q, camera, T_cam_rig, placements, margin_m=0.003)
    counts = np.bincount(plate, minlength=len(placements))
    if np.sum(counts >= min_points_per_plate) < 2:
        raise CalibrationError(
            f"{names[0]}: the laser line is seen on {int(np.sum(counts >= min_points_per_plate))} plate(s) "
            f"(points per plate: {dict(zip([tp.name for tp in placements], counts.tolist()))}); it must cross "
            "two non-parallel plates to fix the plane: check the rig and the laser's aim")
    if point_sigma_m is None:
        rng_m = float(np.median(np.linalg.norm(p, axis=1)))
        point_sigma_m = 0.15 * rng_m / camera.fx_px * 3.0
    fit = fit_plane_ransac(p, residual_threshold_m=3.0 * point_sigma_m, rng=rng)
    if not fit:
        raise CalibrationError(f"{names[0]}: laser plane fit failed: {fit.message}")
    inl = fit.inlier_mask
    per_plate = {placements[k].name: int(np.sum(inl & (plate == k))) for k in range(len(placements))}
    if sum(v >= min_points_per_plate for v in per_plate.values()) < 2:
        raise CalibrationError(f"{names[0]}: after outlier rejection the line is on fewer than two plates: {per_plate}")
    n0 = fit.normal if fit.normal[0] >= 0 else -fit.normal
    sgn = 1.0 if fit.normal[0] >= 0 else -1.0
    d0 = sgn * fit.offset_m

    # Rig-pose uncertainty, propagated by refitting the inlier stripe rays with sampled poses.
    q_inl = q[idx[inl]]
    normals, offsets = [], []
    for T in sample_poses(rig_pose, n_monte_carlo, rng):
        pp, _, _ = stripe_points_on_plates(q_inl, camera, T, placements, margin_m=0.0)
        f2 = fit_plane(pp)
        if f2:
            s2 = 1.0 if f2.normal @ n0 >= 0 else -1.0
            normals.append(s2 * f2.normal)
            offsets.append(s2 * f2.offset_m)
    cov_n = np.asarray(fit.normal_cov)
    var_d = fit.offset_sigma_m**2
    if len(normals) > 10:
        N = np.asarray(normals)
        cov_n = cov_n + np.cov((N - N.mean(0)).T)
        var_d = var_d + float(np.var(offsets, ddof=1))
    P_in = p[inl]
    return LaserPlane(n0, float(d0), float(np.sqrt(np.trace(cov_n))), float(np.sqrt(var_d)), float(fit.rms_m),
                      int(inl.sum()), per_plate, int((~inl).sum()), cov_n, P_in, P_in @ n0 - d0,
                      q[idx[inl], 1], plate[inl])

