r"""A fast *geometric* line-scan simulator of the test jig, for metrology tests and benchmarks.

The physically based virtual scanner (`ulscal.sim.stripe.VirtualScanner`) renders images and
takes ~0.1–0.3 s per frame; the metrology code needs hundreds of scans with known truth. This
module makes the same kind of cloud directly from the geometry, by a different code path from
the measurements it feeds (ray casting of the true mesh here; fits of points there):

1. the head angle ``θ`` runs over the sector in steps of ``step_deg`` (plus a sub-step phase);
   ``T_body_head(θ)`` comes from the device's head kinematics (`HeadKinematics`, body frame);
2. the laser fan leaves its apex (``T_head_laser``) as rays ``(sin φ, 0, cos φ)`` in the laser
   frame's x–z plane, ``|φ| ≤ fan_half_angle_deg``, one ray per ``sample_deg`` (the spec
   sheet's 0.104° per sample along the line; a sub-sample phase shifts the grid). The fan is
   taken as the plane it is in water (the window refraction is not modelled: this is geometry);
3. each ray's first hit on the jig mesh (`ulscal.geometry.raycast.MeshRaycaster`, float64 hit refinement) is
   kept if the camera centre (``T_head_cam``) sees it unoccluded and the incidence angle is
   below ``max_incidence_deg``;
4. *reconstruction*: the camera ray through the true point is turned by a Gaussian angle
   ``δ ~ N(0, σ_θ)`` across the fan (about the camera ray × camera-x plane normal, i.e. the
   stripe-centre noise in image u) and intersected with the **reconstruction** fan plane. With
   the true plane this is a triangulation scanner's noise: the point stays in the fan plane and
   moves along it, ``σ ≈ Z² σ_θ / b`` (2.4 mm at 1 m for uls100 with σ_θ = 1.8e-4 rad in water,
   0.1 px). A *wrong calibration* is simulated exactly as it would act: the fan plane used for
   the reconstruction is tilted by ``fan_tilt_deg`` about the laser x axis (the axis across the
   fan through the apex: the convergence angle of laser and camera), and/or every point is
   scaled about the camera centre by ``range_scale`` (a wrong water index, e.g. 1.006 for a
   wrong salinity).

Every point gets ``sigma_m`` = |∂p/∂δ| σ_θ (the 1-σ the reconstruction would report), the
camera range, the profile (``frame``) and sample (``row_px``) indices, and the true incidence
angle; the truth (noise-free point, object index) is returned beside the cloud.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import numpy as np

from ulscal.geometry.transforms import R_from_rotvec, apply_directions, invert

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from ulscal.geometry.raycast import MeshRaycaster
    from ulscal.jigs.models import JigModel
    from ulscal.scanner.device import DeviceProfile
    from ulscal.scanner.kinematics import HeadKinematics

__all__ = ["SyntheticScan", "simulate_jig_scan", "DEFAULT_SIGMA_THETA_RAD"]

#: Angular stripe noise in water (rad) giving uls100's ≈ 2.4 mm at 1 m (0.1 px at f ≈ 420 px / 1.33).
DEFAULT_SIGMA_THETA_RAD = 1.8e-4


@dataclass
class SyntheticScan:
    """A simulated scan and its truth.

    Attributes
    ----------
    cloud : dict
        As `ulscal.io.clouds.read_cloud` returns it: ``xyz`` (N, 3) body frame, m; ``sigma_m``,
        ``range_m`` (camera centre to point, m), ``frame`` (profile index), ``row_px`` (sample
        index along the fan), ``incidence_rad``, ``intensity`` — all (N,).
    p_true_body : ndarray, shape (N, 3)
        The true surface point of each measured point (body frame, m).
    object_index : ndarray of int, shape (N,)
        Jig object hit (index into ``jig.objects``).
    T_jig_body : ndarray, shape (4, 4)
        The true pose of the scanner body in the jig.
    head_angles_deg : ndarray, shape (F,)
        Head angle of every profile.
    """

    cloud: dict[str, np.ndarray]
    p_true_body: np.ndarray
    object_index: np.ndarray
    T_jig_body: np.ndarray
    head_angles_deg: np.ndarray


def _scan_scene(jig: JigModel, T_jig_body: ArrayLike | None,
                device: str) -> tuple[DeviceProfile, HeadKinematics, np.ndarray, MeshRaycaster]:
    """The device and its head kinematics, the true pose ``T_jig_body`` (4, 4) (default: the
    jig's mount) and the jig mesh in the body frame, ready for ray casting."""
    from ulscal.scanner.device import load_device
    from ulscal.scanner.kinematics import HeadKinematics
    from ulscal.geometry.raycast import MeshRaycaster

    dev = load_device(device)
    kin = HeadKinematics.from_head_spec(dev.head)
    T_jb = np.asarray(jig.mount["T_jig_body"] if T_jig_body is None else T_jig_body, dtype=float)
    scene = MeshRaycaster.from_mesh(jig.mesh().transformed(invert(T_jb)))      # body frame
    return dev, kin, T_jb, scene


def _cross_fan(v: np.ndarray, w: np.ndarray, delta: np.ndarray, C: np.ndarray, apex: np.ndarray,
               n_rec: np.ndarray) -> np.ndarray:
    """Camera rays ``v`` (n, 3) turned by ``delta`` (n,) rad toward ``w`` (n, 3) (unit, ⟂ ``v``),
    from the camera centre ``C`` (3,), ∩ the fan plane through ``apex`` (3,) with normal
    ``n_rec`` (3,): the points (n, 3), m."""
    vv = v * np.cos(delta)[:, None] + w * np.sin(delta)[:, None]
    t = ((apex - C) @ n_rec) / (vv @ n_rec)
    q: np.ndarray = C + t[:, None] * vv
    return q


def _scan_profile(scene: MeshRaycaster, T_body_head: np.ndarray, T_head_laser: np.ndarray, T_head_cam: np.ndarray,
                  d_laser: np.ndarray, R_tilt: np.ndarray, cos_max: float, rng: np.random.Generator,
                  sigma_theta_rad: float, noise: bool, range_scale: float) -> dict[str, np.ndarray] | None:
    """One profile at the head pose ``T_body_head`` (4, 4) (module docstring, 2–4).

    ``d_laser`` (S, 3) are the fan's rays in the laser frame; ``R_tilt`` (3, 3) the error of the
    reconstruction's fan plane; hits with an incidence cosine below ``cos_max`` give no return.
    Draws the stripe noise (one normal per kept sample) from ``rng``, only if ``noise`` and
    ``sigma_theta_rad`` > 0. Returns the kept samples (n of them) under the keys of
    `simulate_jig_scan`'s lists but ``frame``: reconstructed points ``xyz`` (n, 3), m, true
    points ``true`` (n, 3), m, object indices ``obj``, σ ``sigma``, m, camera ``range``, m,
    sample indices ``row`` and incidence angles ``inc``, rad (all (n,)); or None if none is kept.
    """
    T_bl = T_body_head @ T_head_laser
    T_bc = T_body_head @ T_head_cam
    apex = T_bl[:3, 3]
    d = apply_directions(T_bl, d_laser)
    hits = scene.cast(np.broadcast_to(apex, d.shape), d)
    cos_i = np.einsum("ij,ij->i", -hits.normal, d)
    ok = hits.hit & (cos_i >= cos_max)
    if not np.any(ok):
        return None
    idx = np.flatnonzero(ok)
    p = hits.p[idx]
    C = T_bc[:3, 3]
    occ = scene.occluded(np.broadcast_to(C, p.shape), p, eps_m=2e-5)
    idx, p = idx[~occ], p[~occ]
    if idx.size == 0:
        return None
    # reconstruction: camera ray through p, turned across the fan, ∩ the (possibly wrong) plane
    n_rec = T_bl[:3, :3] @ R_tilt[:, 1]
    v = p - C
    rng_m = np.linalg.norm(v, axis=1)
    v /= rng_m[:, None]
    x_cam = T_bc[:3, 0]
    w = x_cam[None, :] - np.einsum("ij,j->i", v, x_cam)[:, None] * v
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    delta = rng.normal(0.0, sigma_theta_rad, idx.size) if noise and sigma_theta_rad > 0 else np.zeros(idx.size)
    q = _cross_fan(v, w, delta, C, apex, n_rec)
    h = 1e-6
    sig = np.linalg.norm(_cross_fan(v, w, delta + h, C, apex, n_rec) - q, axis=1) / h * sigma_theta_rad
    if range_scale != 1.0:
        q = C + range_scale * (q - C)
        sig = sig * range_scale
    return {"xyz": q, "true": p, "obj": hits.obj[idx], "sigma": sig, "range": np.linalg.norm(q - C, axis=1),
            "row": idx.astype(float), "inc": np.arccos(np.clip(cos_i[idx], -1.0, 1.0))}


def _assemble_scan(out: dict[str, list[np.ndarray]], rng: np.random.Generator, outlier_fraction: float,
                   T_jb: np.ndarray, angles: np.ndarray) -> SyntheticScan:
    """The scan from the profiles' lists in ``out`` (``xyz``, ``true``, ``obj``, ``sigma``,
    ``range``, ``frame``, ``row``, ``inc``), with ``outlier_fraction`` of the points moved along
    their ray from the body origin by U(−0.2, 0.2) m (two draws from ``rng``, after the noise)."""
    if not out["xyz"]:
        z = np.zeros(0)
        cloud: dict[str, np.ndarray] = {"xyz": np.zeros((0, 3)), "sigma_m": z, "range_m": z, "frame": z.astype(np.int32),
                 "row_px": z, "incidence_rad": z, "intensity": z}
        return SyntheticScan(cloud, np.zeros((0, 3)), z.astype(int), T_jb, angles)
    xyz: np.ndarray = np.concatenate(out["xyz"])
    rng_all = np.concatenate(out["range"])
    inc = np.concatenate(out["inc"])
    if outlier_fraction > 0:
        m = cast("np.ndarray", rng.random(xyz.shape[0]) < outlier_fraction)      # shape[0] types as Any
        u = xyz[m] / np.linalg.norm(xyz[m], axis=1, keepdims=True)
        xyz[m] = xyz[m] + u * rng.uniform(-0.2, 0.2, (int(m.sum()), 1))
    cloud = {"xyz": xyz, "sigma_m": np.concatenate(out["sigma"]), "range_m": rng_all,
             "frame": np.concatenate(out["frame"]).astype(np.int32), "row_px": np.concatenate(out["row"]),
             "incidence_rad": inc, "intensity": 200.0 * np.cos(inc) / np.maximum(rng_all, 0.1) ** 2}
    return SyntheticScan(cloud, np.concatenate(out["true"]), np.concatenate(out["obj"]), T_jb, angles)


def simulate_jig_scan(jig: JigModel, *, T_jig_body: ArrayLike | None = None,
                      sector_deg: tuple[float, float] = (-80.0, 76.0), step_deg: float = 0.2,
                      sample_deg: float = 0.104, fan_half_angle_deg: float = 25.0,
                      sigma_theta_rad: float = DEFAULT_SIGMA_THETA_RAD, fan_tilt_deg: float = 0.0,
                      range_scale: float = 1.0, max_incidence_deg: float = 85.0, device: str = "uls100",
                      seed: int = 0, random_phase: bool = True, noise: bool = True,
                      outlier_fraction: float = 0.0) -> SyntheticScan:
    """Simulate a line scan of a jig model (see the module docstring).

    Parameters
    ----------
    jig : ulscal.jigs.models.JigModel
    T_jig_body : array_like, shape (4, 4), optional
        True pose of the scanner body in the jig frame; default ``jig.mount["T_jig_body"]``.
    sector_deg : (float, float)
        Head angles of the first and last profile, degrees.
    step_deg : float
        Head step between profiles, degrees (> 0).
    sample_deg : float
        Fan-angle spacing of the samples along a profile, degrees.
    fan_half_angle_deg : float
        Half opening of the fan in water, degrees.
    sigma_theta_rad : float
        1-σ angular stripe noise of the camera ray in water, rad (≥ 0).
    fan_tilt_deg : float
        Error of the reconstruction's laser plane: rotation about the laser x axis, degrees.
    range_scale : float
        Scale of every reconstructed point about the camera centre (1 = correct water index).
    max_incidence_deg : float
        Hits at a larger incidence give no return.
    device : str
        Device profile giving ``T_head_cam``, ``T_head_laser`` and the head kinematics.
    seed : int
        Seeds the noise and the sub-step / sub-sample phases.
    random_phase : bool
        Shift the head angles by a random fraction of a step and the fan samples by a random
        fraction of a sample (so that repeated scans sample the edges at different phases).
    noise : bool
        Add the stripe noise (False: every point exact, up to the calibration error).
    outlier_fraction : float
        Fraction of points replaced by gross outliers (uniform along their camera ray, ±0.2 m).

    Returns
    -------
    SyntheticScan
    """
    if not step_deg > 0 or not sample_deg > 0:
        raise ValueError(f"step_deg and sample_deg must be > 0; got {step_deg}, {sample_deg}")
    if sigma_theta_rad < 0:
        raise ValueError(f"sigma_theta_rad must be ≥ 0; got {sigma_theta_rad}")
    rng = np.random.default_rng(seed)
    dev, kin, T_jb, scene = _scan_scene(jig, T_jig_body, device)
    ph_step, ph_samp = (rng.random(2) if random_phase else (0.0, 0.0))
    lo, hi = float(min(sector_deg)), float(max(sector_deg))
    angles = np.arange(lo + ph_step * step_deg, hi + 1e-9, step_deg)
    phi = np.radians(np.arange(-fan_half_angle_deg + ph_samp * sample_deg, fan_half_angle_deg + 1e-9, sample_deg))
    d_laser = np.column_stack([np.sin(phi), np.zeros_like(phi), np.cos(phi)])
    R_tilt = R_from_rotvec([np.radians(fan_tilt_deg), 0.0, 0.0])
    T_head_cam, T_head_laser = dev.T_head_cam, dev.T_head_laser
    cos_max = np.cos(np.radians(max_incidence_deg))

    out: dict[str, list[np.ndarray]] = {k: [] for k in ("xyz", "true", "obj", "sigma", "range", "frame", "row", "inc")}
    for k, th in enumerate(angles):
        prof = _scan_profile(scene, kin.T_body_head(th), T_head_laser, T_head_cam, d_laser, R_tilt, cos_max, rng,
                             sigma_theta_rad, noise, range_scale)
        if prof is None:
            continue
        prof["frame"] = np.full(prof["row"].size, k)
        for key, val in prof.items():
            out[key].append(val)
    return _assemble_scan(out, rng, outlier_fraction, T_jb, angles)
