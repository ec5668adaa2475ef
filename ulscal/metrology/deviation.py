r"""Signed cloud-to-mesh deviation of a registered scan, and the error against range and incidence.

Every scan point (jig frame) is compared with the nearest point of the jig model's mesh
(`ulscal.geometry.raycast.MeshRaycaster.closest_points` on a mesh with edges ≤ 50 mm, so that
the float32 queries stay exact to < 1 µm): the deviation is the distance, signed + outside the
material (along the outward normal of the nearest triangle). Points farther than ``trust_m``
from the model (other objects in the tank, gross outliers) are counted and left out of the
statistics.

Range is the cloud's ``range_m`` when it has one (the camera-ray length written by
``ulscal convert``), else the distance from the scanner (body origin). Incidence is the cloud's
``incidence_rad`` when it has one, else the angle between the registered model's outward
normal at the nearest surface point and the direction from that point to the scanner (the
model normal is exact; a normal fitted to the noisy points themselves would be off by
several degrees at 1 m).

Per range and incidence bin: count, mean (the bias), standard deviation, RMS, 95th percentile
of ``|dev|``, the RMS of the points' reported ``sigma_m`` × cos(incidence) (what the noise
should give along the normal), and their ratio — above 1 the scan is worse than its own
uncertainty claims.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["DeviationResult", "signed_deviation"]


@dataclass
class DeviationResult:
    """Signed deviations and their statistics.

    Attributes
    ----------
    signed_m : ndarray, shape (N,)
        Signed distance to the model, m (+ outside).
    object_index : ndarray of int, shape (N,)
        Nearest model object.
    range_m, incidence_rad : ndarray, shape (N,)
    valid : ndarray of bool, shape (N,)
        ``|signed_m| ≤ trust_m``.
    trust_m : float
    range_source, incidence_source : str
        Where range and incidence came from (``"cloud"`` or computed).
    summary : dict
    by_range, by_incidence : list of dict
    by_object : dict of str → dict
    """

    signed_m: np.ndarray
    object_index: np.ndarray
    range_m: np.ndarray
    incidence_rad: np.ndarray
    valid: np.ndarray
    trust_m: float
    range_source: str
    incidence_source: str
    summary: dict = field(default_factory=dict)
    by_range: list = field(default_factory=list)
    by_incidence: list = field(default_factory=list)
    by_object: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"trust_mm": self.trust_m * 1e3, "range_source": self.range_source,
                "incidence_source": self.incidence_source, "summary": self.summary,
                "by_range": self.by_range, "by_incidence": self.by_incidence, "by_object": self.by_object}


def _stats(dev, sig_n=None) -> dict:
    d = dev * 1e3
    out = {"n": int(d.size), "mean_mm": float(np.mean(d)), "std_mm": float(np.std(d, ddof=1)) if d.size > 1 else 0.0,
           "rms_mm": float(np.sqrt(np.mean(d * d))), "p95_abs_mm": float(np.percentile(np.abs(d), 95)),
           "median_abs_mm": float(np.median(np.abs(d)))}
    if sig_n is not None:
        s = float(np.sqrt(np.mean((sig_n * 1e3) ** 2)))
        out["sigma_reported_rms_mm"] = s
        out["rms_over_reported"] = out["std_mm"] / s if s > 0 else None
    return out


_MESH_CACHE: dict = {}


def _raycaster(jig):
    """The jig model's mesh (edges ≤ 50 mm) in a `MeshRaycaster`, cached per model."""
    key = (jig.name, jig.source)
    if key not in _MESH_CACHE:
        from ulscal.geometry.raycast import MeshRaycaster

        _MESH_CACHE[key] = MeshRaycaster.from_mesh(jig.mesh(max_edge_m=0.05))
    return _MESH_CACHE[key]


#: Points per block of the closest-point search in `signed_deviation`.
_CHUNK_POINTS = 1 << 19


