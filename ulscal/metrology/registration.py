r"""Registration of a scan (body frame) to the jig model (jig frame): ``T_jig_body``.

Method
------
1. **Model.** The surfaces of the jig that a scanner on its bracket can see: rays from the
   nominal body origin (``mount.T_jig_body``) over ±88° of azimuth and ±27° of elevation at
   0.1°, first hits on the jig mesh (float64 refinement, `ulscal.geometry.raycast.MeshRaycaster`), with their
   outward normals, thinned to one point per 3 mm voxel (`model_points`). Surfaces hidden from
   the mount (backs of plates, the base frame under the plates) never attract scan points.
2. **Coarse pose.** The nominal mounting ``mount.T_jig_body`` (or a given ``T_init``); as a
   fallback (or on request), FPFH features + RANSAC on 10 mm voxels (Open3D), seeded.
3. **Fine pose.** Point-to-plane ICP (Gauss–Newton on the point-to-plane residuals with a
   Tukey kernel whose width follows the correspondence distance; the model's k-d tree is built
   once) with a shrinking correspondence distance 200 → 100 → 50 → 25 → 12 → 6 mm (→ 3σ of the
   point noise if that is larger) on a seeded random subsample of the scan (8 000 points),
   then once more on a larger one (30 000 points). The subsamples depend only on ``seed``, so
   the same scan gives the same pose whatever the start.
4. **Checks.** *fitness* — the fraction of scan points within the inlier distance of the model
   — and the inlier RMSE. Below ``min_fitness`` the scan is not taken to be of this jig
   (`RegistrationError`). *Uniqueness*: ``n_verify`` restarts from the solution perturbed by
   up to ±30 mm and ±5° (seeded) must come back to the same pose — one that places no scanned
   point further from where the solution puts it than the scan's own inlier RMSE about the
   model, and at least 0.25 mm (a quarter of the ±1 mm tolerance of the Table-1 lengths): two
   such poses cannot be told apart by the scan; ICP stops within its own convergence tolerance, which about a weakly
   constrained axis, e.g. the normal of the one plate scanned, reaches a few hundredths of a
   degree: 0.04° moves points 0.1 m away by 0.07 mm); a restart that settles elsewhere with a fitness as good (within 0.02) means the scan does not
   single out one pose (a symmetric or sliding solution) and is reported as a failure, never
   as a pose; one that settles elsewhere with a better fitness replaces the solution (and the
   check is repeated). *Conditioning*: the point-to-plane normal matrix must constrain all
   six degrees of freedom (smallest/largest eigenvalue of the scaled 6×6 matrix > 1e-6).
5. **Uncertainty.** The pose covariance from the point-to-plane Jacobian at the solution
   (sandwich estimate with the residuals), reported as 1-σ of the scanner position (mm) and
   of the rotation (deg) — an upper bound for a scan whose noise is spatially correlated it is
   not; it is the noise-propagated figure.

The measurements do not depend on this pose beyond selecting their points: they come from fits
of the scan's own geometry (`ulscal.metrology.features`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ulscal.geometry.transforms import R_from_rotvec, apply_points, invert, make_transform, rotation_angle
from ulscal.metrology.errors import RegistrationError

__all__ = ["ModelPoints", "RegistrationResult", "model_points", "register", "pose_difference"]

_SCHEDULE_M = (0.2, 0.1, 0.05, 0.025, 0.012, 0.006)
_SAME_MM = 0.1
_SAME_DEG = 0.01
_SAME_SHIFT_MM = 0.25      # restarts: the same pose when no scanned point moves further (or the RMSE)


@dataclass(frozen=True)
class ModelPoints:
    """Visible surface samples of a jig model (jig frame).

    Attributes
    ----------
    p_jig : ndarray, shape (M, 3)
        Points, m.
    n_jig : ndarray, shape (M, 3)
        Unit outward normals.
    object_index : ndarray of int, shape (M,)
        Index into ``jig.objects``.
    """

    p_jig: np.ndarray
    n_jig: np.ndarray
    object_index: np.ndarray


_MODEL_CACHE: dict = {}
_TARGET_CACHE: dict = {}


def _target(model: ModelPoints) -> "_Target":
    key = id(model)
    if key not in _TARGET_CACHE:
        _TARGET_CACHE[key] = _Target(model)
    return _TARGET_CACHE[key]


def model_points(jig, *, voxel_m: float = 0.003, step_deg: float = 0.1) -> ModelPoints:
    """The jig surfaces visible from the nominal mount (module docstring, 1); cached per model."""
    key = (jig.name, jig.source, np.asarray(jig.mount["T_jig_body"]).tobytes(), voxel_m, step_deg)
    if key in _MODEL_CACHE:
        return _MODEL_CACHE[key]
    from ulscal.geometry.raycast import MeshRaycaster

    sc = MeshRaycaster.from_mesh(jig.mesh())
    o = np.asarray(jig.mount["T_jig_body"])[:3, 3]
    R = np.asarray(jig.mount["T_jig_body"])[:3, :3]
    az = np.radians(np.arange(-88.0, 88.0 + 1e-9, step_deg))
    el = np.radians(np.arange(-27.0, 27.0 + 1e-9, step_deg))
    A, E = np.meshgrid(az, el)
    d_body = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    d = d_body @ R.T
    h = sc.cast(np.broadcast_to(o, d.shape), d)
    p, n, obj = h.p[h.hit], h.normal[h.hit], h.obj[h.hit]
    key_v = np.floor(p / voxel_m).astype(np.int64)
    _, first = np.unique(key_v, axis=0, return_index=True)
    first = np.sort(first)
    mp = ModelPoints(p[first], n[first], obj[first])
    _MODEL_CACHE[key] = mp
    return mp


@dataclass
class RegistrationResult:
    """A registration of a scan to the jig model.

    Attributes
    ----------
    T_jig_body : ndarray, shape (4, 4)
        Scanner body → jig.
    fitness : float
        Fraction of the (subsampled) scan points within ``inlier_distance_m`` of the model.
    inlier_rmse_m : float
        RMS point-to-plane distance of those inliers, m.
    inlier_distance_m : float
    n_points : int
        Scan points used for the final fit.
    coarse : str
        Where the accepted solution started: ``"mount"``, ``"given"`` or ``"fpfh"``.
    pose_cov : ndarray, shape (6, 6)
        Covariance of (rotation vector (rad), translation of the scanner origin (m)), jig frame.
    sigma_position_mm : float
        1-σ of the scanner position (root of the trace of its 3×3 block), mm.
    sigma_rotation_deg : float
        1-σ of the rotation angle (root of the trace of its 3×3 block), deg.
    conditioning : float
        Smallest / largest eigenvalue of the scaled point-to-plane normal matrix.
    verify : list of dict
        One entry per uniqueness restart: its perturbation, where it converged relative to the
        solution (mm, deg), its fitness, and whether it is the same pose.
    spread_mm, spread_deg : float
        Largest distance of the restarts that came back from the solution.
    notes : list of str
    """

    T_jig_body: np.ndarray
    fitness: float
    inlier_rmse_m: float
    inlier_distance_m: float
    n_points: int
    coarse: str
    pose_cov: np.ndarray
    sigma_position_mm: float
    sigma_rotation_deg: float
    conditioning: float
    verify: list = field(default_factory=list)
    spread_mm: float = 0.0
    spread_deg: float = 0.0
    notes: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"T_jig_body": self.T_jig_body.tolist(), "fitness": self.fitness,
                "inlier_rmse_mm": self.inlier_rmse_m * 1e3, "inlier_distance_mm": self.inlier_distance_m * 1e3,
                "n_points": self.n_points, "coarse": self.coarse,
                "sigma_position_mm": self.sigma_position_mm, "sigma_rotation_deg": self.sigma_rotation_deg,
                "conditioning": self.conditioning, "verify": self.verify,
                "spread_mm": self.spread_mm, "spread_deg": self.spread_deg, "notes": list(self.notes)}


def pose_difference(T_a, T_b) -> tuple[float, float]:
    """Distance (mm) between the scanner origins and rotation angle (deg) of ``T_a⁻¹ T_b``."""
    D = invert(T_a) @ T_b
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 1e3), float(np.degrees(rotation_angle(D[:3, :3])))


def _o3d_cloud(p, n=None):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(p, dtype=np.float64)))
    if n is not None:
        pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(n, dtype=np.float64))
    return pc


class _Target:
    """The model points with a k-d tree built once (Open3D's ICP rebuilds it on every call)."""

    def __init__(self, model: ModelPoints):
        from scipy.spatial import cKDTree

        self.p = model.p_jig
        self.n = model.n_jig
        self.tree = cKDTree(model.p_jig)

    def match(self, q, dmax):
        dist, idx = self.tree.query(q, distance_upper_bound=dmax)
        ok = np.isfinite(dist)
        idx = np.where(ok, idx, 0)
        r = np.einsum("ij,ij->i", q - self.p[idx], self.n[idx])
        return ok, idx, r


def _icp(p, tgt: _Target, T, schedule, iters: int = 40):
    """Point-to-plane ICP with a Tukey kernel of width = the correspondence distance.

    Gauss–Newton on ``r_i = n_i · (R p_i + t − m_i)`` with the rotation linearised about the
    centroid of the matched points; each stage until the update is below 1e-4 of its distance
    (the last stage: 1e-8 m / 1e-9 rad)."""
    T = np.array(T, dtype=float)
    for j, dmax in enumerate(schedule):
        last = j == len(schedule) - 1
        tol_t, tol_r = (1e-8, 1e-9) if last else (1e-4 * dmax, 1e-4 * dmax)
        for _ in range(iters):
            q = p @ T[:3, :3].T + T[:3, 3]
            ok, idx, r = tgt.match(q, dmax)
            ok &= np.abs(r) < dmax
            if ok.sum() < 6:
                break
            qo, n, ro = q[ok], tgt.n[idx[ok]], r[ok]
            c = qo.mean(axis=0)
            w = (1.0 - (ro / dmax) ** 2) ** 2
            J = np.column_stack([np.cross(qo - c, n), n])
            A = (J * w[:, None]).T @ J
            g = (J * w[:, None]).T @ ro
            try:
                x = -np.linalg.solve(A + 1e-12 * np.trace(A) * np.eye(6), g)
            except np.linalg.LinAlgError:
                break
            dR = R_from_rotvec(x[:3])
            step = make_transform(dR, c - dR @ c + x[3:])
            T = step @ T
            if np.linalg.norm(x[3:]) < tol_t and np.linalg.norm(x[:3]) < tol_r:
                break
    return T, None


def _evaluate(p, tgt: _Target, T, d_in):
    """Fitness (fraction of points with a model point within ``d_in``) and inlier RMS
    point-to-plane distance."""
    q = p @ T[:3, :3].T + T[:3, 3]
    ok, _, r = tgt.match(q, d_in)
    if not ok.any():
        return 0.0, float("inf")
    return float(ok.mean()), float(np.sqrt(np.mean(r[ok] ** 2)))


#: Most voxels the coarse FPFH + RANSAC search works on: a scanned surface at 1 cm voxels is a few
#: thousand; a cloud of volume noise would be millions (hours of FPFH), so the voxel grows instead.
_FPFH_MAX_VOXELS = 40000


def _fpfh_voxels(cloud, voxel: float):
    """``cloud`` voxel-downsampled at ``voxel`` m, or at a coarser voxel that leaves at most
    `_FPFH_MAX_VOXELS` points (returns the cloud and the voxel used)."""
    s = cloud.voxel_down_sample(voxel)
    while len(s.points) > _FPFH_MAX_VOXELS:
        voxel *= 1.05 * math.sqrt(len(s.points) / _FPFH_MAX_VOXELS)
        s = cloud.voxel_down_sample(voxel)
    return s, voxel


def _fpfh(src_p, model: ModelPoints, seed: int, voxel=0.01):
    import open3d as o3d

    reg = o3d.pipelines.registration
    s, voxel = _fpfh_voxels(_o3d_cloud(src_p), voxel)
    s.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    s.orient_normals_towards_camera_location(np.zeros(3))
    t = _o3d_cloud(model.p_jig, model.n_jig).voxel_down_sample(voxel)
    fs = reg.compute_fpfh_feature(s, o3d.geometry.KDTreeSearchParamHybrid(radius=6 * voxel, max_nn=100))
    ft = reg.compute_fpfh_feature(t, o3d.geometry.KDTreeSearchParamHybrid(radius=6 * voxel, max_nn=100))
    o3d.utility.random.seed(int(seed))
    res = reg.registration_ransac_based_on_feature_matching(
        s, t, fs, ft, True, 2 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(2 * voxel)],
        reg.RANSACConvergenceCriteria(200000, 0.999))
    return np.asarray(res.transformation)


