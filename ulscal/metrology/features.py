r"""Measurements of the test jig's features from a registered scan, each with its uncertainty.

Every feature of the jig model (``jig.features``) names its method in ``definition.method``;
this module implements them. The registered pose only *selects* points; every value comes from
fits of the scan's own geometry, and every value carries a standard uncertainty (1-σ) that is
propagated from the fit residuals (not from a noise figure typed in), reported expanded with
k = 2 as ``uncertainty_mm`` (or ``_deg``).

Local alignment. A wrongly calibrated scanner distorts the scan (a 0.2° laser-plane error
moves points by 10–50 mm at 0.5–1 m), and a rigid registration of the whole jig cannot follow
it. Before an object is measured, the scan points near it are therefore re-aligned to that
object alone: each boss plate with its bosses by point-to-plane ICP (6 degrees of freedom, a
shrinking 30 → 4 mm correspondence distance), each sphere by a robust sphere fit near its
registered position, the flatness plate by a robust plane. A rigid motion changes no length,
diameter or form, so this only keeps the selections right.

Methods (``definition.method``)
-------------------------------
``boss_centre_distance`` (the Table-1 lengths)
    Distance between two boss-face centres (`ulscal.metrology.bosses`: face located, face and
    plate planes, four edges by a ray model of the step, centre from the edges; a face that is
    not ≈ 10 mm proud or ≈ 30 mm wide is refused). ``u(L)² = âᵀ(C₁ + C₂)â``
    with ``â`` the unit vector between the centres and ``Cᵢ`` their covariances (the bosses are
    measured from disjoint points, so their errors are independent).
``sphere_fit_diameter`` (PS)
    Sphere, free radius, fitted to the points within ``select_band_mm`` of the located sphere,
    minus those near the objects the definition excludes (4 mm from their surface: the
    definitions' 10 mm from the Ø12 stem's axis, 12 mm from the Ø16 tube's axis). The fit is
    least squares *along the points' rays* (`ulscal.metrology.fits.sphere_along_rays`): a
    radial least-squares fit of a cap whose noise runs along the rays is biased by ≈ −0.24 mm
    in diameter at σ = 1 mm. Value ``2R``; ``u`` = 2 σ(R) from the fit's covariance. A fit is
    refused (the feature is not measured) with fewer than 100 points, a radius outside ±20 % of
    the certified one, or a centre more than 10 mm from the located sphere.
``sphere_fit_form`` (PF)
    The same sphere; the ``outlier_rejection_fraction`` of largest |radial residuals| dropped;
    value = range (max − min) of the rest. ``u`` = the sampling σ of that range for noise of the
    residuals' scale (parametric bootstrap). The range of N noisy residuals is ≈ 6σ of the
    noise whatever the artefact: ``expected_noise_only_mm`` says what a perfect sphere gives.
``sphere_centre_distance`` (SD)
    Distance between two fitted centres; ``u`` from their covariances.
``plane_fit_form`` (F)
    Points in the defined region (``region_mm`` about ``point_jig_m`` along ``axes_jig``)
    within 4σ of a robust plane; least-squares plane; largest |residuals| dropped by the
    fraction; value = range; ``u`` and ``expected_noise_only_mm`` as for PF.
``plane_fit``
    Robust plane of a plate's face between its bosses (5 mm clear of the footprints); reports
    the fit, its tilt from the model normal (registered frame); no value, no tolerance.
``plane_normal_angle``
    ``90° − angle(fitted normal, reference_jig)`` in the registered jig frame; ``u`` from the
    plane's normal covariance and the registration's rotation uncertainty.

Pass/fail: a toleranced feature passes when ``|measured − nominal| ≤ tolerance`` (``measured ≤
nominal + tolerance`` for the form errors PF and F), the *simple acceptance* rule of
ISO 14253-5; ``decision_iso14253_1`` adds the stricter ISO 14253-1 verdict using the expanded
uncertainty (``conforms`` / ``does not conform`` / ``undecided``). A feature that cannot be
measured fails (``measured_mm`` null, ``message`` says why).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from ulscal.cores import worker_count
from ulscal.geometry.transforms import apply_points
from ulscal.metrology.bosses import (BossMeasurement, measure_boss, profile_fan_planes, profile_ray_directions)
from ulscal.metrology.fits import (range_statistic, robust_plane, sphere_along_rays, sphere_with_covariance,
                                   trim_largest)

__all__ = ["FeatureResult", "MeasurementContext", "measure_features", "EXCLUDE_MARGIN_M"]

#: Points closer than this to the surface of an excluded object are left out of a sphere fit.
EXCLUDE_MARGIN_M = 0.004
#: Largest step between the points of adjacent rows within one stripe segment (m).
STRIPE_JUMP_M = 0.005
#: Fewest points for a sphere measurement (VDI/VDE 2634-2 asks for a well-covered cap).
_MIN_SPHERE_POINTS = 100
_K = 2.0


@dataclass
class FeatureResult:
    """One measured feature.

    Attributes
    ----------
    name, kind, description : str
    unit : str or None
        ``"mm"`` or ``"deg"`` (None for a plane, which has no value).
    nominal, measured, tolerance : float or None
        In ``unit``; ``measured`` is None if the feature could not be measured.
    u_std : float or None
        Standard uncertainty (1-σ) of ``measured``, in ``unit``.
    form : bool
        True for PF and F (one-sided acceptance).
    n_points : int
        Scan points the value comes from.
    fit_rms_mm : float or None
        RMS residual of the fit(s) behind the value, mm.
    method : str
    range_class : str or None
    details : dict
        Method-specific figures (centres, edges, fitted radius, tilt …), units in the keys.
    message : str
        Why a feature could not be measured, or a caution.
    """

    name: str
    kind: str
    unit: str | None
    nominal: float | None
    measured: float | None
    tolerance: float | None
    u_std: float | None
    form: bool = False
    n_points: int = 0
    fit_rms_mm: float | None = None
    method: str = ""
    range_class: str | None = None
    description: str = ""
    details: dict = field(default_factory=dict)
    message: str = ""
    fit_object: object = field(default=None, repr=False, compare=False)

    @property
    def deviation(self) -> float | None:
        """``measured − nominal`` in ``unit`` (None if either is missing)."""
        if self.measured is None or self.nominal is None:
            return None
        return self.measured - self.nominal

    @property
    def toleranced(self) -> bool:
        return self.tolerance is not None and self.nominal is not None

    @property
    def passed(self) -> bool | None:
        """Simple acceptance; None for features without a tolerance."""
        if not self.toleranced:
            return None
        if self.measured is None or not math.isfinite(self.measured):
            return False
        dev = self.deviation
        return bool(dev <= self.tolerance) if self.form else bool(abs(dev) <= self.tolerance)

    @property
    def decision(self) -> str | None:
        """ISO 14253-1 with the expanded uncertainty U = 2·u: conforms if the deviation ± U lies
        inside the tolerance, does not conform if it lies outside, else undecided."""
        if not self.toleranced:
            return None
        if self.measured is None or self.u_std is None:
            return "not measured"
        dev, U, tol = self.deviation, _K * self.u_std, self.tolerance
        if self.form:
            return "conforms" if dev + U <= tol else ("does not conform" if dev - U > tol else "undecided")
        return "conforms" if abs(dev) + U <= tol else ("does not conform" if abs(dev) - U > tol else "undecided")

    def to_dict(self) -> dict:
        """JSON-able dict; value keys carry the unit (``nominal_mm`` …, ``_deg`` for angles)."""
        u = self.unit or "mm"
        d = {"name": self.name, "kind": self.kind, "description": self.description, "method": self.method,
             "range_class": self.range_class,
             f"nominal_{u}": self.nominal, f"measured_{u}": self.measured, f"deviation_{u}": self.deviation,
             f"tolerance_{u}": self.tolerance,
             f"uncertainty_{u}": None if self.u_std is None else _K * self.u_std, "uncertainty_k": _K,
             f"u_std_{u}": self.u_std,
             "pass": self.passed, "decision_iso14253_1": self.decision,
             "n_points": int(self.n_points), "fit_rms_mm": self.fit_rms_mm,
             "details": self.details, "message": self.message}
        return d


@dataclass
class MeasurementContext:
    """Everything the measurements share for one scan (jig frame).

    Attributes
    ----------
    p_jig : ndarray, shape (N, 3)
        Registered scan points, m.
    sigma_m : ndarray, shape (N,), or None
    frame : ndarray of int, shape (N,), or None
        Profile index of every point.
    origin_jig : ndarray, shape (3,)
        Scanner position (body origin), m.
    jig : JigModel
    rot_sigma_rad : float
        1-σ rotation uncertainty of the registration (for angles measured in the jig frame).
    axis_jig : ndarray, shape (3,)
        The scanner's motor axis (body z) in the jig frame.
    row_px : ndarray, shape (N,), or None
        Image row of every point; with ``frame`` it marks the stripe-segment ends
        (``stripe_end``, `stripe_end_points`), which the sphere fits leave out.
    """

    p_jig: np.ndarray
    sigma_m: np.ndarray | None
    frame: np.ndarray | None
    origin_jig: np.ndarray
    jig: object
    rot_sigma_rad: float = 0.0
    axis_jig: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    row_px: np.ndarray | None = None
    d_jig: np.ndarray | None = None
    fan_planes: object = None
    stripe_end: np.ndarray | None = None
    _local: dict = field(default_factory=dict)
    _bosses: dict = field(default_factory=dict)
    _groups: dict = field(default_factory=dict)
    _spheres: dict = field(default_factory=dict)

    def __post_init__(self):
        self.axis_jig = np.asarray(self.axis_jig, dtype=float) / np.linalg.norm(self.axis_jig)
        if self.frame is not None:
            self.fan_planes = profile_fan_planes(self.p_jig, self.frame, origin=self.origin_jig, axis=self.axis_jig)
        self.d_jig = profile_ray_directions(self.p_jig, self.frame, self.origin_jig, self.fan_planes)
        if self.frame is not None and self.row_px is not None:
            self.stripe_end = stripe_end_points(self.frame, self.row_px, self.p_jig)

    def local_directions(self, idx) -> np.ndarray:
        """Ray directions of the points ``idx`` with the profiles' fan planes fitted to those
        points only (a real scanner's refracted fan is curved: a whole profile is no plane)."""
        idx = np.asarray(idx)
        if self.frame is None:
            return self.d_jig[idx]
        pl = profile_fan_planes(self.p_jig[idx], self.frame[idx], origin=self.origin_jig, axis=self.axis_jig,
                                min_spread_m=2e-3)
        return profile_ray_directions(self.p_jig[idx], self.frame[idx], self.origin_jig, pl)


# ------------------------------------------------------------------------------------------
# local alignment
# ------------------------------------------------------------------------------------------

def _plate_of_boss(jig, boss_name: str) -> str:
    """The plate a boss sits on: the name before ``_boss`` (the jig files' naming rule), or the
    plate/box whose surface is nearest the boss's back face centre."""
    if "_boss" in boss_name:
        cand = boss_name.split("_boss")[0]
        try:
            jig.object(cand)
            return cand
        except KeyError:
            pass
    b = jig.object(boss_name)
    back = apply_points(b.T_frame_obj, [0.0, 0.0, b.params["size_m"][2] / 2])
    best = min((o for o in jig.objects if o.shape == "plate" and o.name != boss_name),
               key=lambda o: float(o.surface_deviation(back)))
    return best.name


def _local_alignment(ctx: MeasurementContext, group: tuple) -> tuple[np.ndarray, np.ndarray, dict]:
    """Re-align the scan near a group of objects to that group alone (module docstring).

    Returns (indices of the scan points near the group, those points in the group-aligned jig
    frame, info)."""
    if group in ctx._local:
        return ctx._local[group]
    from ulscal.metrology.registration import _icp, _Target, ModelPoints, model_points

    jig = ctx.jig
    mp = model_points(jig)
    idx_obj = [jig.object_index(n) for n in group]
    sel = np.isin(mp.object_index, idx_obj)
    sub = ModelPoints(mp.p_jig[sel], mp.n_jig[sel], mp.object_index[sel])
    tgt = _Target(sub)
    dist, _ = tgt.tree.query(ctx.p_jig, distance_upper_bound=0.05)
    near = np.flatnonzero(np.isfinite(dist))
    info = {"objects": list(group), "n_points": int(near.size)}
    if near.size < 100:
        out = (near, ctx.p_jig[near], {**info, "aligned": False})
        ctx._local[group] = out
        return out
    P = ctx.p_jig[near]
    rng = np.random.default_rng(0)
    fit_pts = P if P.shape[0] <= 20000 else P[rng.choice(P.shape[0], 20000, replace=False)]
    T, _ = _icp(fit_pts, tgt, np.eye(4), (0.03, 0.015, 0.008, 0.004))
    from ulscal.metrology.registration import pose_difference

    dmm, ddeg = pose_difference(np.eye(4), T)
    Q = apply_points(T, P)
    info.update({"aligned": True, "T_correction": T.tolist(), "shift_mm": float(np.linalg.norm(T[:3, 3]) * 1e3),
                 "rotation_deg": ddeg})
    out = (near, Q, info)
    ctx._local[group] = out
    return out


# ------------------------------------------------------------------------------------------
# bosses and lengths
# ------------------------------------------------------------------------------------------

def _boss_group_inputs(ctx: MeasurementContext, group: tuple) -> dict:
    """What `measure_boss` needs for every boss of one plate group (cached): the group-aligned
    points with their σ, profiles, k-d tree and the whole scan's fan planes in that frame."""
    if group in ctx._groups:
        return ctx._groups[group]
    near, Q, info = _local_alignment(ctx, group)
    T = np.asarray(info.get("T_correction", np.eye(4)))
    planes = None
    if ctx.fan_planes is not None:
        from ulscal.metrology.bosses import FanPlanes

        fp = ctx.fan_planes
        planes = FanPlanes(fp.ids, fp.normals @ T[:3, :3].T, apply_points(T, fp.centroids), fp.determined)
    from scipy.spatial import cKDTree

    out = {"p_jig": Q, "sigma_m": None if ctx.sigma_m is None else ctx.sigma_m[near],
           "frame": None if ctx.frame is None else ctx.frame[near],
           "origin_jig": apply_points(T, ctx.origin_jig), "axis_jig": T[:3, :3] @ ctx.axis_jig,
           "global_planes": planes, "tree": cKDTree(Q),
           "local_alignment": {k: v for k, v in info.items() if k != "T_correction"}}
    ctx._groups[group] = out
    return out


def _boss_group(jig, name: str) -> tuple:
    plate = _plate_of_boss(jig, name)
    return tuple([plate] + sorted(o.name for o in jig.objects if o.name.startswith(plate + "_boss")))


def _measure_boss_in_group(ctx: MeasurementContext, name: str) -> BossMeasurement:
    g = dict(_boss_group_inputs(ctx, _boss_group(ctx.jig, name)))
    local = g.pop("local_alignment")
    b = measure_boss(g.pop("p_jig"), g.pop("sigma_m"), ctx.jig.object(name), **g)
    b.local_alignment = local
    return b


def _boss(ctx: MeasurementContext, name: str) -> BossMeasurement:
    if name not in ctx._bosses:
        ctx._bosses[name] = _measure_boss_in_group(ctx, name)
    return ctx._bosses[name]


def _prefetch_bosses(ctx: MeasurementContext, feats) -> None:
    """Measure every boss the length features name, plate group by plate group, on threads
    (`ulscal.cores.worker_count`, at most 4): the bosses are independent and their arithmetic is
    large numpy operations, which run outside the GIL. Each result is the one `_boss` computes
    alone; a group's shared inputs (k-d tree, copies) are dropped when its bosses are done."""
    from concurrent.futures import ThreadPoolExecutor

    objects = {o.name for o in ctx.jig.objects}
    names = list(dict.fromkeys(n for f in feats if f.definition.get("method") == "boss_centre_distance"
                               for n in (f.definition["from"], f.definition["to"])
                               if n not in ctx._bosses and n in objects))
    by_group: dict = {}
    for n in names:
        by_group.setdefault(_boss_group(ctx.jig, n), []).append(n)
    for group, members in by_group.items():
        _boss_group_inputs(ctx, group)                 # shared, cached: computed once, before the threads
        with ThreadPoolExecutor(worker_count(min(len(members), 4))) as ex:
            for n, b in zip(members, ex.map(lambda n: _measure_boss_in_group(ctx, n), members)):
                ctx._bosses[n] = b
        ctx._groups.pop(group, None)


def _length(ctx, f) -> FeatureResult:
    dfn = f.definition
    res = FeatureResult(f.name, f.kind, "mm", f.nominal_mm, None, f.tolerance_mm, None, method=dfn.get("method", ""),
                        range_class=f.range_class, description=f.description)
    b1, b2 = _boss(ctx, dfn["from"]), _boss(ctx, dfn["to"])
    for b in (b1, b2):
        if not b.ok:
            res.message = f"{b.name}: {b.message}"
            res.details = {"bosses": {x.name: _boss_dict(x) for x in (b1, b2)}}
            return res
    v = b2.centre_jig_m - b1.centre_jig_m
    L = float(np.linalg.norm(v))
    a = v / L
    var = float(a @ (b1.centre_cov_m2 + b2.centre_cov_m2) @ a)
    res.measured = L * 1e3
    res.u_std = math.sqrt(var) * 1e3
    res.n_points = b1.n_face_points + b2.n_face_points
    res.fit_rms_mm = float(np.sqrt(0.5 * (b1.face_rms_m ** 2 + b2.face_rms_m ** 2)) * 1e3)
    axis = np.asarray(dfn.get("axis_jig", a), dtype=float)
    res.details = {"bosses": {b.name: _boss_dict(b) for b in (b1, b2)},
                   "direction": dfn.get("direction"),
                   "angle_to_axis_deg": float(np.degrees(np.arccos(min(1.0, abs(a @ axis) / np.linalg.norm(axis)))))}
    return res


def _boss_dict(b: BossMeasurement) -> dict:
    d = {"ok": b.ok, "message": b.message}
    if b.ok:
        sig = np.sqrt(np.clip(np.diag(b.centre_cov_m2), 0, None))
        d.update({"centre_jig_m": b.centre_jig_m.tolist(), "centre_sigma_jig_mm": (sig * 1e3).tolist(),
                  "centre_minus_nominal_mm": ((b.centre_jig_m - b.centre_nominal_jig_m) * 1e3).tolist(),
                  "face_rms_mm": b.face_rms_m * 1e3, "plate_rms_mm": b.plate_rms_m * 1e3,
                  "n_face_points": b.n_face_points, "n_plate_points": b.n_plate_points,
                  "height_mm": b.height_m * 1e3, "width_mm": b.width_mm, "noise_scale": b.noise_scale})
    d["edges"] = {k: {"offset_mm": e.offset_mm, "sigma_mm": e.sigma_mm, "n_points": e.n_points,
                      "n_wall_points": e.n_wall_points, "ok": e.ok, "message": e.message}
                  for k, e in b.edges.items()}
    if b.local_alignment:
        d["local_alignment"] = b.local_alignment
    return d


# ------------------------------------------------------------------------------------------
# spheres
# ------------------------------------------------------------------------------------------

def _excluded_objects(jig, dfn) -> list:
    """The jig objects named in the definition's ``exclude`` text, other than those measured."""
    text = dfn.get("exclude", "")
    if not isinstance(text, str):
        return []
    measured = set(dfn.get("objects", [])) | {dfn.get("from"), dfn.get("to")}
    names = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", text)) - measured
    return [o for o in jig.objects if o.name in names]


def _sphere(ctx: MeasurementContext, name: str, dfn: dict):
    """Locate and fit one sphere; returns (SphereMeasurement or FitFailure, details)."""
    key = (name, float(dfn.get("select_band_mm", 10.0)))
    if key in ctx._spheres:
        return ctx._spheres[key]
    jig = ctx.jig
    obj = jig.object(name)
    c_nom = obj.T_frame_obj[:3, 3]
    R_nom = obj.params["radius_m"]
    band = float(dfn.get("select_band_mm", 10.0)) * 1e-3
    excl = _excluded_objects(jig, dfn)
    # 1. locate: robust fit to the points near the registered sphere
    r0 = np.linalg.norm(ctx.p_jig - c_nom, axis=1)
    near_all = r0 < R_nom + 0.03
    near = np.flatnonzero(near_all if ctx.stripe_end is None else near_all & ~ctx.stripe_end)
    details = {"object": name, "nominal_centre_jig_m": c_nom.tolist(), "nominal_radius_mm": R_nom * 1e3,
               "n_stripe_end_points_left_out": 0 if ctx.stripe_end is None else int(np.sum(near_all & ctx.stripe_end))}
    if near.size < 30:
        out = (None, {**details, "message": f"only {near.size} scan points within 30 mm of the sphere"})
        ctx._spheres[key] = out
        return out
    P = ctx.p_jig[near]
    far_from_excl = np.ones(P.shape[0], dtype=bool)
    for o in excl:
        far_from_excl &= o.surface_deviation(P) > EXCLUDE_MARGIN_M
    from ulscal.geometry.fit import fit_sphere_ransac

    loc = fit_sphere_ransac(P[far_from_excl], 3e-3 + 3 * _median_sigma(ctx, near[far_from_excl]), rng=0,
                            max_trials=2000)
    if not loc or not (0.6 * R_nom < loc.radius_m < 1.4 * R_nom):
        out = (None, {**details, "message": f"no sphere found near {name}: {loc if not loc else 'radius ' + format(loc.radius_m * 1e3, '.1f') + ' mm'}"})
        ctx._spheres[key] = out
        return out
    shift = np.asarray(loc.center) - c_nom
    # 2. select: within the band of the located sphere, away from the excluded objects (moved alike)
    d_surf = np.abs(np.linalg.norm(P - loc.center, axis=1) - loc.radius_m)
    keep = d_surf <= band
    for o in excl:
        keep &= o.surface_deviation(P - shift) > EXCLUDE_MARGIN_M
    start = sphere_with_covariance(P[keep], k_sigma=math.inf)
    if not start:
        out = (start, {**details, "message": f"sphere fit failed: {start}"})
        ctx._spheres[key] = out
        return out
    sel = near[keep]
    S = None if ctx.sigma_m is None else ctx.sigma_m[sel]
    D = ctx.local_directions(near)[keep]
    fit = sphere_along_rays(P[keep], D, S, start=start)
    if fit and not (0.8 * R_nom < fit.radius_m < 1.2 * R_nom and fit.n_points >= _MIN_SPHERE_POINTS
                    and np.linalg.norm(fit.center - np.asarray(loc.center)) < 0.01):
        msg = (f"sphere fit of {name} rejected: radius {fit.radius_m * 1e3:.2f} mm (nominal {R_nom * 1e3:.2f}), "
               f"{fit.n_points} points (need ≥ {_MIN_SPHERE_POINTS}), centre "
               f"{np.linalg.norm(fit.center - np.asarray(loc.center)) * 1e3:.1f} mm from the located one")
        out = (None, {**details, "message": msg})
        ctx._spheres[key] = out
        return out
    if fit:     # per-point scale of the radial residuals: σ along the ray × cos(incidence)
        nrm = (P[keep] - fit.center) / np.linalg.norm(P[keep] - fit.center, axis=1, keepdims=True)
        cos_i = np.abs(np.einsum("ij,ij->i", nrm, D))
        details["_radial_scale"] = (np.ones(len(sel)) if S is None else S) * cos_i
    details.update({"located_shift_mm": (shift * 1e3).tolist(), "n_selected": int(keep.sum()),
                    "excluded_objects": [o.name for o in excl]})
    out = (fit, details)
    ctx._spheres[key] = out
    return out


def stripe_end_points(frame, row_px, p, *, jump_m: float = STRIPE_JUMP_M) -> np.ndarray:
    """Points at an end of their stripe segment: the first or last row of a run of adjacent
    rows of one profile whose points lie within ``jump_m`` of each other.

    Such a row holds part of its neighbours' light, blurred past the stripe's end (where the
    laser leaves a sphere's limb, or a surface ends), and reads several mm off the surface;
    no along-stripe blur correction (`ulscal.laser.blur`) can place it, so the sphere fits
    leave these rows out (on the uls100 demo's probing sphere ≈ 4 % of its points, and PS
    moves from +0.56 to +0.03 mm over 10 seeds: ``benchmarks/sphere_rendered.py``).

    Parameters
    ----------
    frame : ndarray of int, shape (N,)
        Profile index of every point.
    row_px : ndarray, shape (N,)
        Image row of every point (integral values).
    p : ndarray, shape (N, 3)
        The points (any frame, m).

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    frame = np.asarray(frame).astype(np.int64)
    row = np.rint(np.asarray(row_px, dtype=float)).astype(np.int64)
    p = np.asarray(p, dtype=float)
    n = frame.size
    end = np.ones(n, dtype=bool)
    if n < 2:
        return end
    order = np.lexsort((row, frame))
    f, r, q = frame[order], row[order], p[order]
    link = (f[1:] == f[:-1]) & (r[1:] == r[:-1] + 1) & (np.linalg.norm(q[1:] - q[:-1], axis=1) <= jump_m)
    has_prev = np.r_[False, link]
    has_next = np.r_[link, False]
    end[order] = ~(has_prev & has_next)
    return end


def _median_sigma(ctx, idx) -> float:
    if ctx.sigma_m is None or len(idx) == 0:
        return 1e-3
    return float(np.median(ctx.sigma_m[idx]))


def _sphere_details(fit, details):
    d = {k: v for k, v in details.items() if not k.startswith("_")}
    if fit:
        d.update({"centre_jig_m": fit.center.tolist(), "centre_sigma_mm": (np.sqrt(np.diag(fit.center_cov)) * 1e3).tolist(),
                  "radius_mm": fit.radius_m * 1e3, "radius_sigma_mm": fit.radius_sigma_m * 1e3,
                  "rms_mm": fit.rms_m * 1e3, "n_points": fit.n_points,
                  "centre_minus_nominal_mm": ((fit.center - np.asarray(details["nominal_centre_jig_m"])) * 1e3).tolist()})
    return d


def _sphere_diameter(ctx, f) -> FeatureResult:
    dfn = f.definition
    res = FeatureResult(f.name, f.kind, "mm", f.nominal_mm, None, f.tolerance_mm, None, method=dfn["method"],
                        range_class=f.range_class, description=f.description)
    fit, det = _sphere(ctx, dfn["objects"][0], dfn)
    res.details = _sphere_details(fit, det)
    if not fit:
        res.message = det.get("message") or f"sphere fit failed: {fit}"
        return res
    res.measured = 2e3 * fit.radius_m
    res.u_std = 2e3 * fit.radius_sigma_m
    res.n_points = fit.n_points
    res.fit_rms_mm = fit.rms_m * 1e3
    return res


def _sphere_form(ctx, f) -> FeatureResult:
    dfn = f.definition
    res = FeatureResult(f.name, f.kind, "mm", f.nominal_mm, None, f.tolerance_mm, None, form=True,
                        method=dfn["method"], range_class=f.range_class, description=f.description)
    fit, det = _sphere(ctx, dfn["objects"][0], dfn)
    res.details = _sphere_details(fit, det)
    if not fit:
        res.message = det.get("message") or f"sphere fit failed: {fit}"
        return res
    frac = float(dfn.get("outlier_rejection_fraction", 0.0))
    val, sig, noise_only = range_statistic(fit.residuals_m, fraction=frac, scales=det.get("_radial_scale"))
    res.measured, res.u_std = val * 1e3, sig * 1e3
    res.n_points = int(trim_largest(fit.residuals_m, frac).sum())
    res.fit_rms_mm = fit.rms_m * 1e3
    res.details.update({"outlier_rejection_fraction": frac, "expected_noise_only_mm": noise_only * 1e3,
                        "residual_scale_mm": 1.4826e3 * float(np.median(np.abs(fit.residuals_m)))})
    return res


def _sphere_spacing(ctx, f) -> FeatureResult:
    dfn = f.definition
    res = FeatureResult(f.name, f.kind, "mm", f.nominal_mm, None, f.tolerance_mm, None, method=dfn["method"],
                        range_class=f.range_class, description=f.description)
    names = [dfn.get("from", dfn["objects"][0]), dfn.get("to", dfn["objects"][-1])]
    fits = [_sphere(ctx, n, dfn) for n in names]
    res.details = {"spheres": {n: _sphere_details(ft, dt) for n, (ft, dt) in zip(names, fits)}}
    for n, (ft, dt) in zip(names, fits):
        if not ft:
            res.message = f"{n}: {dt.get('message') or ft}"
            return res
    (fa, _), (fb, _) = fits
    v = fb.center - fa.center
    L = float(np.linalg.norm(v))
    a = v / L
    res.measured = L * 1e3
    res.u_std = math.sqrt(float(a @ (fa.center_cov + fb.center_cov) @ a)) * 1e3
    res.n_points = fa.n_points + fb.n_points
    res.fit_rms_mm = float(np.sqrt(0.5 * (fa.rms_m ** 2 + fb.rms_m ** 2)) * 1e3)
    return res


# ------------------------------------------------------------------------------------------
# planes
# ------------------------------------------------------------------------------------------

def _flatness(ctx, f) -> FeatureResult:
    dfn = f.definition
    res = FeatureResult(f.name, f.kind, "mm", f.nominal_mm, None, f.tolerance_mm, None, form=True,
                        method=dfn["method"], range_class=f.range_class, description=f.description)
    c = np.asarray(dfn["point_jig_m"], dtype=float)
    n = np.asarray(dfn["normal_jig"], dtype=float)
    ax = np.asarray(dfn["axes_jig"], dtype=float)
    half = 0.5e-3 * np.asarray(dfn["region_mm"], dtype=float)
    q = ctx.p_jig - c
    inreg = (np.abs(q @ ax[0]) <= half[0]) & (np.abs(q @ ax[1]) <= half[1]) & (np.abs(q @ n) < 0.05)
    idx = np.flatnonzero(inreg)
    if idx.size < 100:
        res.message = f"only {idx.size} scan points in the flatness region"
        return res
    P = ctx.p_jig[idx]
    rp = robust_plane(P, k_sigma=4.0, toward=ctx.origin_jig)
    if not rp:
        res.message = f"plane fit failed: {rp}"
        return res
    sel = idx[rp.mask]
    P = P[rp.mask]
    fit = robust_plane(P, k_sigma=math.inf, max_iter=1)
    r = fit.residuals(P)
    frac = float(dfn.get("outlier_rejection_fraction", 0.0))
    cos_i = np.abs(ctx.d_jig[sel] @ fit.normal)
    scales = cos_i * (1.0 if ctx.sigma_m is None else ctx.sigma_m[sel])
    val, sig, noise_only = range_statistic(r, fraction=frac, scales=scales)
    res.measured, res.u_std = val * 1e3, sig * 1e3
    res.n_points = int(trim_largest(r, frac).sum())
    res.fit_rms_mm = fit.fit.rms_m * 1e3
    tilt = float(np.degrees(np.arccos(min(1.0, abs(fit.normal @ n) / np.linalg.norm(n)))))
    res.details = {"expected_noise_only_mm": noise_only * 1e3, "outlier_rejection_fraction": frac,
                   "n_region_points": int(idx.size), "tilt_from_model_deg": tilt,
                   "residual_scale_mm": rp.sigma_m * 1e3}
    return res


def _face_points(ctx, plate_name):
    """Scan points on a plate's front face between its bosses (5 mm clear of the footprints),
    selected in the plate's locally aligned frame; returns their indices into ``ctx.p_jig``."""
    jig = ctx.jig
    plate = jig.object(plate_name)
    bosses = [o for o in jig.objects if o.name.startswith(plate_name + "_boss")]
    group = tuple([plate_name] + sorted(b.name for b in bosses))
    near, Q, _ = _local_alignment(ctx, group)
    T = plate.T_frame_obj
    hx, hy, hz = (np.asarray(plate.params["size_m"]) / 2).tolist()
    q = (Q - T[:3, 3]) @ T[:3, :3]
    w = -q[:, 2] - hz                                  # height above the front face (−z face)
    ok = (np.abs(q[:, 0]) < hx - 0.01) & (np.abs(q[:, 1]) < hy - 0.01) & (np.abs(w) < 0.006)
    for b in bosses:
        qb = (Q - b.T_frame_obj[:3, 3]) @ b.T_frame_obj[:3, :3]
        hb = np.asarray(b.params["size_m"]) / 2
        ok &= ~((np.abs(qb[:, 0]) < hb[0] + 0.005) & (np.abs(qb[:, 1]) < hb[1] + 0.005))
    return near[ok], -T[:3, 2]


def _plane(ctx, f) -> FeatureResult:
    dfn = f.definition
    res = FeatureResult(f.name, f.kind, None, None, None, None, None, method=dfn["method"],
                        range_class=f.range_class, description=f.description)
    idx, n_model = _face_points(ctx, dfn["objects"][0])
    if idx.size < 50:
        res.message = f"only {idx.size} scan points on the face"
        return res
    rp = robust_plane(ctx.p_jig[idx], toward=ctx.origin_jig)
    if not rp:
        res.message = f"plane fit failed: {rp}"
        return res
    fit = rp.fit
    tilt = float(np.degrees(np.arccos(min(1.0, abs(fit.normal @ n_model)))))
    res.n_points = int(rp.mask.sum())
    res.fit_rms_mm = fit.rms_m * 1e3
    res.details = {"normal_jig": fit.normal.tolist(), "point_jig_m": fit.centroid.tolist(),
                   "normal_sigma_deg": float(np.degrees(fit.normal_sigma_rad)),
                   "tilt_from_model_deg": tilt, "offset_from_model_mm": float(
                       (fit.centroid - np.asarray(dfn.get("point_jig_m", fit.centroid))) @ n_model * 1e3)}
    res.fit_object = rp
    return res


def _angle(ctx, f, planes: dict) -> FeatureResult:
    dfn = f.definition
    res = FeatureResult(f.name, f.kind, "deg", f.nominal, None, f.tolerance, None, method=dfn["method"],
                        range_class=f.range_class, description=f.description)
    pl = planes.get(dfn.get("plane"))
    if pl is None or pl.fit_object is None:
        res.message = f"plane {dfn.get('plane')!r} was not measured" + (f": {pl.message}" if pl is not None else "")
        return res
    rp = pl.fit_object
    ref = np.asarray(dfn["reference_jig"], dtype=float)
    ref = ref / np.linalg.norm(ref)
    n = rp.fit.normal
    ang = math.degrees(math.acos(max(-1.0, min(1.0, float(n @ ref)))))
    res.measured = 90.0 - ang if ang <= 90.0 else ang - 90.0
    s_plane = float(np.degrees(np.sqrt(max(ref @ rp.fit.normal_cov @ ref, 0.0)
                                         / max(1.0 - float(n @ ref) ** 2, 1e-12))))
    res.u_std = float(np.hypot(s_plane, np.degrees(ctx.rot_sigma_rad)))
    res.n_points = pl.n_points
    res.fit_rms_mm = pl.fit_rms_mm
    res.details = {"plane": dfn.get("plane"), "normal_jig": n.tolist(), "u_plane_deg": s_plane,
                   "u_registration_deg": float(np.degrees(ctx.rot_sigma_rad))}
    return res


# ------------------------------------------------------------------------------------------
# all features
# ------------------------------------------------------------------------------------------

_METHODS = {"boss_centre_distance": _length, "sphere_fit_diameter": _sphere_diameter,
            "sphere_fit_form": _sphere_form, "sphere_centre_distance": _sphere_spacing,
            "plane_fit_form": _flatness, "plane_fit": _plane}


def measure_features(ctx: MeasurementContext, names=None, progress=None) -> list[FeatureResult]:
    """Measure the jig's features (all, or those named), in the model file's order.

    Features whose ``definition.method`` is not known here are returned unmeasured with a
    message (and fail if toleranced): a model never silently loses a measurand.
    ``progress(k, n, name)``, if given, is called before the k-th of n features.
    """
    out, planes = [], {}
    feats = [f for f in ctx.jig.features if names is None or f.name in names]
    _prefetch_bosses(ctx, feats)
    for k, f in enumerate(feats, 1):
        if progress is not None:
            progress(k, len(feats), f.name)
        m = f.definition.get("method")
        if m == "plane_normal_angle":
            continue
        fn = _METHODS.get(m)
        if fn is None:
            unit = f.unit if f.unit in ("mm", "deg") else None
            r = FeatureResult(f.name, f.kind, unit, f.nominal, None, f.tolerance, None, method=str(m),
                              range_class=f.range_class, description=f.description,
                              message=f"measurement method {m!r} is not implemented")
        else:
            r = fn(ctx, f)
        if f.kind == "plane":
            planes[f.name] = r
        out.append(r)
    for f in feats:
        if f.definition.get("method") == "plane_normal_angle":
            ref = f.definition.get("plane")
            if ref not in planes:
                planes.update({r.name: r for r in measure_features(ctx, [ref])})
            out.append(_angle(ctx, f, planes))
    order = {f.name: k for k, f in enumerate(ctx.jig.features)}
    return sorted(out, key=lambda r: order.get(r.name, 1 << 30))