def signed_deviation(p_jig, jig, *, origin_jig, range_m=None, incidence_rad=None, sigma_m=None,
                     trust_m: float = 0.02, range_bin_m: float = 0.1, incidence_bin_deg: float = 10.0,
                     min_bin_points: int = 20) -> DeviationResult:
    """Signed deviation of scan points from the jig model (module docstring).

    Parameters
    ----------
    p_jig : array_like, shape (N, 3)
        Registered scan points, jig frame, m.
    jig : ulscal.jigs.models.JigModel
    origin_jig : array_like, shape (3,)
        Scanner position (body origin) in the jig frame, m.
    range_m, incidence_rad, sigma_m : array_like, shape (N,), optional
        Per-point attributes of the cloud, if it has them.
    trust_m : float
        Points farther from the model are not part of the statistics.

    Returns
    -------
    DeviationResult
    """
    p = np.asarray(p_jig, dtype=float)
    o = np.asarray(origin_jig, dtype=float)
    rc = _raycaster(jig)
    tri_obj = rc.object_index
    dev, tri = np.empty(p.shape[0]), np.empty(p.shape[0], dtype=np.int64)
    inc_model = None if incidence_rad is not None else np.empty(p.shape[0])
    for a in range(0, p.shape[0], _CHUNK_POINTS):     # per point; in blocks so that N × 3 temporaries stay small
        b = min(a + _CHUNK_POINTS, p.shape[0])
        q, tri_c = rc.closest_points(p[a:b])
        n = rc.triangle_normal[tri_c]
        v = p[a:b] - q
        dist = np.linalg.norm(v, axis=1)
        dev[a:b] = np.where(np.einsum("ij,ij->i", v, n) >= 0, 1.0, -1.0) * dist
        tri[a:b] = tri_c
        if inc_model is not None:
            to_s = o - q
            to_s /= np.linalg.norm(to_s, axis=1, keepdims=True)
            inc_model[a:b] = np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", n, to_s)), 0.0, 1.0))
    if incidence_rad is not None:
        inc, inc_src = np.asarray(incidence_rad, dtype=float), "cloud"
    else:
        inc, inc_src = inc_model, "registered model normal and scanner position"
    if range_m is not None:
        rng, rng_src = np.asarray(range_m, dtype=float), "cloud"
    else:
        rng, rng_src = np.linalg.norm(p - o, axis=1), "distance from the scanner origin"
    valid = np.abs(dev) <= trust_m
    sig_n = None if sigma_m is None else np.asarray(sigma_m, dtype=float) * np.cos(inc)
    res = DeviationResult(dev, tri_obj[tri], rng, inc, valid, trust_m, rng_src, inc_src)
    if not valid.any():
        res.summary = {"n": int(p.shape[0]), "n_valid": 0}
        return res
    res.summary = {**_stats(dev[valid], None if sig_n is None else sig_n[valid]),
                   "n_total": int(p.shape[0]), "n_beyond_trust": int((~valid).sum())}
    edges = np.arange(np.floor(rng[valid].min() / range_bin_m) * range_bin_m,
                      rng[valid].max() + range_bin_m, range_bin_m)
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = valid & (rng >= lo) & (rng < hi)
        if m.sum() >= min_bin_points:
            res.by_range.append({"range_lo_m": float(lo), "range_hi_m": float(hi),
                                 **_stats(dev[m], None if sig_n is None else sig_n[m])})
    inc_deg = np.degrees(inc)
    for lo in np.arange(0.0, 90.0, incidence_bin_deg):
        m = valid & (inc_deg >= lo) & (inc_deg < lo + incidence_bin_deg)
        if m.sum() >= min_bin_points:
            res.by_incidence.append({"incidence_lo_deg": float(lo), "incidence_hi_deg": float(lo + incidence_bin_deg),
                                     **_stats(dev[m], None if sig_n is None else sig_n[m])})
    for k in np.unique(res.object_index[valid]):
        m = valid & (res.object_index == k)
        if m.sum() >= min_bin_points:
            res.by_object[jig.objects[int(k)].name] = _stats(dev[m], None if sig_n is None else sig_n[m])
    return res