def _pose_covariance(p_body, T, tgt: "_Target", d_in):
    """Sandwich covariance of (rotvec, origin) from point-to-plane residuals; and conditioning."""
    q = apply_points(T, p_body)
    ok, idx, r = tgt.match(q, d_in)
    ok &= np.abs(r) < d_in
    q, idx, r = q[ok], idx[ok], r[ok]
    n = tgt.n[idx]
    o = T[:3, 3]
    # small motion about the scanner origin: δq = ω × (q − o) + t
    J = np.column_stack([np.cross(q - o, n), n])
    A = J.T @ J
    scale = np.sqrt(np.diag(A))
    if J.shape[0] < 12 or not np.all(scale > 0) or not np.all(np.isfinite(A)):
        return np.full((6, 6), np.inf), 0.0
    As = A / np.outer(scale, scale)
    ev = np.linalg.eigvalsh(As)
    cond = float(max(ev[0], 0.0) / ev[-1])
    if cond < 1e-12:
        return np.full((6, 6), np.inf), cond
    Ai = np.linalg.inv(A)
    meat = (J * (r * r)[:, None]).T @ J
    m = len(r)
    return Ai @ meat @ Ai * (m / max(m - 6, 1)), cond


def _checked_points(p_body, coarse: str) -> np.ndarray:
    """The finite rows (M, 3) of the scan points ``p_body`` (N, 3), m; raises `RegistrationError`
    on another shape or fewer than 200 finite points, `ValueError` on an unknown ``coarse``."""
    p = np.asarray(p_body, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise RegistrationError(f"scan points must have shape (N, 3); got {p.shape}")
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[0] < 200:
        raise RegistrationError(f"only {p.shape[0]} finite scan points: too few to register (need ≥ 200)")
    if coarse not in ("auto", "mount", "fpfh"):
        raise ValueError(f"coarse must be 'auto', 'mount' or 'fpfh'; got {coarse!r}")
    return p


def _inlier_distance(sigma_m) -> float:
    """The final inlier distance, m: max(6 mm, 3 × the median finite ``sigma_m`` (N,), m)."""
    d_in = 0.006
    if sigma_m is not None:
        s = np.asarray(sigma_m, dtype=float)
        s = s[np.isfinite(s)]
        if s.size:
            d_in = max(d_in, 3.0 * float(np.median(s)))
    return d_in


def _coarse_pose(p, src, model: ModelPoints, tgt: _Target, T0, given: str, coarse: str, sched, d_in, seed, say):
    """The best start (module docstring, 2), refined by ICP on the subsample ``src`` (n, 3), m.

    From ``T0`` (4, 4) (named ``given``) and/or from FPFH + RANSAC on all the points ``p``
    (M, 3), as ``coarse`` says. Returns (origin name, ``T_jig_body`` (4, 4), fitness, inlier
    RMS, m) of the candidate with the highest fitness.
    """
    candidates = []
    if coarse in ("auto", "mount"):
        T, _ = _icp(src, tgt, T0, sched)
        candidates.append((given, T) + _evaluate(src, tgt, T, d_in))
    if coarse == "fpfh" or (coarse == "auto" and candidates[0][2] < 0.8):
        say("coarse search by FPFH features and RANSAC (the mounting pose does not fit)")
        try:
            Tf = _fpfh(p, model, seed)
            T, _ = _icp(src, tgt, Tf, sched)
            candidates.append(("fpfh", T) + _evaluate(src, tgt, T, d_in))
        except RuntimeError as e:          # pragma: no cover - Open3D internal failure
            if coarse == "fpfh":
                raise RegistrationError(f"FPFH + RANSAC failed: {e}") from None
    return max(candidates, key=lambda c: c[2])


def _restart(src, tgt: _Target, T, rmse, sched, d_in, rng_verify):
    """One uniqueness restart (module docstring, 4) from ``T`` (4, 4) turned by 2–5° about a
    random axis and shifted by up to ±30 mm (three draws from ``rng_verify``, in that order).

    Returns the converged pose (4, 4), its fitness and inlier RMS (m) on ``src`` (n, 3), and
    the record of `RegistrationResult.verify` (``same_pose``: no point of ``src`` moved further
    than max(0.25 mm, ``rmse``)).
    """
    rv = rng_verify.normal(size=3)
    rv *= np.radians(rng_verify.uniform(2.0, 5.0)) / np.linalg.norm(rv)
    dt = rng_verify.uniform(-0.03, 0.03, 3)
    T_start = make_transform(R_from_rotvec(rv), dt) @ T
    Tk, _ = _icp(src, tgt, T_start, sched)
    fk, rk = _evaluate(src, tgt, Tk, d_in)
    dmm, ddeg = pose_difference(T, Tk)
    shift_mm = float(np.max(np.linalg.norm(apply_points(Tk, src) - apply_points(T, src), axis=1))) * 1e3
    same = shift_mm <= max(_SAME_SHIFT_MM, rmse * 1e3)
    record = {"start_offset_mm": float(np.linalg.norm(dt) * 1e3),
              "start_rotation_deg": float(np.degrees(np.linalg.norm(rv))),
              "converged_offset_mm": dmm, "converged_rotation_deg": ddeg,
              "converged_point_shift_mm": shift_mm, "fitness": fk, "same_pose": bool(same)}
    return Tk, fk, rk, record


def _verify_unique(src, tgt: _Target, T, fit, rmse, origin: str, sched, d_in, n_verify: int, rng_verify):
    """``n_verify`` restarts from ``T`` (4, 4); a better pose found is adopted and checked once more.

    Returns the pose (4, 4), its fitness and inlier RMS (m), its origin name, the restarts'
    records (of the last round) and the notes. Raises `RegistrationError` when a restart settles
    elsewhere with a fitness as good (within 0.02): the scan does not single out one pose.
    """
    notes = []
    verify = []
    for _round in range(2):
        verify = []
        better = None
        for _k in range(n_verify):
            Tk, fk, rk, rec = _restart(src, tgt, T, rmse, sched, d_in, rng_verify)
            verify.append(rec)
            if not rec["same_pose"]:
                if fk > fit + 0.02 and (better is None or fk > better[1]):
                    better = (Tk, fk, rk)
                elif fk >= fit - 0.02:
                    raise RegistrationError(
                        f"ambiguous registration: a restart {rec['start_offset_mm']:.0f} mm / "
                        f"{rec['start_rotation_deg']:.1f}° away settles {rec['converged_offset_mm']:.2f} mm / "
                        f"{rec['converged_rotation_deg']:.3f}° from the solution (scan points up to "
                        f"{rec['converged_point_shift_mm']:.2f} mm apart) with a fitness as good ({fk:.3f} vs "
                        f"{fit:.3f}): the scan does not single out one pose of the jig",
                        {"fitness": fit, "verify": verify})
        if better is None:
            break
        notes.append(f"a restart found a better pose (fitness {better[1]:.3f} > {fit:.3f}); adopted")
        T, fit, rmse = better
        origin = "verify"
    return T, fit, rmse, origin, verify, notes


def _final_fit(p, rng, final_points: int, tgt: _Target, T, d_in):
    """The last ICP stage on at most ``final_points`` of the points ``p`` (M, 3) (drawn from
    ``rng`` if there are more), from ``T`` (4, 4), and the figures of merit on that subsample.

    Returns the subsample (n, 3), the pose (4, 4), fitness, inlier RMS (m), the pose covariance
    (6, 6) and its conditioning, and the notes. Raises `RegistrationError` if ill-conditioned.
    """
    big = p if p.shape[0] <= final_points else p[rng.choice(p.shape[0], final_points, replace=False)]
    T_final, _ = _icp(big, tgt, T, (d_in,), iters=30)
    dmm, ddeg = pose_difference(T, T_final)
    notes = []
    if dmm > 5 * _SAME_MM or ddeg > 5 * _SAME_DEG:
        notes.append(f"the final fit on {big.shape[0]} points moved the pose by {dmm:.3f} mm / {ddeg:.4f}°")
    T = T_final
    fit, rmse = _evaluate(big, tgt, T, d_in)
    cov, cond = _pose_covariance(big, T, tgt, d_in)
    if not cond > 1e-6:
        raise RegistrationError(
            f"the registration is ill-conditioned (eigenvalue ratio {cond:.2e}): the scanned surfaces do not fix "
            f"all six degrees of freedom of the pose (e.g. only one flat plate was scanned)",
            {"conditioning": cond, "fitness": fit})
    return big, T, fit, rmse, cov, cond, notes


def register(p_body, jig, *, T_init=None, coarse: str = "auto", sigma_m=None, n_verify: int = 3,
             seed: int = 0, max_points: int = 8000, final_points: int = 30000,
             min_fitness: float = 0.3, progress=None) -> RegistrationResult:
    """Register a scan to the jig model (module docstring).

    Parameters
    ----------
    p_body : array_like, shape (N, 3)
        Scan points in the body frame, m.
    jig : ulscal.jigs.models.JigModel
    T_init : array_like, shape (4, 4), optional
        Initial ``T_jig_body`` (default: the model's ``mount.T_jig_body``).
    coarse : {"auto", "mount", "fpfh"}
        ``"mount"``: start from ``T_init``/the mount only; ``"fpfh"``: start from FPFH + RANSAC
        only; ``"auto"``: the mount, and FPFH + RANSAC as well when the mount's solution has a
        fitness below 0.8 (the better of the two is kept).
    sigma_m : array_like, shape (N,), optional
        Per-point 1-σ (m): the final inlier distance is max(6 mm, 3 × its median).
    n_verify : int
        Uniqueness restarts (0 to skip the check).
    seed : int
        Seeds the subsamples, the restarts and RANSAC (results are reproducible).
    max_points, final_points : int
        Subsample sizes of the ICP stages and of the final fit.
    min_fitness : float
        Below this fraction of the scan on the model, registration fails.
    progress : callable, optional
        ``progress(message)`` at each stage (coarse search, restarts, final fit).

    Returns
    -------
    RegistrationResult

    Raises
    ------
    RegistrationError
        Too few points, not converged, too little of the scan on the model, ill-conditioned
        (the scan does not constrain all six degrees of freedom), or ambiguous (restarts
        settle on different poses that fit as well).
    """
    p = _checked_points(p_body, coarse)
    rng = np.random.default_rng([seed, 1])        # subsamples: independent of the restarts
    rng_verify = np.random.default_rng([seed, 2])
    model = model_points(jig)
    tgt = _target(model)
    src = p[rng.choice(p.shape[0], min(max_points, p.shape[0]), replace=False)]
    d_in = _inlier_distance(sigma_m)
    sched = tuple(x for x in _SCHEDULE_M if x > d_in) + (d_in,)
    T0 = np.asarray(jig.mount["T_jig_body"] if T_init is None else T_init, dtype=float)
    given = "given" if T_init is not None else "mount"
    say = progress or (lambda msg: None)
    origin, T, fit, rmse = _coarse_pose(p, src, model, tgt, T0, given, coarse, sched, d_in, seed, say)
    if not fit >= min_fitness:
        raise RegistrationError(
            f"only {fit:.1%} of the scan lies within {d_in * 1e3:.1f} mm of the jig model '{jig.name}' after "
            f"registration (need ≥ {min_fitness:.0%}): is this a scan of that jig, in metres, in the body frame?",
            {"fitness": fit, "inlier_rmse_mm": rmse * 1e3, "coarse": origin})
    say(f"{n_verify} restarts to check that the pose is unique")
    T, fit, rmse, origin, verify, notes = _verify_unique(src, tgt, T, fit, rmse, origin, sched, d_in, n_verify,
                                                         rng_verify)
    # final fit on a larger subsample, then the figures of merit on it
    say("final fit")
    big, T, fit, rmse, cov, cond, final_notes = _final_fit(p, rng, final_points, tgt, T, d_in)
    notes += final_notes
    spread = [(v["converged_offset_mm"], v["converged_rotation_deg"]) for v in verify if v["same_pose"]]
    return RegistrationResult(
        T_jig_body=T, fitness=fit, inlier_rmse_m=rmse, inlier_distance_m=d_in, n_points=int(big.shape[0]),
        coarse=origin, pose_cov=cov,
        sigma_position_mm=float(np.sqrt(np.trace(cov[3:, 3:])) * 1e3),
        sigma_rotation_deg=float(np.degrees(np.sqrt(np.trace(cov[:3, :3])))),
        conditioning=cond, verify=verify,
        spread_mm=max((s[0] for s in spread), default=0.0), spread_deg=max((s[1] for s in spread), default=0.0),
        notes=notes)
