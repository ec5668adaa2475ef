r"""Boss centres from a line scan: face plane, four edges by a ray model, centre with uncertainty.

The Table-1 lengths of the test jig are distances between the centres of the raised 30 × 30 ×
10 mm bosses' front faces. A line scanner samples a boss along each profile (one laser line,
sample spacing ≈ 0.1° of fan angle) and across profiles (one head step apart), so an edge is
only ever *bracketed* by samples: the last sample on the face and the first one past it. Taking
the last face sample as the edge is biased by half a spacing; taking the midpoint of the two
samples is not biased but is uncertain by ±½ spacing (σ = spacing/√12, ≈ 0.5 mm for a 0.2° step
at 0.5 m); and where the laser lights the boss's side wall, the wall points fix the edge far
better than any spacing. This module uses all three sources of information in one model.

Method (jig frame, per boss)
----------------------------
0. **Locate.** The face is looked for within ±45 mm of its registered place (a wrongly
   calibrated scanner stretches a plate by a few per cent, moving its outer bosses several mm):
   the median position of the points standing more than half the boss height above a robust
   plane of the plate around it.
1. **Planes.** The boss's front face is fitted (least squares, 3-σ rejection) to the scan points
   inside its footprint shrunk by 2.5 mm and more than 5 mm in front of the plate face (the
   definition in ``jig_models/test_jig.json``); the plate face around it to the points in a
   ring 3–10 mm outside the footprint. The edge model uses the registered model's face normal
   (better fixed by the whole jig than by one 30 mm face) and the fitted heights of face and
   plate along it; the free fit is reported (RMS, normal).
2. **Rays.** Each point is a sample of a laser ray; the triangulation noise moves it *along*
   that ray, inside the laser's fan. The ray direction is the direction from the scanner
   to the point inside the profile's fan plane, fitted to the profile's own points within
   25 mm of the footprint (`profile_fan_planes`; a real scanner's fan, refracted by its
   window, is curved: one plane for a whole profile is off by ~1 mm), with the scanner origin
   projected into it. A profile whose points there do not fix a plane (all on the plate)
   takes the plane of the nearest one that does, turned by their azimuth difference about the
   motor axis. Without profile ids the rays run from the scanner origin.
3. **Edges.** Each edge is modelled in cross-section as a step: face (for ``u ≤ u_e``), side
   wall (the plane through the edge perpendicular to the face, between the plate and face
   planes), plate (for ``u ≥ u_e``), with ``u`` the outward in-face coordinate and ``u_e`` the
   unknown edge position. For a candidate ``u_e`` every ray's first hit on this step surface is
   computed exactly, and the along-ray residual ``ε_i`` of the measured point from that hit is
   scored as ``min((ε_i/σ_i)², 3²)`` (a truncated quadratic: a flipped or mixed sample — the
   line straddling the step gives a point in between — costs at most 9). Profiles that run
   along the edge and left no face sample where the face would have been add such a cost
   beyond their trace (`_next_sample_bounds`; the nearest one is dropped, tolerating one
   profile lost at the edge). The posterior density of ``u_e``, ``∝ exp(−J(u_e)/2)`` over a
   ±6 mm window (coarse pass, then 0.002 mm), gives the estimate (its mean) and the standard
   uncertainty (its standard deviation). Samples that bracket the edge make ``J`` step; wall
   samples make it a parabola: the posterior is flat between bracketing samples (σ =
   bracket/√12, the honest quantisation uncertainty) and Gaussian where the wall is lit.
   A lit wall's edge gets a Type-B allowance of 0.3 σ_ray·|cos| (stripe centres on a steep
   surface are biased by a fraction of the noise: 0.1–0.3 σ on the virtual scanner's walls).
   Only the middle of every edge is used (3 mm clear of the corners), so the model is 2-D.
   ``σ_i`` is the point's ``sigma_m`` scaled by the normalised residuals of the two plane
   fits (never below 0.1 of it), or, without ``sigma_m``, the plane fits' scatter divided by
   the ray's cosine. The heights of face and plate are uncertain themselves (σ/√N) and move
   every ray crossing: the edges and the centre are marginalised over them (3 × 3 Gauss–Hermite
   nodes, law of total variance), so both edges of a face share the same height errors.
4. **Centre.** Along each axis, from the two edges: if both are of one kind — both located by
   their lit side walls, or both only bracketed by samples — their midpoint (the nominal size
   cancels, and so does a bias common to both: the virtual scanner's laser line, ≈ 0.5 mm
   wide, makes a bracketed edge appear 0.3–0.6 mm *outward*, on both sides of a face alike);
   if one is lit and the other bracketed, the lit edge and the certified half size (15 mm ±
   ``size_sigma_mm``/2), because the bracketed edge's blur bias would not cancel; if only one
   edge is determined, that one and the half size. The measured face width (edge to edge) is
   reported as a check (≈ 30 mm + the blur of its bracketed edges).
   The centre lies on the fitted face plane; its covariance combines the in-face variances
   with the face plane's offset uncertainty.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import numpy as np

from ulscal.metrology.fits import robust_plane

__all__ = ["EdgeEstimate", "BossMeasurement", "FanPlanes", "measure_boss", "profile_fan_planes",
           "profile_ray_directions"]

_WINDOW_MM = 6.0
_GRID_MM = 0.002
_TRUNC = 3.0
#: Along-ray bias allowance of points on a lit side wall, in units of their σ (the virtual
#: scanner's walls, seen at ≈ 70° incidence, show 0.1–0.3 σ).
_WALL_BIAS = 0.3
#: The points' reported σ is scaled by the plane fits' normalised residuals, but never below this
#: fraction of it (a noise-free cloud would otherwise get σ → 0 and an ill-posed posterior).
_MIN_NOISE_SCALE = 0.1
#: Wall points that make an edge "lit" (located by its side wall rather than bracketed).
_MIN_WALL = 4


@dataclass(frozen=True)
class EdgeEstimate:
    """One edge of a boss face.

    Attributes
    ----------
    name : str
        ``"+x"``, ``"-x"``, ``"+y"``, ``"-y"``: the outward direction in the boss frame.
    offset_mm : float
        Outward displacement of the edge from its nominal position (posterior mean), mm.
    sigma_mm : float
        Standard uncertainty (posterior standard deviation), mm.
    n_points : int
        Scan points in the edge's cross-section window.
    n_wall_points : int
        Of those, points that the fitted model puts on the side wall.
    ok : bool
        False if the edge is not determined (no samples, or the posterior is not confined to
        the search window); then ``message`` says why.
    message : str
    """

    name: str
    offset_mm: float
    sigma_mm: float
    n_points: int
    n_wall_points: int
    ok: bool = True
    message: str = ""


@dataclass
class BossMeasurement:
    """The measured front face of a boss (jig frame).

    Attributes
    ----------
    name : str
    ok : bool
        False if the boss could not be measured (``message`` says why).
    centre_jig_m : ndarray, shape (3,)
        Centre of the front face, m (on the fitted face plane).
    centre_cov_m2 : ndarray, shape (3, 3)
        Covariance of the centre, m².
    centre_nominal_jig_m : ndarray, shape (3,)
    face_normal_jig : ndarray, shape (3,)
        Unit normal of the fitted face, toward the scanner.
    face_rms_m, plate_rms_m : float
        RMS residual of the face and plate-ring plane fits, m.
    n_face_points, n_plate_points : int
    height_m : float
        Face above the plate at the centre, m (nominal 10 mm).
    width_mm : dict
        Measured face width along the boss x and y axes, mm, with ``"sigma_x"``/``"sigma_y"``.
    edges : dict of str → EdgeEstimate
    noise_scale : float
        Ratio of the plane residuals to the points' reported ``sigma_m`` (1 if honest).
    message : str
    local_alignment : dict
        How the points were re-aligned to the boss's plate before measuring (set by the caller).
    """

    name: str
    ok: bool
    centre_jig_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    centre_cov_m2: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    centre_nominal_jig_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    face_normal_jig: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    face_rms_m: float = float("nan")
    plate_rms_m: float = float("nan")
    n_face_points: int = 0
    n_plate_points: int = 0
    height_m: float = float("nan")
    width_mm: dict = field(default_factory=dict)
    edges: dict = field(default_factory=dict)
    noise_scale: float = float("nan")
    message: str = ""
    local_alignment: dict = field(default_factory=dict)


@dataclass(frozen=True)
class FanPlanes:
    """The fan plane of every profile of a scan (frame of the points).

    Attributes
    ----------
    ids : ndarray of int, shape (K,)
        Profile indices (the cloud's ``frame`` values), sorted.
    normals : ndarray, shape (K, 3)
        Unit normals.
    centroids : ndarray, shape (K, 3)
        A point of each plane (the centroid of the profile's points), m.
    determined : ndarray of bool, shape (K,)
        True where the profile's own points fix the plane; False where the normal was taken
        from the nearest determined profile (made perpendicular to this profile's line).
    """

    ids: np.ndarray
    normals: np.ndarray
    centroids: np.ndarray
    determined: np.ndarray

    def index_of(self, frame) -> np.ndarray:
        """Row of every profile id in ``frame`` (N,) → (N,) int."""
        return np.searchsorted(self.ids, np.asarray(frame))


def profile_fan_planes(p, frame, *, origin=None, axis=None, min_spread_m: float | None = None,
                       extra=None) -> FanPlanes:
    """Fit the fan plane of every profile (see `profile_ray_directions`, Notes).

    Parameters
    ----------
    p : ndarray, shape (N, 3)
        Points (any frame, m).
    frame : ndarray of int, shape (N,)
        Profile index of every point.
    origin, axis : ndarray, shape (3,), optional
        The scanner's position and its rotation (motor) axis: a profile whose own points do not
        fix its plane takes the normal of the determined profile nearest in azimuth about this
        axis, turned by the azimuth difference (the head's rotation between them). Without
        them, the nearest profile index's normal is used as it is.
    min_spread_m : float, optional
        A plane is determined by a profile's points when their RMS spread across their main
        direction is at least this (e.g. 2 mm: points on a boss face and on the plate behind
        it). Default: when they are coplanar to 5 % of that spread (exact for a plane fan).
    extra : (ndarray of int (K,), ndarray (K, 3)), optional
        Profiles without points here (ids, and a point of each elsewhere): they get planes by
        the fallback, so that where they *would* have crossed is known.
    """
    p = np.asarray(p, dtype=float)
    frame = np.asarray(frame)
    ids, inv = np.unique(frame, return_inverse=True)
    cents = np.zeros((ids.size, 3))
    normals = np.full((ids.size, 3), np.nan)
    lines = np.zeros((ids.size, 3))
    order = np.argsort(inv, kind="stable")
    bounds = np.searchsorted(inv[order], np.arange(ids.size + 1))
    for k in range(ids.size):
        q = p[order[bounds[k]:bounds[k + 1]]]
        c = q.mean(axis=0)
        cents[k] = c
        if len(q) < 2:
            continue
        _, s, vt = np.linalg.svd(q - c, full_matrices=False)
        lines[k] = vt[0]
        if len(q) < 6:
            continue
        spread = s[1] / np.sqrt(len(q))
        if (spread >= min_spread_m) if min_spread_m is not None else (spread > 1e-4 and s[2] < 0.05 * s[1]):
            normals[k] = vt[2]
    if extra is not None:
        ex_ids, ex_c = np.asarray(extra[0]), np.asarray(extra[1], dtype=float).reshape(-1, 3)
        new = ~np.isin(ex_ids, ids)
        if new.any():
            ids = np.concatenate([ids, ex_ids[new]])
            cents = np.vstack([cents, ex_c[new]])
            normals = np.vstack([normals, np.full((int(new.sum()), 3), np.nan)])
            lines = np.vstack([lines, np.zeros((int(new.sum()), 3))])
            o = np.argsort(ids)
            ids, cents, normals, lines = ids[o], cents[o], normals[o], lines[o]
    det = np.isfinite(normals[:, 0])
    good = np.flatnonzero(det)
    if good.size:
        if origin is not None:
            ax = np.asarray(axis if axis is not None else [0.0, 0.0, 1.0], dtype=float)
            ax = ax / np.linalg.norm(ax)
            e1 = np.cross(ax, [1.0, 0.0, 0.0] if abs(ax[0]) < 0.9 else [0.0, 1.0, 0.0])
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(ax, e1)
            v = cents - np.asarray(origin, dtype=float)
            az = np.arctan2(v @ e2, v @ e1)
        else:
            az = ids.astype(float)
        for k in np.flatnonzero(~det):
            j = good[np.argmin(np.abs(az[good] - az[k]))]
            n = normals[j].copy()
            if origin is not None:
                from ulscal.geometry.transforms import R_from_rotvec

                n = R_from_rotvec(ax * (az[k] - az[j])) @ n
            if np.any(lines[k]):
                n = n - (n @ lines[k]) * lines[k]
            normals[k] = n / np.linalg.norm(n)
    return FanPlanes(ids, normals, cents, det)


def profile_ray_directions(p, frame, origin, planes: FanPlanes | None = None) -> np.ndarray:
    """Unit ray directions (scanner → point) inside each profile's own fan plane.

    Parameters
    ----------
    p : ndarray, shape (N, 3)
        Points (any frame, m).
    frame : ndarray of int, shape (N,), or None
        Profile index of every point. None: directions from ``origin`` straight to the points.
    origin : ndarray, shape (3,)
        The scanner's position (body origin) in the frame of ``p``, m.
    planes : FanPlanes, optional
        From `profile_fan_planes` (computed here if not given).

    Returns
    -------
    d : ndarray, shape (N, 3)
        Unit directions pointing away from the scanner.

    Notes
    -----
    The points of one profile lie in its fan plane (the triangulation noise moves them inside
    it), so a plane fitted to them is the fan plane even when they lie on one flat surface (the
    noise spreads them across the line). Profiles whose points do not determine a plane (too
    few, or exactly on a line) take the normal of the nearest determined profile. The origin
    is projected into each fan plane, so the direction is right within the plane whatever the
    offset of the laser apex from the body origin across it (along it, the apex lies a few cm
    ahead of the body origin: ≲ 1° of in-plane direction at 0.5 m).
    """
    p = np.asarray(p, dtype=float)
    o = np.asarray(origin, dtype=float)
    if frame is None:
        d = p - o
        return d / np.linalg.norm(d, axis=1, keepdims=True)
    planes = profile_fan_planes(p, frame) if planes is None else planes
    if not np.any(planes.determined):
        d = p - o
        return d / np.linalg.norm(d, axis=1, keepdims=True)
    k = planes.index_of(frame)
    n_pt, c_pt = planes.normals[k], planes.centroids[k]
    o_proj = o[None, :] - np.einsum("ij,ij->i", o[None, :] - c_pt, n_pt)[:, None] * n_pt
    d = p - o_proj
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _sample_spacing(ell, frame) -> float:
    """Median spacing (m) of consecutive samples along ``ell`` within the profiles."""
    if frame is None or ell.size < 4:
        return 0.0
    o = np.lexsort((ell, frame))
    e, f = ell[o], frame[o]
    same = f[1:] == f[:-1]
    gaps = np.diff(e)[same]
    gaps = gaps[gaps > 1e-6]
    return float(np.median(gaps)) if gaps.size >= 3 else 0.0


def _next_sample_bounds(uF, ell, frame, face, m, g, e0, planes, half_len, win, ell_near=None, frame_near=None):
    """Upper bounds on the outward edge offset from profiles that left no face sample.

    A profile whose fan plane meets the face plane inside the window (the profiles that run
    *along* the edge) but that left no face sample at some of its would-be sample positions
    there (spaced and phased like the profile's own samples around the boss) shows that the
    face does not reach its trace at those positions: the edge lies short of them. Samples at
    an edge are often lost or corrupted (the laser line and the pixel footprint straddle the
    step and give a mixed, intermediate point), so positions within 1.5 spacings of a face
    sample are not used, and the most restrictive bound is dropped (one profile lost at the
    edge is tolerated). Samples that *were* observed are scored by the step model itself; these
    bounds only stand in for samples that are missing (camera occlusion behind a step).
    Returns the bounds (m, outward coordinate), each to be scored like one contradicting sample.
    """
    out = []
    if frame is None:
        return np.zeros(0)
    if planes is not None:
        nm = planes.normals @ m
        ng = planes.normals @ g
        along = np.abs(nm) > 0.5                  # fan planes roughly parallel to the edge
        if np.any(along):
            rhs = np.einsum("ij,ij->i", planes.normals, planes.centroids - e0)
            with np.errstate(divide="ignore", invalid="ignore"):
                u_lo = (rhs - half_len * ng) / nm
                u_hi = (rhs + half_len * ng) / nm
            cand = along & (np.maximum(u_lo, u_hi) > -win) & (np.minimum(u_lo, u_hi) < win)
            sp = _sample_spacing(ell_near, frame_near)
            for k in np.flatnonzero(cand) if sp > 0 else ():
                fid = planes.ids[k]
                ell_face = ell[face & (frame == fid) & (uF > -win - 3e-3)]
                own = ell_near[frame_near == fid]
                if own.size:            # would-be samples: this profile's own sampling phase
                    ph = float(np.median(np.mod(own - own[0], sp))) + float(own[0])
                    step = sp
                else:                   # no sample of it here at all: its closest approach
                    ph, step = 0.0, sp / 8.0
                j = np.arange(np.floor((-half_len - ph) / step), np.ceil((half_len - ph) / step) + 1)
                pos = ph + j * step
                pos = pos[np.abs(pos) <= half_len]
                if ell_face.size:
                    pos = pos[np.min(np.abs(pos[:, None] - ell_face[None, :]), axis=1) > 1.5 * sp]
                if pos.size:
                    out.append(float(np.min((rhs[k] - pos * ng[k]) / nm[k])))
    out = np.sort(np.asarray(out))
    return out[1:] if out.size else out


def _edge_posterior(p, d, sig, frame, m, g, e0, plane_f, plane_p, half_len_m, planes):
    """Posterior of the outward edge offset on the grid; see the module docstring (3)."""
    nF, dF = plane_f
    nP, dP = plane_p
    dn_f = d @ nF
    dn_p = d @ nP
    ok = (dn_f < -1e-6) & (dn_p < -1e-6)
    p, d, sig, dn_f, dn_p = p[ok], d[ok], sig[ok], dn_f[ok], dn_p[ok]
    fr = None if frame is None else frame[ok]
    # Where each ray crosses the face plane: noise-free coordinates (the noise is along the ray).
    tF = (dF - p @ nF) / dn_f
    tP = (dP - p @ nP) / dn_p
    xF = p + tF[:, None] * d
    uF = (xF - e0) @ m
    uP = (p + tP[:, None] * d - e0) @ m
    ell = (xF - e0) @ g
    nearl = np.abs(ell) <= half_len_m + 3e-3
    ell_near = ell[nearl]
    fr_near = None if fr is None else fr[nearl]
    sel = np.abs(ell) <= half_len_m
    p, d, sig, tF, tP, uF, uP, ell = p[sel], d[sel], sig[sel], tF[sel], tP[sel], uF[sel], uP[sel], ell[sel]
    fr = None if fr is None else fr[sel]
    if p.shape[0] == 0:
        return None
    win = _WINDOW_MM * 1e-3
    near = (np.minimum(uF, uP) < win + 3e-3) & (np.maximum(uF, uP) > -win - 3e-3)
    # face samples: on the face plane within 3σ along the ray, nearer the face than the plate
    face = (np.abs(tF) <= _TRUNC * sig) & (np.abs(tF) < np.abs(tP)) & (uF < win)
    bounds = _next_sample_bounds(uF, ell, fr, face, m, g, e0, planes, half_len_m, win, ell_near, fr_near)
    p, d, sig, tF, tP, uF, uP = p[near], d[near], sig[near], tF[near], tP[near], uF[near], uP[near]
    n = p.shape[0]
    if n == 0:
        return None
    md = d @ m
    pu = (p - e0) @ m
    lit = md < -1e-9
    md_safe = np.where(lit, md, -1.0)
    aP, bP = p @ nP - dP, d @ nP
    aF, bF = p @ nF - dF, d @ nF
    cap = _TRUNC ** 2

    def cost(grid):
        """J (G,) and the wall/hit arrays at the grid of edge offsets. (G, n) work in place: the
        values are those of the plain expressions (the hit is the nearest of the face, wall and
        plate candidates that exist; z² capped at ``cap``), with fewer temporaries."""
        tW = np.subtract(grid[:, None], pu[None, :])
        tW /= md_safe[None, :]
        h = np.multiply(tW, bP[None, :])
        h += aP[None, :]                                        # the plate-plane height of the wall hit
        wall_ok = np.greater_equal(h, 0.0)
        wall_ok &= lit[None, :]
        np.multiply(tW, bF[None, :], out=h)
        h += aF[None, :]                                        # the face-plane height
        wall_ok &= h <= 0.0
        t_hit = np.where(wall_ok, tW, np.inf)
        cand = np.less_equal(uF[None, :], grid[:, None])        # the face is hit
        np.minimum(t_hit, np.where(cand, tF[None, :], np.inf), out=t_hit)
        np.greater_equal(uP[None, :], grid[:, None], out=cand)  # the plate is hit
        np.minimum(t_hit, np.where(cand, tP[None, :], np.inf), out=t_hit)
        z2 = np.divide(t_hit, sig[None, :], out=h)
        np.square(z2, out=z2)
        np.minimum(z2, cap, out=z2)                             # (inf → cap)
        J = z2.sum(axis=1)
        if bounds.size:
            J = J + cap * (grid[:, None] >= bounds[None, :]).sum(axis=1)
        return J, wall_ok, t_hit, tW

    # coarse pass over the window, then a fine pass over where the posterior lives
    coarse = np.linspace(-win, win, 241)
    Jc = cost(coarse)[0]
    live = np.flatnonzero(Jc - Jc.min() < 40.0)
    lo = coarse[max(live[0] - 1, 0)]
    hi = coarse[min(live[-1] + 1, coarse.size - 1)]
    grid = np.linspace(lo, hi, max(int(np.ceil((hi - lo) / (_GRID_MM * 1e-3))) + 1, 201))
    J, wall_ok, t_hit, tW = cost(grid)
    post = np.exp(-0.5 * (J - J.min()))
    post /= post.sum()
    mean = float(post @ grid)
    sd = float(np.sqrt(max(post @ (grid - mean) ** 2, 0.0)))
    k = int(np.argmin(np.abs(grid - mean)))
    on_wall = wall_ok[k] & (t_hit[k] == tW[k]) & (np.abs(t_hit[k]) < _TRUNC * sig)
    post_c = np.exp(-0.5 * (Jc - Jc.min()))
    post_c /= post_c.sum()
    edge_mass = float(post_c[:4].sum() + post_c[-4:].sum())
    # Type-B allowance for a lit wall: stripe centres on a steep surface are biased by a fraction
    # of the noise (module docstring, 3); it does not average down over the wall's points.
    wall_sys = 0.0
    if on_wall.sum() >= _MIN_WALL:
        wall_sys = _WALL_BIAS * float(np.median(sig[on_wall])) * float(np.median(np.abs(md[on_wall])))
    return mean, float(np.hypot(sd, wall_sys)), n, int(on_wall.sum()), edge_mass


#: How far from its nominal place `_locate` looks for a boss face, m.
_LOCATE_SEARCH_M = 0.045


def _locate(p, c_nom, R, hx, hy, height, origin, search_m: float = _LOCATE_SEARCH_M):
    """Where the boss face really is, in the face plane, within ``search_m`` of its nominal
    place: the median of the points standing more than half the boss height above a robust
    fit of the plate around it. A badly calibrated scanner stretches a plate by a few percent,
    moving the outer bosses several mm from where a rigid alignment puts them."""
    q = (p - c_nom) @ R
    w = -q[:, 2]
    wide = (np.abs(q[:, 0]) < hx + search_m) & (np.abs(q[:, 1]) < hy + search_m) & \
           (w > -height - 0.015) & (w < 0.015)
    if wide.sum() < 30:
        return None, f"only {int(wide.sum())} scan points near the boss"
    P, W = p[wide], w[wide]
    low = robust_plane(P[W < -0.5 * height], toward=origin)
    if not low:
        return None, f"no plate found around the boss: {low}"
    h = low.residuals(P)
    face = (h > 0.5 * height) & (h < height + 0.005)
    if face.sum() < 10:
        return None, f"no boss face found ({int(face.sum())} points standing {height * 500:.0f} mm or more above the plate)"
    off = np.median(q[wide][face][:, :2], axis=0)
    if np.any(np.abs(off) > search_m - 0.005):
        return None, f"the boss face is {np.linalg.norm(off) * 1e3:.1f} mm from its expected place (search ±{search_m * 1e3:.0f} mm)"
    c = c_nom + off[0] * R[:, 0] + off[1] * R[:, 1]
    return c, ""


def _cut_to_reach(tree, c_nominal, hx, hy, height, p_jig, sigma_m, frame, d_jig):
    """The points within reach of every selection of `measure_boss`, by its k-d tree.

    The ball about the nominal face centre ``c_nominal`` (3,), m, holds the search (±45 mm) plus
    the local fan-plane margin (25 mm) around the footprint (half sizes ``hx``, ``hy``, m), and
    from 16 mm before the face to the plate ``height`` m behind it. Returns ``p_jig`` (M, 3)
    and ``sigma_m`` (M,), ``frame`` (M,), ``d_jig`` (M, 3) cut alike (None stays None), in the
    points' order.
    """
    reach = float(np.linalg.norm([hx + _LOCATE_SEARCH_M + 0.025, hy + _LOCATE_SEARCH_M + 0.025,
                                  height + 0.016]))
    keep = np.sort(np.asarray(tree.query_ball_point(c_nominal, reach), dtype=np.int64))
    p_jig = np.asarray(p_jig)[keep]
    sigma_m = None if sigma_m is None else np.asarray(sigma_m)[keep]
    frame = None if frame is None else np.asarray(frame)[keep]
    d_jig = None if d_jig is None else np.asarray(d_jig)[keep]
    return p_jig, sigma_m, frame, d_jig


class _BossSamples(NamedTuple):
    """The scan points around one located boss face (n of them) and their rays.

    ``P`` (n, 3) jig frame, m; ``Q`` (n, 3) boss frame about the located face centre, m; ``W``
    (n,) toward the scanner, m (plate at −height); ``S`` (n,) reported σ, m, or None; ``F``
    (n,) profile ids or None; ``D`` (n, 3) unit ray directions; ``fan_planes`` the local
    `FanPlanes` the rays run in (None without profiles or with given rays).
    """

    P: np.ndarray
    Q: np.ndarray
    W: np.ndarray
    S: np.ndarray | None
    F: np.ndarray | None
    D: np.ndarray
    fan_planes: FanPlanes | None


def _boss_samples(p_jig, sigma_m, frame, d_jig, c_face, R, hx, hy, height, margin_mm, origin_jig, axis_jig,
                  global_planes):
    """The points within ``margin_mm`` of the footprint about the located face centre ``c_face``
    (3,), m, with their ray directions (module docstring, 2); boss axes ``R`` (3, 3) (columns),
    half sizes ``hx``, ``hy`` and full ``height`` of the boss, m.

    Returns
    -------
    samples : _BossSamples or None
        None if fewer than 30 points are there.
    message : str
        Why not ("" with samples).
    """
    q = (p_jig - c_face) @ R                         # boss frame, origin at the located face centre
    w = -q[:, 2]                                    # toward the scanner; plate at −height
    M = margin_mm * 1e-3
    cand = (np.abs(q[:, 0]) < hx + M) & (np.abs(q[:, 1]) < hy + M) & (w > -height - 8e-3) & (w < 8e-3)
    if cand.sum() < 30:
        return None, f"only {int(cand.sum())} scan points near the boss"
    P, Q, W = p_jig[cand], q[cand], w[cand]
    S = None if sigma_m is None else np.asarray(sigma_m, dtype=float)[cand]
    F = None if frame is None else np.asarray(frame)[cand]
    fan_planes = None
    if d_jig is not None:
        D = np.asarray(d_jig, dtype=float)[cand]
    elif F is None:
        D = profile_ray_directions(P, None, origin_jig)
    else:
        # local fan planes: the profiles' points within 25 mm around the footprint
        wide = (np.abs(q[:, 0]) < hx + 0.025) & (np.abs(q[:, 1]) < hy + 0.025) & (w > -height - 0.01) & (w < 0.01)
        extra = None if global_planes is None else (global_planes.ids, global_planes.centroids)
        fan_planes = profile_fan_planes(p_jig[wide], np.asarray(frame)[wide], origin=origin_jig, axis=axis_jig,
                                        min_spread_m=2e-3, extra=extra)
        D = profile_ray_directions(P, F, origin_jig, fan_planes)
    return _BossSamples(P, Q, W, S, F, D, fan_planes), ""


def _face_and_plate_fits(smp: _BossSamples, hx, hy, height, origin_jig):
    """Robust planes of the face (footprint shrunk by 2.5 mm, > 5 mm above the plate) and of the
    plate ring 3–10 mm outside the footprint (module docstring, 1).

    Returns the masks ``inner`` and ``ring`` (n,) of the samples and the two fits
    (`ulscal.metrology.fits.robust_plane`; falsy where a plane was not found).
    """
    P, Q, W = smp.P, smp.Q, smp.W
    outside = np.maximum(np.abs(Q[:, 0]) - hx, np.abs(Q[:, 1]) - hy)
    ring = (outside > 3e-3) & (np.abs(W + height) < 5e-3)
    inner = (np.abs(Q[:, 0]) < hx - 2.5e-3) & (np.abs(Q[:, 1]) < hy - 2.5e-3) & (W > -height + 5e-3)
    pf = robust_plane(P[inner], toward=origin_jig)
    pp = robust_plane(P[ring], toward=origin_jig)
    return inner, ring, pf, pp


def _heights_and_noise(smp: _BossSamples, n, inner, ring, pf, pp):
    """Heights of face and plate along the model normal ``n`` (3,) and every sample's σ along
    its ray (module docstring, 3).

    Returns
    -------
    dF, dP : float
        Mean heights ``n · x`` of the face and plate inliers, m.
    rf, rp : ndarray, shape (n_face,), (n_plate,)
        The inliers' residuals about them, m.
    sig : ndarray, shape (n,)
        σ of every sample along its ray, m.
    scale : float
        ``sig / S`` (nan without reported σ).
    """
    P, D, S = smp.P, smp.D, smp.S
    rf_all = P[inner][pf.mask] @ n
    rp_all = P[ring][pp.mask] @ n
    dF, dP = float(np.mean(rf_all)), float(np.mean(rp_all))
    rf, rp = rf_all - dF, rp_all - dP
    cos_f = np.abs(D[inner][pf.mask] @ n)
    cos_p = np.abs(D[ring][pp.mask] @ n)
    if S is not None:
        z = np.concatenate([rf / (S[inner][pf.mask] * cos_f), rp / (S[ring][pp.mask] * cos_p)])
        scale = max(float(np.sqrt(np.mean(z ** 2))), _MIN_NOISE_SCALE)
        sig = S * scale
    else:
        scale = float("nan")
        s_ray = float(np.sqrt(np.mean(np.concatenate([(rf / cos_f) ** 2, (rp / cos_p) ** 2]))))
        sig = np.full(P.shape[0], s_ray)
    return dF, dP, rf, rp, sig, scale


def _face_edges(c0, R, hx, hy, nF, dF_, nP, dP_, P, D, sig, F, fan_planes):
    """The four edges of the face about its centre ``c0`` (3,), m, on the face plane
    ``nF · x = dF_`` over the plate ``nP · x = dP_`` (module docstring, 3).

    Returns the edges (``"+x"``, ``"-x"``, ``"+y"``, ``"-y"`` → `EdgeEstimate`, offsets in mm)
    and the boss axes projected into the face plane (0, 1 → unit (3,)).
    """
    edges, axes = {}, {}
    for a, (h_a, h_o) in enumerate(((hx, hy), (hy, hx))):
        m_ax = R[:, a] - (R[:, a] @ nF) * nF
        m_ax /= np.linalg.norm(m_ax)
        axes[a] = m_ax
        for sgn, lab in ((1, "+"), (-1, "-")):
            m = sgn * m_ax
            g = np.cross(nF, m)
            e0 = c0 + h_a * m
            res = _edge_posterior(P, D, sig, F, m, g, e0, (nF, dF_), (nP, dP_), h_o - 3e-3, fan_planes)
            name = f"{lab}{'xy'[a]}"
            if res is None:
                edges[name] = EdgeEstimate(name, float("nan"), float("nan"), 0, 0, False, "no samples at the edge")
                continue
            mean, sd, n_e, n_w, edge_mass = res
            ok = edge_mass < 0.01 and sd < 2.5e-3
            edges[name] = EdgeEstimate(name, mean * 1e3, sd * 1e3, n_e, n_w, ok,
                                       "" if ok else f"edge not confined (σ {sd * 1e3:.2f} mm, "
                                                      f"{edge_mass:.0%} of the posterior at the window's ends)")
    return edges, axes


def _face_centre(edges, axes, c0, hx, hy, s_size):
    """The face centre from its edges (module docstring, 4), about ``c0`` (3,), m; ``s_size`` is
    the face size's σ, m.

    Returns the centre (3,), m, its covariance (3, 3), m², the face widths (mm, with
    ``"sigma_x"``, ``"sigma_y"``) and ""; or None, None, the widths so far and why not.
    """
    centre = c0.copy()
    cov = np.zeros((3, 3))
    widths = {}
    for a, ax_name in ((0, "x"), (1, "y")):
        ep, em = edges[f"+{ax_name}"], edges[f"-{ax_name}"]
        h_a = (hx, hy)[a]
        lit_p, lit_m = ep.n_wall_points >= _MIN_WALL, em.n_wall_points >= _MIN_WALL
        if ep.ok and em.ok:
            widths[ax_name] = 2 * h_a * 1e3 + ep.offset_mm + em.offset_mm
            widths[f"sigma_{ax_name}"] = float(np.hypot(ep.sigma_mm, em.sigma_mm))
        if ep.ok and em.ok and lit_p == lit_m:       # alike: the midpoint (a common bias cancels)
            off = 0.5e-3 * (ep.offset_mm - em.offset_mm)
            s_off = 0.5e-3 * float(np.hypot(ep.sigma_mm, em.sigma_mm))
        elif ep.ok or em.ok:                          # one lit and one bracketed, or only one
            e, sg = ((ep, 1.0) if (ep.ok and (lit_p or not em.ok)) else (em, -1.0))
            off, s_off = sg * e.offset_mm * 1e-3, float(np.hypot(e.sigma_mm * 1e-3, 0.5 * s_size))
        else:
            return None, None, widths, (f"neither {ax_name} edge of the face is determined "
                                        f"({ep.message}; {em.message})")
        centre = centre + off * axes[a]
        cov += s_off ** 2 * np.outer(axes[a], axes[a])
    return centre, cov, widths, ""


def _solve_at_heights(dF_, dP_, c_face, R, hx, hy, nF, nP, P, D, sig, F, fan_planes, s_size):
    """Edges and centre of a face for given heights of face and plate (the nuisance parameters).

    ``dF_``, ``dP_``: heights ``nF · x`` of the face and ``nP · x`` of the plate, m; ``c_face``
    (3,) the located face centre, m; ``P``, ``D``, ``sig``, ``F`` the samples (`_BossSamples`)
    and their σ, m; ``s_size`` the face size's σ, m.

    Returns
    -------
    edges, centre, cov, widths, message
        As `_face_edges` and `_face_centre` (centre and cov None where an axis has no edge).
    """
    c0 = c_face - (nF @ c_face - dF_) * nF           # nominal centre projected onto the face plane
    edges, axes = _face_edges(c0, R, hx, hy, nF, dF_, nP, dP_, P, D, sig, F, fan_planes)
    centre, cov, widths, msg = _face_centre(edges, axes, c0, hx, hy, s_size)
    return edges, centre, cov, widths, msg


def _marginalise_heights(solve, dF, dP, rf, rp):
    """``solve(dF_, dP_)`` (`_solve_at_heights` for one boss) on 3 × 3 Gauss–Hermite nodes of the
    face and plate heights ``dF``, ``dP`` (m), whose σ is that of the mean of their residuals
    ``rf``, ``rp`` (m).

    Returns the 9 runs as (weight, ``solve`` result); the first is at ``dF``, ``dP``.
    """
    sF, sP = float(np.std(rf)) / np.sqrt(rf.size), float(np.std(rp)) / np.sqrt(rp.size)
    nodes = ((0.0, 2.0 / 3.0), (np.sqrt(3.0), 1.0 / 6.0), (-np.sqrt(3.0), 1.0 / 6.0))
    runs = []
    for xf, wf in nodes:
        for xp, wp in nodes:
            runs.append((wf * wp, solve(dF + xf * sF, dP + xp * sP)))
    return runs


def _combine_runs(runs, R, loc):
    """Law of total variance over the runs of `_marginalise_heights` (all with a centre).

    ``loc`` (3,) is the located face centre relative to the nominal one, m: the edge offsets
    are turned into offsets from the nominal edges. Returns the centre (3,), m, its covariance
    (3, 3), m², and the mixed edges (name → `EdgeEstimate`, mm).
    """
    w = np.array([r[0] for r in runs])
    C = np.array([r[1][1] for r in runs])
    centre = w @ C
    cov = sum(wi * (r[1][2] + np.outer(ci - centre, ci - centre)) for wi, r, ci in zip(w, runs, C))
    mixed = {}
    for name, e0_ in runs[0][1][0].items():
        ax_v = R[:, "xy".index(name[1])] * (1.0 if name[0] == "+" else -1.0)
        offs = np.array([r[1][0][name].offset_mm for r in runs]) + 1e3 * float(loc @ ax_v)
        sds = np.array([r[1][0][name].sigma_mm for r in runs])
        mu = float(w @ offs)
        mixed[name] = EdgeEstimate(name, mu, float(np.sqrt(w @ (sds ** 2 + (offs - mu) ** 2))), e0_.n_points,
                                   e0_.n_wall_points, e0_.ok, e0_.message)
    return centre, cov, mixed


def _implausible(height_m, height, widths, hx, hy) -> list:
    """What makes the measured face not this boss's: a height ``height_m`` (m) outside half to
    one and a half the nominal ``height``, or a width (``widths``, mm) more than 3 mm + 3 σ off
    the nominal ``2 hx``, ``2 hy`` (m). Returns the messages (empty: plausible)."""
    bad = []
    if not 0.5 * height < height_m < 1.5 * height:
        bad.append(f"face {height_m * 1e3:.2f} mm above the plate (nominal {height * 1e3:.0f})")
    for ax_name, h_a in (("x", hx), ("y", hy)):
        wv = widths.get(ax_name)
        if wv is not None and abs(wv - 2e3 * h_a) > 3.0 + 3.0 * widths[f"sigma_{ax_name}"]:
            bad.append(f"face {wv:.2f} mm wide along {ax_name} (nominal {2e3 * h_a:.0f})")
    return bad


def measure_boss(p_jig, sigma_m, boss, *, origin_jig, axis_jig=None, frame=None, d_jig=None,
                 global_planes: FanPlanes | None = None, size_sigma_mm: float = 0.02,
                 margin_mm: float = 10.0, tree=None) -> BossMeasurement:
    """Measure the front face of a boss (see the module docstring).

    Parameters
    ----------
    p_jig : ndarray, shape (N, 3)
        Scan points in the jig frame (registered), m — any superset of the boss's points.
    sigma_m : ndarray, shape (N,), or None
        Reported 1-σ of every point along its ray, m (None: from the plane fits).
    boss : ulscal.jigs.models.JigObject
        A ``box`` whose −z face (object frame) is the front face and +z face sits on the plate.
    origin_jig : ndarray, shape (3,)
        Scanner position in the jig frame, m (orients the normals, origin of the rays).
    axis_jig : ndarray, shape (3,), optional
        The scanner's motor axis in the jig frame (default jig z).
    frame : ndarray of int, shape (N,), optional
        Profile index of every point. With it, every profile's fan plane is fitted locally
        around the boss (the refracted fan of a real scanner is curved: one plane per whole
        profile is off by mm) and the rays run inside it; without it, rays run straight from
        ``origin_jig`` (≈ 4° off for uls100, whose laser sits 4 cm from the motor axis) and
        only observed samples bracket the edges.
    d_jig : ndarray, shape (N, 3), optional
        Ray directions to use instead (scanner → point), e.g. known from the simulator.
    global_planes : FanPlanes, optional
        The whole scan's profile planes (`profile_fan_planes`): tells where profiles that left
        no point near this boss passed.
    size_sigma_mm : float
        Standard uncertainty of the boss's face size (30 mm nominal), mm.
    margin_mm : float
        How far around the footprint points are considered, mm.
    tree : scipy.spatial.cKDTree, optional
        A k-d tree of ``p_jig``: the points are first cut to a ball around the boss that holds
        every point any step below uses (same result, one pass less over a full scan per step).

    Returns
    -------
    BossMeasurement
    """
    T = boss.T_frame_obj
    R = T[:3, :3]
    hx, hy, hz = (np.asarray(boss.params["size_m"]) / 2).tolist()
    height = 2 * hz
    c_nominal = T[:3, 3] - hz * R[:, 2]
    out = BossMeasurement(boss.name, False, centre_nominal_jig_m=c_nominal.copy())
    if tree is not None:
        p_jig, sigma_m, frame, d_jig = _cut_to_reach(tree, c_nominal, hx, hy, height, p_jig, sigma_m, frame, d_jig)
    c_face, msg = _locate(p_jig, c_nominal, R, hx, hy, height, origin_jig)
    if c_face is None:
        out.message = msg
        return out
    smp, msg = _boss_samples(p_jig, sigma_m, frame, d_jig, c_face, R, hx, hy, height, margin_mm, origin_jig,
                             axis_jig, global_planes)
    if smp is None:
        out.message = msg
        return out
    inner, ring, pf, pp = _face_and_plate_fits(smp, hx, hy, height, origin_jig)
    if not pf or not pp:
        out.message = f"face plane: {pf if not pf else 'ok'}; plate plane: {pp if not pp else 'ok'}"
        return out
    # The edge model uses the registered model's directions (far better determined by the whole
    # jig than by one 30 mm face) and the fitted heights of the face and the plate along them.
    nF = nP = -R[:, 2]
    dF, dP, rf, rp, sig, scale = _heights_and_noise(smp, nF, inner, ring, pf, pp)
    # The heights of the face and the plate are themselves uncertain (σ/√N of their fits) and
    # move every ray crossing; marginalise over them (3 × 3 Gauss–Hermite nodes) and combine by
    # the law of total variance, so the edges of one boss share the same height errors.
    solve = partial(_solve_at_heights, c_face=c_face, R=R, hx=hx, hy=hy, nF=nF, nP=nP, P=smp.P, D=smp.D, sig=sig,
                    F=smp.F, fan_planes=smp.fan_planes, s_size=size_sigma_mm * 1e-3)
    runs = _marginalise_heights(solve, dF, dP, rf, rp)
    edges, centre, cov, widths, msg = runs[0][1]
    if centre is None or any(r[1][1] is None for r in runs):
        out.edges = edges
        out.message = msg or next(r[1][4] for r in runs if r[1][1] is None)
        return out
    centre, cov, edges = _combine_runs(runs, R, c_face - c_nominal)
    out.ok = True
    # sanity: a face that is not 10 mm proud of its plate or not about 30 mm wide is not this boss
    height_m = float(nP @ centre - dP)
    bad = _implausible(height_m, height, widths, hx, hy)
    if bad:
        out.ok = False
        out.message = "implausible boss face: " + "; ".join(bad)
    out.centre_jig_m = centre
    out.centre_cov_m2 = cov
    out.face_normal_jig = pf.normal
    out.face_rms_m = float(pf.fit.rms_m)
    out.plate_rms_m = float(pp.fit.rms_m)
    out.n_face_points = int(rf.size)
    out.n_plate_points = int(rp.size)
    out.height_m = height_m
    out.width_mm = widths
    out.edges = edges
    out.noise_scale = scale
    return out
