"""Scan assembly: stripe profiles + head steps + scanner model → one body-frame point cloud.

For every profile (one frame: step index, approach direction, per-row stripe column) and every
valid row ``v`` with column ``u``:

1. pixel → point on the refracted laser fan, camera frame (`ScannerModel.triangulate`):

   - the **exact path** (`ulscal.scanner.triangulation.triangulate_exact`): ray in water through
     the camera port (`RefractiveCamera.pixel_to_water_ray`: undistortion, closed-form Snell at
     every face), crossed with the fan refracted by its window (`LaserFan.intersect`: a secant
     solve over the fan angle, closed-form per step, rounding-level exact; the fan is a curved
     ruled surface when the window normal leaves the fan plane, as on `uls100`);
   - the **fast path** (default): a per-row cubic Hermite table of that same map, built once per
     model (the camera, ports, laser and water are rigid in the camera frame), cached on the
     model, every interval certified against the exact path at build time
     (`ulscal.scanner.triangulation.TriangulationTable`). Certified bound: 2e-8 m from the
     exact path (measured ≤ 9e-9 m over every pixel of both reference devices, to 12 m);
     pixels on non-integer rows, off the table or in uncertified intervals (rays that miss the
     fan or run beyond 12 m and their neighbours) take the exact path. Throughput: see
     `benchmarks/triangulation.py`.

   Both give the point, its range along the ray in water and ``∂p/∂u``;
2. camera → head (``T_head_cam``) → body by the head pose of that step, approached in that
   direction (`HeadKinematics`; backlash compensated unless told otherwise): one rigid
   transform per profile;
3. per-point 1-σ: ``|∂p/∂u| σ_u`` with σ_u the stripe-centre noise (given, or estimated from the
   stripe's own smoothness by `ulscal.laser.noise.stripe_noise_px`).

Before step 1, profiles that carry their rows' signal (peak DN) have their columns corrected for
the along-stripe blur bias (`ulscal.laser.blur`: a slanted stripe whose brightness changes
along it, or a curved one, is read off its true course by the lens blur), with the blur at each
row's depth from a first triangulation; the correction's size joins σ_u.

`ScannerModel` holds what this needs, built from a calibration file and the water conditions
(`from_calibration`) or from a device profile's true values (`from_device`, for the virtual
scanner's tests).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ulscal.camera.refractive import RefractiveCamera
from ulscal.errors import ShapeError
from ulscal.geometry.transforms import invert, make_transform, R_from_rotvec
from ulscal.laser.blur import LensBlur
from ulscal.laser.fan import LaserFan
from ulscal.optics.flatport import FlatPort, PortLayer
from ulscal.optics.glass import get_material
from ulscal.scanner.kinematics import HeadKinematics
from ulscal.scanner.triangulation import TriangulationTable, triangulate_exact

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
        Camera frame in the head frame.
    kinematics : HeadKinematics
    blur : ulscal.laser.blur.LensBlur, optional
        The camera's blur against depth in this water, for the along-stripe blur correction
        (None: no correction; a calibration file without ``optics``).

    Notes
    -----
    The camera, port, fan and water of a model are fixed, so its pixel → ``p_cam`` map is
    tabulated once, on first use (`triangulation_table`), and kept on the instance;
    `without_backlash` shares it. A model for other water is another model (another table).
    """

    camera: RefractiveCamera
    fan: LaserFan
    T_head_cam: np.ndarray
    kinematics: HeadKinematics
    blur: LensBlur | None = None

    @classmethod
    def from_device(cls, device, n_water: float) -> "ScannerModel":
        """The true model of a (virtual) device in water of index ``n_water``."""
        blur = LensBlur.from_optics(device.optics.to_dict(), device.camera.fx_px, device.camera.fy_px, n_water)
        return cls(device.refractive_camera(n_water), LaserFan(device.T_cam_laser, device.laser_window(n_water)),
                   device.T_head_cam, HeadKinematics.from_head_spec(device.head), blur)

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
        blur = None if "optics" not in d else LensBlur.from_optics(d["optics"], cam.fx_px, cam.fy_px, n_water)
        return cls(rc, fan, T_head_cam, kin, blur)

    def without_backlash(self) -> "ScannerModel":
        """The same model ignoring the gear backlash (for comparison); it shares the
        triangulation table (which does not depend on the kinematics)."""
        m = replace(self, kinematics=replace(self.kinematics, backlash_deg=0.0))
        tab = self.__dict__.get("_triangulation_table")
        if tab is not None:
            object.__setattr__(m, "_triangulation_table", tab)
        return m

    def triangulation_table(self) -> TriangulationTable:
        """The certified per-row lookup table of this model's pixel → ``p_cam`` map, built on
        first use (≈ 0.3 s) and kept on the model (`ulscal.scanner.triangulation`)."""
        tab = self.__dict__.get("_triangulation_table")
        if tab is None:
            tab = TriangulationTable.build(self.camera, self.fan)
            object.__setattr__(self, "_triangulation_table", tab)
        return tab

    def triangulate(self, q_px, *, method: str = "table", jacobian: bool = True):
        """Stripe pixels → points on the refracted fan, camera frame.

        Parameters
        ----------
        q_px : array_like, shape (N, 2)
            Stripe pixels ``(u, v)``.
        method : {"table", "exact"}
            The lookup table (pixels on integer image rows inside certified intervals; all
            others take the exact path) or the exact path for every pixel.
        jacobian : bool
            Also return ``∂p_cam/∂u``.

        Returns
        -------
        p_cam : ndarray, shape (N, 3), m
        range_m : ndarray, shape (N,)
            Distance along the ray in water from the camera port's outer face (m).
        dp_du : ndarray, shape (N, 3), m/px, or None
        valid : ndarray of bool, shape (N,)
            Outputs are zeros where False (see `ulscal.scanner.triangulation.triangulate_exact`).
        """
        if method == "table":
            return self.triangulation_table().lookup(self.camera, self.fan, q_px, jacobian=jacobian)
        if method == "exact":
            return triangulate_exact(self.camera, self.fan, q_px, jacobian=jacobian)
        raise ValueError(f"method must be 'table' or 'exact'; got {method!r}")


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


