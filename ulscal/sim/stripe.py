"""The virtual scanner: physically based laser-stripe frames with exact ground truth.

A frame at head angle θ is made by *forward* projection only:

1. the laser fan leaves its apex (laser frame, rays in the x–z plane, uniform power per fan
   angle in air) and is traced out through the laser window face by face with vector Snell's
   law (`ulscal.sim.trace`), then moved to the body frame by ``T_body_head(θ) T_head_laser``;
2. the rays are cast into the scene (`Scene.cast`, float64 hit refinement);
3. each hit point is projected into the camera through the camera port by the exact forward
   solve (`FlatPort.forward_project`) and the lens model with distortion; points hidden from
   the camera (another surface between them and the port) or outside the image are dropped;
4. radiometry per sample: laser power share × window transmittance × Beer–Lambert on the way
   out × diffuse reflectance ``ρ (1 − F_Schlick(i))`` × ``cos e / π`` toward the camera ×
   pupil area / range² × Beer–Lambert back × port transmittance × pupil foreshortening;
   photoelectrons from the exposure time, quantum efficiency and photon energy;
5. the beam's thickness (Gaussian, 1/e² radius ``w(R) = √(w0² + (θ_div R)²)``) is laid on the
   surface as sub-samples across the fan; every sample is splatted with the lens PSF and the
   defocus blur for its distance (`ulscal.sim.splat`);
6. the laser sheet's backscatter in the water (samples along each ray), ambient light, then the
   sensor (`ulscal.sim.sensor`): speckle on the laser light, shot and read noise, full well,
   gain, quantisation.

Ground truth (`StripeGroundTruth`): for every image row the stripe crosses, the exact sub-pixel
column of the fan's centre sheet and the 3-D point on the surface (body frame), solved by a
bracketed secant iteration over the fan angle to 1e-9 px; rows with no visible stripe have
none. The reconstruction back-projects pixels; nothing here calls `FlatPort.back_project`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ulscal.geometry.roots import illinois_point, illinois_update
from ulscal.geometry.transforms import apply_directions, apply_points, invert
from ulscal.optics.water import Water
from ulscal.scanner.kinematics import HeadKinematics
from ulscal.sim.scene import Scene
from ulscal.sim.sensor import expose, speckle_grains_per_pixel
from ulscal.sim.splat import splat, splat_smooth
from ulscal.sim.trace import trace_out_through_port
from ulscal.sim.water_types import WaterType, get_water_type

if TYPE_CHECKING:
    from collections.abc import Iterator

    from numpy.typing import ArrayLike

    from ulscal.optics.flatport import FlatPort
    from ulscal.scanner.device import DeviceProfile

__all__ = ["VirtualScanner", "StripeFrame", "StripeGroundTruth"]

H_PLANCK = 6.62607015e-34
C_LIGHT = 299_792_458.0


@dataclass
class StripeGroundTruth:
    """Exact stripe of one frame.

    Attributes
    ----------
    rows : ndarray of int, shape (R,)
        Image rows (v, px) crossed by the visible stripe (one entry per row: the brightest
        crossing where several surfaces cross a row).
    u_px : ndarray, shape (R,)
        True sub-pixel column of the fan's centre sheet on each row.
    p_body : ndarray, shape (R, 3)
        True surface point (body frame, m).
    p_cam : ndarray, shape (R, 3)
        The same point in the camera frame (m).
    object_index : ndarray of int, shape (R,)
    incidence_rad : ndarray, shape (R,)
        Angle between the laser ray and the surface normal.
    expected_e : ndarray, shape (R,)
        Expected laser photoelectrons of the row (all of the row's stripe energy).
    n_crossings : ndarray of int, shape (R,)
        How many visible surface crossings the row has (> 1 at steps and edges).
    """

    rows: np.ndarray
    u_px: np.ndarray
    p_body: np.ndarray
    p_cam: np.ndarray
    object_index: np.ndarray
    incidence_rad: np.ndarray
    expected_e: np.ndarray
    n_crossings: np.ndarray

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def empty(cls) -> "StripeGroundTruth":
        z = np.zeros(0)
        return cls(z.astype(int), z, np.zeros((0, 3)), np.zeros((0, 3)), z.astype(int), z, z, z.astype(int))


@dataclass
class StripeFrame:
    """One rendered frame and its ground truth.

    Attributes
    ----------
    image : ndarray, shape (H, W), uint8 or uint16 (DN)
    step, direction : int
        Step index and the direction it was approached in (±1).
    angle_deg : float
        True head angle (backlash included).
    T_body_head : ndarray, shape (4, 4)
        True head pose.
    laser_on : bool
    exposure_us : float
    gt : StripeGroundTruth
    laser_expected_e : ndarray, shape (H, W)
        Noise-free expected laser photoelectrons (before speckle), for tests and diagnostics.
    """

    image: np.ndarray
    step: int
    direction: int
    angle_deg: float
    T_body_head: np.ndarray
    laser_on: bool
    exposure_us: float
    gt: StripeGroundTruth
    laser_expected_e: np.ndarray = field(repr=False)


class VirtualScanner:
    """A device profile in water, in a scene: renders stripe frames at head positions.

    Parameters
    ----------
    device : ulscal.scanner.device.DeviceProfile
        True parameters (ground truth).
    scene : Scene
        Surfaces in the body frame.
    water : Water
        Temperature and salinity (sets the refractive index at the laser wavelength).
    water_type : str
        Optical water type (`ulscal.sim.water_types`): attenuation and backscatter.
    ambient_e : float
        Ambient light, mean photoelectrons per pixel per frame (at the default exposure).
    oversample : int
        Fan rays per image row.
    backscatter : bool
        Render the laser sheet's glow in the water.
    medium : {"water", "air"}
        ``"air"``: the factory (back plate in air, no ports, no window, no attenuation).
    speckle_seed : int
        Seed of the speckle patterns: a pattern is fixed by the head pose (a static scene seen
        twice shows the same speckle; averaging frames does not remove it, as in reality).
    """

    def __init__(self, device: DeviceProfile, scene: Scene, *, water: Water | None = None, water_type: str = "clear",
                 ambient_e: float = 40.0, oversample: int = 4, backscatter: bool = True, medium: str = "water",
                 speckle_seed: int = 0) -> None:
        if medium not in ("water", "air"):
            raise ValueError(f"medium must be 'water' or 'air'; got {medium!r}")
        self.device = device
        self.scene = scene
        self.medium = medium
        self.water = water if water is not None else Water(10.0, 35.0)
        self.ambient_e = float(ambient_e)
        self.oversample = int(oversample)
        self.speckle_seed = int(speckle_seed)
        lam = device.laser.wavelength_nm
        self.cam_port: FlatPort | None
        self.window: FlatPort | None
        if medium == "water":
            self.water_type = get_water_type(water_type)
            self.n_water = self.water.refractive_index(lam)
            self.cam_port = device.camera_port_model(self.n_water)
            self.window = device.laser_window(self.n_water)
            self.backscatter = bool(backscatter)
        else:
            # The factory: back plate in air, no ports, no window, no water.
            self.water_type = WaterType("air", 0.0, 0.0, 0.0, "air")
            self.n_water = 1.0
            self.cam_port = None
            self.window = None
            self.backscatter = False
        self.camera = device.camera
        self.kin = HeadKinematics.from_head_spec(device.head)
        self.grains = speckle_grains_per_pixel(lam, device.optics.f_number, device.optics.pixel_pitch_um)
        pitch_m = 1e-6 * float(np.mean(device.optics.pixel_pitch_um))
        self.focal_m = 0.5 * (self.camera.fx_px + self.camera.fy_px) * pitch_m
        self.pupil_diam_m = self.focal_m / device.optics.f_number
        self.pupil_area_m2 = np.pi * self.pupil_diam_m**2 / 4.0
        self.pitch_m = pitch_m
        self.photon_j = H_PLANCK * C_LIGHT / (lam * 1e-9)
        fan = np.radians(device.laser.fan_angle_air_deg)
        self.fan_angle_rad = fan

    # ------------------------------------------------------------------ geometry
    def poses(self, angle_deg_or_T: float | ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """``(T_body_cam, T_body_laser)`` at a true head angle (degrees) or a head pose (4×4)."""
        T = np.asarray(angle_deg_or_T, dtype=float)
        T_body_head = T if T.shape == (4, 4) else self.kin.T_body_head(float(T))
        return T_body_head @ self.device.T_head_cam, T_body_head @ self.device.T_head_laser

    def _project(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Forward projection of camera-frame points: (in-air ray, pixels, valid)."""
        if self.cam_port is None:
            nrm = np.linalg.norm(p_cam, axis=1, keepdims=True)
            v = p_cam / np.maximum(nrm, 1e-300)
            ok = p_cam[:, 2] > 0
        else:
            v, ok = self.cam_port.forward_project(p_cam)
        q, ok2 = self.camera.project(v)
        return v, q, ok & ok2

    def _fan(self, phi: np.ndarray, T_body_laser: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Trace fan rays (angles in air, rad) out of the window; body-frame rays in water."""
        d_l = np.column_stack([np.sin(phi), np.zeros_like(phi), np.cos(phi)])
        if self.window is None:
            o_w, d_w, T_win, ok = np.zeros_like(d_l), d_l, np.ones(phi.size), np.ones(phi.size, dtype=bool)
        else:
            o_w, d_w, T_win, ok = trace_out_through_port(self.window, np.zeros_like(d_l), d_l)
        air_glass_len = np.linalg.norm(o_w, axis=1)
        return (apply_points(T_body_laser, o_w), apply_directions(T_body_laser, d_w), T_win, ok, air_glass_len)

    def _observe(self, p_body: np.ndarray, T_cam_body: np.ndarray, T_body_cam: np.ndarray, check_occlusion: bool = True
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Project body points into the camera through the port; visibility and return path."""
        p_cam = apply_points(T_cam_body, p_body)
        v_cam, q, ok = self._project(p_cam)
        if self.cam_port is None:
            o_exit, T_port = np.zeros_like(v_cam), np.ones(v_cam.shape[0])
        else:
            o_exit, _, T_port, ok3 = trace_out_through_port(self.cam_port, np.zeros_like(v_cam), v_cam)
            ok &= ok3
        ok &= self._in_image(q, margin=-12.0)    # render a little beyond the edges: no edge bias
        if check_occlusion and np.any(ok):
            idx = np.flatnonzero(ok)
            o_exit_body = apply_points(T_body_cam, o_exit[idx])
            occ = self.scene.occluded(o_exit_body, p_body[idx], eps_m=2e-5)
            ok[idx[occ]] = False
        L_ret = np.linalg.norm(p_cam - o_exit, axis=1)
        return q, v_cam, o_exit, L_ret, T_port, ok

    def _in_image(self, q: np.ndarray, margin: float = 0.0) -> np.ndarray:
        W, H = self.camera.width_px, self.camera.height_px
        return (q[:, 0] >= -0.5 + margin) & (q[:, 0] <= W - 0.5 - margin) & (q[:, 1] >= -0.5 + margin) & (q[:, 1] <= H - 0.5 - margin)

    def _centre_samples(self, angle_deg: float | np.ndarray, phi: np.ndarray) -> dict[str, Any]:
        """Everything about the fan's centre-sheet hits for fan angles ``phi``."""
        T_body_cam, T_body_laser = self.poses(angle_deg)
        T_cam_body = invert(T_body_cam)
        o, d, T_win, ok, L_in = self._fan(phi, T_body_laser)
        hits = self.scene.cast(o, d)
        ok &= hits.hit
        p = hits.p
        q, v_cam, o_exit, L_ret, T_port, vis = self._observe(p, T_cam_body, T_body_cam)
        vis &= ok
        return dict(T_body_cam=T_body_cam, T_cam_body=T_cam_body, T_body_laser=T_body_laser, o=o, d=d,
                    T_win=T_win, L_in=L_in, hits=hits, q=q, v_cam=v_cam, o_exit=o_exit, L_ret=L_ret,
                    T_port=T_port, vis=vis)

    # ------------------------------------------------------------------ radiometry
    def _radiometry(self, s: dict[str, Any], dphi: np.ndarray, exposure_us: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Expected photoelectrons of each centre sample (before the thickness split)."""
        dev = self.device
        c = self.water_type.attenuation_per_m
        hits = s["hits"]
        L_laser = np.linalg.norm(hits.p - s["o"], axis=1)
        cos_i = np.clip(-np.einsum("ij,ij->i", hits.normal, s["d"]), 0.0, 1.0)
        o_exit_body = apply_points(s["T_body_cam"], s["o_exit"])
        to_cam = o_exit_body - hits.p
        to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-12)
        cos_e = np.clip(np.einsum("ij,ij->i", hits.normal, to_cam), 0.0, 1.0)
        obj = np.maximum(hits.obj, 0)
        f0 = self.scene.specular_f0[obj]
        fresnel = f0 + (1.0 - f0) * (1.0 - cos_i) ** 5
        rho = self.scene.albedo_at(hits.obj, hits.p) * (1.0 - fresnel)
        P = dev.laser.power_w * (dphi / self.fan_angle_rad) * s["T_win"] * np.exp(-c * L_laser)
        intensity = rho * P * cos_e / np.pi                                   # W/sr toward the camera
        cos_pupil = s["v_cam"][:, 2]                                         # pupil foreshortening
        P_coll = intensity * self.pupil_area_m2 * cos_pupil / np.maximum(s["L_ret"], 1e-6) ** 2
        P_coll *= np.exp(-c * s["L_ret"]) * s["T_port"]
        e = P_coll * exposure_us * 1e-6 * dev.sensor.quantum_efficiency / self.photon_j
        return np.where(s["vis"], e, 0.0), cos_i, L_laser

    def _blur_sigma_px(self, p_cam: np.ndarray) -> np.ndarray:
        """Lens PSF combined with defocus for points at camera-frame positions (m)."""
        opt = self.device.optics
        z_app = np.maximum(p_cam[:, 2], 1e-3) / self.n_water          # apparent (air-equivalent) distance
        z_focus = opt.focus_distance_m / self.n_water
        blur_diam_m = self.pupil_diam_m * self.focal_m * np.abs(1.0 / z_app - 1.0 / z_focus)
        sigma_defocus = blur_diam_m / 4.0 / self.pitch_m
        sigma_px: np.ndarray = np.sqrt(opt.psf_sigma_px**2 + sigma_defocus**2)
        return sigma_px

    # ------------------------------------------------------------------ rendering
    def render(self, step: int, direction: int = 1, *, laser: bool = True, noise: bool = True,
               rng: np.random.Generator | None = None, exposure_us: float | None = None,
               ground_truth: bool = True) -> StripeFrame:
        """Render the frame at a step index approached in ``direction`` (±1)."""
        angle = float(self.kin.angle_deg(step, direction))
        f = self.render_at_angle(angle, laser=laser, noise=noise, rng=rng, exposure_us=exposure_us,
                                 ground_truth=ground_truth)
        f.step, f.direction = int(step), int(direction)
        return f

    def render_at_angle(self, angle_deg: float | np.ndarray, *, laser: bool = True, noise: bool = True,
                        rng: np.random.Generator | None = None, exposure_us: float | None = None,
                        ground_truth: bool = True, extra_e: ArrayLike | None = None) -> StripeFrame:
        """Render the frame at a true head angle (degrees) or at a head pose ``T_body_head`` (4×4).

        ``extra_e`` (H, W) adds expected photoelectrons of other incoherent light (e.g. the
        ambient-lit rig texture for a laser-on factory image)."""
        rng = rng if rng is not None else np.random.default_rng(0)
        dev = self.device
        exp_us = float(exposure_us if exposure_us is not None else dev.sensor.exposure_us)
        H, W = self.camera.height_px, self.camera.width_px
        laser_e = np.zeros((H, W))
        other_e = self._ambient(exp_us)
        if extra_e is not None:
            other_e = other_e + np.asarray(extra_e, dtype=np.float64)
        gt = StripeGroundTruth.empty()
        if laser:
            n = self.oversample * H
            phi = np.linspace(-0.5 * self.fan_angle_rad, 0.5 * self.fan_angle_rad, n)
            dphi = np.full(n, self.fan_angle_rad / (n - 1))
            s = self._centre_samples(angle_deg, phi)
            e, cos_i, L_laser = self._radiometry(s, dphi, exp_us)
            self._splat_beam(laser_e, s, e, L_laser)
            if self.backscatter:
                self._splat_backscatter(other_e, s, dphi, exp_us)
            if ground_truth:
                gt = self._ground_truth(angle_deg, phi, s, e, cos_i)
        # Speckle is a property of the geometry: the same head pose gives the same pattern.
        T_key = np.asarray(self.poses(angle_deg)[0])
        key = np.round(T_key[:3, :] * 1e7).astype(np.int64).ravel() % (2**31)
        sp_rng = np.random.default_rng([self.speckle_seed, *key.tolist()])
        img = expose(other_e, dev.sensor, rng, laser_e=laser_e, speckle_grains=self.grains, noise=noise,
                     speckle_rng=sp_rng)
        T_bh = np.asarray(angle_deg, dtype=float)
        if T_bh.shape != (4, 4):
            T_bh = self.kin.T_body_head(float(T_bh))
            ang = float(angle_deg)
        else:
            ang = float("nan")
        return StripeFrame(img, 0, 0, ang, T_bh, laser, exp_us, gt, laser_e)

    def auto_exposure_us(self, angle_deg: float, target_fraction: float = 0.6,
                         limits_us: tuple[float, float] = (20.0, 50_000.0)) -> float:
        """Exposure that puts the brightest expected stripe pixel at ``target_fraction`` of the
        sensor's range (what the scanner's exposure control does before a scan)."""
        dev = self.device
        f = self.render_at_angle(angle_deg, noise=False, ground_truth=False)
        peak = float(f.laser_expected_e.max() + self._ambient(dev.sensor.exposure_us).max())
        if peak <= 0:
            return float(limits_us[1])
        full = min(dev.sensor.full_well_e, (dev.sensor.max_dn - dev.sensor.black_level_dn) * dev.sensor.gain_e_per_dn)
        t = dev.sensor.exposure_us * target_fraction * full / peak
        return float(np.clip(t, *limits_us))

    def scan(self, steps: ArrayLike, directions: ArrayLike, *, noise: bool = True, seed: int = 0, exposure_us: float | None = None,
             laser_off_every: int = 0, ground_truth: bool = True) -> Iterator[StripeFrame]:
        """Render a scan: yields one `StripeFrame` per (step, direction), deterministic for a seed.

        ``laser_off_every > 0`` also yields a laser-off frame before every N-th laser frame
        (its ``laser_on`` is False), for laser-off subtraction.
        """
        for k, (st, di) in enumerate(zip(np.asarray(steps), np.asarray(directions))):
            rng = np.random.default_rng([seed, k])
            if laser_off_every and k % laser_off_every == 0:
                yield self.render(int(st), int(di), laser=False, noise=noise, rng=np.random.default_rng([seed, k, 1]),
                                  exposure_us=exposure_us, ground_truth=False)
            yield self.render(int(st), int(di), noise=noise, rng=rng, exposure_us=exposure_us,
                              ground_truth=ground_truth)

    def _ambient(self, exposure_us: float) -> np.ndarray:
        H, W = self.camera.height_px, self.camera.width_px
        scale = exposure_us / self.device.sensor.exposure_us
        v = (np.arange(H) / max(H - 1, 1))[:, None]
        return np.broadcast_to(self.ambient_e * scale * (1.2 - 0.4 * v), (H, W)).copy()

    def _splat_beam(self, out: np.ndarray, s: dict[str, Any], e: np.ndarray, L_laser: np.ndarray) -> None:
        """Lay the beam's Gaussian thickness on the surface as sub-samples and splat them."""
        vis = np.flatnonzero(s["vis"] & (e > 0))
        if vis.size == 0:
            return
        hits = s["hits"]
        lz = self.device.laser
        p = hits.p[vis]
        d = s["d"][vis]
        nrm = hits.normal[vis]
        R = L_laser[vis] + s["L_in"][vis]
        sigma_y = 0.5 * np.sqrt(lz.beam_waist_m**2 + (lz.divergence_rad * R) ** 2)
        e_y = apply_directions(s["T_body_laser"], np.array([0.0, 1.0, 0.0]))
        e_y = e_y[None, :] - np.einsum("ij,j->i", d, e_y)[:, None] * d
        e_y /= np.linalg.norm(e_y, axis=1, keepdims=True)
        # Offset along e_y in the beam ⇒ displacement on the (locally flat) surface.
        dn = np.einsum("ij,ij->i", nrm, d)
        t_y = e_y - d * (np.einsum("ij,ij->i", nrm, e_y) / np.where(np.abs(dn) > 1e-6, dn, 1e-6))[:, None]
        # Image size of one σ_y, to choose the number of sub-samples.
        q0 = s["q"][vis]
        probe = apply_points(s["T_cam_body"], p + sigma_y[:, None] * t_y)
        _, qp, okp = self._project(probe)
        sig_img = np.where(okp, np.linalg.norm(qp - q0, axis=1), 0.0)
        p_cam = apply_points(s["T_cam_body"], p)
        blur = self._blur_sigma_px(p_cam)
        ratio = float(np.percentile(sig_img / blur, 99))
        K = int(np.clip(2 * np.ceil(3.0 * ratio / 0.5) + 1, 3, 41))
        xi = np.linspace(-3.0, 3.0, K)
        wx = np.exp(-0.5 * xi**2)
        wx /= wx.sum()
        pts = (p[:, None, :] + (xi[None, :, None] * sigma_y[:, None, None]) * t_y[:, None, :]).reshape(-1, 3)
        _, q, ok = self._project(apply_points(s["T_cam_body"], pts))
        w = (e[vis][:, None] * wx[None, :]).reshape(-1)
        sig = np.repeat(blur, K)
        splat(out.shape, q[ok], w[ok], sig[ok], out=out)

    def _splat_backscatter(self, out: np.ndarray, s: dict[str, Any], dphi: np.ndarray, exposure_us: float) -> None:
        """Glow of the laser sheet in the water: single scattering toward the camera."""
        wt = self.water_type
        beta = wt.backscatter_per_m / (2.0 * np.pi)          # 1/(m sr), flat over the back hemisphere
        if beta <= 0:
            return
        hits = s["hits"]
        L_end = np.where(hits.hit, hits.t, 3.0)
        M = 64
        frac = (np.arange(M) + 0.5) / M
        # One ray in `oversample` carries the glow of its neighbours too.
        step = max(1, self.oversample)
        ok_ray = np.arange(0, L_end.size, step)
        ok_ray = ok_ray[np.isfinite(L_end[ok_ray])]
        dphi = dphi * step
        if ok_ray.size == 0:
            return
        Lr = L_end[ok_ray]
        dist = Lr[:, None] * frac[None, :]                              # along each ray, m
        pts = s["o"][ok_ray, None, :] + dist[..., None] * s["d"][ok_ray, None, :]
        pts = pts.reshape(-1, 3)
        p_cam = apply_points(s["T_cam_body"], pts)
        _, q, ok = self._project(p_cam)
        ok &= self._in_image(q)
        c = wt.attenuation_per_m
        ds = (Lr / M)[:, None] * np.ones((1, M))
        P_ray = (self.device.laser.power_w * (dphi[ok_ray] / self.fan_angle_rad) * s["T_win"][ok_ray])[:, None]
        L_ret = np.linalg.norm(p_cam, axis=1).reshape(-1, M)
        P = P_ray * np.exp(-c * dist) * beta * ds * self.pupil_area_m2 / np.maximum(L_ret, 0.02) ** 2 * np.exp(-c * L_ret)
        e = (P * exposure_us * 1e-6 * self.device.sensor.quantum_efficiency / self.photon_j).reshape(-1)
        qq = q.reshape(-1, M, 2)
        gap = np.linalg.norm(np.diff(qq, axis=1), axis=2)
        gap = np.concatenate([gap, gap[:, -1:]], axis=1).reshape(-1)
        sig = np.maximum(self.device.optics.psf_sigma_px, 0.6 * np.where(np.isfinite(gap), gap, 1.0))
        sig = np.minimum(sig, 16.0)
        # The glow is smooth: splat it on a grid 8× coarser (`splat_smooth`: energy and centroids
        # kept, footprint widths in classes of 2^(1/4)), then spread it back (energy kept).
        f = 8
        H, W = out.shape
        low = splat_smooth(((H + f - 1) // f, (W + f - 1) // f), (q[ok] + 0.5) / f - 0.5, e[ok],
                           np.maximum(sig[ok] / f, 0.5))
        up = np.repeat(np.repeat(low, f, axis=0), f, axis=1)[:H, :W] / (f * f)
        from scipy.ndimage import uniform_filter

        out += uniform_filter(up, size=f, mode="nearest")

    # ------------------------------------------------------------------ ground truth
    def _ground_truth(self, angle_deg: float | np.ndarray, phi: np.ndarray, s: dict[str, Any], e: np.ndarray,
                      cos_i: np.ndarray) -> StripeGroundTruth:
        q, vis, obj = s["q"], s["vis"], s["hits"].obj
        v = q[:, 1]
        i = np.arange(phi.size - 1)
        pair = vis[i] & vis[i + 1] & (obj[i] == obj[i + 1]) & (np.linalg.norm(q[i + 1] - q[i], axis=1) < 3.0)
        lo_row = np.ceil(np.minimum(v[i], v[i + 1]))
        hi_row = np.floor(np.maximum(v[i], v[i + 1]))
        cand_i, cand_row = [], []
        for k in np.flatnonzero(pair & (hi_row >= lo_row)):
            for r in range(int(lo_row[k]), int(hi_row[k]) + 1):
                cand_i.append(k)
                cand_row.append(r)
        if not cand_i:
            return StripeGroundTruth.empty()
        H = self.camera.height_px
        keep = [(k, r) for k, r in zip(cand_i, cand_row) if 0 <= r < H]
        if not keep:
            return StripeGroundTruth.empty()
        cand_i, cand_row = zip(*keep)
        ci = np.array(cand_i)
        rows = np.array(cand_row, dtype=np.int64)
        a, b = phi[ci].copy(), phi[ci + 1].copy()
        fa, fb = v[ci] - rows, v[ci + 1] - rows
        # Illinois (modified regula falsi) on φ, re-tracing and re-projecting at each step;
        # a step that lands on an invisible point (an edge) bisects instead.
        side = np.zeros(ci.size)
        for _ in range(80):
            x = illinois_point(a, b, fa, fb)
            ss = self._centre_samples(angle_deg, x)
            fx = ss["q"][:, 1] - rows
            inval = ~ss["vis"]
            if inval.any():
                x = np.where(inval, 0.5 * (a + b), x)
                ss = self._centre_samples(angle_deg, x)
                fx = ss["q"][:, 1] - rows
            if np.all(np.abs(np.where(ss["vis"], fx, 0.0)) < 1e-9):
                break
            a, b, fa, fb, side = illinois_update(a, b, fa, fb, x, fx, side)
        ok = ss["vis"] & (np.abs(ss["q"][:, 1] - rows) < 1e-6)
        if not np.any(ok):
            return StripeGroundTruth.empty()
        # Expected row energy: the centre-sample energies interpolated to the crossing.
        t = np.clip((x - phi[ci]) / (phi[ci + 1] - phi[ci]), 0, 1)
        dv = np.abs(v[ci + 1] - v[ci])
        e_row = ((1 - t) * e[ci] + t * e[ci + 1]) / np.maximum(dv, 1e-9)
        inc = np.arccos(np.clip(-np.einsum("ij,ij->i", ss["hits"].normal, ss["d"]), -1, 1))
        rows, ci, e_row, inc = rows[ok], ci[ok], e_row[ok], inc[ok]
        u = ss["q"][ok, 0]
        p_body = ss["hits"].p[ok]
        objs = ss["hits"].obj[ok]
        # One entry per row: the brightest crossing.
        order = np.lexsort((-e_row, rows))
        rows, u, p_body, objs, inc, e_row = rows[order], u[order], p_body[order], objs[order], inc[order], e_row[order]
        first = np.concatenate([[True], rows[1:] != rows[:-1]])
        counts = np.diff(np.concatenate([np.flatnonzero(first), [rows.size]]))
        sel = np.flatnonzero(first)
        p_cam = apply_points(s["T_cam_body"], p_body[sel])
        return StripeGroundTruth(rows[sel], u[sel], p_body[sel], p_cam, objs[sel], inc[sel], e_row[sel], counts)
