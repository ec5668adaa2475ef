r"""The laser plane from factory rig images (thesis §3.6; DESIGN §6).

In air, at the factory, the fan leaves the laser without a window: it is a plane. Its line on
the rig's pattern plates (whose planes are known from the rig model and the camera's pose in
the rig) gives 3-D points on two non-parallel planes, hence the laser plane:

1. laser-on − laser-off → sub-pixel stripe per image row (`ulscal.laser.peaks`, centre of
   gravity); rows where a print edge crosses the line are left out (`print_edge_rows`);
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
from ulscal.calib.extrinsics import PoseEstimate, estimate_pose, sample_poses
from ulscal.geometry.fit import fit_plane, fit_plane_ransac
from ulscal.geometry.transforms import apply_points, invert
from ulscal.laser.peaks import detect_stripe

__all__ = ["LaserPlane", "RigStop", "stripe_points_on_plates", "calibrate_laser_plane", "calibrate_laser_plane_stops",
           "slide_axis_rig", "print_edge_rows", "plane_in_frame"]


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
    n_stops: int = 1                                              # rig stops fitted together

    def in_frame(self, T_dst_cam) -> tuple[np.ndarray, float]:
        """``(normal, offset_m)`` of the plane in another frame (``T_dst_cam`` maps cam → dst)."""
        return plane_in_frame(self.normal_cam, self.offset_cam_m, T_dst_cam)

    def to_dict(self, T_head_cam=None) -> dict:
        d = {"normal_cam": self.normal_cam.tolist(), "offset_cam_m": self.offset_cam_m,
             "normal_sigma_deg": float(np.degrees(self.normal_sigma_rad)), "offset_sigma_m": self.offset_sigma_m,
             "rms_m": self.rms_m, "n_points": self.n_points, "points_per_plate": self.points_per_plate,
             "n_rejected": self.n_rejected, "n_stops": self.n_stops}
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


@dataclass(frozen=True)
class RigStop:
    """One position of the rig for the laser plane: a laser-on / laser-off pair and the rig pose.

    The station may slide the rig along the line shared by its two plate planes (`slide_axis_rig`)
    and take a pair at each stop: the plates' planes — hence the laser's lines on them — stay
    where they are in the camera frame, while the print and the surface grain under the line
    change, so the speckle and the albedo-edge errors of the stripe become independent from stop
    to stop and average out in the fit.

    Attributes
    ----------
    laser_on, laser_off : ndarray, shape (H, W)
    rig_pose : PoseEstimate
        ``T_cam_rig`` at this stop (from its laser-off image's corners) and its covariance.
    names : tuple of str
        File names of the two images, for messages.
    """

    laser_on: np.ndarray
    laser_off: np.ndarray
    rig_pose: PoseEstimate
    names: tuple = ("laser_on", "laser_off")
    corners_rig: np.ndarray | None = None      # (N, 3) rig-frame corners the pose came from …
    corners_px: np.ndarray | None = None       # … (N, 2) and their pixels (to redo the pose)


def _camera_draws(camera, intrinsics, n: int, rng) -> list:
    """``n`` cameras drawn from the intrinsics' covariance (``IntrinsicsResult``-like: ``params``,
    ``covariance``, ``param_names``), or ``n`` times ``camera`` when none is given."""
    if intrinsics is None:
        return [camera] * n
    from ulscal.camera.pinhole import CameraModel

    mu = np.asarray(intrinsics.params, dtype=float)
    cov = np.asarray(intrinsics.covariance, dtype=float)
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    L = V * np.sqrt(np.clip(w, 0.0, None))
    draws = mu + rng.standard_normal((n, mu.size)) @ L.T
    return [CameraModel(camera.width_px, camera.height_px, *d[:4], tuple(d[4:])) for d in draws]


def slide_axis_rig(placements) -> np.ndarray:
    """Unit direction (rig frame) that lies in every target plate's plane: the rig's slide axis.

    Raises
    ------
    CalibrationError
        If the plates' planes share no direction (fewer than two plates, or parallel plates).
    """
    normals = [np.asarray(tp.T_rig_board, dtype=float)[:3, 2] for tp in placements]
    if len(normals) < 2:
        raise CalibrationError(f"a rig with {len(normals)} target plate(s) cannot fix the laser plane; it needs two")
    a = np.cross(normals[0], normals[1])
    s = np.linalg.norm(a)
    if s < 1e-6:
        raise CalibrationError("the rig's first two target plates are parallel: the laser plane is not determined")
    a /= s
    for n in normals[2:]:
        if abs(a @ n) > 1e-6:
            raise CalibrationError("the rig's target plates share no in-plane direction: it cannot slide")
    return a if a[np.argmax(np.abs(a))] > 0 else -a


def print_edge_rows(laser_off, q_px, *, half_rows: int = 3, half_cols: int = 2, contrast: float = 0.25) -> np.ndarray:
    """Stripe samples near a print edge that crosses the line: flagged, to be left out of the fit.

    Where the printed pattern changes reflectance *along* the stripe (a chessboard edge crossing
    the line), the lens blur and the pixel mix the bright and the dark part of the line on one
    row; a slanted line has them at different columns, so the row's centre is pulled sideways
    (up to 0.3 px on the uls100 rig's bottom plate, noise-free) — the same way at every rig stop,
    because a slide along the plates does not move those crossings. A sample is flagged when the
    laser-off image, averaged over ``±half_cols`` around the stripe, varies by more than
    ``contrast`` × the print's white level (the 90th percentile along the line) within
    ``±half_rows`` rows.

    Parameters
    ----------
    laser_off : ndarray, shape (H, W)
    q_px : ndarray, shape (N, 2)
        Stripe samples (u, v) with integer rows v.

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    img = np.asarray(laser_off, dtype=np.float64)
    H, W = img.shape
    q = np.asarray(q_px, dtype=np.float64)
    if q.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    u0 = np.clip(np.rint(q[:, 0]).astype(int), 0, W - 1)
    v0 = q[:, 1].astype(int)
    du = np.arange(-half_cols, half_cols + 1)
    dv = np.arange(-half_rows, half_rows + 1)
    vv = np.clip(v0[:, None, None] + dv[None, :, None], 0, H - 1)
    uu = np.clip(u0[:, None, None] + du[None, None, :], 0, W - 1)
    local = img[vv, uu].mean(axis=2)                      # (N, 2·half_rows + 1)
    white = float(np.percentile(local[:, half_rows], 90))
    return (local.max(axis=1) - local.min(axis=1)) > contrast * max(white, 1e-9)


def _stop_points(stop: RigStop, camera, placements, threshold_dn, min_points_per_plate):
    """Stripe pixels of one stop and their points on the plates: ``(q, p_cam, plate, index)``."""
    on = np.asarray(stop.laser_on)
    off = np.asarray(stop.laser_off)
    names = stop.names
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
    q = q[~print_edge_rows(off, q)]
    p, plate, idx = stripe_points_on_plates(q, camera, stop.rig_pose.T_cam_obj, placements, margin_m=0.003)
    counts = np.bincount(plate, minlength=len(placements))
    if np.sum(counts >= min_points_per_plate) < 2:
        raise CalibrationError(
            f"{names[0]}: the laser line is seen on {int(np.sum(counts >= min_points_per_plate))} plate(s) "
            f"(points per plate: {dict(zip([tp.name for tp in placements], counts.tolist()))}); it must cross "
            "two non-parallel plates to fix the plane: check the rig and the laser's aim")
    return q, p, plate, idx


def calibrate_laser_plane(laser_on, laser_off, camera, rig_pose: PoseEstimate, placements, *,
                          threshold_dn: float = 12.0, point_sigma_m: float | None = None,
                          min_points_per_plate: int = 30, n_monte_carlo: int = 100,
                          rng: np.random.Generator | None = None, names=("laser_on", "laser_off")) -> LaserPlane:
    """Fit the laser plane from one laser-on / laser-off image pair of the rig (see module doc).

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
    return calibrate_laser_plane_stops([RigStop(laser_on, laser_off, rig_pose, tuple(names))], camera, placements,
                                       threshold_dn=threshold_dn, point_sigma_m=point_sigma_m,
                                       min_points_per_plate=min_points_per_plate, n_monte_carlo=n_monte_carlo, rng=rng)


def calibrate_laser_plane_stops(stops, camera, placements, *, threshold_dn: float = 12.0,
                                point_sigma_m: float | None = None, min_points_per_plate: int = 30,
                                n_monte_carlo: int = 100, rng: np.random.Generator | None = None,
                                intrinsics=None) -> LaserPlane:
    """Fit one laser plane to the stripe points of several rig stops (`RigStop`; see its doc).

    Every stop must see the line on two plates. The points of all stops (camera frame, each
    through its own rig pose) go into one RANSAC + least-squares fit; the rig-pose part of the
    uncertainty is propagated by refitting with every stop's pose drawn from its own covariance.
    With ``intrinsics`` (an `ulscal.calib.intrinsics.IntrinsicsResult`: ``params``,
    ``covariance``) and the stops' corners (``RigStop.corners_rig/corners_px``), the intrinsics'
    uncertainty is propagated too: per draw the camera is drawn from their covariance and every
    stop's pose redone with it. The plane is in the frame of the calibrated camera, so an error
    of its principal point or focal length tilts the plane's normal by about that error's angle
    (and T_head_cam, taken from the same rig poses, moves with it).
    Returns what `calibrate_laser_plane` returns; ``n_stops`` tells how many stops were fitted.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    stops = list(stops)
    if not stops:
        raise CalibrationError("no rig images: the laser plane needs at least one laser-on / laser-off pair")
    Q, P, PL, STOP = [], [], [], []
    for j, st in enumerate(stops):
        q, p, plate, idx = _stop_points(st, camera, placements, threshold_dn, min_points_per_plate)
        Q.append(q[idx])
        P.append(p)
        PL.append(plate)
        STOP.append(np.full(len(p), j))
    q, p, plate, stop_of = np.vstack(Q), np.vstack(P), np.concatenate(PL), np.concatenate(STOP)
    if point_sigma_m is None:
        rng_m = float(np.median(np.linalg.norm(p, axis=1)))
        point_sigma_m = 0.15 * rng_m / camera.fx_px * 3.0
    fit = fit_plane_ransac(p, residual_threshold_m=3.0 * point_sigma_m, rng=rng)
    if not fit:
        raise CalibrationError(f"{stops[0].names[0]}: laser plane fit failed: {fit.message}")
    inl = fit.inlier_mask
    per_plate = {placements[k].name: int(np.sum(inl & (plate == k))) for k in range(len(placements))}
    if sum(v >= min_points_per_plate for v in per_plate.values()) < 2:
        raise CalibrationError(f"{stops[0].names[0]}: after outlier rejection the line is on fewer than two "
                               f"plates: {per_plate}")
    n0 = fit.normal if fit.normal[0] >= 0 else -fit.normal
    sgn = 1.0 if fit.normal[0] >= 0 else -1.0
    d0 = sgn * fit.offset_m

    # Rig-pose (and, given the intrinsics' covariance, intrinsics) uncertainty, propagated by
    # refitting the inlier stripe pixels: per draw a camera from the intrinsics' covariance, each
    # stop's pose redone with it from that stop's corners, then drawn from its own covariance.
    cams = _camera_draws(camera, intrinsics, n_monte_carlo, rng)
    redo = intrinsics is not None and all(st.corners_rig is not None for st in stops)
    draws = [sample_poses(st.rig_pose, n_monte_carlo, rng) for st in stops]
    normals, offsets = [], []
    for i in range(n_monte_carlo):
        pts = []
        for j, st in enumerate(stops):
            sel = inl & (stop_of == j)
            T = draws[j][i]
            if redo:
                try:
                    pe = estimate_pose(st.corners_rig, st.corners_px, cams[i], what=st.names[1])
                except CalibrationError:
                    continue
                # the sampled pose noise, moved onto the pose redone with this camera
                T = pe.T_cam_obj @ invert(st.rig_pose.T_cam_obj) @ T
            pp, _, _ = stripe_points_on_plates(q[sel], cams[i], T, placements, margin_m=0.0)
            pts.append(pp)
        f2 = fit_plane(np.vstack(pts))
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
                      q[inl, 1], plate[inl], len(stops))