def assemble_scan(model: ScannerModel, profiles, *, compensate_backlash: bool = True,
                  method: str = "table", blur_correction: bool = True) -> Cloud:
    """Turn stripe profiles into one body-frame cloud (see the module docstring).

    Parameters
    ----------
    model : ScannerModel
    profiles : iterable of (step, direction, u_px, valid[, sigma_u_px[, signal]])
        Per frame: step index, approach direction (±1), stripe columns per row (H,) and their
        validity (H,) — e.g. `ulscal.laser.peaks.StripeProfile` fields — optionally the per-row
        stripe noise (H,) in px (None or absent: estimated from the stripe's own smoothness,
        `ulscal.laser.noise.stripe_noise_px`) and the per-row stripe signal (H,), e.g. the peak
        DN, which enables the along-stripe blur correction.
    compensate_backlash : bool
        Use the approach direction (True) or ignore the backlash (False).
    method : {"table", "exact"}
        Pixel → camera-frame point by the certified lookup table (default, exact to ≈ 1e-8 m,
        see `ulscal.scanner.triangulation`) or by the exact path alone.
    blur_correction : bool
        Correct the along-stripe blur bias of the stripe columns (`ulscal.laser.blur`) of
        profiles that carry a signal, when the model has a lens-blur model; the correction
        is also added to the row's noise (``σ_u² + Δu²``, what it leaves behind at grazing
        incidence).

    Returns
    -------
    Cloud
        Points of valid rows whose ray crosses the fan, in profile order, rows ascending.
        ``u_px`` holds the (corrected) columns that were triangulated.

    Raises
    ------
    ValueError
        For an unknown ``method`` or a direction other than ±1.
    ShapeError
        If ``u_px``, ``valid`` (``sigma_u_px``, ``signal``) of a profile differ in shape or
        are not 1-D.
    """
    if method not in ("table", "exact"):
        raise ValueError(f"method must be 'table' or 'exact'; got {method!r}")
    kin = model.kinematics if compensate_backlash else replace(model.kinematics, backlash_deg=0.0)
    from ulscal.laser.noise import stripe_noise_px

    ks, steps, dirs, rows, us, sigs = [], [], [], [], [], []
    pending = []
    with_signal = []                   # (index into ks, u_px, valid, signal) of profiles with a signal
    for k, prof in enumerate(profiles):
        step, direction, u_px, valid = prof[:4]
        u_px = np.asarray(u_px, dtype=float)
        valid = np.asarray(valid, dtype=bool)
        if u_px.ndim != 1 or valid.shape != u_px.shape:
            raise ShapeError(f"profile {k}: u_px and valid must be 1-D of one length; got {u_px.shape}, {valid.shape}")
        sig_u = None if len(prof) <= 4 or prof[4] is None else np.asarray(prof[4], dtype=float)
        if sig_u is not None and sig_u.shape != u_px.shape:
            raise ShapeError(f"profile {k}: sigma_u_px must have shape {u_px.shape}; got {sig_u.shape}")
        signal = None if len(prof) <= 5 or prof[5] is None else np.asarray(prof[5], dtype=float)
        if signal is not None and signal.shape != u_px.shape:
            raise ShapeError(f"profile {k}: signal must have shape {u_px.shape}; got {signal.shape}")
        r = np.flatnonzero(valid)
        if r.size == 0:
            continue
        if sig_u is None:
            # estimated below, all such profiles of one length in one batch
            pending.append((len(ks), u_px, valid))
        if signal is not None:
            with_signal.append((len(ks), u_px, valid, signal))
        ks.append(k)
        steps.append(int(step))
        dirs.append(int(direction))
        rows.append(r)
        us.append(u_px[r])
        sigs.append(None if sig_u is None else sig_u[r])
    for group in _by_length(pending):
        est = stripe_noise_px(np.stack([g[1] for g in group]), np.stack([g[2] for g in group]))
        for (i, _, _), s_u in zip(group, est):
            sigs[i] = s_u[rows[i]]
    if not ks:
        z = np.zeros(0)
        return Cloud(np.zeros((0, 3)), z.astype(int), z, z, z, z)
    counts = np.array([r.size for r in rows])
    ends = np.cumsum(counts)
    row = np.concatenate(rows)
    u = np.concatenate(us)
    sig_u = np.concatenate(sigs)
    p_cam, t, dp_du, ok = model.triangulate(np.column_stack([u, row.astype(float)]), method=method)
    if blur_correction and model.blur is not None and with_signal:
        shift = _blur_shift(model.blur, with_signal, rows, ends - counts, p_cam[:, 2], ok, u.size)
        moved = shift != 0.0
        if np.any(moved):
            u = u - shift
            sig_u = np.sqrt(sig_u**2 + shift**2)
            p2, t2, d2, ok2 = model.triangulate(np.column_stack([u[moved], row[moved].astype(float)]), method=method)
            p_cam[moved], t[moved], dp_du[moved], ok[moved] = p2, t2, d2, ok2
    # One rigid transform per profile: T_body_cam = T_body_head(step, direction) T_head_cam.
    T_body_cam = kin.T_body_head_at_step(np.array(steps), np.array(dirs)) @ model.T_head_cam
    p_body = np.empty_like(p_cam)
    for i, (a, b) in enumerate(zip(ends - counts, ends)):
        T = T_body_cam[i]
        p_body[a:b] = p_cam[a:b] @ T[:3, :3].T + T[:3, 3]
    frame = np.repeat(np.array(ks), counts)
    sigma = np.linalg.norm(dp_du, axis=1) * sig_u
    return Cloud(p_body[ok], frame[ok], row[ok].astype(float), u[ok], t[ok], sigma[ok])


