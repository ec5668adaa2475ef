"""Scan assembly: stripe profiles + head steps + scanner model → one body-frame point cloud.

For every profile (one frame: step index, approach direction, per-row stripe column) and every
valid row ``v`` with column ``u``:

1. pixel → ray in water through the camera port (`RefractiveCamera.pixel_to_water_ray`:
   undistortion, closed-form Snell at every face);
2. ray ∩ laser fan refracted by its window (`LaserFan.intersect`) → point in the camera frame;
3. camera → head (``T_head_cam``) → body by the head pose of that step, approached in that
   direction (`HeadKinematics`; backlash compensated unless told otherwise).

`ScannerModel` holds what this needs, built from a calibration file and the water conditions
(`from_calibration`) or from a device profile's true values (`from_device`, for the virtual
scanner's tests).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ulscal.camera.refractive import RefractiveCamera
from ulscal.geometry.transforms import apply_points, invert, make_transform, R_from_rotvec
from ulscal.laser.fan import LaserFan
from ulscal.optics.flatport import FlatPort, PortLayer
from ulscal.optics.glass import get_material
from ulscal.scanner.kinematics import HeadKinematics

__all__ = ["ScannerModel", "Cloud", "assemble_scan"]


@dataclass(frozen=True)
class ScannerModel:
    """Everything needed to turn stripe pixels into body-frame points.

    Attributes
    ----------
    camera : RefractiveCamera
        Intrinsics + camera port (camera frame), for the water of the scan.
    fan : LaserFan
        Laser pose in the camera frame and its window (laser frame).
    T_head_cam : ndarray, shape (4, 4)
    kinematics : HeadKinematics
    """

    camera: RefractiveCamera
    fan: LaserFan
    T_head_cam: np.ndarray
    kinematics: HeadKinematics

    @classmethod
    def from_device(cls, device, n_water: float) -> "ScannerModel":
        """The true model of a (virtual) device in water of index ``n_water``."""
        return cls(device.refractive_camera(n_water), LaserFan(device.T_cam_laser, device.laser_window(n_water)),
                   device.T_head_cam, HeadKinematics.from_head_spec(device.head))

    @classmethod
    def from_calibration(cls, cal, n_water: float) -> "ScannerModel":
        """A model from a calibration file (`ulscal.calib.calfile.Calibration`) and the water index.

        The laser's pose is the design pose of the file's ``laser`` section moved onto the
        calibrated ``laser_plane`` (smallest rotation of its fan normal onto the calibrated
        normal, then a shift along it), so the dry fan is exactly the calibrated plane.
        """
        d = cal.to_dict()
        cam = cal.camera
        lam = d["laser"]["wavelength_nm"]

        def port(p, R_head_dev):
            layers = tuple(PortLayer(L["thickness_m"], float(get_material(L["material"]).index(lam)), L["material"])
                           for L in p["layers"])
            return FlatPort(R_head_dev.T @ np.asarray(p["normal_head"], dtype=float), p["distance_m"], layers, n_water)

        T_head_cam = np.asarray(d["T_head_cam"]["matrix"], dtype=float)
        T_cam_laser = invert(T_head_cam) @ np.asarray(d["laser"]["T_head_laser"], dtype=float)
        lp = d.get("laser_plane")
        if lp is not None:
            T_cam_laser = _align_fan_to_plane(T_cam_laser, np.asarray(lp["normal"], dtype=float), float(lp["offset_m"]))
        R_head_laser = (T_head_cam @ T_cam_laser)[:3, :3]
        rc = RefractiveCamera(cam, port(d["camera_port"], T_head_cam[:3, :3]))
        fan = LaserFan(T_cam_laser, port(d["laser"]["window"], R_head_laser))
        h, st = d["head"], d["stepper"]
        kin = HeadKinematics(st["step_deg"], h["zero_offset_deg"], st["backlash_arcmin"] / 60.0,
                             np.asarray(h["axis_body"], dtype=float), np.asarray(h["axis_point_body_m"], dtype=float),
                             np.asarray(h["T_body_head0"], dtype=float), tuple(st["sector_deg"]))
        return cls(rc, fan, T_head_cam, kin)

    def without_backlash(self) -> "ScannerModel":
        """The same model ignoring the gear backlash (for comparison)."""
        return replace(self, kinematics=replace(self.kinematics, backlash_deg=0.0))


def _align_fan_to_plane(T_cam_laser, n_cal, d_cal):
    """Rotate/shift a laser pose so that its fan plane (laser x–z) is ``n_cal · p = d_cal``."""
    n_cur = T_cam_laser[:3, 1]
    if n_cur @ n_cal < 0:
        n_cal, d_cal = -n_cal, -d_cal
    axis = np.cross(n_cur, n_cal)
    s = np.linalg.norm(axis)
    ang = np.arctan2(s, float(n_cur @ n_cal))
    R = R_from_rotvec(axis / s * ang) if s > 1e-15 else np.eye(3)
    apex = T_cam_laser[:3, 3]
    R_new = R @ T_cam_laser[:3, :3]
    apex_new = apex + (d_cal - n_cal @ apex) * n_cal
    return make_transform(R_new, apex_new)


@dataclass
class Cloud:
    """A body-frame point cloud with per-point attributes (one entry per point).

    Attributes
    ----------
    p_body : ndarray, shape (N, 3), m
    frame : ndarray of int, shape (N,)
        Index of the profile each point came from.
    row_px, u_px : ndarray, shape (N,)
        Image row and stripe column of each point.
    range_m : ndarray, shape (N,)
        Distance along the camera ray in water (from the port's outer face).
    sigma_m : ndarray, shape (N,)
        1-σ position uncertainty propagated from the stripe-centre noise: ``|∂p/∂u| σ_u``
        (the stripe noise moves a point along one direction, mostly in depth).
    """

    p_body: np.ndarray
    frame: np.ndarray
    row_px: np.ndarray
    u_px: np.ndarray
    range_m: np.ndarray
    sigma_m: np.ndarray


def assemble_scan(model: ScannerModel, profiles, *, compensate_backlash: bool = True) -> Cloud:
    """Turn stripe profiles into one body-frame cloud (see the module docstring).

    Parameters
    ----------
    model : ScannerModel
    profiles : iterable of (step, direction, u_px, valid[, sigma_u_px])
        Per frame: step index, approach direction (±1), stripe columns per row (H,) and their
        validity (H,) — e.g. `ulscal.laser.peaks.StripeProfile` fields — and optionally the
        per-row stripe noise (H,) in px; else it is estimated from the stripe's own smoothness
        (`ulscal.laser.noise.stripe_noise_px`).
    compensate_backlash : bool
        Use the approach direction (True) or ignore the backlash (False).

    Returns
    -------
    Cloud
    """
    kin = model.kinematics if compensate_backlash else replace(model.kinematics, backlash_deg=0.0)
    from ulscal.laser.noise import stripe_noise_px

    pts, frames, rows, us, ranges, sigmas = [], [], [], [], [], []
    du = 0.01
    for k, prof in enumerate(profiles):
        step, direction, u_px, valid = prof[:4]
        u_px = np.asarray(u_px, dtype=float)
        valid = np.asarray(valid, dtype=bool)
        sig_u = np.asarray(prof[4], dtype=float) if len(prof) > 4 else stripe_noise_px(u_px, valid)
        r = np.flatnonzero(valid)
        if r.size == 0:
            continue
        q = np.column_stack([u_px[r], r.astype(float)])
        o, d, ok = model.camera.pixel_to_water_ray(q)
        p_cam, t, ok2 = model.fan.intersect(o, d)
        o2, d2, ok3 = model.camera.pixel_to_water_ray(q + [du, 0.0])
        p_cam2, _, ok4 = model.fan.intersect(o2, d2)
        good = ok & ok2 & ok3 & ok4
        T_body_cam = kin.T_body_head_at_step(int(step), int(direction)) @ model.T_head_cam
        pts.append(apply_points(T_body_cam, p_cam[good]))
        frames.append(np.full(int(good.sum()), k))
        rows.append(r[good])
        us.append(u_px[r][good])
        ranges.append(t[good])
        sigmas.append(np.linalg.norm(p_cam2[good] - p_cam[good], axis=1) / du * sig_u[r][good])
    if not pts:
        z = np.zeros(0)
        return Cloud(np.zeros((0, 3)), z.astype(int), z, z, z, z)
    return Cloud(np.concatenate(pts), np.concatenate(frames), np.concatenate(rows).astype(float),
                 np.concatenate(us), np.concatenate(ranges), np.concatenate(sigmas))