def _by_length(items, max_batch: int = 256):
    """Batches of ``(i, u_px, …)`` items whose arrays have one length (≤ ``max_batch`` each)."""
    by_len: dict = {}
    for it in items:
        by_len.setdefault(it[1].size, []).append(it)
    for group in by_len.values():
        for a in range(0, len(group), max_batch):
            yield group[a:a + max_batch]


def _blur_shift(blur, with_signal, rows, starts, z_cam, ok, n):
    """Along-stripe blur shift (px) of every triangulated row (0 for profiles without a
    signal), from each row's first-pass depth."""
    from ulscal.laser.blur import along_stripe_shift_px

    shift = np.zeros(n)
    for group in _by_length(with_signal):
        U = np.stack([g[1] for g in group])
        S = np.stack([g[3] for g in group])
        V = np.zeros(U.shape, dtype=bool)
        Z = np.full(U.shape, np.nan)
        for j, (i, _, _, _) in enumerate(group):
            a = starts[i]
            sel = slice(a, a + rows[i].size)
            V[j, rows[i]] = ok[sel]
            Z[j, rows[i]] = np.where(ok[sel], z_cam[sel], np.nan)
        z_fill = np.nanmedian(Z) if np.any(V) else 1.0
        sig = blur.sigma_px(np.where(V, Z, z_fill))
        d = along_stripe_shift_px(U, S, V, sig, width_px=sig)
        for j, (i, _, _, _) in enumerate(group):
            a = starts[i]
            shift[a:a + rows[i].size] = d[j, rows[i]]
    return shift
